//! The dashboard's side of the API: the shell and its assets under a strict policy (no token,
//! no data, nothing from another origin), and the read-only views it draws — the studies list
//! paged newest first with progress, the workers seen and what they run, a dataset's
//! statistics, a study's figures — each refusing bad input with a 4xx naming the field.

use reqwest::StatusCode;
use serde_json::Value;

use opesel_server::api::dashboard::CONTENT_SECURITY_POLICY;

use crate::helpers::*;

/// GET without a token; the status, the headers and the body.
async fn get_public(app: &TestApp, path: &str) -> (StatusCode, reqwest::header::HeaderMap, String) {
    let resp = app.client.get(app.url(path)).send().await.unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    (status, headers, resp.text().await.unwrap())
}

#[tokio::test]
async fn the_shell_and_its_assets_need_no_token_hold_no_data_and_load_nothing_foreign() {
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 1).await;
    let id = create_study(&app, &grid_study(&val, &val, 3, "fqe", false)).await;

    let policy = CONTENT_SECURITY_POLICY;
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "style-src 'self'",
        "connect-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(policy.contains(directive), "{policy} lacks {directive}");
    }
    assert!(!policy.contains("unsafe"), "{policy}");

    for (path, content_type) in [
        ("/", "text/html"),
        (&format!("/studies/{id}") as &str, "text/html"),
        ("/studies/not-a-study", "text/html"),
        (&format!("/datasets/{val}"), "text/html"),
        ("/workers", "text/html"),
        ("/assets/app.js", "text/javascript"),
        ("/assets/app.css", "text/css"),
        ("/assets/favicon.svg", "image/svg+xml"),
    ] {
        let (s, h, body) = get_public(&app, path).await;
        assert_eq!(s, StatusCode::OK, "{path}");
        assert_eq!(h["content-security-policy"], policy, "{path}");
        assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
        assert_eq!(h["referrer-policy"], "no-referrer", "{path}");
        assert!(
            h["content-type"]
                .to_str()
                .unwrap()
                .starts_with(content_type),
            "{path}: {:?}",
            h["content-type"]
        );
        // The shell is the same for every page and names no study or dataset.
        assert!(
            !body.contains(&id) && !body.contains(&val),
            "{path} holds data"
        );
        // Nothing is fetched from another origin: the only absolute URL is the SVG namespace.
        let foreign: Vec<&str> = body
            .match_indices("http")
            .map(|(i, _)| &body[i..(i + 40).min(body.len())])
            .filter(|u| !u.starts_with("http://www.w3.org/2000/svg"))
            .collect();
        assert!(foreign.is_empty(), "{path} names {foreign:?}");
    }
    // The script keeps the token for the tab only.
    let (_, _, js) = get_public(&app, "/assets/app.js").await;
    assert!(js.contains("sessionStorage") && !js.contains("localStorage"));
    assert!(
        !js.contains("innerHTML"),
        "elements are built with the DOM API"
    );
    // The API itself still needs a token.
    let (s, _, _) = get_public(&app, "/v1/studies").await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
}

/// A path no route serves: a browser asking for a page gets the shell with status 404 (its
/// script draws the not-found page); an API path, another method or a client that does not ask
/// for HTML gets the JSON 404.
#[tokio::test]
async fn unknown_paths_give_a_browser_the_not_found_page_and_the_api_its_json_404() {
    let app = TestApp::spawn().await;
    let html = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";
    let get = |path: &str, accept: Option<&str>| {
        let mut req = app.client.get(app.url(path));
        if let Some(a) = accept {
            req = req.header("accept", a);
        }
        req.send()
    };
    let (_, _, shell) = get_public(&app, "/").await;
    for path in [
        "/nope",
        "/studies",
        "/studies/a/b",
        "/datasets/",
        "/workers/x",
        "/assets/nope.js",
    ] {
        let resp = get(path, Some(html)).await.unwrap();
        assert_eq!(resp.status(), StatusCode::NOT_FOUND, "{path}");
        let h = resp.headers().clone();
        assert!(
            h["content-type"].to_str().unwrap().starts_with("text/html"),
            "{path}: {h:?}"
        );
        assert_eq!(
            h["content-security-policy"], CONTENT_SECURITY_POLICY,
            "{path}"
        );
        assert!(h.contains_key("x-request-id"), "{path}");
        assert_eq!(
            resp.text().await.unwrap(),
            shell,
            "{path}: the dashboard's shell"
        );
        // Without asking for HTML (curl, the clients): the JSON error shape.
        for accept in [None, Some("application/json"), Some("*/*")] {
            let resp = get(path, accept).await.unwrap();
            assert_eq!(resp.status(), StatusCode::NOT_FOUND, "{path} {accept:?}");
            let body: Value = resp.json().await.unwrap();
            assert_eq!(body["error"]["code"], "not_found", "{path} {accept:?}");
        }
    }
    // Under /v1/ always JSON, even for a browser; and other methods never get the page.
    for path in ["/v1/nope", "/v1", "/v1/studies/x/y/z"] {
        let resp = get(path, Some(html)).await.unwrap();
        assert_eq!(resp.status(), StatusCode::NOT_FOUND, "{path}");
        let body: Value = resp.json().await.unwrap();
        assert_eq!(body["error"]["code"], "not_found", "{path}");
        assert_eq!(body["error"]["message"], "no such route", "{path}");
    }
    let resp = app
        .client
        .post(app.url("/nope"))
        .header("accept", html)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
    let body: Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "not_found");
}

