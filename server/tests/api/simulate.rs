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

/// A simulation over the inline cap is a job of no study; its completion registers the
/// dataset from the worker's summary only when the summary and the uploaded artifact agree
/// (each refusal a 422 naming the field, the job still leased), then the simulation is done.
#[tokio::test]
async fn a_simulation_job_registers_its_dataset_from_a_checked_summary() {
    use opesel_protocol::jobs::{JobResult, JobSpec};
    use opesel_protocol::simulations::DatasetSummary;

    let app = TestApp::spawn_with(Config {
        max_inline_simulated_episodes: 5,
        ..test_config()
    })
    .await;
    let body = json!({"behavior": {"type": "uniform"}, "episodes": 30, "seed": 4});
    let (s, sim) = app.post("/v1/datasets/simulate", &body).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{sim}");
    assert_eq!(sim["state"], "pending", "{sim}");
    let id = sim["id"].as_str().unwrap().to_owned();
    let job = app.claim("w").await.expect("the simulation's job");
    assert!(job.study_id.is_none());
    let JobSpec::GenerateDataset(spec) = &job.spec else {
        panic!("{:?}", job.spec)
    };
    assert_eq!(spec.simulate.episodes, 30);
    let (s, v) = app.get(&format!("/v1/simulations/{id}")).await;
    assert_eq!((s, v["state"].as_str()), (StatusCode::OK, Some("running")));

    // What the worker computes: the same dataset the coordinator would simulate.
    let data = ope::sepsis::convert::generate(
        &ope::sepsis::SepsisMdp::new(),
        &ope::sepsis::convert::GenerateOptions {
            behavior: ope::sepsis::Behavior::Uniform,
            episodes: 30,
            seed: 4,
            skip: 0,
            convention: ope::dataset::Convention::Native,
        },
    )
    .unwrap();
    let bytes = data.to_json_vec();
    let hash = app.put_artifact(&bytes).await;
    let summary = DatasetSummary {
        episodes: 30,
        steps: data.n_steps() as u64,
        feature_dim: data.feature_dim as u32,
        n_actions: data.n_actions as u32,
        n_states: data.n_states.map(|n| n as u32),
        gamma: data.gamma,
        bytes: bytes.len() as u64,
    };
    let result = |summary: Option<DatasetSummary>| JobResult::GenerateDataset {
        dataset: hash.clone(),
        summary,
    };
    let wrong = |f: &dyn Fn(&mut DatasetSummary)| {
        let mut s = summary.clone();
        f(&mut s);
        Some(s)
    };
    for (bad, field) in [
        (None, "result.summary"),
        (wrong(&|s| s.bytes += 1), "result.summary.bytes"),
        (wrong(&|s| s.episodes = 29), "result.summary.episodes"),
        (wrong(&|s| s.n_actions = 9), "result.summary.n_actions"),
        (wrong(&|s| s.gamma = 0.9), "result.summary.gamma"),
        (wrong(&|s| s.steps = 30 * 22), "result.summary.steps"),
    ] {
        let (s, v) = app.complete(&job, result(bad), vec![]).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{field}: {v}");
        assert_eq!(v["error"]["field"], field, "{v}");
    }
    let (s, v) = app.get(&format!("/v1/simulations/{id}")).await;
    assert_eq!((s, v["state"].as_str()), (StatusCode::OK, Some("running")));

    let (s, v) = app.complete(&job, result(Some(summary)), vec![]).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (s, v) = app.get(&format!("/v1/simulations/{id}")).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v["state"], "done", "{v}");
    assert_eq!(v["dataset"]["id"], hash.as_str());
    assert_eq!(v["dataset"]["origin"]["type"], "simulated");
    // The dataset is the one the coordinator itself would store for this request.
    let (s, d) = app.get(&format!("/v1/datasets/{hash}")).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(d["episodes"], 30);
    assert_eq!(d["steps"], data.n_steps() as u64);
    // Posting it again: the same simulation, done.
    let (s, again) = app.post("/v1/datasets/simulate", &body).await;
    assert_eq!(s, StatusCode::ACCEPTED);
    assert_eq!(
        (again["id"].as_str(), again["created"].as_bool()),
        (Some(id.as_str()), Some(false))
    );
    assert_eq!(again["dataset"]["id"], hash.as_str());
}
