//! `opesel server` end to end: usage errors exit 2 with one line; a real process serves the
//! API on a free port, answers health and authenticated requests, keeps its data across a
//! restart on the same file, and stops on SIGTERM.

use std::process::Command;

use opesel_testkit::processes::{refused_server, start_server_quiet, Proc};

fn opesel() -> Command {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
}

#[test]
fn usage_errors_exit_2_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    for args in [
        vec!["server", "--db", db],
        vec![
            "server",
            "--db",
            db,
            "--token",
            "t",
            "--listen",
            "not-an-address",
        ],
        vec!["server", "--db", db, "--token", "t", "--max-attempts", "0"],
        vec!["server", "--db", "/no/such/dir/c.db", "--token", "t"],
    ] {
        let out = opesel()
            .args(&args)
            .env_remove("OPESEL_TOKENS")
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.starts_with("error: "), "{err}");
    }
}

#[test]
fn the_upload_limit_is_bounded_by_where_artifacts_are_stored() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    // Artifact files (always on SQLite): up to 64 GiB; without them (PostgreSQL without
    // --artifact-dir) each artifact is one database value, so at most 953 MiB.
    for (args, says) in [
        (vec!["--db", db, "--max-upload-mib", "65537"], "1..=65536"),
        (
            vec![
                "--db",
                "postgres://u@127.0.0.1:1/x",
                "--max-upload-mib",
                "954",
            ],
            "without --artifact-dir",
        ),
    ] {
        let out = opesel_server(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("error: --max-upload-mib") && err.contains(says),
            "{err}"
        );
    }
}

fn opesel_server(args: &[&str]) -> std::process::Output {
    opesel()
        .arg("server")
        .args(args)
        .args(["--token", "t"])
        .env_remove("OPESEL_TOKENS")
        .env_remove("OPESEL_DB")
        .output()
        .unwrap()
}

/// Starts the server on port 0 and returns it with its base URL.
fn start(db: &str) -> (Proc, String) {
    start_server_quiet(db, "secret")
}

#[test]
fn serves_and_keeps_data_across_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (child, url) = start(db);
    let client = reqwest::Client::new();
    let id = rt.block_on(async {
        let h = client.get(format!("{url}/healthz")).send().await.unwrap();
        assert_eq!(h.status(), 200);
        let r = client
            .get(format!("{url}/v1/studies"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 401);
        let r = client
            .post(format!("{url}/v1/datasets/simulate"))
            .bearer_auth("secret")
            .json(&serde_json::json!({"behavior": {"type": "uniform"}, "episodes": 5, "seed": 1}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201);
        let v: serde_json::Value = r.json().await.unwrap();
        v["id"].as_str().unwrap().to_owned()
    });
    child.terminate();
    let (child, url) = start(db);
    rt.block_on(async {
        let r = client
            .get(format!("{url}/v1/datasets/{id}"))
            .bearer_auth("secret")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["episodes"], 5);
    });
    child.terminate();
}

/// Runs `opesel server` on `db` expecting it to refuse to start: returns its exit code,
/// stdout and stderr.
fn refused(db: &str, extra: &[&str]) -> (Option<i32>, String, String) {
    let out = refused_server(db, "t", extra);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_second_coordinator_on_the_same_file_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    let (first, url) = start(db);
    let (code, stdout, stderr) = refused(db, &[]);
    assert_eq!(code, Some(2), "{stdout} {stderr}");
    assert!(!stdout.contains("listening"), "{stdout}");
    assert!(
        stderr.contains("another coordinator is already serving"),
        "{stderr}"
    );
    // The first one is unaffected.
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let r = reqwest::get(format!("{url}/readyz")).await.unwrap();
        assert_eq!(r.status(), 200);
    });
    first.terminate();
    // Once it stopped, the file can be served again.
    let (again, _) = start(db);
    again.terminate();
}

#[test]
fn a_damaged_database_is_refused_at_start_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    let (child, url) = start(db);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let client = reqwest::Client::new();
        // Enough rows that the file has many pages of b-tree.
        for seed in 1..=12 {
            let r = client
                .post(format!("{url}/v1/datasets/simulate"))
                .bearer_auth("secret")
                .json(&serde_json::json!({"behavior": {"type": "uniform"}, "episodes": 50, "seed": seed}))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 201);
        }
    });
    child.terminate();
    // Overwrite pages in the middle of the file (not the header page) with garbage.
    let mut bytes = std::fs::read(db).unwrap();
    let pages = bytes.len() / 4096;
    assert!(pages > 8, "{pages} pages");
    for page in [pages / 3, pages / 2, 2 * pages / 3] {
        bytes[page * 4096..(page + 1) * 4096].fill(0xA7);
    }
    std::fs::write(db, &bytes).unwrap();
    let (code, stdout, stderr) = refused(db, &[]);
    assert_eq!(code, Some(2), "{stdout} {stderr}");
    assert!(!stdout.contains("listening"), "{stdout}");
    assert!(stderr.contains("is damaged"), "{stderr}");
    assert!(stderr.contains("--skip-quick-check"), "{stderr}");
}

#[test]
fn a_database_with_a_newer_schema_is_refused_with_one_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.db");
    let db = db.to_str().unwrap();
    let (child, _) = start(db);
    child.terminate();
    // What a newer opesel would leave behind: one more applied migration.
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        use sqlx::ConnectOptions;
        let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(db)
            .connect()
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO _sqlx_migrations
                 (version, description, installed_on, success, checksum, execution_time)
             VALUES (99990101000000, 'from a newer opesel', CURRENT_TIMESTAMP, 1, x'00', 0)",
        )
        .execute(&mut conn)
        .await
        .unwrap();
    });
    let (code, stdout, stderr) = refused(db, &[]);
    assert_eq!(code, Some(2), "{stdout} {stderr}");
    assert!(!stdout.contains("listening"), "{stdout}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains("has schema version 99990101000000, newer than this opesel"),
        "{stderr}"
    );
}