#[tokio::test]
async fn the_studies_list_pages_newest_first_with_each_studys_progress() {
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 1).await;
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(create_study(&app, &grid_study(&val, &val, 3, "fqe", false)).await);
        app.clock.advance(1_000);
    }
    // One job of the newest study done.
    let job = app.claim("w").await.expect("a job");
    let (result, arts) = scripted_result(&app, &job).await;
    let (s, v) = app.complete(&job, result, arts).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let done_of = job.study_id.expect("a study's job").to_string();

    let ids_of = |v: &Value| -> Vec<String> {
        v["studies"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_str().unwrap().to_owned())
            .collect()
    };
    let (s, first) = app.get("/v1/studies?limit=2").await;
    assert_eq!(s, StatusCode::OK, "{first}");
    assert_eq!(first["total"], 3);
    assert_eq!(ids_of(&first), [ids[2].clone(), ids[1].clone()]);
    let (_, rest) = app.get("/v1/studies?limit=2&offset=2").await;
    assert_eq!(rest["total"], 3);
    assert_eq!(ids_of(&rest), [ids[0].clone()]);
    let (_, past) = app.get("/v1/studies?limit=2&offset=9").await;
    assert_eq!(ids_of(&past), Vec::<String>::new());

    let (_, all) = app.get("/v1/studies").await;
    for st in all["studies"].as_array().unwrap() {
        let sid = st["id"].as_str().unwrap();
        let (_, status) = app.get(&format!("/v1/studies/{sid}")).await;
        let planned: u64 = status["jobs_by_state"]
            .as_object()
            .unwrap()
            .values()
            .map(|n| n.as_u64().unwrap())
            .sum();
        assert_eq!(st["jobs_total"], planned, "{st}");
        let done = u64::from(sid == done_of);
        assert_eq!(st["jobs_completed"], done, "{st}");
        assert_eq!(st["state"], "running");
        assert_eq!(st["candidates"], 12);
    }

    for (query, field) in [
        ("offset=-1", "offset"),
        ("offset=x", "offset"),
        ("limit=0", "limit"),
        ("page=2", "page"),
    ] {
        let (s, v) = app.get(&format!("/v1/studies?{query}")).await;
        assert_eq!(s, StatusCode::BAD_REQUEST, "{query}: {v}");
        assert_eq!(v["error"]["field"], field, "{query}: {v}");
    }
}

#[tokio::test]
async fn the_workers_view_shows_what_each_worker_runs_and_what_it_spent() {
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 1).await;
    let study = create_study(&app, &grid_study(&val, &val, 3, "fqe", false)).await;
    let (_, empty) = app.get("/v1/workers").await;
    assert_eq!(empty["workers"], serde_json::json!([]));

    let job = app.claim("w-busy").await.expect("a job");
    app.clock.advance(500);
    let (s, v) = app.heartbeat(&job).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (s, v) = app.get("/v1/workers").await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let w = &v["workers"][0];
    assert_eq!(w["worker_id"], "w-busy", "{v}");
    assert_eq!(w["running"][0]["job_id"], job.job_id.0, "{v}");
    assert_eq!(w["running"][0]["kind"], job.kind.to_string(), "{v}");
    assert_eq!(w["running"][0]["study_id"], study, "{v}");
    assert_eq!(w["running"][0]["attempt"], 1, "{v}");
    assert_eq!(w["last_heartbeat_at"], T0 + 500, "{v}");
    assert_eq!(w["attempts_completed"], 0, "{v}");

    let (result, arts) = scripted_result(&app, &job).await;
    let (s, v) = app.complete(&job, result, arts).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (_, v) = app.get("/v1/workers").await;
    let w = &v["workers"][0];
    assert_eq!(w["worker_id"], "w-busy", "{v}");
    assert_eq!(w["running"], serde_json::json!([]), "{v}");
    assert_eq!(w["attempts_completed"], 1, "{v}");
    assert_eq!(w["last_heartbeat_at"], Value::Null, "{v}");

    // Outside the window it is not listed.
    app.clock.advance(10_000);
    let (_, v) = app.get("/v1/workers?window_ms=5000").await;
    assert_eq!(v["workers"], serde_json::json!([]), "{v}");
    assert_eq!(v["since"], T0 + 10_500 - 5_000, "{v}");

    for query in ["window_ms=0", "window_ms=x", "window_ms=999999999999"] {
        let (s, v) = app.get(&format!("/v1/workers?{query}")).await;
        assert_eq!(s, StatusCode::BAD_REQUEST, "{query}: {v}");
        assert_eq!(v["error"]["field"], "window_ms", "{query}: {v}");
    }
    let (s, v) = app.get("/v1/workers?limit=3").await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{v}");
    assert_eq!(v["error"]["field"], "limit", "{v}");
}

