//! Leases, fencing, idempotent completion, retries, exhaustion and cancellation.

use reqwest::StatusCode;
use serde_json::json;

use opesel_protocol::jobs::{JobKind, JobResult};
use opesel_server::backoff::retry_delay_ms;

use crate::helpers::*;

/// Posts the same completion `n` times at once; every answer must be 200. Returns the bodies.
async fn complete_concurrently(
    app: &std::sync::Arc<TestApp>,
    job: &opesel_protocol::jobs::ClaimedJob,
    result: JobResult,
    artifacts: Vec<opesel_protocol::ArtifactHash>,
    n: usize,
) -> Vec<serde_json::Value> {
    let mut handles = Vec::new();
    for _ in 0..n {
        let (app, job, result, artifacts) =
            (app.clone(), job.clone(), result.clone(), artifacts.clone());
        handles.push(tokio::spawn(async move {
            app.complete(&job, result, artifacts).await
        }));
    }
    let mut bodies = Vec::new();
    for hd in handles {
        let (s, v) = hd.await.unwrap();
        assert_eq!(s, StatusCode::OK, "{v}");
        bodies.push(v);
    }
    bodies
}

/// A study whose only available job is its AM-model fit.
async fn one_job_app() -> (TestApp, String) {
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    let spec = uploaded_am_study(&app, &val, 3, 1).await;
    let study = create_study(&app, &spec).await;
    (app, study)
}

#[tokio::test]
async fn stale_lease_after_reclaim_gets_409_and_the_second_result_is_kept() {
    let (app, _) = one_job_app().await;
    let a = app.claim("worker-a").await.expect("job");
    assert_eq!(a.kind, JobKind::FitAmModels);
    assert_eq!(a.attempt, 1);
    assert_eq!(a.lease_expires_at, T0 + TTL);

    // A's lease expires; the reaper returns it; B claims the next attempt.
    app.clock.advance(TTL + 1);
    let stats = app.coordinator.reap().await.unwrap();
    assert_eq!((stats.retried, stats.dead), (1, 0));
    let retry_at = app.job(a.job_id.0).await["retry_at"].as_i64().unwrap();
    assert!(
        app.claim("worker-b").await.is_none(),
        "not before its backoff"
    );
    app.clock.set(retry_at);
    let b = app.claim("worker-b").await.expect("reclaimed");
    assert_eq!((b.job_id, b.attempt), (a.job_id, 2));
    assert_ne!(a.lease_token, b.lease_token);

    // The zombie A: heartbeat, complete and fail are all fenced off and change nothing.
    let (s, v) = app.heartbeat(&a).await;
    assert_eq!(s, StatusCode::CONFLICT);
    assert_eq!(v["error"]["code"], "stale_lease");
    let ha = app.put_artifact(b"model-from-a").await;
    let (s, v) = app
        .complete(&a, JobResult::FitAmModels { model: ha.clone() }, vec![ha])
        .await;
    assert_eq!(s, StatusCode::CONFLICT, "{v}");
    assert_eq!(v["error"]["code"], "stale_lease");
    let (s, _) = app.fail(&a, "late failure", true).await;
    assert_eq!(s, StatusCode::CONFLICT);
    let info = app.job(a.job_id.0).await;
    assert_eq!(info["state"], "running");
    assert_eq!(info["attempt"], 2);

    let hb = app.put_artifact(b"model-from-b").await;
    let (s, _) = app
        .complete(
            &b,
            JobResult::FitAmModels { model: hb.clone() },
            vec![hb.clone()],
        )
        .await;
    assert_eq!(s, StatusCode::OK);
    let info = app.job(a.job_id.0).await;
    assert_eq!(info["state"], "completed");
    assert_eq!(info["result"]["model"], hb.as_str());
    let outcomes: Vec<&str> = info["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["outcome"].as_str().unwrap())
        .collect();
    assert_eq!(outcomes, ["expired", "completed"]);
    assert!(app.metric("opesel_fenced_writes_total").await >= 3.0);
}

#[tokio::test]
async fn twenty_identical_completions_store_one_result() {
    let (app, _) = one_job_app().await;
    let job = app.claim("w").await.unwrap();
    let h = app.put_artifact(b"the-model").await;
    let app = std::sync::Arc::new(app);
    let bodies = complete_concurrently(
        &app,
        &job,
        JobResult::FitAmModels { model: h.clone() },
        vec![h.clone()],
        20,
    )
    .await;
    assert!(
        bodies.iter().all(|b| *b == bodies[0]),
        "all responses identical"
    );
    assert_eq!(app.metric("opesel_completions_total").await, 1.0);
    // The same lease with another idempotency key is a conflict, not a second result.
    let (s, v) = app
        .post(
            &format!("/v1/jobs/{}/complete", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": job.lease_token, "idempotency_key": "other",
                    "result": {"kind": "fit_am_models", "model": h}, "cpu_seconds": 1, "wall_seconds": 1}),
        )
        .await;
    assert_eq!(s, StatusCode::CONFLICT, "{v}");
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", app.db.display()))
        .await
        .unwrap();
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM results WHERE job_id = ?1")
        .bind(job.job_id.0)
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(n, 1);
}

