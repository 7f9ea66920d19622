//! Inputs that were accepted or answered in the wrong shape, now refused with the right 4xx:
//! unknown fields, dataset shape errors, reused idempotency keys, non-canonical ids, and
//! every error (routing, methods, percent-encoding) in the JSON error shape.

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

fn assert_refused(label: &str, status: StatusCode, body: &Value, want: StatusCode, field: &str) {
    assert_eq!(status, want, "{label}: {body}");
    assert!(body["error"]["code"].is_string(), "{label}: {body}");
    assert!(body["error"]["message"].is_string(), "{label}: {body}");
    assert_eq!(body["error"]["field"], field, "{label}: {body}");
}

/// An edit of a valid study spec.
type Edit<'a> = &'a dyn Fn(&mut Value);

#[tokio::test]
async fn unknown_fields_get_422_naming_the_field() {
    let app = TestApp::spawn().await;
    let train = app.simulate(10, 1).await;
    let val = app.simulate(10, 2).await;
    let good = grid_study(&train, &val, 2, "fqe", false);
    let (s, v) = app.post("/v1/studies", &good).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");

    let edits: [(&str, Edit); 4] = [
        ("ground_truht", &|s| s["ground_truht"] = json!(true)),
        ("selection.alhpa", &|s| s["selection"]["alhpa"] = json!(2)),
        ("candidates.layerz", &|s| {
            s["candidates"]["layerz"] = json!([1])
        }),
        ("networks.patiense", &|s| {
            s["networks"] = json!({"patiense": 3})
        }),
    ];
    for (field, edit) in edits {
        let mut spec = good.clone();
        edit(&mut spec);
        let (s, v) = app.post("/v1/studies", &spec).await;
        assert_refused(field, s, &v, StatusCode::UNPROCESSABLE_ENTITY, field);
    }
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": 5, "seed": 1, "skp": 3}),
        )
        .await;
    assert_refused("simulate", s, &v, StatusCode::UNPROCESSABLE_ENTITY, "skp");
}

/// A small valid dataset in the canonical format, as text to edit.
const DATASET: &str = r#"{"schema_version":1,"feature_dim":1,"n_actions":2,"gamma":0.5,"episodes":[{"id":4,"end":"terminated","steps":[{"features":[0.25],"action":1,"reward":0.0},{"features":[1.0],"reward":-1.0}]}]}"#;

#[tokio::test]
async fn dataset_shape_errors_and_sizes_get_422_naming_the_field() {
    let app = TestApp::spawn().await;
    let upload = |text: String| {
        let app = &app;
        async move {
            app.send(Method::POST, "/v1/datasets", Some(text.into_bytes()))
                .await
        }
    };
    let (s, v) = upload(DATASET.to_owned()).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let cases = [
        ("\"schema_version\":1,", "", "schema_version"),
        (
            "\"action\":1",
            "\"action\":-1",
            "episodes[0].steps[0].action",
        ),
        ("\"terminated\"", "\"exploded\"", "episodes[0].end"),
        (
            "\"gamma\":0.5",
            "\"gamma\":0.5,\"ground_truht\":true",
            "ground_truht",
        ),
        (
            "\"reward\":0.0",
            "\"reward\":0.0,\"rewrd\":0",
            "episodes[0].steps[0].rewrd",
        ),
        // Far above the bound, and above u32::MAX: refused, never truncated to 3.
        ("\"n_actions\":2", "\"n_actions\":4294967299", "n_actions"),
        (
            "\"feature_dim\":1",
            "\"feature_dim\":1099511627776",
            "feature_dim",
        ),
        (
            "\"gamma\":0.5",
            "\"gamma\":0.5,\"n_states\":8589934592",
            "n_states",
        ),
    ];
    for (from, to, field) in cases {
        let text = DATASET.replacen(from, to, 1);
        assert_ne!(text, DATASET);
        let (s, v) = upload(text).await;
        assert_refused(field, s, &v, StatusCode::UNPROCESSABLE_ENTITY, field);
    }
    let (s, v) = upload(DATASET.replacen("\"n_actions\":2", "\"n_actions\":4294967299", 1)).await;
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("at most 4096"),
        "{s}: {v}"
    );
    // A syntax error stays a 400 invalid_json, with its line and column.
    let (s, v) = upload(DATASET.replacen('}', "", 1)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{v}");
    assert_eq!(v["error"]["code"], "invalid_json");
}

