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

/// GET `path` with `x-request-id: id` (when given) and the token (when given); the status and
/// the echoed id.
async fn get_with_id(
    app: &TestApp,
    path: &str,
    id: Option<&str>,
    token: Option<&str>,
) -> (StatusCode, Option<String>, String) {
    let mut req = app.client.get(app.url(path));
    if let Some(id) = id {
        req = req.header("x-request-id", id);
    }
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    let resp = req.send().await.unwrap();
    let echoed = resp
        .headers()
        .get("x-request-id")
        .map(|v| v.to_str().unwrap().to_owned());
    (resp.status(), echoed, resp.text().await.unwrap())
}

/// A client's request id is echoed on every answer (errors and refusals included) and names
/// the request's log lines; without one, or with one too long to log, each request gets a
/// fresh UUID.
#[tokio::test]
async fn request_ids_are_echoed_on_every_answer_and_name_the_log_lines() {
    let captured = capture_logs();
    let app = TestApp::spawn().await;
    let unknown = "/v1/studies/00000000-0000-4000-8000-000000000000";
    for (path, token, want) in [
        ("/v1/studies", Some(TOKEN), StatusCode::OK),
        (unknown, Some(TOKEN), StatusCode::NOT_FOUND),
        (
            "/v1/studies/not-a-study",
            Some(TOKEN),
            StatusCode::BAD_REQUEST,
        ),
        ("/v1/studies", None, StatusCode::UNAUTHORIZED),
        ("/v1/nope", Some(TOKEN), StatusCode::NOT_FOUND),
        ("/healthz", None, StatusCode::OK),
        ("/", None, StatusCode::OK),
    ] {
        let id = format!("req-{}", path.len());
        let (s, echoed, body) = get_with_id(&app, path, Some(&id), token).await;
        assert_eq!(s, want, "{path}: {body}");
        assert_eq!(echoed.as_deref(), Some(id.as_str()), "{path}");
        if s.is_client_error() {
            let v: Value = serde_json::from_str(&body).unwrap();
            assert!(
                v["error"]["code"].is_string(),
                "{path}: the JSON error shape {body}"
            );
        }
    }
    let fresh = async |id: Option<&str>| {
        let (_, echoed, _) = get_with_id(&app, "/v1/studies", id, Some(TOKEN)).await;
        let echoed = echoed.expect("an x-request-id");
        uuid::Uuid::parse_str(&echoed).unwrap_or_else(|e| panic!("{echoed:?}: {e}"))
    };
    let a = fresh(None).await;
    let b = fresh(None).await;
    assert_ne!(a, b, "a fresh id per request");
    assert_eq!(a.get_version_num(), 4);
    let long = "x".repeat(129);
    assert_ne!(
        fresh(Some(&long)).await,
        a,
        "an id too long to log is replaced"
    );
    let (_, echoed, _) =
        get_with_id(&app, "/v1/studies", Some(&"y".repeat(128)), Some(TOKEN)).await;
    assert_eq!(echoed, Some("y".repeat(128)), "128 characters are kept");

    // The id names the log lines of the request (here the claim's).
    let val = app.simulate(20, 2).await;
    create_study(&app, &uploaded_am_study(&app, &val, 2, 1).await).await;
    let (s, v) = post(
        &app,
        "/v1/jobs/claim",
        "req-echoed-claim",
        json!({"worker_id": "tracer-8"}),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let leased = line(&captured, "job leased");
    assert!(
        leased.contains("request_id=\"req-echoed-claim\"")
            || leased.contains("request_id=req-echoed-claim"),
        "{leased}"
    );
}
