//! Tracing (R16): the job handlers log inside spans naming the request, the worker, the job
//! and the attempt.

use std::sync::Mutex;

use reqwest::StatusCode;
use serde_json::{json, Value};

use opesel_protocol::jobs::{ClaimResponse, CompleteRequest, WORKER_ID_HEADER};

use crate::helpers::*;

/// The one captured line holding `message`.
fn line(captured: &Mutex<Vec<u8>>, message: &str) -> String {
    let text = String::from_utf8(captured.lock().unwrap().clone()).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| l.contains(message)).collect();
    assert_eq!(lines.len(), 1, "one {message:?} line in\n{text}");
    lines[0].to_owned()
}

async fn post(app: &TestApp, path: &str, request_id: &str, body: Value) -> (StatusCode, Value) {
    let resp = app
        .client
        .post(app.url(path))
        .bearer_auth(TOKEN)
        .header(WORKER_ID_HEADER, "tracer-7")
        .header("x-request-id", request_id)
        .json(&body)
        .send()
        .await
        .unwrap();
    (resp.status(), resp.json().await.unwrap())
}

#[tokio::test]
async fn job_handlers_log_the_request_worker_job_and_attempt() {
    let captured = capture_logs();
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    create_study(&app, &uploaded_am_study(&app, &val, 2, 1).await).await;
    let (s, v) = post(
        &app,
        "/v1/jobs/claim",
        "req-claim",
        json!({"worker_id": "tracer-7"}),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let job = serde_json::from_value::<ClaimResponse>(v)
        .unwrap()
        .job
        .expect("the AM-model fit");
    let id = job.job_id.0;
    let (s, _) = post(
        &app,
        &format!("/v1/jobs/{id}/heartbeat"),
        "req-heartbeat",
        json!({"attempt": job.attempt, "lease_token": job.lease_token}),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let (result, artifacts) = scripted_result(&app, &job).await;
    let complete = CompleteRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        idempotency_key: "k".into(),
        result,
        artifacts,
        cpu_seconds: 1.0,
        wall_seconds: 1.0,
    };
    let (s, v) = post(
        &app,
        &format!("/v1/jobs/{id}/complete"),
        "req-complete",
        serde_json::to_value(complete).unwrap(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");

    // The claim's span got the granted job and attempt after the claim.
    for (message, request) in [
        ("job leased", "req-claim"),
        ("lease extended", "req-heartbeat"),
        ("job completed", "req-complete"),
    ] {
        let line = line(&captured, message);
        for field in [
            format!("job_id={id}"),
            "attempt=1".to_owned(),
            r#"worker_id="tracer-7""#.to_owned(),
            request.to_owned(),
        ] {
            assert!(line.contains(&field), "{field} missing in {line}");
        }
    }
    assert!(line(&captured, "job completed").contains("promoted=2"));
}