#[tokio::test]
async fn a_datasets_stats_add_up_and_unknown_ids_are_refused() {
    let app = TestApp::spawn().await;
    let val = app.simulate(40, 3).await;
    let (s, info) = app.get(&format!("/v1/datasets/{val}")).await;
    assert_eq!(s, StatusCode::OK, "{info}");
    let (s, st) = app.get(&format!("/v1/datasets/{val}/stats")).await;
    assert_eq!(s, StatusCode::OK, "{st}");
    assert_eq!(st["episodes"], 40);
    assert_eq!(st["episodes"], info["episodes"]);
    assert_eq!(st["steps"], info["steps"]);
    let sum = |v: &Value, key: &str| -> u64 {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| if key.is_empty() { x } else { &x[key] })
            .map(|x| x.as_u64().unwrap())
            .sum()
    };
    assert_eq!(sum(&st["length_histogram"], "count"), 40);
    assert_eq!(
        st["action_counts"].as_array().unwrap().len() as u64,
        info["n_actions"].as_u64().unwrap()
    );
    let (min, max) = (
        st["min_length"].as_u64().unwrap(),
        st["max_length"].as_u64().unwrap(),
    );
    let mean = st["mean_length"].as_f64().unwrap();
    assert!(min as f64 <= mean && mean <= max as f64, "{st}");
    let steps = st["steps"].as_u64().unwrap();
    assert!((mean * 40.0 - steps as f64).abs() < 1e-6, "{st}");
    // Bins ascend and cover min..=max without gaps.
    let bins = st["length_histogram"].as_array().unwrap();
    assert_eq!(bins[0]["lo"], min);
    assert_eq!(bins[bins.len() - 1]["hi"], max);
    for w in bins.windows(2) {
        assert_eq!(
            w[1]["lo"].as_u64().unwrap(),
            w[0]["hi"].as_u64().unwrap() + 1
        );
    }
    let r = &st["step_reward"];
    assert_eq!(r["count"], st["steps"]);
    assert!(r["min"].as_f64().unwrap() <= r["mean"].as_f64().unwrap());
    assert!(r["mean"].as_f64().unwrap() <= r["max"].as_f64().unwrap());
    assert_eq!(st["episode_return"]["count"], 40);

    let (s, v) = app
        .get(&format!("/v1/datasets/{}/stats", "0".repeat(64)))
        .await;
    assert_eq!(s, StatusCode::NOT_FOUND, "{v}");
    let (s, v) = app.get("/v1/datasets/nothex/stats").await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{v}");
    assert_eq!(v["error"]["field"], "id", "{v}");
}

#[tokio::test]
async fn a_studys_figures_wait_for_data_and_unknown_ids_are_refused() {
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 1).await;
    let study = create_study(&app, &grid_study(&val, &val, 3, "fqe", true)).await;
    let (s, v) = app.get(&format!("/v1/studies/{study}/figures")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(
        v["figures"],
        serde_json::json!([]),
        "no figure before any score"
    );

    drain(&app, "w").await;
    let (_, status) = app.get(&format!("/v1/studies/{study}")).await;
    assert_eq!(status["state"], "completed", "{status}");
    let (s, v) = app.get(&format!("/v1/studies/{study}/figures")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let figures = v["figures"].as_array().unwrap();
    let names: Vec<&str> = figures
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"scores_vs_truth.svg"), "{names:?}");
    for f in figures {
        let svg = f["svg"].as_str().unwrap();
        assert!(
            svg.starts_with("<svg") || svg.starts_with("<?xml"),
            "{}",
            f["name"]
        );
        assert!(!svg.contains("<script"), "{}", f["name"]);
        assert!(!f["title"].as_str().unwrap().is_empty());
    }

    let (s, v) = app
        .get("/v1/studies/00000000-0000-4000-8000-000000000000/figures")
        .await;
    assert_eq!(s, StatusCode::NOT_FOUND, "{v}");
    let (s, v) = app.get("/v1/studies/not-a-study/figures").await;
    assert_eq!(s, StatusCode::BAD_REQUEST, "{v}");
    assert!(v["error"]["field"].is_string(), "{v}");
}
