//! The built-in studies: the reference paper's sepsis study at its own sizes, and a reduced
//! scale of the same shape (96 candidates, WIS → FQE with α = 24, ground truth) that runs in
//! minutes on a laptop. `opesel study submit --preset` and `opesel demo` both use these, so the
//! two cannot drift apart.

use clap::ValueEnum;
use opesel_protocol::datasets::{SimBehavior, SimulateRequest};
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, SelectionPlan, Stage1, Stage2, StudySpec,
};
use opesel_protocol::{Approximator, ArtifactHash, Convention};

/// How big a built-in study is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Scale {
    /// Reduced sizes that finish in minutes on 2 cores: 5,000 + 5,000 episodes and tabular
    /// FQI, whose 96 snapshots are the candidates.
    Demo,
    /// The paper's sizes: 10,000 + 10,000 episodes and the neural grid
    /// {1, 2} layers × {100, 200, 500, 1000} units × {1e-3, 1e-4} × iterations {1, 2, 4, 8, 16,
    /// 32} (hours of CPU).
    Paper,
}

/// Candidates of every built-in study.
pub const CANDIDATES: u32 = 96;
/// Candidates kept for stage 2.
pub const ALPHA: u32 = 24;

impl Scale {
    /// Episodes of each of the training and validation datasets.
    pub fn episodes(self) -> u32 {
        match self {
            Scale::Demo => 5_000,
            Scale::Paper => 10_000,
        }
    }

    /// One line stating the sizes, printed before a run so nobody mistakes the reduced scale
    /// for the paper's.
    pub fn describe(self) -> String {
        match self {
            Scale::Demo => format!(
                "scale demo (reduced): {e} training + {e} validation uniform-behaviour episodes; \
                 tabular FQI, 95 iterations, snapshots 0..=95 as the {CANDIDATES} candidates; \
                 WIS → FQE (50 iterations) with α = {ALPHA}; exact ground truth \
                 (the paper: --scale paper)",
                e = self.episodes()
            ),
            Scale::Paper => format!(
                "scale paper: {e} training + {e} validation uniform-behaviour episodes; neural \
                 FQI grid 2 layers × 4 widths × 2 learning rates × 6 snapshots = {CANDIDATES} \
                 candidates; WIS → FQE (H = 20) with α = {ALPHA}; exact ground truth",
                e = self.episodes()
            ),
        }
    }

    /// The simulator requests of the training (seed 1) and validation (seed 2) data of
    /// replication `run` (the reference's seeds and blocks).
    pub fn datasets(self, run: u32) -> (SimulateRequest, SimulateRequest) {
        let request = |seed| SimulateRequest {
            behavior: SimBehavior::Uniform,
            episodes: self.episodes(),
            seed,
            skip: 10_000 * run as u64,
            convention: Convention::TangWiens2021,
        };
        (request(1), request(2))
    }

    /// The study spec on the given datasets.
    pub fn spec(self, training: ArtifactHash, validation: ArtifactHash, seed: u64) -> StudySpec {
        let (grid, approximator, horizon) = match self {
            Scale::Demo => (
                FqiGrid {
                    layers: Vec::new(),
                    units: Vec::new(),
                    learning_rates: Vec::new(),
                    iterations: CANDIDATES - 1,
                    snapshots: (0..CANDIDATES).collect(),
                },
                Approximator::Tabular,
                50,
            ),
            Scale::Paper => (
                FqiGrid {
                    layers: vec![1, 2],
                    units: vec![100, 200, 500, 1000],
                    learning_rates: vec![1e-3, 1e-4],
                    // The paper ran 50 iterations but only kept snapshots up to 32; each
                    // iteration fits a fresh network, so the candidates are the same.
                    iterations: 32,
                    snapshots: vec![1, 2, 4, 8, 16, 32],
                },
                Approximator::Neural,
                20,
            ),
        };
        StudySpec {
            name: Some(format!(
                "sepsis-{}",
                match self {
                    Scale::Demo => "demo",
                    Scale::Paper => "paper",
                }
            )),
            training_dataset: training,
            validation_dataset: validation,
            candidates: CandidateSource::FqiGrid(grid),
            selection: SelectionPlan {
                stage1: Stage1::Wis,
                stage2: Stage2::Fqe,
                alpha: ALPHA,
                epsilon: 0.01,
                horizon,
                extra_estimators: Vec::new(),
            },
            ground_truth: true,
            convention: Convention::TangWiens2021,
            approximator,
            networks: Default::default(),
            seed,
            max_attempts: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_scales_plan_96_candidates_and_keep_24() {
        let h = ArtifactHash::parse(&"0".repeat(64)).expect("hash");
        for scale in [Scale::Demo, Scale::Paper] {
            let spec = scale.spec(h.clone(), h.clone(), 0);
            let CandidateSource::FqiGrid(g) = &spec.candidates else {
                panic!("grid expected");
            };
            let per_config = g.snapshots.len() as u32;
            let configs = if g.layers.is_empty() {
                1
            } else {
                (g.layers.len() * g.units.len() * g.learning_rates.len()) as u32
            };
            assert_eq!(configs * per_config, CANDIDATES);
            assert!(g.snapshots.iter().all(|&s| s <= g.iterations));
            assert_eq!(spec.selection.alpha, ALPHA);
            assert!(spec.ground_truth);
            let (train, val) = scale.datasets(0);
            assert_ne!(train.seed, val.seed);
        }
    }
}
