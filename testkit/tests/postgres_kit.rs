//! The PostgreSQL part of the test kit: the clusters it starts are real, usable, separate per
//! database, and gone afterwards, also when the process exits without dropping them.

use std::io::{BufRead as _, Write as _};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use opesel_testkit::postgres::{self, Cluster};
use sqlx::{Connection as _, PgConnection};

/// Set in the child process of `an_exiting_process_leaves_no_cluster_behind`.
const CHILD_ENV: &str = "OPESEL_TESTKIT_PG_CHILD";

async fn connect(url: &str) -> PgConnection {
    PgConnection::connect(url)
        .await
        .unwrap_or_else(|e| panic!("connecting to {url}: {e}"))
}

async fn exists(admin: &mut PgConnection, name: &str) -> bool {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM pg_database WHERE datname = $1)")
        .bind(name)
        .fetch_one(admin)
        .await
        .unwrap()
}

async fn port_refuses(port: u16) -> bool {
    tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
}

#[tokio::test]
async fn fresh_databases_answer_and_are_distinct() {
    let Some(a) = postgres::postgres_or_skip() else {
        return;
    };
    let Some(b) = postgres::postgres_or_skip() else {
        return;
    };
    assert_ne!(a.name(), b.name());
    assert_ne!(a.url(), b.url());
    assert!(
        a.url().starts_with("postgres://postgres@127.0.0.1:"),
        "{}",
        a.url()
    );

    let mut ca = connect(a.url()).await;
    let mut cb = connect(b.url()).await;
    let one: i32 = sqlx::query_scalar("SELECT 1")
        .fetch_one(&mut ca)
        .await
        .unwrap();
    assert_eq!(one, 1);
    let name_a: String = sqlx::query_scalar("SELECT current_database()")
        .fetch_one(&mut ca)
        .await
        .unwrap();
    let name_b: String = sqlx::query_scalar("SELECT current_database()")
        .fetch_one(&mut cb)
        .await
        .unwrap();
    assert_eq!(name_a, a.name());
    assert_eq!(name_b, b.name());

    // What one test writes, the other does not see.
    sqlx::raw_sql("CREATE TABLE t (x BIGINT); INSERT INTO t VALUES (7)")
        .execute(&mut ca)
        .await
        .unwrap();
    let in_b: Option<String> = sqlx::query_scalar("SELECT to_regclass('t')::text")
        .fetch_one(&mut cb)
        .await
        .unwrap();
    assert_eq!(
        in_b,
        None,
        "database {} sees a table of {}",
        b.name(),
        a.name()
    );
}

#[tokio::test]
async fn a_dropped_database_is_gone() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let cluster = postgres::shared_cluster().unwrap();
    let name = db.name().to_owned();
    let mut admin = connect(&cluster.url("postgres")).await;
    // An open connection does not keep it alive.
    let _open = connect(db.url()).await;
    assert!(exists(&mut admin, &name).await);
    drop(db);
    assert!(!exists(&mut admin, &name).await);
}

#[tokio::test]
async fn a_dropped_cluster_stops_and_leaves_no_directory() {
    if postgres::postgres_or_skip().is_none() {
        return;
    }
    let cluster = Cluster::start().unwrap();
    let dir = cluster.dir().to_path_buf();
    let port = cluster.port();
    assert_ne!(port, postgres::shared_cluster().unwrap().port());
    assert!(dir.join("data").join("PG_VERSION").is_file());
    let db = cluster.create_database().unwrap();
    let mut conn = connect(db.url()).await;
    let one: i32 = sqlx::query_scalar("SELECT 1")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(one, 1);
    drop(conn);
    drop(db);

    drop(cluster);
    assert!(!dir.exists(), "{} is still there", dir.display());
    assert!(port_refuses(port).await, "port {port} still answers");
}

#[tokio::test]
async fn a_crashed_server_starts_again_with_its_data() {
    if postgres::postgres_or_skip().is_none() {
        return;
    }
    let cluster = Cluster::start().unwrap();
    let db = cluster.create_database().unwrap();
    let mut conn = connect(db.url()).await;
    sqlx::raw_sql("CREATE TABLE t (x BIGINT); INSERT INTO t VALUES (42)")
        .execute(&mut conn)
        .await
        .unwrap();

    cluster.crash().unwrap();
    assert!(sqlx::query("SELECT 1").execute(&mut conn).await.is_err());
    assert!(PgConnection::connect(db.url()).await.is_err());

    cluster.start_again().unwrap();
    let mut conn = connect(db.url()).await;
    let x: i64 = sqlx::query_scalar("SELECT x FROM t")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(x, 42, "a committed row was lost in the crash");
}

/// The shared cluster lives in a static and is never dropped: the watchdog must clean up when
/// the process ends. A child process (this test binary again) starts it and exits at once.
#[test]
fn an_exiting_process_leaves_no_cluster_behind() {
    if std::env::var_os(CHILD_ENV).is_some() {
        let cluster = postgres::shared_cluster().unwrap();
        let mut out = std::io::stdout();
        writeln!(out, "dir={}", cluster.dir().display()).unwrap();
        writeln!(out, "port={}", cluster.port()).unwrap();
        out.flush().unwrap();
        // No destructor runs.
        std::process::exit(0);
    }
    if postgres::postgres_or_skip().is_none() {
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let child = Command::new(exe)
        .args([
            "--exact",
            "an_exiting_process_leaves_no_cluster_behind",
            "--nocapture",
        ])
        .env(CHILD_ENV, "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .output()
        .unwrap();
    assert!(child.status.success(), "child: {}", child.status);
    let (mut dir, mut port) = (None, None);
    for line in child.stdout.lines() {
        let line = line.unwrap();
        if let Some(d) = line.strip_prefix("dir=") {
            dir = Some(PathBuf::from(d));
        } else if let Some(p) = line.strip_prefix("port=") {
            port = Some(p.parse::<u16>().unwrap());
        }
    }
    let (dir, port) = (
        dir.expect("the child's dir"),
        port.expect("the child's port"),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while dir.exists() || std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
        assert!(
            Instant::now() < deadline,
            "30 s after the process exited, {} exists: {} and port {port} answers: {}",
            dir.display(),
            dir.exists(),
            std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}
