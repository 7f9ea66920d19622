//! Graceful shutdown (R12): a draining coordinator refuses claims with 503 + `Retry-After`,
//! keeps serving heartbeats and reports, expires no lease, and stops within its timeouts.

use std::sync::atomic::Ordering;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{json, Value};

use opesel_protocol::jobs::ClaimedJob;

use crate::helpers::*;

/// One answer of the load, kept for the assertions at the end.
struct Answer {
    what: String,
    status: StatusCode,
    retry_after: Option<String>,
    body: Value,
}

async fn post(app: &TestApp, what: String, path: String, body: Value) -> Answer {
    let resp = app
        .client
        .post(app.url(&path))
        .bearer_auth(TOKEN)
        .json(&body)
        .send()
        .await
        .expect("the draining coordinator still accepts requests");
    let status = resp.status();
    let retry_after = resp
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let body = resp.json().await.unwrap_or(Value::Null);
    Answer {
        what,
        status,
        retry_after,
        body,
    }
}

async fn claim(app: &TestApp, worker: &str) -> Answer {
    post(
        app,
        format!("claim by {worker}"),
        "/v1/jobs/claim".into(),
        json!({"worker_id": worker}),
    )
    .await
}

async fn heartbeat(app: &TestApp, job: &ClaimedJob) -> Answer {
    post(
        app,
        format!("heartbeat of job {}", job.job_id),
        format!("/v1/jobs/{}/heartbeat", job.job_id),
        json!({"attempt": job.attempt, "lease_token": job.lease_token}),
    )
    .await
}

/// The AM study of four uploaded policies with its model fitted: four AM jobs available.
async fn four_am_jobs(app: &TestApp) {
    let val = app.simulate(20, 2).await;
    create_study(app, &uploaded_am_study(app, &val, 4, 1).await).await;
    let fit = app.claim("fitter").await.expect("the AM-model fit");
    let (r, a) = scripted_result(app, &fit).await;
    assert_eq!(app.complete(&fit, r, a).await.0, StatusCode::OK);
}

#[tokio::test]
async fn a_draining_coordinator_refuses_claims_and_serves_reports_until_leases_settle() {
    let mut app = TestApp::spawn().await;
    four_am_jobs(&app).await;
    let mut leases = Vec::new();
    for w in ["w1", "w2", "w3"] {
        leases.push(app.claim(w).await.expect("an AM job"));
    }
    // One AM job is left: a claim would get it, were the coordinator not draining. A long
    // poll for a kind that has no job is waiting when the shutdown starts (or arrives just
    // after): either way it is refused, not answered "no job".
    let long_poll = post(
        &app,
        "long-poll claim".into(),
        "/v1/jobs/claim".into(),
        json!({"worker_id": "poller", "kinds": ["ground_truth"], "wait_ms": 2_000}),
    );
    let (long_poll, ()) = tokio::join!(long_poll, app.begin_shutdown());
    let mut answers = vec![long_poll];

    let (s, _) = app.get("/readyz").await;
    assert_eq!(
        s,
        StatusCode::SERVICE_UNAVAILABLE,
        "not ready while draining"
    );

    // Rounds of concurrent claims (from lease holders and from an idle worker) and
    // heartbeats; between rounds the clock moves 0.6 lease TTL and the reaper runs, so the
    // drain outlasts a lease and only the heartbeats keep the leases alive.
    for round in 0..4 {
        let (a, b, c, d, e, f, g) = tokio::join!(
            claim(&app, "w1"),
            claim(&app, "w2"),
            claim(&app, "idle"),
            claim(&app, "idle"),
            heartbeat(&app, &leases[0]),
            heartbeat(&app, &leases[1]),
            heartbeat(&app, &leases[2]),
        );
        for hb in [&e, &f, &g] {
            assert_eq!(hb.status, StatusCode::OK, "round {round}: {}", hb.body);
            assert_eq!(hb.body["cancelled"], false);
        }
        answers.extend([a, b, c, d, e, f, g]);
        app.clock.advance(TTL * 3 / 5);
        let reaped = app.coordinator.reap().await.unwrap();
        assert_eq!(
            (reaped.retried, reaped.dead),
            (0, 0),
            "round {round}: a heartbeating lease was reclaimed"
        );
    }
    assert_eq!(app.metric("opesel_lease_expiries_total").await, 0.0);

    // The lease holders report, concurrently with more refused claims.
    let (r1, a1) = scripted_result(&app, &leases[0]).await;
    let (r3, a3) = scripted_result(&app, &leases[2]).await;
    let key = |j: &ClaimedJob| format!("{}-{}", j.job_id, j.attempt);
    let complete = |job: &ClaimedJob, r, a| {
        post(
            &app,
            format!("complete of job {}", job.job_id),
            format!("/v1/jobs/{}/complete", job.job_id),
            json!({"attempt": job.attempt, "lease_token": job.lease_token,
                   "idempotency_key": key(job), "result": r, "artifacts": a,
                   "cpu_seconds": 1.0, "wall_seconds": 1.0}),
        )
    };
    let (c1, f2, c3, x) = tokio::join!(
        complete(&leases[0], serde_json::to_value(r1).unwrap(), json!(a1)),
        post(
            &app,
            "fail".into(),
            format!("/v1/jobs/{}/fail", leases[1].job_id),
            json!({"attempt": leases[1].attempt, "lease_token": leases[1].lease_token,
                   "message": "out of memory", "retryable": true}),
        ),
        complete(&leases[2], serde_json::to_value(r3).unwrap(), json!(a3)),
        claim(&app, "idle"),
    );
    assert_eq!(c1.status, StatusCode::OK, "{}", c1.body);
    assert_eq!(c1.body["state"], "completed");
    assert_eq!(f2.status, StatusCode::OK, "{}", f2.body);
    assert_eq!(f2.body["state"], "retryable");
    assert_eq!(c3.status, StatusCode::OK, "{}", c3.body);
    answers.extend([c1, f2, c3, x]);

    // Every claim was refused the same way, and nothing else failed.
    let mut refused = 0;
    for a in &answers {
        assert!(
            !a.status.is_server_error() || a.status == StatusCode::SERVICE_UNAVAILABLE,
            "{}: {} {}",
            a.what,
            a.status,
            a.body
        );
        if a.what.contains("claim") {
            assert_eq!(
                a.status,
                StatusCode::SERVICE_UNAVAILABLE,
                "{}: {}",
                a.what,
                a.body
            );
        }
        if a.status == StatusCode::SERVICE_UNAVAILABLE {
            refused += 1;
            assert_eq!(a.retry_after.as_deref(), Some("1"), "{}", a.what);
            assert_eq!(a.body["error"]["code"], "unavailable", "{}", a.body);
            assert!(a.body["error"]["message"].is_string(), "{}", a.body);
        }
    }
    assert_eq!(refused, 1 + 4 * 4 + 1);

    // No lease is outstanding any more: the server stops on its own, long before the
    // 30 s drain timeout, and closes the database.
    app.stopped(Duration::from_secs(20)).await.unwrap();
    assert!(
        app.client.get(app.url("/healthz")).send().await.is_err(),
        "the listener is closed"
    );
    // Closed cleanly: the last connection checkpointed the log back into the database.
    let mut wal = app.db.clone().into_os_string();
    wal.push("-wal");
    let wal_bytes = std::fs::metadata(&wal).map_or(0, |m| m.len());
    assert_eq!(wal_bytes, 0, "write-ahead log left behind");

    // Everything acknowledged during the drain is on disk, no attempt expired, and the
    // restarted coordinator (not draining) leases again.
    let app = app.reopen(1_000, 0).await;
    let expected = [
        (&leases[0], "completed", "completed"),
        (&leases[1], "retryable", "failed"),
        (&leases[2], "completed", "completed"),
    ];
    for (lease, state, outcome) in expected {
        let info = app.job(lease.job_id.0).await;
        assert_eq!(info["state"], state, "{info}");
        assert_eq!(info["attempt"], 1, "{info}");
        assert_eq!(info["attempts"][0]["outcome"], outcome, "{info}");
    }
    let next = app.claim("after-restart").await.expect("the fourth AM job");
    assert!(leases.iter().all(|l| l.job_id != next.job_id));
    assert_eq!(
        app.coordinator
            .metrics
            .lease_expiries
            .load(Ordering::SeqCst),
        0
    );
}

