//! Worker tokens and client tokens: a worker box cannot create or cancel studies, a client
//! cannot post job results; a plain token does both; the scheme's case does not matter.

use reqwest::StatusCode;
use serde_json::{json, Value};

use opesel_server::api::auth::Access;
use opesel_server::api::route_access;

use crate::helpers::*;

async fn call(
    app: &TestApp,
    method: reqwest::Method,
    path: &str,
    auth: &str,
    body: Option<&Value>,
) -> (StatusCode, Value) {
    let mut rb = app
        .client
        .request(method, app.url(path))
        .header("authorization", auth);
    if let Some(b) = body {
        rb = rb.json(b);
    }
    let resp = rb.send().await.unwrap();
    let status = resp.status();
    let v = resp.json().await.unwrap_or(Value::Null);
    (status, v)
}

#[tokio::test]
async fn each_role_reaches_its_own_operations_only() {
    let app = TestApp::spawn().await;
    let worker = format!("Bearer {WORKER_TOKEN}");
    let client = format!("Bearer {CLIENT_TOKEN}");
    let sim = json!({"behavior": {"type": "uniform"}, "episodes": 5, "seed": 1});
    let post = reqwest::Method::POST;

    // A client simulates data and creates a study; a worker may not.
    let (s, v) = call(
        &app,
        post.clone(),
        "/v1/datasets/simulate",
        &worker,
        Some(&sim),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    assert_eq!(v["error"]["code"], "forbidden");
    let (s, v) = call(
        &app,
        post.clone(),
        "/v1/datasets/simulate",
        &client,
        Some(&sim),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let val = v["id"].as_str().unwrap().to_owned();
    let spec = uploaded_am_study(&app, &val, 2, 1).await;
    let (s, v) = call(&app, post.clone(), "/v1/studies", &worker, Some(&spec)).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    let (s, v) = call(&app, post.clone(), "/v1/studies", &client, Some(&spec)).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let study = v["id"].as_str().unwrap().to_owned();

    // A worker claims; a client may not, nor post a result for the worker's lease.
    let claim = json!({"worker_id": "w"});
    let (s, v) = call(&app, post.clone(), "/v1/jobs/claim", &client, Some(&claim)).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    let (s, v) = call(&app, post.clone(), "/v1/jobs/claim", &worker, Some(&claim)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let job = &v["job"];
    let id = job["job_id"].as_i64().unwrap();
    let hb = json!({"attempt": job["attempt"], "lease_token": job["lease_token"]});
    let (s, v) = call(
        &app,
        post.clone(),
        &format!("/v1/jobs/{id}/heartbeat"),
        &client,
        Some(&hb),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    let (s, v) = call(
        &app,
        post.clone(),
        &format!("/v1/jobs/{id}/heartbeat"),
        &worker,
        Some(&hb),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (s, v) = call(
        &app,
        post.clone(),
        &format!("/v1/studies/{study}/cancel"),
        &worker,
        None,
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    let (s, v) = call(
        &app,
        post.clone(),
        &format!("/v1/studies/{study}/cancel"),
        &client,
        None,
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");

    // Unknown tokens are 401, whatever the route's role.
    let (s, _) = call(&app, post, "/v1/jobs/claim", "Bearer nope", Some(&claim)).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);

    // Every operation that needs a token has a role, and the job-result ones are the
    // worker's, the study ones the client's.
    for (method, path, access) in route_access() {
        let want = match path {
            p if p.starts_with("/v1/jobs/") && p != "/v1/jobs/{id}" => Some(Access::Worker),
            p if p.starts_with("/v1/studies") => Some(Access::Client),
            "/v1/datasets" | "/v1/datasets/simulate" => Some(Access::Client),
            _ => None,
        };
        if let Some(want) = want {
            assert_eq!(access, want, "{method} {path}");
        }
    }
}

#[tokio::test]
async fn the_bearer_scheme_is_case_insensitive() {
    let app = TestApp::spawn().await;
    for scheme in ["Bearer", "bearer", "BEARER", "BeArEr"] {
        let (s, v) = call(
            &app,
            reqwest::Method::GET,
            "/v1/studies",
            &format!("{scheme} {TOKEN}"),
            None,
        )
        .await;
        assert_eq!(s, StatusCode::OK, "{scheme}: {v}");
    }
    let (s, _) = call(
        &app,
        reqwest::Method::GET,
        "/v1/studies",
        &format!("Basic {TOKEN}"),
        None,
    )
    .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
}
