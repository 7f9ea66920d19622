//! Simulation inside the coordinator is bounded by its cost and stops when its client leaves.

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::json;

use opesel_server::Config;

use crate::helpers::*;

#[tokio::test]
async fn a_simulation_over_its_cost_is_refused_naming_the_bound() {
    let app = TestApp::spawn_with(Config {
        max_simulation_cost: 4_000_000,
        ..test_config()
    })
    .await;
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": 10, "seed": 1, "skip": 10_000_000}),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert_eq!(v["error"]["field"], "skip");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("at most 4000000"),
        "{v}"
    );
    // Within the bound it runs.
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": 10, "seed": 1, "skip": 100_000}),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulation_stops_when_its_client_leaves() {
    let app = TestApp::spawn().await;
    // About a minute of CPU if it ran to its end.
    let body =
        json!({"behavior": {"type": "uniform"}, "episodes": 10, "seed": 1, "skip": 60_000_000});
    let gone = app
        .client
        .post(app.url("/v1/datasets/simulate"))
        .bearer_auth(TOKEN)
        .json(&body)
        .timeout(Duration::from_millis(700))
        .send()
        .await;
    assert!(gone.is_err(), "the request should have timed out: {gone:?}");
    let left = Instant::now();
    loop {
        let running = app.metric("opesel_simulations_running").await;
        let abandoned = app.metric("opesel_simulations_abandoned_total").await;
        if running == 0.0 && abandoned == 1.0 {
            break;
        }
        assert!(
            left.elapsed() < Duration::from_secs(5),
            "still running {running}, abandoned {abandoned} after the client left"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulation_too_big_to_store_is_refused_before_it_runs() {
    // Episodes and cost allow a million episodes: only the size limit (8 MiB) refuses them.
    let app = TestApp::spawn_with(Config {
        max_simulated_episodes: 1_000_000,
        max_simulation_cost: 100_000_000,
        ..test_config()
    })
    .await;
    let limit = test_config().max_upload_bytes as u64;
    let native = ope::dataset::Convention::Native;
    let bound = ope::sepsis::convert::json_size_bound(1_000_000, native);
    let fit = ope::sepsis::convert::episodes_within(limit, native);
    // Simulating a million episodes takes tens of seconds and gigabytes; the refusal is
    // arithmetic, so the client gives up long before a simulation could end.
    let resp = app
        .client
        .post(app.url("/v1/datasets/simulate"))
        .bearer_auth(TOKEN)
        .json(&json!({"behavior": {"type": "uniform"}, "episodes": 1_000_000, "seed": 1}))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("refused at once, not after a simulation");
    assert_eq!(resp.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(v["error"]["field"], "episodes", "{v}");
    let message = v["error"]["message"].as_str().unwrap();
    for part in [
        format!("up to {bound} bytes"),
        format!("limit of {limit} bytes"),
        format!("at most {fit} episodes"),
    ] {
        assert!(message.contains(&part), "{part:?} not in {message:?}");
    }
    assert_eq!(app.metric("opesel_simulations_running").await, 0.0);
    assert_eq!(app.metric("opesel_simulations_abandoned_total").await, 0.0);
    // As many as are sure to fit are simulated and stored, and are within the limit.
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "epsilon_greedy", "epsilon": 0.1}, "episodes": fit, "seed": 1}),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let bytes = v["bytes"].as_u64().unwrap();
    assert!(bytes <= limit && bytes <= bound, "{v}");
    // One more may not fit, so it is refused.
    let (s, v) = app
        .post(
            "/v1/datasets/simulate",
            &json!({"behavior": {"type": "uniform"}, "episodes": fit + 1, "seed": 1}),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert_eq!(v["error"]["field"], "episodes", "{v}");
}