#[tokio::test]
async fn an_idempotency_key_reused_with_another_result_is_a_conflict() {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    let spec = uploaded_am_study(&app, &val, 2, 1).await;
    create_study(&app, &spec).await;
    let job = app.claim("w").await.expect("a job");
    let (result, artifacts) = scripted_result(&app, &job).await;
    let other = app.put_artifact(b"another model").await;
    let (s, first) = app.complete(&job, result.clone(), artifacts.clone()).await;
    assert_eq!(s, StatusCode::OK, "{first}");
    // The identical request is replayed...
    let (s, again) = app.complete(&job, result.clone(), artifacts.clone()).await;
    assert_eq!((s, &again), (StatusCode::OK, &first));
    // ...but the same key with another body is refused, not answered with the first response.
    let mut more = artifacts.clone();
    more.push(other);
    let (s, v) = app.complete(&job, result, more).await;
    assert_eq!(s, StatusCode::CONFLICT, "{v}");
    assert_eq!(v["error"]["code"], "conflict");
}

#[tokio::test]
async fn every_error_is_json_and_ids_are_canonical() {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    let spec = uploaded_am_study(&app, &val, 2, 1).await;
    let study = create_study(&app, &spec).await;
    let (s, v) = app.get("/v1/jobs/1").await;
    assert_eq!(s, StatusCode::OK, "job 1 exists: {v}");
    let (s, _) = app.get(&format!("/v1/studies/{study}")).await;
    assert_eq!(s, StatusCode::OK);

    let bad = StatusCode::BAD_REQUEST;
    let cases: Vec<(Method, String, StatusCode, Option<&str>)> = vec![
        (Method::GET, "/v1/jobs/+1".into(), bad, Some("id")),
        (Method::GET, "/v1/jobs/01".into(), bad, Some("id")),
        (Method::GET, "/v1/jobs/%31".into(), bad, Some("id")),
        (Method::GET, "/v1/jobs/1%20".into(), bad, Some("id")),
        (Method::GET, "/v1/artifacts/%ff%fe".into(), bad, None),
        (
            Method::GET,
            format!("/v1/studies/{}", study.to_uppercase()),
            bad,
            Some("id"),
        ),
        (
            Method::GET,
            format!("/v1/studies/{}", study.replace('-', "")),
            bad,
            Some("id"),
        ),
        (
            Method::GET,
            format!("/v1/studies/{{{study}}}"),
            bad,
            Some("id"),
        ),
        (
            Method::GET,
            "/v1/no-such-route".into(),
            StatusCode::NOT_FOUND,
            None,
        ),
        (
            Method::DELETE,
            "/v1/studies".into(),
            StatusCode::METHOD_NOT_ALLOWED,
            None,
        ),
    ];
    for (method, path, want, field) in cases {
        let resp = app
            .client
            .request(method.clone(), app.url(&path))
            .bearer_auth(TOKEN)
            .send()
            .await
            .unwrap();
        let status = resp.status();
        let ctype = resp
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_owned())
            .unwrap_or_default();
        let text = resp.text().await.unwrap();
        let label = format!("{method} {path}");
        assert_eq!(status, want, "{label}: {text}");
        assert!(
            ctype.starts_with("application/json"),
            "{label}: {ctype} {text}"
        );
        let v: Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{label}: {text}"));
        assert!(v["error"]["code"].is_string(), "{label}: {v}");
        assert!(v["error"]["message"].is_string(), "{label}: {v}");
        if let Some(f) = field {
            assert_eq!(v["error"]["field"], f, "{label}: {v}");
        }
    }
}

