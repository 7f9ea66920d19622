//! `opesel server --db postgres://…` as real processes on the test kit's PostgreSQL: a
//! malformed URL, an unreachable server, refused credentials and a database whose schema is
//! newer than the binary each stop it before it listens, with one line on stderr and exit 2
//! (never a panic); two replicas started at once on one database both serve it.

use opesel_testkit::postgres;
use opesel_testkit::processes::{refused_server, start_server_quiet, Proc};
use sqlx::Connection as _;

/// Runs `opesel server --db DB` expecting it to refuse to start: its exit code and stderr.
fn refused(db: &str) -> (Option<i32>, String) {
    let out = refused_server(db, "t", &[]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!stdout.contains("listening"), "it started: {stdout}");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Asserts the refusal: exit 2 and exactly one line, `error: …` containing `want`.
fn assert_one_line(db: &str, want: &str) -> String {
    let (code, stderr) = refused(db);
    assert_eq!(code, Some(2), "{db}: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{db}: {stderr}");
    assert!(stderr.starts_with("error: "), "{db}: {stderr}");
    assert!(stderr.contains(want), "{db}: wanted {want:?} in {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    stderr
}

/// Starts a replica on `db` and returns it with its base URL once it listens.
fn start(db: &str) -> (Proc, String) {
    start_server_quiet(db, "secret")
}

/// Runs statements on `url` (a superuser's).
fn sql(url: &str, statements: &[&str]) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
        for s in statements {
            sqlx::raw_sql(s).execute(&mut conn).await.unwrap();
        }
        conn.close().await.unwrap();
    });
}

#[test]
fn a_malformed_postgres_url_exits_2_with_one_line() {
    for (url, want) in [
        ("postgres://opesel@localhost:99999/opesel", "port `99999`"),
        ("postgres://opesel@/opesel", "no host"),
        ("postgres://opesel:hunter2@db/a/b", "not a database name"),
        (
            "mysql://opesel@localhost/opesel",
            "unsupported database `mysql`",
        ),
    ] {
        let line = assert_one_line(url, want);
        assert!(!line.contains("hunter2"), "{line}");
    }
}

#[test]
fn an_unreachable_database_exits_2_with_one_line() {
    // A loopback port nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("postgres://opesel:hunter2@127.0.0.1:{port}/opesel");
    let line = assert_one_line(&url, "cannot reach PostgreSQL at");
    assert!(
        line.contains(&format!("opesel:***@127.0.0.1:{port}/opesel")),
        "{line}"
    );
    assert!(!line.contains("hunter2"), "{line}");
}

#[test]
fn refused_credentials_exit_2_with_one_line() {
    if postgres::postgres_or_skip().is_none() {
        return;
    }
    // A cluster of its own: this test changes how it authenticates.
    let cluster = postgres::Cluster::start().expect("a PostgreSQL cluster");
    let db = cluster.create_database().unwrap();
    let admin = cluster.url("postgres");
    sql(&admin, &["CREATE ROLE opesel_pw LOGIN PASSWORD 'right'"]);
    // The first matching line wins: this role must give its password over TCP.
    let hba = cluster.dir().join("data").join("pg_hba.conf");
    let rest = std::fs::read_to_string(&hba).unwrap();
    std::fs::write(
        &hba,
        format!("host all opesel_pw 127.0.0.1/32 scram-sha-256\n{rest}"),
    )
    .unwrap();
    sql(&admin, &["SELECT pg_reload_conf()"]);
    let port = cluster.port();
    let wrong = format!("postgres://opesel_pw:wrong@127.0.0.1:{port}/{}", db.name());
    let line = assert_one_line(&wrong, "refused the credentials");
    assert!(!line.contains(":wrong@"), "{line}");
    let nobody = format!("postgres://nobody_here@127.0.0.1:{port}/{}", db.name());
    assert_one_line(&nobody, "refused the user");
    let missing = format!("postgres://opesel_pw:right@127.0.0.1:{port}/no_such_db");
    assert_one_line(&missing, "does not exist");
    // The right password gets in.
    let right = format!("postgres://opesel_pw:right@127.0.0.1:{port}/{}", db.name());
    sql(
        &cluster.url(db.name()),
        &["GRANT ALL ON SCHEMA public TO opesel_pw"],
    );
    let (child, _) = start(&right);
    child.terminate();
}

#[test]
fn a_database_with_a_newer_schema_exits_2_with_one_line() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let (child, _) = start(db.url());
    child.terminate();
    // What a newer opesel would leave behind: one more applied migration.
    sql(
        db.url(),
        &["INSERT INTO _sqlx_migrations
               (version, description, installed_on, success, checksum, execution_time)
           VALUES (99990101000000, 'from a newer opesel', now(), true, '\\x00', 0)"],
    );
    assert_one_line(
        db.url(),
        "has schema version 99990101000000, newer than this opesel",
    );
}

#[test]
fn two_replicas_starting_at_once_share_the_database() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    // Both apply the migrations at once on the fresh database.
    let url = db.url().to_owned();
    let other = std::thread::spawn({
        let url = url.clone();
        move || start(&url)
    });
    let (a, url_a) = start(&url);
    let (b, url_b) = other.join().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let client = reqwest::Client::new();
        for base in [&url_a, &url_b] {
            let r = client.get(format!("{base}/readyz")).send().await.unwrap();
            assert_eq!(r.status(), 200, "{base}");
        }
        // Written through one replica, read through the other.
        let r = client
            .post(format!("{url_a}/v1/datasets/simulate"))
            .bearer_auth("secret")
            .json(&serde_json::json!({"behavior": {"type": "uniform"}, "episodes": 5, "seed": 1}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201);
        let v: serde_json::Value = r.json().await.unwrap();
        let id = v["id"].as_str().unwrap();
        let r = client
            .get(format!("{url_b}/v1/datasets/{id}"))
            .bearer_auth("secret")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["episodes"], 5);
    });
    a.terminate();
    b.terminate();
}
