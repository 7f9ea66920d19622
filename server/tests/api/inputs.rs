//! Every endpoint answers invalid input with a 4xx JSON error naming the field; nothing
//! produces a 5xx. Also: authentication, body limits, the OpenAPI document, metrics.

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use opesel_server::api::openapi::ROUTES;

use crate::helpers::*;

fn assert_error(
    label: &str,
    status: StatusCode,
    body: &Value,
    want: StatusCode,
    field: Option<&str>,
) {
    assert_eq!(status, want, "{label}: {body}");
    assert!(
        body["error"]["code"].is_string(),
        "{label}: no error code in {body}"
    );
    assert!(body["error"]["message"].is_string(), "{label}: {body}");
    if let Some(f) = field {
        assert_eq!(body["error"]["field"], f, "{label}: {body}");
    }
}

#[tokio::test]
async fn invalid_inputs_get_4xx_naming_the_field() {
    let app = TestApp::spawn().await;
    let train = app.simulate(10, 1).await;
    let val = app.simulate(10, 2).await;
    let good = grid_study(&train, &val, 2, "fqe", false);
    let missing = "f".repeat(64);
    let unprocessable = StatusCode::UNPROCESSABLE_ENTITY;
    let bad_request = StatusCode::BAD_REQUEST;

    let mut cases: Vec<(&str, Value, StatusCode, Option<&str>)> = Vec::new();
    let mut with = |label: &'static str,
                    edit: &dyn Fn(&mut Value),
                    want: StatusCode,
                    field: Option<&'static str>| {
        let mut spec = good.clone();
        edit(&mut spec);
        cases.push((label, spec, want, field));
    };
    with(
        "alpha 0",
        &|s| s["selection"]["alpha"] = json!(0),
        unprocessable,
        Some("selection.alpha"),
    );
    with(
        "alpha > K",
        &|s| s["selection"]["alpha"] = json!(13),
        unprocessable,
        Some("selection.alpha"),
    );
    with(
        "alpha negative",
        &|s| s["selection"]["alpha"] = json!(-1),
        unprocessable,
        Some("selection.alpha"),
    );
    with(
        "alpha string",
        &|s| s["selection"]["alpha"] = json!("two"),
        unprocessable,
        Some("selection.alpha"),
    );
    with(
        "epsilon",
        &|s| s["selection"]["epsilon"] = json!(1.5),
        unprocessable,
        Some("selection.epsilon"),
    );
    with(
        "horizon",
        &|s| s["selection"]["horizon"] = json!(0),
        unprocessable,
        Some("selection.horizon"),
    );
    with(
        "stage1",
        &|s| s["selection"]["stage1"] = json!("fqe"),
        unprocessable,
        Some("selection.stage1"),
    );
    with(
        "missing selection",
        &|s| {
            s.as_object_mut().unwrap().remove("selection");
        },
        unprocessable,
        Some("selection"),
    );
    with(
        "missing alpha",
        &|s| {
            s["selection"].as_object_mut().unwrap().remove("alpha");
        },
        unprocessable,
        Some("selection.alpha"),
    );
    with(
        "bad hash",
        &|s| s["training_dataset"] = json!("nothex"),
        unprocessable,
        Some("training_dataset"),
    );
    with(
        "unknown dataset",
        &|s| s["validation_dataset"] = json!("f".repeat(64)),
        unprocessable,
        Some("validation_dataset"),
    );
    with(
        "snapshots order",
        &|s| s["candidates"]["snapshots"] = json!([4, 2]),
        unprocessable,
        Some("candidates.snapshots[1]"),
    );
    with(
        "snapshot > iterations",
        &|s| s["candidates"]["snapshots"] = json!([64]),
        unprocessable,
        Some("candidates.snapshots[0]"),
    );
    with(
        "empty units",
        &|s| s["candidates"]["units"] = json!([]),
        unprocessable,
        Some("candidates.units"),
    );
    with(
        "learning rate",
        &|s| s["candidates"]["learning_rates"] = json!([0.0]),
        unprocessable,
        Some("candidates.learning_rates[0]"),
    );
    with(
        "unknown source",
        &|s| s["candidates"]["type"] = json!("magic"),
        unprocessable,
        Some("candidates.type"),
    );
    with(
        "max_attempts",
        &|s| s["max_attempts"] = json!(0),
        unprocessable,
        Some("max_attempts"),
    );
    with(
        "convention",
        &|s| s["convention"] = json!("other"),
        unprocessable,
        Some("convention"),
    );
    with(
        "auxiliary width",
        &|s| s["networks"] = json!({"auxiliary_hidden": [32, 0]}),
        unprocessable,
        Some("networks.auxiliary_hidden[1]"),
    );
    with(
        "max epochs",
        &|s| s["networks"] = json!({"fqi_max_epochs": 0}),
        unprocessable,
        Some("networks.fqi_max_epochs"),
    );
    with(
        "auxiliary learning rate type",
        &|s| s["networks"] = json!({"auxiliary_learning_rate": "fast"}),
        unprocessable,
        Some("networks.auxiliary_learning_rate"),
    );
    with(
        "small networks",
        &|s| {
            s["networks"] =
                json!({"auxiliary_hidden": [16], "fqi_max_epochs": 3, "auxiliary_max_epochs": 4})
        },
        StatusCode::CREATED,
        None,
    );
    with("the valid spec itself", &|_| {}, StatusCode::CREATED, None);
    for (label, spec, want, field) in &cases {
        let (s, v) = app.post("/v1/studies", spec).await;
        if *want == StatusCode::CREATED {
            assert_eq!(s, StatusCode::CREATED, "{label}: {v}");
        } else {
            assert_error(label, s, &v, *want, *field);
        }
    }

    // Uploaded policies that were never uploaded.
    let spec = json!({"training_dataset": val, "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": [{"name": "p", "policy": missing}]},
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1}});
    let (s, v) = app.post("/v1/studies", &spec).await;
    assert_error(
        "policy artifact",
        s,
        &v,
        unprocessable,
        Some("candidates.policies[0].policy"),
    );

    // Ground truth needs simulated data.
    let uploaded = {
        let ds = ope::dataset::Dataset {
            schema_version: ope::dataset::SCHEMA_VERSION,
            feature_dim: 1,
            n_actions: 2,
            gamma: 0.9,
            n_states: None,
            episodes: vec![ope::dataset::Episode {
                id: 0,
                end: ope::dataset::EpisodeEnd::Terminated,
                steps: vec![ope::dataset::Step {
                    features: vec![0.5],
                    state: None,
                    action: Some(1),
                    reward: 1.0,
                    propensity: None,
                }],
            }],
            feature_names: Vec::new(),
        };
        let (s, v) = app
            .send(Method::POST, "/v1/datasets", Some(ds.to_json_vec()))
            .await;
        assert_eq!(s, StatusCode::CREATED, "{v}");
        let (s2, v2) = app
            .send(Method::POST, "/v1/datasets", Some(ds.to_json_vec()))
            .await;
        assert_eq!(s2, StatusCode::OK, "re-upload is idempotent");
        assert_eq!(v2["id"], v["id"]);
        v["id"].as_str().unwrap().to_owned()
    };
    let mut spec = good.clone();
    spec["validation_dataset"] = json!(uploaded);
    spec["ground_truth"] = json!(true);
    let (s, v) = app.post("/v1/studies", &spec).await;
    assert_error("ground truth", s, &v, unprocessable, Some("ground_truth"));

    // Datasets.
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(b"{not json".to_vec()))
        .await;
    assert_error("dataset syntax", s, &v, bad_request, None);
    let bad_ds = br#"{"schema_version":1,"feature_dim":1,"n_actions":2,"gamma":0.9,
        "episodes":[{"id":0,"end":"terminated","steps":[{"features":[0.5],"action":7,"reward":0}]}]}"#;
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(bad_ds.to_vec()))
        .await;
    assert_error(
        "dataset action",
        s,
        &v,
        unprocessable,
        Some("episodes[0].steps[0].action"),
    );
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": 0, "seed": 1}),
        )
        .await;
    assert_error("simulate episodes", s, &v, unprocessable, Some("episodes"));
    let (s, v) = app
        .post("/v1/datasets/simulate", &json!({"behavior": {"type": "epsilon_greedy", "epsilon": 2.0}, "episodes": 5, "seed": 1}))
        .await;
    assert_error(
        "simulate epsilon",
        s,
        &v,
        unprocessable,
        Some("behavior.epsilon"),
    );
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "constant", "action": 8}, "episodes": 5, "seed": 1}),
        )
        .await;
    assert_error(
        "simulate action",
        s,
        &v,
        unprocessable,
        Some("behavior.action"),
    );
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": 5}),
        )
        .await;
    assert_error("simulate seed", s, &v, unprocessable, Some("seed"));
    let (s, v) = app.get("/v1/datasets/xyz").await;
    assert_error("dataset id", s, &v, bad_request, Some("id"));
    let (s, v) = app.get(&format!("/v1/datasets/{missing}")).await;
    assert_error("dataset missing", s, &v, StatusCode::NOT_FOUND, None);

    // Studies by id.
    for path in ["/v1/studies/nope", "/v1/studies/nope/report"] {
        let (s, v) = app.get(path).await;
        assert_error(path, s, &v, bad_request, Some("id"));
    }
    let (s, v) = app.post("/v1/studies/nope/cancel", &json!({})).await;
    assert_error("cancel id", s, &v, bad_request, Some("id"));
    let unknown = uuid::Uuid::new_v4();
    let (s, v) = app.get(&format!("/v1/studies/{unknown}")).await;
    assert_error("unknown study", s, &v, StatusCode::NOT_FOUND, None);
    let (s, v) = app.get("/v1/studies?limit=0").await;
    assert_error("limit", s, &v, bad_request, Some("limit"));
    let (s, v) = app.get("/v1/studies?color=red").await;
    assert_error("unknown query", s, &v, bad_request, Some("color"));

    // Jobs.
    let (s, v) = app.post("/v1/jobs/claim", &json!({"worker_id": ""})).await;
    assert_error("worker id", s, &v, unprocessable, Some("worker_id"));
    let (s, v) = app
        .post(
            "/v1/jobs/claim",
            &json!({"worker_id": "w", "kinds": ["teleport"]}),
        )
        .await;
    assert_error("kinds", s, &v, unprocessable, Some("kinds[0]"));
    let (s, v) = app
        .post("/v1/jobs/claim", &json!({"worker_id": "w", "wait_ms": -5}))
        .await;
    assert_error("wait", s, &v, unprocessable, Some("wait_ms"));
    let job = app.claim("w").await.expect("a job");
    let lease = json!({"attempt": job.attempt, "lease_token": job.lease_token});
    let (s, v) = app.post("/v1/jobs/abc/heartbeat", &lease).await;
    assert_error("job id", s, &v, bad_request, Some("id"));
    let (s, v) = app.post("/v1/jobs/0/heartbeat", &lease).await;
    assert_error("job id 0", s, &v, bad_request, Some("id"));
    let (s, v) = app.post("/v1/jobs/999999/heartbeat", &lease).await;
    assert_error("unknown job", s, &v, StatusCode::NOT_FOUND, None);
    let (s, v) = app
        .post(
            &format!("/v1/jobs/{}/heartbeat", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": "x"}),
        )
        .await;
    assert_error("token shape", s, &v, unprocessable, Some("lease_token"));
    let complete = |result: Value, cpu: Value, key: &str| {
        json!({"attempt": job.attempt, "lease_token": job.lease_token, "idempotency_key": key,
               "result": result, "artifacts": [], "cpu_seconds": cpu, "wall_seconds": 1.0})
    };
    let path = format!("/v1/jobs/{}/complete", job.job_id);
    let (s, v) = app
        .post(
            &path,
            &complete(json!({"kind": "wis", "scores": []}), json!(1.0), "k"),
        )
        .await;
    assert_error("result kind", s, &v, unprocessable, Some("result.kind"));
    let (s, v) = app
        .post(
            &path,
            &complete(json!({"kind": "nonsense"}), json!(1.0), "k"),
        )
        .await;
    assert_error(
        "unknown result kind",
        s,
        &v,
        unprocessable,
        Some("result.kind"),
    );
    let (s, v) = app
        .post(
            &path,
            &complete(
                json!({"kind": job.kind, "model": missing}),
                json!(-1.0),
                "k",
            ),
        )
        .await;
    assert_error("cpu", s, &v, unprocessable, Some("cpu_seconds"));
    let (s, v) = app
        .post(
            &path,
            &complete(json!({"kind": job.kind, "model": missing}), json!(1.0), ""),
        )
        .await;
    assert_error("key", s, &v, unprocessable, Some("idempotency_key"));
    let (s, v) = app
        .post(
            &path,
            &complete(json!({"kind": job.kind, "model": missing}), json!(1.0), "k"),
        )
        .await;
    assert_error("model artifact", s, &v, unprocessable, Some("result.model"));
    // None of those changed the job.
    assert_eq!(app.job(job.job_id.0).await["state"], "running");
    let (s, v) = app
        .post(
            &format!("/v1/jobs/{}/fail", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": job.lease_token, "message": "m"}),
        )
        .await;
    assert_error("fail retryable", s, &v, unprocessable, Some("retryable"));
    let (s, v) = app.post(&format!("/v1/jobs/{}/fail", job.job_id), &json!({"attempt": 99, "lease_token": job.lease_token, "message": "m", "retryable": true})).await;
    assert_error("fail stale", s, &v, StatusCode::CONFLICT, None);

    // Artifacts.
    let resp = app
        .client
        .put(app.url(&format!("/v1/artifacts/{missing}")))
        .bearer_auth(TOKEN)
        .body("abc")
        .send()
        .await
        .unwrap();
    let s = resp.status();
    let v: Value = resp.json().await.unwrap();
    assert_error("hash mismatch", s, &v, unprocessable, Some("sha256"));
    let (s, v) = app.get("/v1/artifacts/ABC").await;
    assert_error("artifact hash", s, &v, bad_request, Some("sha256"));
    let (s, v) = app.get(&format!("/v1/artifacts/{missing}")).await;
    assert_error("artifact missing", s, &v, StatusCode::NOT_FOUND, None);

    // Shape and routing.
    let (s, v) = app
        .send(
            Method::POST,
            "/v1/studies",
            Some(b"{\"name\": \"x\"".to_vec()),
        )
        .await;
    assert_error("syntax", s, &v, bad_request, None);
    let (s, v) = app
        .send(
            Method::POST,
            "/v1/jobs/claim",
            Some(br#"{"worker_id": "w"} trailing"#.to_vec()),
        )
        .await;
    assert_error("trailing", s, &v, bad_request, None);
    let (s, v) = app
        .send(Method::POST, "/v1/studies", Some(Vec::new()))
        .await;
    assert_error("empty", s, &v, bad_request, None);
    let (s, v) = app.get("/v1/nothing").await;
    assert_error("route", s, &v, StatusCode::NOT_FOUND, None);
    let (s, v) = app.send(Method::DELETE, "/v1/studies", None).await;
    assert_error("method", s, &v, StatusCode::METHOD_NOT_ALLOWED, None);

    assert_eq!(app.metric("opesel_server_errors_total").await, 0.0);
}

#[tokio::test]
async fn bodies_over_the_limit_get_413() {
    let mut config = test_config();
    config.max_body_bytes = 1024;
    config.max_upload_bytes = 4096;
    let app = TestApp::spawn_with(config).await;
    let big = json!({"worker_id": "x".repeat(2000)});
    let (s, v) = app.post("/v1/jobs/claim", &big).await;
    assert_error("json body", s, &v, StatusCode::PAYLOAD_TOO_LARGE, None);
    let blob = vec![7u8; 5000];
    let h = opesel_server::coordinator::sha256_hex(&blob);
    let resp = app
        .client
        .put(app.url(&format!("/v1/artifacts/{h}")))
        .bearer_auth(TOKEN)
        .body(blob)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["error"]["code"], "payload_too_large");
    // The answer names the limit, so a client knows what would fit.
    assert_eq!(v["error"]["field"], "body");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("limit of 4096 bytes"),
        "{v}"
    );
    // Uploads may be larger than ordinary bodies.
    let blob = vec![7u8; 3000];
    let h = opesel_server::coordinator::sha256_hex(&blob);
    let resp = app
        .client
        .put(app.url(&format!("/v1/artifacts/{h}")))
        .bearer_auth(TOKEN)
        .body(blob.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::CREATED);
    let back = app
        .client
        .get(app.url(&format!("/v1/artifacts/{h}")))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(back.bytes().await.unwrap().to_vec(), blob);
}

