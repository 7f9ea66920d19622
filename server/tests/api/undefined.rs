//! Estimates that cannot be computed: a candidate that no validation episode supports is
//! completed as undefined (not failed, not retried), left out of the gate and the choice, and
//! listed in the report with the reason, while the study completes on the other candidates.
//! The jobs run on the real kernels ([`OpeRunner`]), claimed and completed over HTTP.

use std::sync::Arc;

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use opesel_protocol::jobs::{JobKind, JobResult};
use opesel_worker::kinds::OpeRunner;
use opesel_worker::runner::spec_inputs;
use opesel_worker::{CancelFlag, JobInputs, JobRunner};

use crate::helpers::*;

/// Four episodes of three actions whose behaviour policy only ever takes actions 0 and 1
/// (logged propensity 0.5 each): action 2 is never taken.
fn two_of_three_actions_dataset() -> Vec<u8> {
    use ope::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
    let step = |x: f32, action: Option<u32>, reward: f64| Step {
        features: vec![x, 1.0 - x],
        state: None,
        action,
        reward,
        propensity: action.map(|_| 0.5),
    };
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: 2,
        n_actions: 3,
        gamma: 0.9,
        n_states: None,
        feature_names: vec!["hr".into(), "sbp".into()],
        episodes: (0..4)
            .map(|id| Episode {
                id,
                end: EpisodeEnd::Terminated,
                steps: vec![
                    step(0.25, Some(id as u32 % 2), 0.0),
                    step(0.5, Some(1 - id as u32 % 2), 0.0),
                    step(0.75, None, if id % 2 == 0 { 1.0 } else { -1.0 }),
                ],
            })
            .collect(),
    }
    .to_json_vec()
}

/// Claims every claimable job and completes it with what the real kernels compute; returns
/// the kind and id of each job completed.
async fn run_on_the_kernels(app: &TestApp) -> Vec<(JobKind, i64)> {
    let runner = OpeRunner::new();
    let mut done = Vec::new();
    while let Some(job) = app.claim("kernels").await {
        let mut inputs = JobInputs::new();
        for h in spec_inputs(&job.spec) {
            let resp = app
                .client
                .get(app.url(&format!("/v1/artifacts/{h}")))
                .bearer_auth(TOKEN)
                .send()
                .await
                .expect("get artifact");
            assert!(
                resp.status().is_success(),
                "artifact {h}: {}",
                resp.status()
            );
            let bytes = resp.bytes().await.expect("artifact bytes").to_vec();
            inputs.insert(h, Arc::new(bytes));
        }
        let out = runner
            .run(&job.spec, &inputs, &CancelFlag::new())
            .unwrap_or_else(|e| panic!("{} job: {e}", job.kind));
        for (_, bytes) in out.artifacts.items() {
            app.put_artifact(bytes).await;
        }
        let (s, v) = app.complete(&job, out.result, out.artifacts.hashes()).await;
        assert_eq!(s, StatusCode::OK, "complete {}: {v}", job.kind);
        assert_eq!(v["state"], "completed", "{v}");
        done.push((job.kind, job.job_id.0));
    }
    done
}

#[tokio::test]
async fn a_candidate_without_support_is_undefined_and_the_study_chooses_among_the_others() {
    let app = TestApp::spawn().await;
    let (s, v) = app
        .send(
            Method::POST,
            "/v1/datasets",
            Some(two_of_three_actions_dataset()),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let val = v["id"].as_str().unwrap().to_owned();
    // One row per state of the dataset: 3 steps in each of the 4 episodes.
    let table = |row: [f64; 3]| {
        ope::policy::ActionTable::new(3, row.repeat(12))
            .unwrap()
            .to_bytes()
    };
    let net = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[3], 3), 1);
    let policies = json!([
        // Probability 1 on the action the behaviour policy never took: no support.
        {"name": "never-taken", "policy": app.put_artifact(&table([0.0, 0.0, 1.0])).await},
        {"name": "net", "policy": app.put_artifact(&net.to_bytes()).await},
        {"name": "coin", "policy": app.put_artifact(&table([0.5, 0.5, 0.0])).await},
    ]);
    let spec = json!({
        "training_dataset": val,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": policies},
        // α = 3 but only 2 are defined: the gate keeps what is defined.
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 3, "horizon": 2},
        "behavior": "logged",
        "networks": {"auxiliary_hidden": [4], "auxiliary_max_epochs": 2, "patience": 1},
    });
    let id = create_study(&app, &spec).await;
    let kinds = run_on_the_kernels(&app).await;
    // Stage 2 ran for the two defined candidates only.
    assert_eq!(
        kinds.iter().filter(|(k, _)| *k == JobKind::Fqe).count(),
        2,
        "{kinds:?}"
    );

    let (s, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(s, StatusCode::OK, "{report}");
    assert_eq!(report["state"], "completed", "{report}");
    // Listed apart, with the reason.
    let undefined = report["undefined"].as_array().expect("undefined section");
    assert_eq!(undefined.len(), 1, "{report}");
    assert_eq!(undefined[0]["candidate"], 0);
    assert_eq!(undefined[0]["name"], "never-taken");
    assert_eq!(undefined[0]["estimator"], "wis");
    let reason = undefined[0]["reason"].as_str().unwrap();
    assert!(
        reason.contains("no support") && reason.contains("4 validation episodes"),
        "{reason}"
    );
    // Neither kept nor ranked by the gate, and without a WIS score.
    let gate = &report["gate"];
    assert_eq!(gate["undefined"], json!([0]), "{gate}");
    assert_eq!(gate["scores"][0], Value::Null, "{gate}");
    let mut kept: Vec<u64> = gate["kept"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .collect();
    kept.sort_unstable();
    assert_eq!(kept, [1, 2], "{gate}");
    assert_eq!(gate["pruned"], json!([]), "{gate}");
    assert!(
        gate["reason"].as_str().unwrap().contains("undefined"),
        "{gate}"
    );
    let candidates = report["candidates"].as_array().unwrap();
    assert!(candidates[0]["scores"].get("wis").is_none(), "{report}");
    assert!(candidates[1]["scores"]["wis"].is_number(), "{report}");
    assert_eq!(candidates[0]["kept"], false, "{report}");
    // The choice is a defined candidate.
    let chosen = report["chosen"]["candidate"].as_u64().unwrap();
    assert!(chosen == 1 || chosen == 2, "{report}");

    // The WIS job completed once, not failed or retried; its result says why.
    let (_, status) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(status["state"], "completed", "{status}");
    let wis: Vec<i64> = kinds
        .iter()
        .filter(|(k, _)| *k == JobKind::Wis)
        .map(|(_, id)| *id)
        .collect();
    assert_eq!(wis.len(), 1, "{kinds:?}");
    let job = app.job(wis[0]).await;
    assert_eq!(job["state"], "completed", "{job}");
    assert_eq!(job["attempt"], 1, "{job}");
    let result: JobResult = serde_json::from_value(job["result"].clone()).expect("wis result");
    let JobResult::Wis { scores, undefined } = result else {
        panic!("{job}")
    };
    assert_eq!(scores.len(), 2);
    assert_eq!(undefined.len(), 1);
    assert_eq!(undefined[0].candidate, 0);
    assert_eq!(undefined[0].undefined.reason, reason);
}
