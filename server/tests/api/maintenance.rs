//! Bounded storage: pruning the bulky data of old terminal jobs without losing a study's
//! results, and a WAL that shrinks once a pinned reader lets go.

use reqwest::StatusCode;
use serde_json::Value;
use sqlx::{ConnectOptions, Connection};

use crate::helpers::*;

/// Claims and completes everything claimable; returns the last completion (job and result).
async fn run_all(app: &TestApp) -> Option<(opesel_protocol::jobs::ClaimedJob, Value)> {
    let mut last = None;
    while let Some(job) = app.claim("w").await {
        let (r, a) = scripted_result(app, &job).await;
        let (s, v) = app.complete(&job, r.clone(), a).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        last = Some((job, v));
    }
    last
}

#[tokio::test]
async fn old_terminal_jobs_of_finished_studies_lose_their_bulk_but_no_result() {
    let app = TestApp::spawn().await;
    let retention = app.config.retention_ms;
    let val = app.simulate(10, 3).await;
    let s1 = create_study(&app, &uploaded_am_study(&app, &val, 3, 1).await).await;
    // The first attempt of the AM fit fails (its error text is bulk), the retry succeeds.
    let fit = app.claim("w").await.unwrap();
    let (s, _) = app.fail(&fit, &"disk full ".repeat(100), true).await;
    assert_eq!(s, StatusCode::OK);
    app.clock.advance(60_000);
    let (last, last_resp) = run_all(&app).await.unwrap();
    let (_, st1) = app.get(&format!("/v1/studies/{s1}")).await;
    assert_eq!(st1["state"], "completed", "{st1}");
    let s1_jobs: u64 = st1["jobs_by_state"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| n.as_u64().unwrap())
        .sum();

    // A second study, still running, with one completed job: never pruned.
    let mut spec2 = uploaded_am_study(&app, &val, 2, 1).await;
    spec2["name"] = "second".into();
    let s2 = create_study(&app, &spec2).await;
    let j2 = app.claim("w").await.unwrap();
    assert_eq!(j2.study_id.unwrap().to_string(), s2);
    let (r, a) = scripted_result(&app, &j2).await;
    assert_eq!(app.complete(&j2, r, a).await.0, StatusCode::OK);

    let (_, report_before) = app.get(&format!("/v1/studies/{s1}/report")).await;
    let fit_before = app.job(fit.job_id.0).await;
    assert!(fit_before["attempts"][0]["error"].is_string());

    // Inside the retention nothing goes.
    app.clock.advance(retention - 120_000);
    let m = app.coordinator.maintain().await.unwrap();
    assert_eq!(m.pruned_jobs, 0);

    // Past it, exactly the finished study's jobs are pruned, once.
    app.clock.advance(180_000);
    let m = app.coordinator.maintain().await.unwrap();
    assert_eq!(m.pruned_jobs, s1_jobs);
    assert_eq!(app.coordinator.maintain().await.unwrap().pruned_jobs, 0);
    assert_eq!(app.metric("opesel_pruned_jobs_total").await, s1_jobs as f64);

    // What the study produced is all still there.
    let (s, report_after) = app.get(&format!("/v1/studies/{s1}/report")).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(report_before, report_after);
    let fit_after = app.job(fit.job_id.0).await;
    assert_eq!(fit_after["state"], "completed");
    assert_eq!(fit_after["result"], fit_before["result"]);
    assert_eq!(fit_after["attempts"][0]["outcome"], "failed");
    assert!(fit_after["attempts"][0]["error"].is_null(), "{fit_after}");
    assert_eq!(fit_after["last_error"], fit_before["last_error"]);
    // A late duplicate of an acknowledged completion still replays its answer.
    let (r, a) = scripted_result(&app, &last).await;
    let (s, again) = app.complete(&last, r, a).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(again, last_resp);
    // The running study carries on untouched.
    assert_eq!(app.job(j2.job_id.0).await["state"], "completed");
    assert!(run_all(&app).await.is_some());
    let (_, st2) = app.get(&format!("/v1/studies/{s2}")).await;
    assert_eq!(st2["state"], "completed", "{st2}");
}

fn wal_len(app: &TestApp) -> u64 {
    let mut p = app.db.as_os_str().to_owned();
    p.push("-wal");
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

#[tokio::test]
async fn the_wal_shrinks_after_a_pinned_reader_lets_go() {
    let app = TestApp::spawn().await;
    let limit = app.config.wal_size_limit_bytes;
    // A reader holding an old snapshot: no checkpoint may overwrite what it still reads.
    let mut reader = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(&app.db)
        .read_only(true)
        .connect()
        .await
        .unwrap();
    let mut snapshot = reader.begin().await.unwrap();
    sqlx::query("SELECT COUNT(*) FROM artifacts")
        .fetch_one(&mut *snapshot)
        .await
        .unwrap();
    let mut hashes = Vec::new();
    for i in 0..24u8 {
        hashes.push(app.put_artifact(&vec![i; 64 << 10]).await);
    }
    let grown = wal_len(&app);
    assert!(grown > 4 * limit, "the WAL grew to {grown}");
    let m = app.coordinator.maintain().await.unwrap();
    assert!(!m.log.complete, "{m:?}");
    assert!(wal_len(&app) > limit, "the pinned reader keeps the log");

    snapshot.commit().await.unwrap();
    let m = app.coordinator.maintain().await.unwrap();
    assert!(m.log.complete && m.log.truncated, "{m:?}");
    assert_eq!(m.log.log_bytes_before, grown);
    assert!(wal_len(&app) <= limit, "{}", wal_len(&app));
    // Everything is in the database file now, and reads back.
    let back = app
        .client
        .get(app.url(&format!("/v1/artifacts/{}", hashes[23])))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert_eq!(back.to_vec(), vec![23u8; 64 << 10]);
    // Writes go on as before.
    assert_eq!(app.simulate(5, 9).await.len(), 64);
}