#[tokio::test]
async fn retries_back_off_within_bounds_then_the_job_dies_with_its_history() {
    let (app, study) = one_job_app().await;
    let backoff = app.config.backoff;
    let mut id = 0;
    for attempt in 1..=3u32 {
        let job = app.claim("w").await.expect("claimable");
        assert_eq!(job.attempt, attempt);
        id = job.job_id.0;
        let (s, v) = app.fail(&job, &format!("disk full #{attempt}"), true).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        if attempt < 3 {
            assert_eq!(v["state"], "retryable");
            let delay = v["retry_at"].as_i64().unwrap() - app.clock.now_ms();
            assert_eq!(delay, retry_delay_ms(&backoff, id, attempt));
            let nominal = backoff.base_ms as f64 * 2f64.powi(attempt as i32 - 1);
            assert!(
                (delay as f64) >= nominal * 0.75 - 1.0 && (delay as f64) <= nominal * 1.25 + 1.0
            );
            // Never earlier than scheduled.
            app.clock.advance(delay - 1);
            assert!(app.claim("w").await.is_none());
            app.clock.advance(1);
        } else {
            assert_eq!(v["state"], "dead");
            assert!(v["retry_at"].is_null());
        }
    }
    let info = app.job(id).await;
    assert_eq!(info["state"], "dead");
    assert_eq!(info["attempt"], 3);
    let errors: Vec<&str> = info["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["error"].as_str().unwrap())
        .collect();
    assert_eq!(errors, ["disk full #1", "disk full #2", "disk full #3"]);
    // Its dependents can never run: cancelled, and the study failed with the reason.
    let (_, st) = app.get(&format!("/v1/studies/{study}")).await;
    assert_eq!(st["state"], "failed");
    assert!(st["error"].as_str().unwrap().contains("disk full #3"));
    assert!(st["jobs_by_state"]["pending"].is_null());
    assert!(app.claim("w").await.is_none());
    assert_eq!(app.metric("opesel_dead_jobs_total").await, 1.0);
}

#[tokio::test]
async fn a_job_whose_workers_keep_crashing_ends_dead_not_running() {
    // Expiries do not use up the three attempts (they are for failures) but have their own
    // budget of ten: the eleventh expiry kills the job.
    let (app, _) = one_job_app().await;
    let mut id = 0;
    for _ in 0..11 {
        // Each attempt's worker vanishes: the lease expires and the reaper takes it back.
        let job = app.claim("crashy").await.expect("claimable");
        id = job.job_id.0;
        app.clock.advance(TTL + 1);
        app.coordinator.reap().await.unwrap();
        if let Some(t) = app.job(id).await["retry_at"].as_i64() {
            app.clock.set(t);
        }
    }
    let info = app.job(id).await;
    assert_eq!(info["state"], "dead");
    assert_eq!(info["attempts"].as_array().unwrap().len(), 11);
    assert!(info["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .all(|a| a["outcome"] == "expired"));
}

#[tokio::test]
async fn non_retryable_failure_is_dead_at_once() {
    let (app, _) = one_job_app().await;
    let job = app.claim("w").await.unwrap();
    let (s, v) = app.fail(&job, "dataset has no initial states", false).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v["state"], "dead");
    let info = app.job(job.job_id.0).await;
    assert_eq!(info["attempt"], 1);
    assert_eq!(info["last_error"], "dataset has no initial states");
}

#[tokio::test]
async fn a_heartbeating_job_is_never_reclaimed_and_a_silent_one_is_at_the_bound() {
    let (app, _) = one_job_app().await;
    let job = app.claim("steady").await.unwrap();
    for _ in 0..20 {
        app.clock.advance(TTL / 2);
        let (s, v) = app.heartbeat(&job).await;
        assert_eq!(s, StatusCode::OK);
        assert_eq!(v["cancelled"], false);
        assert_eq!(v["lease_expires_at"], app.clock.now_ms() + TTL);
        assert_eq!(app.coordinator.reap().await.unwrap().retried, 0);
    }
    let info = app.job(job.job_id.0).await;
    assert_eq!(
        (info["state"].as_str(), info["attempt"].as_i64()),
        (Some("running"), Some(1))
    );

    // Silence: at exactly the expiry nothing happens; one millisecond later it is reclaimed.
    app.clock.advance(TTL);
    assert_eq!(app.coordinator.reap().await.unwrap().retried, 0);
    app.clock.advance(1);
    assert_eq!(app.coordinator.reap().await.unwrap().retried, 1);
    assert_eq!(app.metric("opesel_lease_expiries_total").await, 1.0);
}

#[tokio::test]
async fn release_gives_the_job_back_without_using_an_attempt() {
    let (app, _) = one_job_app().await;
    let job = app.claim("leaving").await.unwrap();
    let (s, v) = app
        .post(
            &format!("/v1/jobs/{}/release", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": job.lease_token}),
        )
        .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let again = app.claim("other").await.expect("available at once");
    assert_eq!(again.attempt, 2);
    let info = app.job(job.job_id.0).await;
    assert_eq!(info["max_attempts"], 4);
}

#[tokio::test]
async fn cancelling_a_study_stops_its_jobs_and_tells_the_running_worker() {
    let app = TestApp::spawn().await;
    let train = app.simulate(20, 1).await;
    let val = app.simulate(20, 2).await;
    let study = create_study(&app, &grid_study(&train, &val, 3, "fqe", false)).await;
    let running = app.claim("w").await.unwrap();
    let (s, st) = app
        .post(&format!("/v1/studies/{study}/cancel"), &json!({}))
        .await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(st["state"], "cancelled");
    let by_state = st["jobs_by_state"].as_object().unwrap();
    assert_eq!(by_state.keys().collect::<Vec<_>>(), ["cancelled"], "{st}");
    assert!(app.claim("w").await.is_none());

    let (s, v) = app.heartbeat(&running).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v["cancelled"], true);
    let (result, arts) = scripted_result(&app, &running).await;
    let (s, v) = app.complete(&running, result, arts).await;
    assert_eq!(s, StatusCode::CONFLICT);
    assert_eq!(v["error"]["code"], "job_cancelled");
    // Cancelling again is harmless.
    let (s, _) = app
        .post(&format!("/v1/studies/{study}/cancel"), &json!({}))
        .await;
    assert_eq!(s, StatusCode::OK);
}

/// [`one_job_app`] with its AM models fitted: its three AM jobs are available.
async fn am_jobs_app() -> TestApp {
    let (app, _) = one_job_app().await;
    let fit = app.claim("w").await.unwrap();
    let h = app.put_artifact(b"the-model").await;
    let (s, _) = app
        .complete(&fit, JobResult::FitAmModels { model: h.clone() }, vec![h])
        .await;
    assert_eq!(s, StatusCode::OK);
    app
}

/// The identical completions of a plain score (recorded by the one-round-trip write) replay
/// the first response, like those of any other job.
#[tokio::test]
async fn identical_score_completions_store_one_result() {
    let app = am_jobs_app().await;
    let job = app.claim("w").await.unwrap();
    assert_eq!(job.kind, JobKind::Am);
    let app = std::sync::Arc::new(app);
    let bodies = complete_concurrently(
        &app,
        &job,
        JobResult::Am {
            score: Some(0.25),
            uncertainty: None,
            undefined: None,
        },
        vec![],
        10,
    )
    .await;
    assert!(bodies.iter().all(|b| *b == bodies[0]), "{bodies:?}");
    assert_eq!(bodies[0]["state"], "completed");
    assert_eq!(bodies[0]["promoted"], 0);
    let info = app.job(job.job_id.0).await;
    assert_eq!(info["state"], "completed");
    assert_eq!(info["result"]["score"], 0.25);
    let outcomes: Vec<&str> = info["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["outcome"].as_str().unwrap())
        .collect();
    assert_eq!(outcomes, ["completed"]);
    assert_eq!(app.metric("opesel_completions_total").await, 2.0);
}

/// A job whose stored spec cannot be read is buried with the reason (no retries) and the
/// claim hands out the next job instead of failing every claim after it.
#[tokio::test]
async fn a_job_with_an_unreadable_spec_is_buried_and_the_next_one_claimed() {
    let app = am_jobs_app().await;
    // A second study, which reuses the fitted AM models: the dead job fails the first study
    // (a dead stage-1 job ends it), and the claim must then find the second study's jobs.
    let val = app.simulate(20, 2).await;
    let spec = uploaded_am_study(&app, &val, 2, 1).await;
    let second = create_study(&app, &spec).await;
    // Damage the first available AM job's spec behind the coordinator's back.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", app.db.display()))
        .await
        .unwrap();
    let damaged: i64 = sqlx::query_scalar(
        "UPDATE jobs SET spec = '{\"kind\": \"am\", \"truncated' WHERE id = (
             SELECT id FROM jobs WHERE state = 'available' ORDER BY priority, id LIMIT 1)
         RETURNING id",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    pool.close().await;

    let job = app.claim("w").await.expect("the next job");
    assert_ne!(job.job_id.0, damaged);
    assert_eq!(job.kind, JobKind::Am);
    assert_eq!(job.study_id.map(|s| s.to_string()), Some(second));
    let info = app.job(damaged).await;
    assert_eq!(info["state"], "dead", "{info}");
    assert_eq!(info["attempt"], 1);
    let attempt = &info["attempts"][0];
    assert_eq!(attempt["outcome"], "failed");
    assert!(
        attempt["error"]
            .as_str()
            .unwrap()
            .contains("cannot read this job"),
        "{attempt}"
    );
    assert_eq!(app.metric("opesel_dead_jobs_total").await, 1.0);
    assert_eq!(app.metric("opesel_server_errors_total").await, 0.0);
}