#[tokio::test]
async fn a_study_planning_too_many_jobs_is_refused_naming_the_limit() {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    let h = app
        .put_artifact(&opesel_testkit::fixtures::policy_net(0))
        .await;
    let policies: Vec<Value> = (0..2_000)
        .map(|i| json!({"name": format!("p{i}"), "policy": h}))
        .collect();
    let mut spec = json!({
        "training_dataset": val,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": policies},
        "selection": {"stage1": "am", "stage2": "fqe", "alpha": 10,
                      "extra_estimators": ["fqe", "wdr_fqe"]},
    });
    let (s, v) = app.post("/v1/studies", &spec).await;
    assert_refused(
        "too many jobs",
        s,
        &v,
        StatusCode::UNPROCESSABLE_ENTITY,
        "selection.extra_estimators",
    );
    let message = v["error"]["message"].as_str().unwrap();
    assert!(message.contains("at most 5000 per study"), "{message}");
    // The same candidates without the extra estimators fit.
    spec["selection"]["extra_estimators"] = json!([]);
    let (s, v) = app.post("/v1/studies", &spec).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
}

#[tokio::test]
async fn the_openapi_document_lists_201_503_and_id_patterns() {
    let app = TestApp::spawn().await;
    let doc: Value = app
        .client
        .get(app.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let paths = doc["paths"].as_object().unwrap();
    for (method, path) in [
        ("post", "/v1/datasets"),
        ("post", "/v1/datasets/simulate"),
        ("post", "/v1/studies"),
        ("put", "/v1/artifacts/{sha256}"),
    ] {
        assert!(
            paths[path][method]["responses"]["201"].is_object(),
            "{method} {path}"
        );
    }
    for (path, ops) in paths {
        for (method, op) in ops.as_object().unwrap() {
            assert!(op["responses"]["503"].is_object(), "{method} {path}");
            for p in op["parameters"].as_array().into_iter().flatten() {
                let pattern = p["schema"]["pattern"].as_str().unwrap_or_default();
                assert!(pattern.starts_with('^'), "{method} {path}: {p}");
            }
        }
    }
    let job = paths["/v1/jobs/{id}"]["get"]["parameters"][0]["schema"]["pattern"].clone();
    assert_eq!(job, "^[1-9][0-9]{0,18}$");
}

/// A simulation's behaviour refuses fields its variant does not have, the uniform one
/// included (found by the schema fuzzer: `{"type": "uniform", "epsilon": 0.0, …}` was 201).
#[tokio::test]
async fn a_simulated_behaviour_with_a_stray_field_is_422_naming_it() {
    let app = TestApp::spawn().await;
    for (behavior, field) in [
        (
            json!({"type": "uniform", "epsilon": 0.0}),
            "behavior.epsilon",
        ),
        (
            json!({"type": "constant", "action": 1, "seed": 2}),
            "behavior.seed",
        ),
    ] {
        let body = json!({"behavior": behavior, "episodes": 1, "seed": 1});
        let (s, v) = app.post("/v1/datasets/simulate", &body).await;
        assert_refused(
            &behavior.to_string(),
            s,
            &v,
            StatusCode::UNPROCESSABLE_ENTITY,
            field,
        );
    }
    let ok = json!({"behavior": {"type": "uniform"}, "episodes": 1, "seed": 1});
    let (s, v) = app.post("/v1/datasets/simulate", &ok).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
}

/// Stateful fuzzing follows the document's links: each names an operation that exists, and
/// each parameter it fills is one of the target's; a created dataset feeds study creation,
/// a study its reads, cancel and retry, a claim its heartbeat and reports.
#[tokio::test]
async fn the_openapi_document_links_operations_that_feed_each_other() {
    let app = TestApp::spawn().await;
    let doc: Value = app
        .client
        .get(app.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let mut ops = std::collections::BTreeMap::new();
    for (path, methods) in doc["paths"].as_object().unwrap() {
        for (method, op) in methods.as_object().unwrap() {
            let id = op["operationId"].as_str().expect("an operationId");
            assert!(
                ops.insert(id.to_owned(), (path.clone(), method.clone(), op.clone()))
                    .is_none(),
                "{id} twice"
            );
        }
    }
    let mut edges = std::collections::BTreeSet::new();
    for (source, (_, _, op)) in &ops {
        for (status, response) in op["responses"].as_object().unwrap() {
            for (name, link) in response["links"].as_object().into_iter().flatten() {
                let target = link["operationId"].as_str().unwrap();
                let (_, _, t) = ops
                    .get(target)
                    .unwrap_or_else(|| panic!("{name}: {target}"));
                let params: Vec<&str> = t["parameters"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|p| p["name"].as_str().unwrap())
                    .collect();
                let source_params: Vec<&str> = op["parameters"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|p| p["name"].as_str().unwrap())
                    .collect();
                for (p, expr) in link["parameters"].as_object().into_iter().flatten() {
                    assert!(params.contains(&p.as_str()), "{name}: {p} not in {target}");
                    let expr = expr.as_str().unwrap();
                    // A value from the source's answer, a parameter of the source's own request,
                    // or a constant the target's pattern admits.
                    let from_request = expr
                        .strip_prefix("$request.path.")
                        .is_some_and(|q| source_params.contains(&q));
                    let constant = !expr.starts_with('$') && {
                        let t_param = t["parameters"]
                            .as_array()
                            .unwrap()
                            .iter()
                            .find(|x| x["name"] == p.as_str())
                            .unwrap();
                        let pattern = t_param["schema"]["pattern"].as_str().unwrap();
                        pattern == "^[0-9a-f]{64}$"
                            && expr.len() == 64
                            && expr
                                .bytes()
                                .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
                    };
                    assert!(
                        expr.starts_with("$response.body#/") || from_request || constant,
                        "{name}: {p} = {expr}"
                    );
                }
                assert!(
                    op["responses"][status.as_str()]["content"].is_object(),
                    "{name} leaves {status}, which answers no body"
                );
                let whole = link["x-schemathesis"]["merge_body"] == false;
                if let (false, Some(body)) = (whole, link["requestBody"].as_object()) {
                    let schema = t["requestBody"]["content"]["application/json"]["schema"]["$ref"]
                        .as_str()
                        .unwrap()
                        .rsplit('/')
                        .next()
                        .unwrap();
                    let props = &doc["components"]["schemas"][schema]["properties"];
                    for field in body.keys() {
                        assert!(props[field].is_object(), "{name}: {field} not in {schema}");
                    }
                }
                edges.insert((source.clone(), status.clone(), target.to_owned()));
            }
        }
    }
    for (source, status, target) in [
        ("simulateDataset", "201", "createStudy"),
        ("uploadDataset", "201", "getDatasetStats"),
        ("createStudy", "201", "getStudyReport"),
        ("createStudy", "201", "cancelStudy"),
        ("createStudy", "201", "retryStudy"),
        ("claimJob", "200", "heartbeatJob"),
        ("claimJob", "200", "completeJob"),
        ("putArtifact", "201", "getArtifact"),
    ] {
        assert!(
            edges.contains(&(source.into(), status.into(), target.into())),
            "no link {source} {status} -> {target}"
        );
    }
    // A study is always new: no 200 is documented for its creation, so no link leaves one.
    assert!(ops["createStudy"].2["responses"]["200"].is_null());
    assert!(!edges
        .iter()
        .any(|(s, st, _)| s == "createStudy" && st == "200"));
    for (source, status, target) in [
        ("getHealth", "200", "uploadDataset"),
        ("getReadiness", "200", "uploadDataset"),
        ("getHealth", "200", "putArtifact"),
        ("claimJob", "200", "retryStudy"),
        ("getJob", "200", "getStudy"),
        ("heartbeatJob", "200", "completeJob"),
    ] {
        assert!(
            edges.contains(&(source.into(), status.into(), target.into())),
            "no link {source} {status} -> {target}"
        );
    }
    let claim = &ops["claimJob"].2["responses"]["200"]["links"]["claimJobToHeartbeatJob"];
    assert_eq!(
        claim["requestBody"]["lease_token"],
        "$response.body#/job/lease_token"
    );
    // The bounds the server enforces are in the schemas, so fuzzed requests get past them.
    let schemas = &doc["components"]["schemas"];
    assert_eq!(schemas["ArtifactHash"]["pattern"], "^[0-9a-f]{64}$");
    assert_eq!(
        schemas["SimulateRequest"]["properties"]["episodes"]["minimum"],
        1
    );
}

/// The value of a link's runtime expression (or of each one inside a whole body) after a
/// response: `$response.body#/pointer`, and `{$response.header.NAME}` inside a string.
fn resolve(expr: &Value, body: &Value, headers: &reqwest::header::HeaderMap) -> Value {
    match expr {
        Value::String(s) => {
            if let Some(pointer) = s.strip_prefix("$response.body#") {
                return body.pointer(pointer).cloned().unwrap_or(Value::Null);
            }
            let mut out = s.clone();
            while let Some(start) = out.find("{$response.header.") {
                let end = start + out[start..].find('}').expect("a closed expression");
                let name = &out[start + "{$response.header.".len()..end];
                let value = headers[name].to_str().unwrap().to_owned();
                out.replace_range(start..=end, &value);
            }
            Value::String(out)
        }
        Value::Array(a) => Value::Array(a.iter().map(|x| resolve(x, body, headers)).collect()),
        Value::Object(m) => Value::Object(
            m.iter()
                .map(|(k, v)| (k.clone(), resolve(v, body, headers)))
                .collect(),
        ),
        other => other.clone(),
    }
}

/// The seed links and the whole bodies in the document are requests the server accepts, so
/// stateful fuzzing that follows them reaches a created dataset, a stored artifact, a study,
/// a claimed job, its fatal failure and the retry of the failed study: each step is taken
/// here as the document says, against the server.
#[tokio::test]
async fn the_documented_links_lead_a_client_through_the_api() {
    let app = TestApp::spawn().await;
    let (_, doc) = app.get("/openapi.json").await;
    let links = |path: &str, method: &str, status: &str| {
        doc["paths"][path][method]["responses"][status]["links"].clone()
    };
    let send = |method: Method, path: String, body: Vec<u8>, json: bool| {
        let mut rb = app
            .client
            .request(method, app.url(&path))
            .bearer_auth(TOKEN)
            .body(body);
        if json {
            rb = rb.header("content-type", "application/json");
        }
        async move {
            let r = rb.send().await.unwrap();
            let status = r.status();
            let headers = r.headers().clone();
            let v: Value = serde_json::from_slice(&r.bytes().await.unwrap()).unwrap_or(Value::Null);
            (status, headers, v)
        }
    };
    // Up and ready: the seeds. Each stores once, then finds what it stored; the fresh dataset
    // is new each time the coordinator is found ready.
    for path in ["/healthz", "/readyz"] {
        let (s, headers, source) = send(Method::GET, path.into(), vec![], false).await;
        assert_eq!(s, StatusCode::OK);
        let seeds = links(path, "get", "200");
        let mut seen = 0;
        for (name, link) in seeds.as_object().unwrap() {
            let body = resolve(&link["requestBody"], &source, &headers);
            let (method, target, bytes, json) = match link["operationId"].as_str().unwrap() {
                "uploadDataset" => (
                    Method::POST,
                    "/v1/datasets".to_owned(),
                    body.to_string(),
                    true,
                ),
                "simulateDataset" => (
                    Method::POST,
                    "/v1/datasets/simulate".to_owned(),
                    body.to_string(),
                    true,
                ),
                "putArtifact" => (
                    Method::PUT,
                    format!(
                        "/v1/artifacts/{}",
                        link["parameters"]["sha256"].as_str().unwrap()
                    ),
                    body.as_str().unwrap().to_owned(),
                    false,
                ),
                other => panic!("{name}: an unexpected seed target {other}"),
            };
            let (first, _, v) =
                send(method.clone(), target.clone(), bytes.clone().into(), json).await;
            assert_eq!(first, StatusCode::CREATED, "{name}: {v}");
            let (again, _, v) = send(method, target, bytes.into(), json).await;
            assert_eq!(again, StatusCode::OK, "{name}, the same again: {v}");
            seen += 1;
        }
        assert!(seen >= 2, "{path}: {seeds}");
        if path == "/readyz" {
            // A second readiness answer (a new request id) makes a new dataset.
            let (_, headers, source) = send(Method::GET, path.into(), vec![], false).await;
            let link = &seeds["getReadinessToUploadDataset"];
            let body = resolve(&link["requestBody"], &source, &headers);
            let (s, _, v) = send(
                Method::POST,
                "/v1/datasets".into(),
                body.to_string().into(),
                true,
            )
            .await;
            assert_eq!(s, StatusCode::CREATED, "{v}");
        }
    }
    // A simulated dataset into a study, the study into a claim, the claim into a fatal
    // failure, and the failed study into its retry.
    let (s, headers, dataset) = send(
        Method::POST,
        "/v1/datasets/simulate".into(),
        json!({"behavior": {"type": "uniform"}, "episodes": 20, "seed": 7})
            .to_string()
            .into(),
        true,
    )
    .await;
    assert_eq!(s, StatusCode::CREATED, "{dataset}");
    let link = &links("/v1/datasets/simulate", "post", "201")["simulateDatasetToCreateStudy"];
    let spec = resolve(&link["requestBody"], &dataset, &headers);
    let (s, headers, study) = send(
        Method::POST,
        "/v1/studies".into(),
        spec.to_string().into(),
        true,
    )
    .await;
    assert_eq!(s, StatusCode::CREATED, "{study}");
    let link = &links("/v1/studies", "post", "201")["createStudyToClaimJob"];
    let claim_body = resolve(&link["requestBody"], &study, &headers);
    let (s, headers, claim) = send(
        Method::POST,
        "/v1/jobs/claim".into(),
        claim_body.to_string().into(),
        true,
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{claim}");
    assert_eq!(claim["job"]["study_id"], study["id"], "{claim}");
    let claimed = links("/v1/jobs/claim", "post", "200");
    let job = claim["job"]["job_id"].as_i64().unwrap();
    let fail = resolve(
        &claimed["claimJobToFailJob"]["requestBody"],
        &claim,
        &headers,
    );
    let (s, _, failed) = send(
        Method::POST,
        format!("/v1/jobs/{job}/fail"),
        fail.to_string().into(),
        true,
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{failed}");
    assert_eq!(failed["state"], "dead", "{failed}");
    let retry = resolve(
        &claimed["claimJobToRetryStudy"]["parameters"]["id"],
        &claim,
        &headers,
    );
    let (s, _, retried) = send(
        Method::POST,
        format!("/v1/studies/{}/retry", retry.as_str().unwrap()),
        vec![],
        false,
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{retried}");
    assert_eq!(retried["id"], study["id"]);
}

#[tokio::test]
async fn bad_uncertainty_settings_and_rules_get_422_naming_the_field() {
    let app = TestApp::spawn().await;
    let train = app.simulate(10, 1).await;
    let val = app.simulate(10, 2).await;
    let mut good = grid_study(&train, &val, 2, "fqe", false);
    good["uncertainty"] = json!({"replicates": 50, "level": 0.8, "tau": 0.05});
    good["selection"]["rule"] = json!("p_best");
    good["selection"]["gate_rule"] = json!("overlap");
    let (s, v) = app.post("/v1/studies", &good).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");

    let cases: [(&str, Value, &str); 11] = [
        ("level 1", json!({"level": 1.0}), "uncertainty.level"),
        ("level 0", json!({"level": 0.0}), "uncertainty.level"),
        ("level -0.5", json!({"level": -0.5}), "uncertainty.level"),
        ("B 9", json!({"replicates": 9}), "uncertainty.replicates"),
        ("B 0", json!({"replicates": 0}), "uncertainty.replicates"),
        (
            "B huge",
            json!({"replicates": 100_000}),
            "uncertainty.replicates",
        ),
        (
            "B negative",
            json!({"replicates": -3}),
            "uncertainty.replicates",
        ),
        ("tau 1.5", json!({"tau": 1.5}), "uncertainty.tau"),
        ("tau -0.1", json!({"tau": -0.1}), "uncertainty.tau"),
        ("level text", json!({"level": "high"}), "uncertainty.level"),
        ("misspelt", json!({"levle": 0.9}), "uncertainty.levle"),
    ];
    for (label, block, field) in cases {
        let mut spec = good.clone();
        spec["uncertainty"] = block;
        let (s, v) = app.post("/v1/studies", &spec).await;
        assert_refused(label, s, &v, StatusCode::UNPROCESSABLE_ENTITY, field);
    }
    for (key, value) in [("rule", "best"), ("gate_rule", "top")] {
        let mut spec = good.clone();
        spec["selection"][key] = json!(value);
        let (s, v) = app.post("/v1/studies", &spec).await;
        let field = format!("selection.{key}");
        assert_refused(&field, s, &v, StatusCode::UNPROCESSABLE_ENTITY, &field);
    }
}
