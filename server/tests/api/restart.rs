//! Durability across an abrupt restart on the same database file, and the startup grace.

use reqwest::StatusCode;

use crate::helpers::*;

#[tokio::test]
async fn a_restart_loses_no_acknowledged_write() {
    let app = TestApp::spawn().await;
    let train = app.simulate(20, 1).await;
    let val = app.simulate(20, 2).await;
    let id = create_study(&app, &grid_study(&train, &val, 2, "fqe", false)).await;
    let mut completed = Vec::new();
    for _ in 0..2 {
        let job = app.claim("w").await.unwrap();
        let (r, a) = scripted_result(&app, &job).await;
        let (s, resp) = app.complete(&job, r.clone(), a.clone()).await;
        assert_eq!(s, StatusCode::OK);
        completed.push((job, r, a, resp));
    }
    let running = app.claim("w").await.unwrap();
    let (_, before) = app.get(&format!("/v1/studies/{id}")).await;

    let app = app.crash_and_restart(1_000, 0).await;
    let (s, after) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(before, after, "the study reads back identically");
    assert_eq!(
        app.get(&format!("/v1/datasets/{train}")).await.0,
        StatusCode::OK
    );
    for (job, r, a, resp) in &completed {
        // Re-posting an acknowledged completion after the restart replays the same answer.
        let (s, again) = app.complete(job, r.clone(), a.clone()).await;
        assert_eq!(s, StatusCode::OK);
        assert_eq!(&again, resp);
        assert_eq!(app.job(job.job_id.0).await["state"], "completed");
    }
    // The lease held across the restart is still valid.
    let (s, _) = app.heartbeat(&running).await;
    assert_eq!(s, StatusCode::OK);
    drain(&app, "w").await;
    let (r, a) = scripted_result(&app, &running).await;
    assert_eq!(app.complete(&running, r, a).await.0, StatusCode::OK);
    drain(&app, "w").await;
    let (_, st) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(st["state"], "completed", "{st}");
}

#[tokio::test]
async fn leases_that_expired_while_down_are_spared_for_the_grace_period() {
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    let spec = uploaded_am_study(&app, &val, 2, 1).await;
    create_study(&app, &spec).await;
    let job = app.claim("survivor").await.unwrap();
    let grace = 30_000;
    // Down for longer than the lease: it expired while nobody could heartbeat.
    let app = app.crash_and_restart(3 * TTL, grace).await;
    assert_eq!(
        app.coordinator.reap().await.unwrap().retried,
        0,
        "within the grace period"
    );
    app.clock.advance(grace - 1);
    assert_eq!(app.coordinator.reap().await.unwrap().retried, 0);
    // The worker that kept computing reports within the grace period: accepted.
    let (r, a) = scripted_result(&app, &job).await;
    let (s, v) = app.complete(&job, r, a).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    // After the grace period the reaper works as usual.
    let next = app.claim("other").await.unwrap();
    app.clock.advance(TTL + 2);
    assert_eq!(app.coordinator.reap().await.unwrap().retried, 1);
    assert_eq!(app.job(next.job_id.0).await["state"], "retryable");
}
