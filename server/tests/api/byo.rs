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
