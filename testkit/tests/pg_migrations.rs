//! The PostgreSQL migrations (migrations/postgres/): they apply, two replicas applying them at
//! once is safe (sqlx serialises migrators with an advisory lock), and the schema they build
//! has the same tables, columns, keys and indexes as the SQLite migrations' (migrations/), so
//! the two cannot drift apart.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use opesel_testkit::postgres;
use sqlx::migrate::Migrator;
use sqlx::postgres::PgPoolOptions;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{Connection as _, PgPool, Row as _};

fn migrations_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations")
}

async fn pg_migrator() -> Migrator {
    Migrator::new(migrations_dir().join("postgres"))
        .await
        .unwrap()
}

async fn pool(url: &str) -> PgPool {
    PgPoolOptions::new()
        .max_connections(2)
        .connect(url)
        .await
        .unwrap()
}

async fn tables(pool: &PgPool) -> Vec<String> {
    sqlx::query_scalar(
        "SELECT table_name::text FROM information_schema.tables
         WHERE table_schema = 'public' AND table_name <> '_sqlx_migrations' ORDER BY 1",
    )
    .fetch_all(pool)
    .await
    .unwrap()
}

async fn applied(pool: &PgPool) -> Vec<(i64, bool)> {
    sqlx::query_as("SELECT version, success FROM _sqlx_migrations ORDER BY version")
        .fetch_all(pool)
        .await
        .unwrap()
}

/// The advisory lock sqlx's PostgreSQL migrator takes (sqlx-postgres `generate_lock_id`):
/// 0x3d32ad9e times the CRC-32 (ISO-HDLC) of the database's name.
fn sqlx_migration_lock_id(database: &str) -> i64 {
    0x3d32ad9e * i64::from(crc32(database.as_bytes()))
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn crc32_is_the_iso_hdlc_one() {
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
}

#[tokio::test]
async fn two_replicas_migrating_at_once_both_succeed_once() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let migrator = pg_migrator().await;
    assert!(migrator.iter().count() >= 1);
    let (a, b) = (pool(db.url()).await, pool(db.url()).await);
    let (ra, rb) = tokio::join!(migrator.run(&a), migrator.run(&b));
    ra.unwrap();
    rb.unwrap();
    let expected: Vec<(i64, bool)> = migrator.iter().map(|m| (m.version, true)).collect();
    assert_eq!(applied(&a).await, expected);
    assert!(tables(&a).await.contains(&"jobs".to_owned()));
    // A restart applies nothing and changes nothing.
    migrator.run(&b).await.unwrap();
    assert_eq!(applied(&b).await, expected);
}

/// What makes the concurrent start safe: each migrator waits for the database's advisory lock
/// before it even creates its bookkeeping table.
#[tokio::test]
async fn migrators_wait_for_the_advisory_lock() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let lock = sqlx_migration_lock_id(db.name());
    let mut holder = sqlx::PgConnection::connect(db.url()).await.unwrap();
    sqlx::query("SELECT pg_advisory_lock($1)")
        .bind(lock)
        .execute(&mut holder)
        .await
        .unwrap();

    let (a, b) = (pool(db.url()).await, pool(db.url()).await);
    let run = |p: PgPool| {
        tokio::spawn(async move {
            let m = pg_migrator().await;
            m.run(&p).await
        })
    };
    let (ta, tb) = (run(a.clone()), run(b.clone()));
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert!(
        !ta.is_finished() && !tb.is_finished(),
        "a migrator ran past the held lock"
    );
    let waiting: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM pg_locks l JOIN pg_database d ON d.oid = l.database
         WHERE l.locktype = 'advisory' AND NOT l.granted AND d.datname = current_database()",
    )
    .fetch_one(&mut holder)
    .await
    .unwrap();
    assert_eq!(
        waiting, 2,
        "both migrators should be queued on the advisory lock"
    );
    assert!(
        tables(&a).await.is_empty(),
        "a migrator created tables while locked out"
    );

    sqlx::query("SELECT pg_advisory_unlock($1)")
        .bind(lock)
        .execute(&mut holder)
        .await
        .unwrap();
    ta.await.unwrap().unwrap();
    tb.await.unwrap().unwrap();
    let expected: Vec<(i64, bool)> = pg_migrator()
        .await
        .iter()
        .map(|m| (m.version, true))
        .collect();
    assert_eq!(applied(&b).await, expected);
}

/// A column as both schemas describe it: type class, NOT NULL, position in the primary key.
#[derive(Debug, PartialEq, Eq, Clone)]
struct Column {
    ty: &'static str,
    not_null: bool,
    pk: i64,
}

/// An index created by CREATE INDEX (not one backing a key): unique, partial.
type Indexes = BTreeMap<String, (bool, bool)>;
type Schema = BTreeMap<(String, String), Column>;

/// The PostgreSQL types each SQLite declared type may become.
fn sqlite_class(decl: &str) -> &'static str {
    match decl.to_ascii_uppercase().as_str() {
        "INTEGER" => "integer",
        "REAL" => "real",
        "TEXT" => "text",
        "BLOB" => "blob",
        other => panic!("SQLite type {other} has no PostgreSQL counterpart in this test"),
    }
}

fn pg_class(data_type: &str) -> &'static str {
    match data_type {
        // 0/1 flags in SQLite are BOOLEAN in PostgreSQL.
        "bigint" | "boolean" => "integer",
        "double precision" => "real",
        "text" => "text",
        "bytea" => "blob",
        other => panic!("PostgreSQL type {other} is not one the schemas share"),
    }
}

