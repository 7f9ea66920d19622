//! Bring-your-own data: logged propensities on upload and in a `behavior: logged` study.

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use opesel_protocol::jobs::JobSpec;
use opesel_protocol::studies::BehaviorSource;

use crate::helpers::*;

/// A two-episode dataset whose every step with an action logs `propensity`.
fn logged_dataset(propensity: f64) -> Vec<u8> {
    use ope::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
    let step = |x: f32, action: Option<u32>, reward: f64| Step {
        features: vec![x, 1.0 - x],
        state: None,
        action,
        reward,
        propensity: action.map(|_| propensity),
    };
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: 2,
        n_actions: 2,
        gamma: 0.9,
        n_states: None,
        feature_names: vec!["hr".into(), "sbp".into()],
        episodes: (0..2)
            .map(|id| Episode {
                id,
                end: EpisodeEnd::Terminated,
                steps: vec![
                    step(0.25, Some(1), 0.0),
                    step(0.5, Some(0), 0.0),
                    step(0.75, None, 1.0),
                ],
            })
            .collect(),
    }
    .to_json_vec()
}

fn wis_study(val: &str, policy: &str) -> Value {
    json!({
        "training_dataset": val,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": [{"name": "p", "policy": policy}]},
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1},
        "behavior": "logged",
    })
}

#[tokio::test]
async fn logged_behaviour_is_checked_at_upload_and_at_study_creation() {
    let app = TestApp::spawn().await;
    let unprocessable = StatusCode::UNPROCESSABLE_ENTITY;

    // A propensity outside (0, 1] is refused at upload, naming the step; nothing is stored.
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(1.5)))
        .await;
    assert_eq!(s, unprocessable, "{v}");
    assert_eq!(
        v["error"]["field"], "episodes[0].steps[0].propensity",
        "{v}"
    );
    assert!(
        v["error"]["message"].as_str().unwrap().contains("(0, 1]"),
        "{v}"
    );

    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(0.5)))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let logged = v["id"].as_str().unwrap().to_owned();
    let policy = app
        .put_artifact(&ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[3], 2), 1).to_bytes())
        .await;

    // Simulated data logs no propensities: the study is refused, naming the first step.
    let simulated = app.simulate(5, 1).await;
    let sepsis_policy = app
        .put_artifact(&ope::nn::Mlp::glorot(ope::nn::MlpShape::new(21, &[3], 8), 1).to_bytes())
        .await;
    let (s, v) = app
        .post(
            "/v1/studies",
            &wis_study(&simulated, sepsis_policy.as_str()),
        )
        .await;
    assert_eq!(s, unprocessable, "{v}");
    assert_eq!(v["error"]["field"], "behavior", "{v}");
    let message = v["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("episodes[0].steps[0].propensity"),
        "{message}"
    );

    // Tabular estimators and the reference convention cannot use them.
    for (key, value) in [
        ("approximator", "tabular"),
        ("convention", "tang-wiens-2021"),
    ] {
        let mut spec = wis_study(&logged, policy.as_str());
        spec[key] = json!(value);
        let (s, v) = app.post("/v1/studies", &spec).await;
        assert_eq!(s, unprocessable, "{key}: {v}");
        assert_eq!(v["error"]["field"], "behavior", "{key}: {v}");
    }

    // With propensities the study runs; its behaviour job asks for the logged source and the
    // report says which behaviour policy was used.
    let id = create_study(&app, &wis_study(&logged, policy.as_str())).await;
    let job = app.claim("w").await.expect("the behaviour job");
    match &job.spec {
        JobSpec::FitBehavior(m) => assert_eq!(m.behavior, BehaviorSource::Logged),
        other => panic!("expected fit_behavior first, got {other:?}"),
    }
    let (s, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(s, StatusCode::OK, "{report}");
    assert_eq!(report["behavior"], "logged");
    // Both episodes return γ² · 1 (the exit reward at step 2).
    let value = report["behavior_value"].as_f64().unwrap();
    assert!((value - 0.81).abs() < 1e-12, "{report}");

    // A fitted-behaviour study of the same data keys its model apart from the logged one.
    let mut fitted = wis_study(&logged, policy.as_str());
    fitted["behavior"] = json!("fitted");
    create_study(&app, &fitted).await;
    let job = app.claim("w").await.expect("a second behaviour job");
    match &job.spec {
        JobSpec::FitBehavior(m) => assert_eq!(m.behavior, BehaviorSource::Fitted),
        other => panic!("expected fit_behavior, got {other:?}"),
    }
}

