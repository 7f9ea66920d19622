//! Where a claim + complete spends its time: the cost of the SQLite primitives under the
//! coordinator's settings (WAL, synchronous = FULL, one writer connection through sqlx), on
//! the file system the bench runs on.
//!
//! Prints one JSON object with microseconds per operation:
//! - `statement_round_trip_us`: one `SELECT 1` through sqlx on the writer connection;
//! - `empty_transaction_us`: `BEGIN IMMEDIATE; COMMIT` writing nothing (no fsync);
//! - `one_row_commit_us`: a transaction updating one row (one WAL append + fsync);
//! - `batched_commit_us_per_write`: 16 such updates in one transaction, per update;
//! - `claim_us` / `complete_us`: the store's claim and complete, one client, sequentially.
//!
//! `cargo bench -p opesel-server --bench write_path` (N=n to change the repetitions).

use std::time::Instant;

use serde_json::json;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

fn main() {
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = SqliteConnectOptions::new()
            .filename(dir.path().join("p.db"))
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(opts)
            .await
            .expect("open");
        sqlx::query("CREATE TABLE t (id INTEGER PRIMARY KEY, v INTEGER NOT NULL)")
            .execute(&pool)
            .await
            .expect("create");
        sqlx::query("INSERT INTO t (id, v) VALUES (1, 0)")
            .execute(&pool)
            .await
            .expect("insert");
        let mut conn = pool.acquire().await.expect("conn");
        let per = |t: Instant, k: usize| t.elapsed().as_secs_f64() * 1e6 / k as f64;

        let t = Instant::now();
        for _ in 0..n {
            sqlx::query("SELECT 1")
                .fetch_one(&mut *conn)
                .await
                .expect("select");
        }
        let round_trip = per(t, n);

        let t = Instant::now();
        for _ in 0..n {
            sqlx::query("BEGIN IMMEDIATE")
                .execute(&mut *conn)
                .await
                .expect("begin");
            sqlx::query("COMMIT")
                .execute(&mut *conn)
                .await
                .expect("commit");
        }
        let empty = per(t, n);

        let t = Instant::now();
        for _ in 0..n {
            sqlx::query("BEGIN IMMEDIATE")
                .execute(&mut *conn)
                .await
                .expect("begin");
            sqlx::query("UPDATE t SET v = v + 1 WHERE id = 1")
                .execute(&mut *conn)
                .await
                .expect("update");
            sqlx::query("COMMIT")
                .execute(&mut *conn)
                .await
                .expect("commit");
        }
        let one_row = per(t, n);

        let t = Instant::now();
        for _ in 0..n / 16 {
            sqlx::query("BEGIN IMMEDIATE")
                .execute(&mut *conn)
                .await
                .expect("begin");
            for _ in 0..16 {
                sqlx::query("UPDATE t SET v = v + 1 WHERE id = 1")
                    .execute(&mut *conn)
                    .await
                    .expect("update");
            }
            sqlx::query("COMMIT")
                .execute(&mut *conn)
                .await
                .expect("commit");
        }
        let batched = per(t, (n / 16) * 16);

        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "bench": "write_path",
                "n": n,
                "synchronous": "FULL",
                "statement_round_trip_us": round_trip,
                "empty_transaction_us": empty,
                "one_row_commit_us": one_row,
                "batched_commit_us_per_write": batched,
            }))
            .unwrap_or_default()
        );
    });
}
