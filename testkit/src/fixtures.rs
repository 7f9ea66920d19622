//! The small inputs most tests run, written once so that every test means the same by them:
//! simulated sepsis episodes (asked of a coordinator over HTTP or put into one directly), a
//! tabular two-stage study whose candidates are FQI snapshots (seconds of CPU with the real
//! kernels), and a study of uploaded networks scored by AM whose jobs all become available at
//! once.

use opesel_protocol::datasets::{DatasetInfo, DatasetOrigin, SimBehavior, SimulateRequest};
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, SelectionPlan, Stage1, Stage2, StudySpec, UploadedPolicy,
};
use opesel_protocol::{Approximator, ArtifactHash, Convention};
use opesel_server::store::NewDataset;

/// Uniform-behaviour sepsis episodes.
pub fn sim(episodes: u32, seed: u32) -> SimulateRequest {
    SimulateRequest {
        behavior: SimBehavior::Uniform,
        episodes,
        seed,
        skip: 0,
        convention: Convention::Native,
    }
}

/// A tabular study: FQI snapshots 0..k as the candidates, `stage1` → FQE with α kept,
/// ground truth on.
pub fn tabular_spec(
    train: &DatasetInfo,
    val: &DatasetInfo,
    k: u32,
    stage1: Stage1,
    alpha: u32,
) -> StudySpec {
    let candidates = CandidateSource::FqiGrid(FqiGrid {
        layers: vec![],
        units: vec![],
        learning_rates: vec![],
        iterations: k - 1,
        snapshots: (0..k).collect(),
    });
    StudySpec {
        name: Some("e2e".into()),
        ground_truth: true,
        approximator: Approximator::Tabular,
        seed: 7,
        ..spec(&train.id, &val.id, candidates, selection(stage1, alpha))
    }
}

/// Uniform-behaviour sepsis episodes as the coordinator stores an uploaded dataset, for tests
/// that put data into a [`opesel_server::Coordinator`] directly.
pub fn simulated_dataset(episodes: u64, seed: u32) -> NewDataset {
    let ds = ope::sepsis::convert::generate(
        &ope::sepsis::SepsisMdp::new(),
        &ope::sepsis::convert::GenerateOptions {
            behavior: ope::sepsis::Behavior::Uniform,
            episodes,
            seed,
            skip: 0,
            convention: ope::dataset::Convention::Native,
        },
    )
    .expect("the simulator generates episodes");
    NewDataset::of(&ds, ds.to_json_vec(), DatasetOrigin::Uploaded)
}

/// The bytes of a real policy network of the simulator's shape (21 features, one hidden layer
/// of 2 units, 8 actions), Glorot-initialised from `seed`: the coordinator decodes uploaded
/// candidates against the validation data when a study is created.
pub fn policy_net(seed: u64) -> Vec<u8> {
    ope::nn::Mlp::glorot(ope::nn::MlpShape::new(21, &[2], 8), seed).to_bytes()
}

/// A neural study of uploaded `policies` (named `p0`, `p1`, …) on one dataset, AM in stage 1
/// and FQE on the `alpha` kept in stage 2, no ground truth, seed 0: its one AM fit is
/// available at once, and completing it makes every AM job available together.
pub fn uploaded_am_spec(
    dataset: &ArtifactHash,
    policies: &[ArtifactHash],
    alpha: u32,
) -> StudySpec {
    let candidates = CandidateSource::Uploaded {
        policies: policies
            .iter()
            .enumerate()
            .map(|(i, policy)| UploadedPolicy {
                name: format!("p{i}"),
                policy: policy.clone(),
            })
            .collect(),
    };
    StudySpec {
        approximator: Approximator::Neural,
        ..spec(dataset, dataset, candidates, selection(Stage1::Am, alpha))
    }
}

/// `stage1`, then FQE on the `alpha` kept; the API's defaults otherwise.
fn selection(stage1: Stage1, alpha: u32) -> SelectionPlan {
    SelectionPlan {
        stage1,
        stage2: Stage2::Fqe,
        alpha,
        epsilon: 0.01,
        horizon: 20,
        extra_estimators: vec![],
        rule: Default::default(),
        gate_rule: Default::default(),
    }
}

/// A study of `candidates` on `train` and `val`, selected by `selection`, with the API's
/// defaults for everything else.
fn spec(
    train: &ArtifactHash,
    val: &ArtifactHash,
    candidates: CandidateSource,
    selection: SelectionPlan,
) -> StudySpec {
    StudySpec {
        name: None,
        training_dataset: train.clone(),
        validation_dataset: val.clone(),
        candidates,
        selection,
        ground_truth: false,
        convention: Convention::Native,
        approximator: Approximator::default(),
        networks: Default::default(),
        seed: 0,
        max_attempts: None,
        uncertainty: Default::default(),
        behavior: Default::default(),
        behavior_table: None,
    }
}