async fn sqlite_schema(file: &Path) -> (Schema, Indexes) {
    let opts = SqliteConnectOptions::new()
        .filename(file)
        .create_if_missing(true);
    let mut conn = sqlx::SqliteConnection::connect_with(&opts).await.unwrap();
    Migrator::new(migrations_dir())
        .await
        .unwrap()
        .run(&mut conn)
        .await
        .unwrap();
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table'
         AND name NOT LIKE 'sqlite_%' AND name <> '_sqlx_migrations'",
    )
    .fetch_all(&mut conn)
    .await
    .unwrap();
    let (mut schema, mut indexes) = (Schema::new(), Indexes::new());
    for t in tables {
        let cols = sqlx::query(r#"SELECT name, type, "notnull", pk FROM pragma_table_info(?1)"#)
            .bind(&t)
            .fetch_all(&mut conn)
            .await
            .unwrap();
        for c in cols {
            let pk: i64 = c.get("pk");
            let column = Column {
                ty: sqlite_class(c.get::<String, _>("type").as_str()),
                // SQLite lets a non-INTEGER primary key be NULL; PostgreSQL never does, and
                // the coordinator never writes one.
                not_null: c.get::<i64, _>("notnull") == 1 || pk > 0,
                pk,
            };
            schema.insert((t.clone(), c.get("name")), column);
        }
        let idx = sqlx::query(
            r#"SELECT name, "unique", partial FROM pragma_index_list(?1) WHERE origin = 'c'"#,
        )
        .bind(&t)
        .fetch_all(&mut conn)
        .await
        .unwrap();
        for i in idx {
            let unique: i64 = i.get("unique");
            let partial: i64 = i.get("partial");
            indexes.insert(i.get("name"), (unique == 1, partial == 1));
        }
    }
    (schema, indexes)
}

async fn pg_schema(pool: &PgPool) -> (Schema, Indexes) {
    let pks: BTreeMap<(String, String), i64> = sqlx::query_as::<_, (String, String, i32)>(
        "SELECT k.table_name::text, k.column_name::text, k.ordinal_position::int
         FROM information_schema.table_constraints c
         JOIN information_schema.key_column_usage k
           ON k.constraint_name = c.constraint_name AND k.table_schema = c.table_schema
         WHERE c.constraint_type = 'PRIMARY KEY' AND c.table_schema = 'public'",
    )
    .fetch_all(pool)
    .await
    .unwrap()
    .into_iter()
    .map(|(t, c, n)| ((t, c), i64::from(n)))
    .collect();
    let cols = sqlx::query_as::<_, (String, String, String, String)>(
        "SELECT table_name::text, column_name::text, data_type::text, is_nullable::text
         FROM information_schema.columns
         WHERE table_schema = 'public' AND table_name <> '_sqlx_migrations'",
    )
    .fetch_all(pool)
    .await
    .unwrap();
    let schema = cols
        .into_iter()
        .map(|(t, c, ty, nullable)| {
            let pk = pks.get(&(t.clone(), c.clone())).copied().unwrap_or(0);
            let column = Column {
                ty: pg_class(&ty),
                not_null: nullable == "NO",
                pk,
            };
            ((t, c), column)
        })
        .collect();
    let indexes = sqlx::query_as::<_, (String, bool, bool)>(
        "SELECT c.relname::text, i.indisunique, i.indpred IS NOT NULL
         FROM pg_index i
         JOIN pg_class c ON c.oid = i.indexrelid
         JOIN pg_namespace n ON n.oid = c.relnamespace
         WHERE n.nspname = 'public'
           AND NOT EXISTS (SELECT 1 FROM pg_constraint k WHERE k.conindid = i.indexrelid)",
    )
    .fetch_all(pool)
    .await
    .unwrap()
    .into_iter()
    .map(|(name, unique, partial)| (name, (unique, partial)))
    .collect();
    (schema, indexes)
}

#[tokio::test]
async fn both_databases_get_the_same_schema() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let sqlite_migrations = Migrator::new(migrations_dir()).await.unwrap();
    let pg_migrations = pg_migrator().await;
    let versions = |m: &Migrator| -> Vec<(i64, String)> {
        m.iter()
            .map(|m| (m.version, m.description.to_string()))
            .collect()
    };
    assert_eq!(
        versions(&pg_migrations),
        versions(&sqlite_migrations),
        "migration files"
    );

    let tmp = tempfile::tempdir().unwrap();
    let (lite, lite_idx) = sqlite_schema(&tmp.path().join("schema.db")).await;
    let pool = pool(db.url()).await;
    pg_migrations.run(&pool).await.unwrap();
    let (pg, pg_idx) = pg_schema(&pool).await;

    assert!(lite.len() > 50, "the SQLite schema was not read: {lite:?}");
    for (key, col) in &lite {
        assert_eq!(
            pg.get(key),
            Some(col),
            "column {}.{} (SQLite {col:?})",
            key.0,
            key.1
        );
    }
    for key in pg.keys() {
        assert!(
            lite.contains_key(key),
            "column {}.{} exists only in PostgreSQL",
            key.0,
            key.1
        );
    }
    assert!(lite_idx.len() >= 6, "{lite_idx:?}");
    assert_eq!(pg_idx, lite_idx, "indexes (name -> unique, partial)");
}
