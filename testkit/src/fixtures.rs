//! The small inputs most tests run: simulated sepsis episodes and a tabular two-stage study
//! whose candidates are FQI snapshots (seconds of CPU with the real kernels).

use opesel_protocol::datasets::{DatasetInfo, SimBehavior, SimulateRequest};
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, SelectionPlan, Stage1, Stage2, StudySpec,
};
use opesel_protocol::{Approximator, Convention};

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
    StudySpec {
        name: Some("e2e".into()),
        training_dataset: train.id.clone(),
        validation_dataset: val.id.clone(),
        candidates: CandidateSource::FqiGrid(FqiGrid {
            layers: vec![],
            units: vec![],
            learning_rates: vec![],
            iterations: k - 1,
            snapshots: (0..k).collect(),
        }),
        selection: SelectionPlan {
            stage1,
            stage2: Stage2::Fqe,
            alpha,
            epsilon: 0.01,
            horizon: 20,
            extra_estimators: vec![],
            rule: Default::default(),
            gate_rule: Default::default(),
        },
        ground_truth: true,
        convention: Convention::Native,
        approximator: Approximator::Tabular,
        networks: Default::default(),
        seed: 7,
        max_attempts: None,
        uncertainty: Default::default(),
        behavior: Default::default(),
        behavior_table: None,
    }
}