#[tokio::test]
async fn tokens_are_required_everywhere_but_health_and_rotation_works() {
    let app = TestApp::spawn().await;
    for (path, open) in [
        ("/healthz", true),
        ("/readyz", true),
        ("/openapi.json", true),
        ("/metrics", false),
        ("/v1/studies", false),
    ] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        if open {
            assert_eq!(r.status(), StatusCode::OK, "{path}");
        } else {
            assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "{path}");
            let v: Value = r.json().await.unwrap();
            assert_eq!(v["error"]["code"], "unauthorized");
        }
    }
    let r = app
        .client
        .get(app.url("/v1/studies"))
        .bearer_auth("wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let r = app
        .client
        .get(app.url("/v1/studies"))
        .header("authorization", "Basic dGVzdA==")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    for t in [TOKEN, "rotated-token"] {
        let r = app
            .client
            .get(app.url("/v1/studies"))
            .bearer_auth(t)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        assert!(r.headers().contains_key("x-request-id"));
    }
}

#[tokio::test]
async fn every_documented_route_is_served() {
    let app = TestApp::spawn().await;
    let doc = app
        .client
        .get(app.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    for r in ROUTES {
        assert!(
            doc["paths"][r.path][r.method].is_object(),
            "{} {} missing from the document",
            r.method,
            r.path
        );
        let path = r
            .path
            .replace("{id}", "1")
            .replace("{sha256}", &"a".repeat(64));
        let method = Method::from_bytes(r.method.to_uppercase().as_bytes()).unwrap();
        let resp = app
            .client
            .request(method, app.url(&path))
            .bearer_auth(TOKEN)
            .body("{}")
            .send()
            .await
            .unwrap();
        let status = resp.status();
        let body: Value = resp.json().await.unwrap_or(Value::Null);
        assert!(
            !(status == StatusCode::NOT_FOUND && body["error"]["message"] == "no such route")
                && status != StatusCode::METHOD_NOT_ALLOWED,
            "{} {} is documented but not routed ({status})",
            r.method,
            r.path
        );
        assert!(
            !status.is_server_error(),
            "{} {}: {status} {body}",
            r.method,
            r.path
        );
    }
}

#[tokio::test]
async fn metrics_count_jobs_by_state() {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    let spec = uploaded_am_study(&app, &val, 4, 2).await;
    create_study(&app, &spec).await;
    assert_eq!(app.metric("opesel_jobs{state=\"available\"}").await, 1.0);
    assert_eq!(app.metric("opesel_jobs{state=\"pending\"}").await, 4.0);
    let job = app.claim("w").await.unwrap();
    assert_eq!(app.metric("opesel_claims_total").await, 1.0);
    let (r, a) = scripted_result(&app, &job).await;
    app.complete(&job, r, a).await;
    assert_eq!(app.metric("opesel_jobs{state=\"available\"}").await, 4.0);
    assert_eq!(app.metric("opesel_promotions_total").await, 4.0);
}

/// Every `$ref` in `v`.
fn refs<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                match (k.as_str(), x) {
                    ("$ref", Value::String(r)) => out.push(r),
                    _ => refs(x, out),
                }
            }
        }
        Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
        _ => {}
    }
}