#[tokio::test]
async fn uploaded_policies_are_decoded_against_the_dataset_at_study_creation() {
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 2).await;
    let spec = |policy: &str| {
        json!({
            "training_dataset": val,
            "validation_dataset": val,
            "candidates": {"type": "uploaded", "policies": [
                {"name": "fits", "policy": policy},
            ]},
            "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1},
        })
    };
    let fits = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(21, &[4], 8), 1).to_bytes();
    let fits = app.put_artifact(&fits).await;
    let mut bad = spec(fits.as_str());
    for (name, bytes, problem) in [
        (
            "garbage",
            b"not a network".to_vec(),
            "not a neural policy artifact",
        ),
        (
            "wrong-shape",
            ope::nn::Mlp::glorot(ope::nn::MlpShape::new(48, &[4], 25), 1).to_bytes(),
            "maps 48 features to 25 actions",
        ),
    ] {
        let h = app.put_artifact(&bytes).await;
        bad["candidates"]["policies"] = json!([
            {"name": "fits", "policy": fits},
            {"name": name, "policy": h},
        ]);
        let (s, v) = app.post("/v1/studies", &bad).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{name}: {v}");
        assert_eq!(v["error"]["field"], "candidates.policies[1].policy", "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(name) && message.contains(problem),
            "{message}"
        );
    }
    // Nothing was stored by the refusals; the fitting policy alone makes a study.
    let (_, list) = app.get("/v1/studies").await;
    assert_eq!(list["studies"].as_array().unwrap().len(), 0, "{list}");
    create_study(&app, &spec(fits.as_str())).await;
}

#[tokio::test]
async fn action_tables_are_checked_against_the_dataset_and_the_plan() {
    let app = TestApp::spawn().await;
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(0.5)))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let val = v["id"].as_str().unwrap().to_owned();
    assert_eq!(v["steps"], 6);
    let table = |rows: usize| {
        ope::policy::ActionTable::new(2, [0.25, 0.75].repeat(rows))
            .unwrap()
            .to_bytes()
    };
    let fits = app.put_artifact(&table(6)).await;
    let short = app.put_artifact(&table(5)).await;
    let spec = |policy: &str, stage1: &str| {
        json!({
            "training_dataset": val,
            "validation_dataset": val,
            "candidates": {"type": "uploaded", "policies": [{"name": "t", "policy": policy}]},
            "selection": {"stage1": stage1, "stage2": "wdr_fqe", "alpha": 1},
        })
    };
    let refused = |v: &Value, want: &str| {
        assert_eq!(v["error"]["field"], "candidates.policies[0].policy", "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(want), "{message}");
    };
    let (s, v) = app.post("/v1/studies", &spec(short.as_str(), "wis")).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    refused(&v, "5 rows, the dataset 6 steps");
    let (s, v) = app.post("/v1/studies", &spec(fits.as_str(), "am")).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    refused(&v, "does not cover");
    // A refit fits on resampled episodes, whose steps a table's rows do not follow.
    let mut refits = spec(fits.as_str(), "wis");
    refits["uncertainty"] = json!({"fqe_refits": 10});
    let (s, v) = app.post("/v1/studies", &refits).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    refused(&v, "FQE refits");
    create_study(&app, &spec(fits.as_str(), "wis")).await;
}