#[tokio::test]
async fn the_drain_ends_at_its_timeout_and_an_outstanding_lease_stays_valid() {
    let mut config = test_config();
    config.drain_timeout_ms = 200;
    let mut app = TestApp::spawn_with(config).await;
    let val = app.simulate(20, 2).await;
    create_study(&app, &uploaded_am_study(&app, &val, 2, 1).await).await;
    let job = app.claim("slow").await.expect("the AM-model fit");

    app.begin_shutdown().await;
    let hb = heartbeat(&app, &job).await;
    assert_eq!(hb.status, StatusCode::OK, "{}", hb.body);
    // The job never reports; the server stops anyway after the drain timeout.
    app.stopped(Duration::from_secs(20)).await.unwrap();

    // The shutdown expired nothing: after a restart longer than the lease, the worker that
    // kept computing reports within the startup grace and its result is kept.
    let app = app.reopen(2 * TTL, 60_000).await;
    assert_eq!(app.job(job.job_id.0).await["state"], "running");
    assert_eq!(app.coordinator.reap().await.unwrap().retried, 0);
    let (r, a) = scripted_result(&app, &job).await;
    let (s, v) = app.complete(&job, r, a).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let info = app.job(job.job_id.0).await;
    assert_eq!(info["attempt"], 1, "{info}");
    assert_eq!(info["attempts"][0]["outcome"], "completed", "{info}");
}

/// A connection still open when the coordinator closes (a straggling reader, or another
/// process reading the file) must not leave the log behind: SQLite only checkpoints on the
/// close of the last connection, so the close checkpoints explicitly.
#[tokio::test]
async fn a_clean_close_empties_the_log_even_with_another_connection_open() {
    use sqlx::ConnectOptions;
    let mut app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    create_study(&app, &uploaded_am_study(&app, &val, 2, 1).await).await;
    let mut wal = app.db.clone().into_os_string();
    wal.push("-wal");
    let wal_bytes = || std::fs::metadata(&wal).map_or(0, |m| m.len());
    assert!(wal_bytes() > 0, "the writes went to the log");
    let mut straggler = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(&app.db)
        .read_only(true)
        .connect()
        .await
        .expect("a second reader");
    let (n,): (i64,) = sqlx::query_as("SELECT count(*) FROM jobs")
        .fetch_one(&mut straggler)
        .await
        .expect("the straggler reads");
    assert!(n > 0);

    app.begin_shutdown().await;
    app.stopped(Duration::from_secs(20)).await.unwrap();
    assert_eq!(wal_bytes(), 0, "write-ahead log left behind");
    drop(straggler);
}