#[tokio::test]
async fn every_served_route_is_documented_with_field_schemas() {
    let app = TestApp::spawn().await;
    let (s, doc) = app.get("/openapi.json").await;
    assert_eq!(s, StatusCode::OK);
    let served = opesel_server::api::served_routes();
    assert!(served.len() >= 20);
    for (method, path, auth) in served {
        let op = &doc["paths"][path][method];
        assert!(
            op.is_object(),
            "{method} {path} is served but not documented"
        );
        assert_eq!(
            op["security"].is_array(),
            auth,
            "{method} {path}: documented authentication differs from the router's"
        );
    }
    // Every reference resolves to a schema in the document.
    let mut all = Vec::new();
    refs(&doc, &mut all);
    assert!(all.len() > 50, "{}", all.len());
    for r in all {
        let name = r.strip_prefix("#/components/schemas/").unwrap_or(r);
        assert!(
            doc["components"]["schemas"][name].is_object(),
            "dangling reference {r}"
        );
    }
    let schema = |name: &str| doc["components"]["schemas"][name].clone();
    // Field-level schemas, derived from the protocol types.
    let complete = schema("CompleteRequest");
    for field in ["attempt", "lease_token", "idempotency_key", "result"] {
        assert!(complete["properties"][field].is_object(), "{field}");
        assert!(
            complete["required"]
                .as_array()
                .unwrap()
                .contains(&json!(field)),
            "{field} is required"
        );
    }
    assert_eq!(complete["properties"]["attempt"]["type"], "integer");
    assert_eq!(complete["properties"]["lease_token"]["format"], "uuid");
    let spec = schema("StudySpec");
    assert_eq!(
        spec["properties"]["selection"]["$ref"],
        "#/components/schemas/SelectionPlan"
    );
    let required = spec["required"].as_array().unwrap();
    assert!(required.contains(&json!("training_dataset")));
    // A defaulted field is optional on the wire, and so in the schema.
    assert!(!required.contains(&json!("ground_truth")));
    assert_eq!(
        schema("SelectionPlan")["properties"]["alpha"]["type"],
        "integer"
    );
    let states = schema("JobState")["enum"].clone();
    assert!(
        states.as_array().unwrap().contains(&json!("dead")),
        "{states}"
    );
    // The tagged result enum documents each variant with its tag.
    let variants = schema("JobResult")["oneOf"].as_array().unwrap().clone();
    assert!(variants
        .iter()
        .any(|v| v["properties"]["kind"]["enum"] == json!(["fqe"])
            && v["properties"]["q_model"].is_object()));
    // The claim response's spec is the tagged spec enum, not an opaque object: one variant
    // per job kind, each the kind tag plus a reference to that kind's spec struct.
    let claimed = schema("ClaimedJob");
    assert_eq!(
        claimed["properties"]["spec"]["$ref"],
        "#/components/schemas/JobSpec"
    );
    let variants = schema("JobSpec")["oneOf"].as_array().unwrap().clone();
    let tag_of = |v: &Value| -> Option<(String, Option<String>)> {
        let parts = v["allOf"].as_array()?;
        let tag = parts
            .iter()
            .find_map(|p| p["properties"]["kind"]["enum"][0].as_str())?;
        assert!(
            parts.iter().any(|p| p["required"]
                .as_array()
                .is_some_and(|r| r.contains(&json!("kind")))),
            "the kind tag of {tag} is required"
        );
        let target = parts.iter().find_map(|p| p["$ref"].as_str());
        Some((tag.to_owned(), target.map(str::to_owned)))
    };
    let tags: Vec<_> = variants.iter().filter_map(tag_of).collect();
    let names: Vec<&str> = tags.iter().map(|(t, _)| t.as_str()).collect();
    let kinds: Vec<&str> = opesel_protocol::jobs::JobKind::ALL
        .iter()
        .map(|k| k.as_str())
        .collect();
    assert_eq!(names, kinds, "{}", schema("JobSpec"));
    let fqe_ref = tags
        .iter()
        .find(|(t, _)| t == "fqe")
        .and_then(|(_, r)| r.clone())
        .expect("the fqe variant refers to its spec struct");
    assert_eq!(fqe_ref, "#/components/schemas/FqeSpec");
    let fqe = schema("FqeSpec");
    for field in [
        "dataset",
        "convention",
        "approximator",
        "horizon",
        "seed",
        "candidate",
    ] {
        assert!(
            fqe["properties"][field].is_object(),
            "FqeSpec.{field}: {fqe}"
        );
        assert!(
            fqe["required"].as_array().unwrap().contains(&json!(field)),
            "FqeSpec.{field} is required"
        );
    }
    assert_eq!(fqe["properties"]["horizon"]["type"], "integer");
    assert_eq!(
        fqe["properties"]["candidate"]["$ref"],
        "#/components/schemas/CandidatePolicy"
    );
    // `networks` has a serde default, so it may be omitted.
    assert!(!fqe["required"]
        .as_array()
        .unwrap()
        .contains(&json!("networks")));
    assert!(schema("CandidatePolicy")["properties"]["policy"].is_object());
    // Both fit kinds share one spec struct.
    for kind in ["fit_behavior", "fit_am_models"] {
        assert!(
            tags.iter().any(
                |(t, r)| t == kind && r.as_deref() == Some("#/components/schemas/FitModelSpec")
            ),
            "{kind}"
        );
    }
    // The posted request routes name their bodies.
    assert_eq!(
        doc["paths"]["/v1/jobs/{id}/complete"]["post"]["requestBody"]["content"]
            ["application/json"]["schema"]["$ref"],
        "#/components/schemas/CompleteRequest"
    );
}