#[tokio::test]
async fn a_behaviour_table_is_checked_like_logged_propensities() {
    let app = TestApp::spawn().await;
    let (_, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(0.5)))
        .await;
    let val = v["id"].as_str().unwrap().to_owned();
    let policy = app
        .put_artifact(&ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[3], 2), 1).to_bytes())
        .await;
    let table = |rows: Vec<f64>| ope::policy::ActionTable::new(2, rows).unwrap().to_bytes();
    // Steps 0 and 1 of each episode take actions 1 and 0; step 2 is the exit (no action).
    let good = app
        .put_artifact(&table([0.2, 0.8, 0.6, 0.4, 0.5, 0.5].repeat(2)))
        .await;
    // Gives the logged action of episode 1, step 1 (action 0) probability 0.
    let mut zero = [0.2, 0.8, 0.6, 0.4, 0.5, 0.5].repeat(2);
    zero[8] = 0.0;
    zero[9] = 1.0;
    let zero = app.put_artifact(&table(zero)).await;
    let short = app.put_artifact(&table(vec![0.5; 10])).await;
    let spec = |behavior: &str, t: &str| {
        let mut s = wis_study(&val, policy.as_str());
        s["behavior"] = json!(behavior);
        s["behavior_table"] = json!(t);
        s
    };
    for (label, s, field, want) in [
        (
            "fitted",
            spec("fitted", good.as_str()),
            "behavior_table",
            "needs behavior: logged",
        ),
        (
            "zero",
            spec("logged", zero.as_str()),
            "behavior_table",
            "episodes[1].steps[1]",
        ),
        (
            "short",
            spec("logged", short.as_str()),
            "behavior_table",
            "5 × 2",
        ),
        (
            "missing",
            spec("logged", &"e".repeat(64)),
            "behavior_table",
            "was not uploaded",
        ),
    ] {
        let (status, v) = app.post("/v1/studies", &s).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{label}: {v}");
        assert_eq!(v["error"]["field"], field, "{label}: {v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(want), "{label}: {message}");
    }
    create_study(&app, &spec("logged", good.as_str())).await;
    let job = app.claim("w").await.expect("the behaviour job");
    match &job.spec {
        JobSpec::FitBehavior(m) => {
            assert_eq!(m.behavior, BehaviorSource::Logged);
            assert_eq!(m.behavior_table.as_ref(), Some(&good));
        }
        other => panic!("expected fit_behavior first, got {other:?}"),
    }
}

/// A committed ONNX fixture (`tools/make_onnx_fixtures.py`: sepsis's 21 features, 8 actions).
fn onnx_fixture(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/../ope/tests/fixtures/onnx/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

#[tokio::test]
async fn onnx_candidates_are_loaded_and_run_on_the_dataset_at_study_creation() {
    use ope::onnx::{artifact, OnnxOutput};
    let app = TestApp::spawn().await;
    let val = app.simulate(5, 2).await;
    let spec = |policy: &str, stage1: &str| {
        json!({
            "training_dataset": val,
            "validation_dataset": val,
            "candidates": {"type": "uploaded", "policies": [
                {"name": "fits", "policy": policy},
            ]},
            "selection": {"stage1": stage1, "stage2": "fqe", "alpha": 1},
        })
    };
    let q = onnx_fixture("q.onnx");
    let fits = app.put_artifact(&artifact(OnnxOutput::Q, &q)).await;
    let mut refused = Vec::new();
    for (name, bytes, problem) in [
        (
            "undeclared",
            q.clone(),
            "with a float output could give Q-values, logits or probabilities",
        ),
        (
            "garbage",
            b"\x08\x07garbage that is not a model".to_vec(),
            "not a usable ONNX policy: not an ONNX model",
        ),
        (
            "truncated",
            artifact(OnnxOutput::Q, &q[..q.len() / 2]),
            "not a usable ONNX policy",
        ),
        (
            "action-as-q",
            artifact(OnnxOutput::Q, &onnx_fixture("action.onnx")),
            "an integer output is `--output action`",
        ),
        (
            "nonfinite",
            artifact(OnnxOutput::Q, &onnx_fixture("nonfinite.onnx")),
            "on the state of episodes[0].steps[0]: Q-value 0 is",
        ),
        (
            "logits-as-probs",
            artifact(OnnxOutput::Probs, &onnx_fixture("logits.onnx")),
            "on the state of episodes[0].steps[0]:",
        ),
    ] {
        let h = app.put_artifact(&bytes).await;
        let mut bad = spec(fits.as_str(), "wis");
        bad["candidates"]["policies"] = json!([
            {"name": "fits", "policy": fits},
            {"name": name, "policy": h},
        ]);
        let (s, v) = app.post("/v1/studies", &bad).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{name}: {v}");
        assert_eq!(v["error"]["field"], "candidates.policies[1].policy", "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(name) && message.contains(problem),
            "{name}: {message}"
        );
        refused.push(h);
    }
    // A model of the wrong width for a 2-feature dataset; a tabular study; a stochastic
    // model under the reference convention.
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(0.5)))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let narrow = v["id"].as_str().unwrap().to_owned();
    let mut wrong = spec(fits.as_str(), "wis");
    wrong["validation_dataset"] = json!(narrow);
    wrong["training_dataset"] = json!(narrow);
    let (s, v) = app.post("/v1/studies", &wrong).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("takes 21 features, the data has 2"),
        "{v}"
    );
    let mut tabular = spec(fits.as_str(), "wis");
    tabular["approximator"] = json!("tabular");
    let (s, v) = app.post("/v1/studies", &tabular).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("approximator: neural"),
        "{v}"
    );
    let logits = app
        .put_artifact(&artifact(OnnxOutput::Logits, &onnx_fixture("logits.onnx")))
        .await;
    let mut reference = spec(logits.as_str(), "wis");
    reference["convention"] = json!("tang-wiens-2021");
    let (s, v) = app.post("/v1/studies", &reference).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("native convention"),
        "{v}"
    );
    // Nothing was stored by the refusals.
    let (_, list) = app.get("/v1/studies").await;
    assert_eq!(list["studies"].as_array().unwrap().len(), 0, "{list}");
    // Every usable form makes a study, AM included: the declared Q network, the bare d3rlpy
    // export, a stochastic model.
    create_study(&app, &spec(fits.as_str(), "wis")).await;
    let d3rlpy = app.put_artifact(&onnx_fixture("action.onnx")).await;
    create_study(&app, &spec(d3rlpy.as_str(), "am")).await;
    create_study(&app, &spec(logits.as_str(), "am")).await;
    let probs = app
        .put_artifact(&artifact(OnnxOutput::Probs, &onnx_fixture("probs.onnx")))
        .await;
    create_study(&app, &spec(probs.as_str(), "wis")).await;
}

