//! One policy in its three upload forms — an action table, an ONNX model and opesel's own
//! network format — scored by the worker's jobs on data that is not the sepsis simulator's:
//! `ope::drift`'s continuous features with logged propensities (the behaviour is
//! `BehaviorSource::Logged`, no fitted model). The committed ONNX fixtures map 21 features to
//! 8 actions, so the environment is built with that shape.

use ope::dataset::Dataset;
use ope::drift::{DriftEnv, DriftPolicy};
use ope::nn::Mlp;
use ope::onnx::{artifact, OnnxOutput, OnnxPolicy};
use ope::policy::ActionTable;
use opesel_protocol::networks::NetworkSettings;
use opesel_protocol::studies::BehaviorSource;

use super::*;

/// 400 episodes of a softmax behaviour on a 21-feature, 8-action drift environment.
fn drift_data() -> Dataset {
    let env = DriftEnv::new(21, 8, 5);
    let behaviour = DriftPolicy::softmax_along_merit(&env, 0.5, 100);
    let data = env.sample(&behaviour, 400, 11);
    data.validate().unwrap();
    data
}

/// Every step's features, in the order of an action table's rows.
fn step_features(data: &Dataset) -> Vec<f32> {
    data.episodes
        .iter()
        .flat_map(|e| &e.steps)
        .flat_map(|s| s.features.clone())
        .collect()
}

fn small_networks() -> NetworkSettings {
    NetworkSettings {
        auxiliary_hidden: vec![8],
        auxiliary_max_epochs: 2,
        ..Default::default()
    }
}

/// WIS (ε as given, the logged behaviour, bootstrap) of all candidates, and FQE (score and
/// fitted Q network) and WDR of each.
struct Scored {
    wis: Vec<f64>,
    wis_se: Vec<Option<f64>>,
    fqe: Vec<f64>,
    q_models: Vec<ArtifactHash>,
    wdr: Vec<f64>,
}

fn score(
    store: &mut JobInputs,
    val: &ArtifactHash,
    cands: &[CandidatePolicy],
    epsilon: f64,
) -> Scored {
    let JobResult::FitBehavior { model } = run(
        store,
        JobSpec::FitBehavior(FitModelSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: small_networks(),
            behavior: BehaviorSource::Logged,
            behavior_table: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores, .. } = run(
        store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model.clone(),
            epsilon,
            candidates: cands.to_vec(),
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let mut out = Scored {
        wis: scores.iter().map(|s| s.score).collect(),
        wis_se: scores
            .iter()
            .map(|s| s.uncertainty.as_ref().map(|u| u.se))
            .collect(),
        fqe: Vec::new(),
        q_models: Vec::new(),
        wdr: Vec::new(),
    };
    for c in cands {
        let JobResult::Fqe {
            score: Some(score),
            q_model,
            ..
        } = run(
            store,
            JobSpec::Fqe(FqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                horizon: 2,
                seed: 1,
                candidate: c.clone(),
                networks: small_networks(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        out.fqe.push(score);
        let JobResult::WdrFqe {
            score: Some(score), ..
        } = run(
            store,
            JobSpec::WdrFqe(WdrFqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                behavior_model: model.clone(),
                q_model: q_model.clone(),
                epsilon,
                candidate: c.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        out.q_models.push(q_model);
        out.wdr.push(score);
    }
    out
}

fn candidates(store: &mut JobInputs, policies: Vec<Vec<u8>>) -> Vec<CandidatePolicy> {
    policies
        .into_iter()
        .enumerate()
        .map(|(i, bytes)| CandidatePolicy {
            candidate: i as u32,
            policy: put(store, bytes),
        })
        .collect()
}

/// The fixture's Q network as an action table (its greedy action on every step, one-hot), as
/// `q.onnx` and as `q.opesel`: WIS with the logged propensities, FQE and WDR give the same
/// number, bit for bit, in all three forms. ε = 0, because ε-softening applies to the
/// deterministic forms (the networks) and not to a table, whose one-hot rows are used as given.
#[test]
fn table_onnx_and_opesel_forms_of_one_policy_score_alike_on_drift_data() {
    let data = drift_data();
    let q_onnx = onnx_fixture("q.onnx");
    let net = Mlp::from_bytes(&onnx_fixture("q.opesel")).unwrap();
    let table = DriftPolicy::Greedy(net.clone())
        .action_table(&data)
        .unwrap();
    // The ONNX model read off on the same rows gives the same table: one policy, three forms.
    let x = step_features(&data);
    let onnx = OnnxPolicy::from_model(&q_onnx, OnnxOutput::Q).unwrap();
    assert_eq!(
        ActionTable::new(8, onnx.probs(&x, 8).unwrap()).unwrap(),
        table
    );
    // Not a constant policy: it picks several actions on this data.
    let used = (0..8)
        .filter(|&a| table.probs.chunks(8).any(|row| row[a] == 1.0))
        .count();
    assert!(used >= 3, "{used} actions");

    let mut store = JobInputs::new();
    let val = put(&mut store, data.to_json_vec());
    let cands = candidates(
        &mut store,
        vec![
            table.to_bytes(),
            artifact(OnnxOutput::Q, &q_onnx),
            net.to_bytes(),
        ],
    );
    let s = score(&mut store, &val, &cands, 0.0);
    for k in 1..3 {
        assert_eq!(s.wis[0], s.wis[k], "WIS of form {k}");
        assert_eq!(s.fqe[0], s.fqe[k], "FQE of form {k}");
        assert_eq!(s.q_models[0], s.q_models[k], "fitted Q of form {k}");
        assert_eq!(s.wdr[0], s.wdr[k], "WDR of form {k}");
    }
    assert!(s.wis[0].is_finite() && s.wis[0] != 0.0, "{}", s.wis[0]);
    assert!(s.fqe[0].is_finite() && s.wdr[0].is_finite());
}

/// A stochastic ONNX policy (`logits.onnx`, its softmax) and its action table on drift data:
/// the same WIS, FQE and WDR within 1e-9 relative (the model is evaluated by the jobs on other
/// batches than the table was read off, and tract's float32 products may round differently
/// with the batch's size; softening never applies to either).
#[test]
fn a_stochastic_onnx_policy_and_its_table_score_alike_on_drift_data() {
    let data = drift_data();
    let logits = onnx_fixture("logits.onnx");
    let model = OnnxPolicy::from_model(&logits, OnnxOutput::Logits).unwrap();
    let table = ActionTable::new(8, model.probs(&step_features(&data), 8).unwrap()).unwrap();
    assert!(
        table.probs.iter().any(|p| *p > 0.05 && *p < 0.95),
        "stochastic"
    );
    let mut store = JobInputs::new();
    let val = put(&mut store, data.to_json_vec());
    let cands = candidates(
        &mut store,
        vec![artifact(OnnxOutput::Logits, &logits), table.to_bytes()],
    );
    // ε = 0.1 is asked for and applies to neither: both forms are stochastic.
    let s = score(&mut store, &val, &cands, 0.1);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs());
    for (what, a, b) in [
        ("WIS", s.wis[0], s.wis[1]),
        ("FQE", s.fqe[0], s.fqe[1]),
        ("WDR", s.wdr[0], s.wdr[1]),
    ] {
        assert!(a.is_finite() && close(a, b), "{what}: ONNX {a}, table {b}");
    }
    assert_eq!(s.wis_se, vec![None, None], "no bootstrap of stochastic WIS");
}