/// The `(le, count)` buckets, `_sum` and `_count` of one histogram series in a scrape.
fn histogram(text: &str, name: &str, labels: &str) -> (Vec<(f64, f64)>, f64, f64) {
    let mut buckets = Vec::new();
    let (mut sum, mut count) = (f64::NAN, f64::NAN);
    let braces = if labels.is_empty() {
        String::new()
    } else {
        format!("{{{labels}}}")
    };
    for line in text.lines() {
        let (key, value) = line.rsplit_once(' ').unwrap();
        let value: f64 = match value.parse() {
            Ok(v) => v,
            Err(_) => continue,
        };
        if let Some(rest) = key.strip_prefix(&format!("{name}_bucket{{")) {
            let rest = rest.strip_prefix(labels).unwrap_or("");
            let Some(le) = rest
                .trim_start_matches(',')
                .strip_prefix("le=\"")
                .and_then(|r| r.strip_suffix("\"}"))
            else {
                continue;
            };
            if !labels.is_empty() && !key.contains(labels) {
                continue;
            }
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().unwrap()
            };
            buckets.push((le, value));
        } else if key == format!("{name}_sum{braces}") {
            sum = value;
        } else if key == format!("{name}_count{braces}") {
            count = value;
        }
    }
    (buckets, sum, count)
}