#[tokio::test]
async fn the_report_says_where_epsilon_softening_was_applied() {
    let app = TestApp::spawn().await;
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(logged_dataset(0.5)))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let val = v["id"].as_str().unwrap().to_owned();
    let net = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[3], 2), 1);
    let table = |row: [f64; 2]| {
        ope::policy::ActionTable::new(2, row.repeat(6))
            .unwrap()
            .to_bytes()
    };
    let policies = json!([
        {"name": "net", "policy": app.put_artifact(&net.to_bytes()).await},
        {"name": "softmax", "policy": app.put_artifact(&table([0.25, 0.75])).await},
        // One-hot rows are deterministic steps, but a table is used as given.
        {"name": "one-hot", "policy": app.put_artifact(&table([0.0, 1.0])).await},
    ]);
    let spec = |epsilon: f64| {
        json!({
            "training_dataset": val,
            "validation_dataset": val,
            "candidates": {"type": "uploaded", "policies": policies},
            "selection": {"stage1": "wis", "stage2": "wdr_fqe", "alpha": 3, "epsilon": epsilon},
        })
    };
    let id = create_study(&app, &spec(0.05)).await;
    let softening = |report: &Value| -> Vec<Value> {
        report["candidates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["softening"].clone())
            .collect()
    };
    let as_given = json!({"deterministic": false, "epsilon": 0.0, "estimators": []});
    // Before any estimate: what each candidate is, and no estimate softened yet.
    let (s, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(s, StatusCode::OK, "{report}");
    assert_eq!(
        softening(&report),
        [
            json!({"deterministic": true, "epsilon": 0.05, "estimators": []}),
            as_given.clone(),
            as_given.clone(),
        ]
    );
    drain(&app, "w").await;
    let (_, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(report["state"], "completed", "{report}");
    assert_eq!(
        softening(&report),
        [
            json!({"deterministic": true, "epsilon": 0.05, "estimators": ["wis", "wdr_fqe"]}),
            as_given.clone(),
            as_given.clone(),
        ],
        "{report}"
    );
    // ε = 0 softens nothing.
    let id = create_study(&app, &spec(0.0)).await;
    drain(&app, "w").await;
    let (_, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(
        softening(&report)[0],
        json!({"deterministic": true, "epsilon": 0.0, "estimators": []}),
        "{report}"
    );
    // Trained candidates are greedy policies, before they are trained.
    let sim = app.simulate(5, 1).await;
    let id = create_study(&app, &grid_study(&sim, &sim, 2, "fqe", false)).await;
    let (_, report) = app.get(&format!("/v1/studies/{id}/report")).await;
    let all = softening(&report);
    assert_eq!(all.len(), 12);
    assert!(all.iter().all(|s| s["deterministic"] == true), "{report}");
}

/// A tabular study of a discrete MDP other than the sepsis simulator's: states and actions
/// come from its datasets. Out-of-range states and actions are refused at upload (422 naming
/// the step's field), and at study creation a tabular policy that does not fit the dataset's
/// state space (wrong length, an action out of range), datasets of two state spaces and the
/// sepsis-only reference convention are refused naming the field; nothing is stored.
#[tokio::test]
async fn a_tabular_study_of_another_state_space_is_checked_against_it() {
    use ope::policy::{TabularGreedyPolicy, TabularPolicy};
    use ope::tabular::random_mdp::RandomMdp;

    let app = TestApp::spawn().await;
    let unprocessable = StatusCode::UNPROCESSABLE_ENTITY;
    let uniform = TabularPolicy::uniform(5, 3).unwrap();
    let data = RandomMdp::new(5, 3, 0.9, 1).sample(&uniform, 30, 10, 2);

    for (field, bad) in [
        ("episodes[0].steps[1].state", {
            let mut d = data.clone();
            d.episodes[0].steps[1].state = Some(5);
            d
        }),
        ("episodes[0].steps[0].action", {
            let mut d = data.clone();
            d.episodes[0].steps[0].action = Some(3);
            d
        }),
    ] {
        let (s, v) = app
            .send(Method::POST, "/v1/datasets", Some(bad.to_json_vec()))
            .await;
        assert_eq!(s, unprocessable, "{field}: {v}");
        assert_eq!(v["error"]["field"], field, "{v}");
    }
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(data.to_json_vec()))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let val = v["id"].as_str().unwrap().to_owned();
    let other =
        RandomMdp::new(4, 3, 0.9, 1).sample(&TabularPolicy::uniform(4, 3).unwrap(), 30, 10, 2);
    let (s, v) = app
        .send(Method::POST, "/v1/datasets", Some(other.to_json_vec()))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let other = v["id"].as_str().unwrap().to_owned();

    let policy = |actions: Vec<u32>| TabularGreedyPolicy {
        format: ope::policy::TABULAR_GREEDY_POLICY_FORMAT.into(),
        n_states: actions.len(),
        n_actions: 3,
        actions,
    };
    let fits = app
        .put_artifact(&serde_json::to_vec(&policy(vec![0, 1, 2, 0, 1])).unwrap())
        .await;
    let spec = |train: &str, policy: &str| {
        json!({
            "training_dataset": train,
            "validation_dataset": val,
            "approximator": "tabular",
            "candidates": {"type": "uploaded", "policies": [{"name": "p", "policy": policy}]},
            "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1},
        })
    };
    for (name, actions, problem) in [
        (
            "with-the-sink",
            vec![0, 1, 2, 0, 1, 0],
            "covers 6 states, the data 5",
        ),
        ("action-3", vec![0, 1, 3, 0, 1], "action 3"),
    ] {
        let h = app
            .put_artifact(&serde_json::to_vec(&policy(actions)).unwrap())
            .await;
        let (s, v) = app.post("/v1/studies", &spec(&val, h.as_str())).await;
        assert_eq!(s, unprocessable, "{name}: {v}");
        assert_eq!(v["error"]["field"], "candidates.policies[0].policy", "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(problem), "{name}: {message}");
    }
    let (s, v) = app.post("/v1/studies", &spec(&other, fits.as_str())).await;
    assert_eq!(s, unprocessable, "{v}");
    assert_eq!(v["error"]["field"], "validation_dataset", "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("4 states and 3 actions, the validation dataset 5 states"),
        "{v}"
    );
    let mut reference = spec(&val, fits.as_str());
    reference["convention"] = json!("tang-wiens-2021");
    let (s, v) = app.post("/v1/studies", &reference).await;
    assert_eq!(s, unprocessable, "{v}");
    assert_eq!(v["error"]["field"], "convention", "{v}");

    let (_, list) = app.get("/v1/studies").await;
    assert_eq!(list["studies"].as_array().unwrap().len(), 0, "{list}");
    create_study(&app, &spec(&val, fits.as_str())).await;
}