#[tokio::test]
async fn metrics_export_latency_histograms() {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    create_study(&app, &uploaded_am_study(&app, &val, 2, 1).await).await;
    let fit = app.claim("w").await.unwrap();
    for _ in 0..3 {
        assert_eq!(app.heartbeat(&fit).await.0, StatusCode::OK);
    }
    let (r, a) = scripted_result(&app, &fit).await;
    assert_eq!(app.complete(&fit, r, a).await.0, StatusCode::OK);
    // A refused request is timed too.
    let (r, a) = scripted_result(&app, &fit).await;
    let mut stale = fit.clone();
    stale.lease_token = uuid::Uuid::new_v4();
    assert_eq!(app.complete(&stale, r, a).await.0, StatusCode::CONFLICT);
    app.claim("w").await.unwrap();

    let text = app.metrics_text().await;
    assert!(text.contains("# TYPE opesel_request_duration_seconds histogram"));
    assert!(text.contains("# TYPE opesel_write_transaction_seconds histogram"));
    for (endpoint, n) in [
        ("claim", 2.0),
        ("heartbeat", 3.0),
        ("complete", 2.0),
        ("fail", 0.0),
    ] {
        let labels = format!("endpoint=\"{endpoint}\"");
        let (buckets, sum, count) = histogram(&text, "opesel_request_duration_seconds", &labels);
        assert_eq!(buckets.len(), 15, "{endpoint}: {buckets:?}");
        assert!(buckets
            .windows(2)
            .all(|w| w[0].0 < w[1].0 && w[0].1 <= w[1].1));
        let (le, total) = *buckets.last().unwrap();
        assert!(le.is_infinite());
        assert_eq!(total, n, "{endpoint}");
        assert_eq!(count, n, "{endpoint}");
        assert!(
            sum >= 0.0 && (n == 0.0) == (sum == 0.0),
            "{endpoint}: sum {sum}"
        );
    }
    // Every write went through a timed transaction; each took at least one fsync's time.
    let (buckets, sum, count) = histogram(&text, "opesel_write_transaction_seconds", "");
    assert!(count >= 5.0, "{count}");
    assert_eq!(buckets.last().unwrap().1, count);
    assert_eq!(app.metric("opesel_write_batches_total").await, count);
    assert!(sum > 0.0);
    // One COMMIT per transaction, inside its time; one queue wait per write request.
    let (_, commit_sum, commits) = histogram(&text, "opesel_write_commit_seconds", "");
    assert_eq!(commits, count);
    assert!(
        commit_sum > 0.0 && commit_sum <= sum,
        "{commit_sum} of {sum}"
    );
    let (_, _, waits) = histogram(&text, "opesel_write_queue_wait_seconds", "");
    assert_eq!(waits, app.metric("opesel_write_batch_requests_total").await);
    assert!(waits >= count);
}
