//! The built-in studies: the reference paper's sepsis study at its own sizes, and a reduced
//! scale of the same shape (the paper's 96 neural FQI candidates, WIS → FQE with α = 24,
//! ground truth) that runs in minutes on 2 cores. Either scale also exists with tabular
//! models (FQI's 96 snapshots as the candidates). `opesel study submit --preset` and
//! `opesel demo` both use these, so the two cannot drift apart.

use clap::ValueEnum;
use opesel_protocol::datasets::{SimBehavior, SimulateRequest};
use opesel_protocol::networks::NetworkSettings;
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, SelectionPlan, Stage1, Stage2, StudySpec,
};
use opesel_protocol::{Approximator, ArtifactHash, Convention};

/// How big a built-in study is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Scale {
    /// Reduced sizes that finish in minutes on 2 cores: the paper's neural grid on 5,000 +
    /// 5,000 episodes, at most [`DEMO_FQI_MAX_EPOCHS`] epochs per FQI fit and
    /// [`DEMO_AUXILIARY_MAX_EPOCHS`] per auxiliary fit, on merged rows.
    Demo,
    /// The paper's sizes: 10,000 + 10,000 episodes and the neural grid
    /// {1, 2} layers × {100, 200, 500, 1000} units × {1e-3, 1e-4} × iterations {1, 2, 4, 8, 16,
    /// 32}, every network fitted for up to 100 epochs (hours of CPU).
    Paper,
}

/// Candidates of every built-in study.
pub const CANDIDATES: u32 = 96;
/// Candidates kept for stage 2.
pub const ALPHA: u32 = 24;
/// Most epochs of each FQI fit at the demo scale (the paper: 100 with early stopping).
pub const DEMO_FQI_MAX_EPOCHS: u32 = 2;
/// Most epochs of each fit of π̂_b and of FQE's Q̂ at the demo scale (the paper: 100).
pub const DEMO_AUXILIARY_MAX_EPOCHS: u32 = 5;

/// The paper's candidate grid: 2 × 4 × 2 configurations × 6 snapshots = 96.
fn paper_grid() -> FqiGrid {
    FqiGrid {
        layers: vec![1, 2],
        units: vec![100, 200, 500, 1000],
        learning_rates: vec![1e-3, 1e-4],
        // The paper ran 50 iterations but only kept snapshots up to 32; each iteration fits a
        // fresh network, so the candidates are the same.
        iterations: 32,
        snapshots: vec![1, 2, 4, 8, 16, 32],
    }
}

/// Tabular FQI whose first 96 iterates are the candidates.
fn tabular_grid() -> FqiGrid {
    FqiGrid {
        layers: Vec::new(),
        units: Vec::new(),
        learning_rates: Vec::new(),
        iterations: CANDIDATES - 1,
        snapshots: (0..CANDIDATES).collect(),
    }
}

impl Scale {
    /// Episodes of each of the training and validation datasets.
    pub fn episodes(self) -> u32 {
        match self {
            Scale::Demo => 5_000,
            Scale::Paper => 10_000,
        }
    }

    /// The network settings of a neural study at this scale.
    pub fn networks(self) -> NetworkSettings {
        match self {
            // Merged (x, a) rows make an epoch on sepsis's one-hot features ~10× cheaper; the
            // few epochs are what brings the two 2 × 1000 configurations (most of the FLOPs)
            // within minutes.
            Scale::Demo => NetworkSettings {
                fqi_max_epochs: DEMO_FQI_MAX_EPOCHS,
                auxiliary_max_epochs: DEMO_AUXILIARY_MAX_EPOCHS,
                merge_rows: true,
                ..NetworkSettings::default()
            },
            Scale::Paper => NetworkSettings::default(),
        }
    }

    /// One line stating the sizes, printed before a run so nobody mistakes the reduced scale
    /// for the paper's.
    pub fn describe(self, approximator: Approximator) -> String {
        let e = self.episodes();
        match (self, approximator) {
            (Scale::Demo, Approximator::Neural) => format!(
                "scale demo (reduced): the paper's neural FQI grid (layers {{1, 2}} × units \
                 {{100, 200, 500, 1000}} × lr {{1e-3, 1e-4}} × snapshots {{1, 2, 4, 8, 16, 32}} \
                 = {CANDIDATES} candidates), WIS → FQE (1 × 1000, H = 20) with α = {ALPHA}, \
                 exact ground truth; REDUCED: {e} + {e} episodes (paper 10,000 + 10,000), at \
                 most {DEMO_FQI_MAX_EPOCHS} epochs per FQI fit and \
                 {DEMO_AUXILIARY_MAX_EPOCHS} per behaviour-model and FQE fit (paper 100 with \
                 early stopping), identical (x, a) rows merged into weighted rows (paper: per row) \
                 (the paper's sizes: --scale paper)"
            ),
            (Scale::Demo, Approximator::Tabular) => format!(
                "scale demo (reduced), tabular: {e} training + {e} validation \
                 uniform-behaviour episodes; tabular FQI, 95 iterations, snapshots 0..=95 as the \
                 {CANDIDATES} candidates; WIS → FQE (50 iterations) with α = {ALPHA}; exact \
                 ground truth (the paper's neural study: --scale paper)"
            ),
            (Scale::Paper, Approximator::Neural) => format!(
                "scale paper: {e} training + {e} validation uniform-behaviour episodes; neural \
                 FQI grid 2 layers × 4 widths × 2 learning rates × 6 snapshots = {CANDIDATES} \
                 candidates; WIS → FQE (1 × 1000, H = 20) with α = {ALPHA}; up to 100 epochs \
                 per fit; exact ground truth"
            ),
            (Scale::Paper, Approximator::Tabular) => format!(
                "scale paper, tabular: {e} training + {e} validation uniform-behaviour \
                 episodes; tabular FQI, snapshots 0..=95 as the {CANDIDATES} candidates; WIS → \
                 FQE (50 iterations) with α = {ALPHA}; exact ground truth"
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
    pub fn spec(
        self,
        approximator: Approximator,
        training: ArtifactHash,
        validation: ArtifactHash,
        seed: u64,
    ) -> StudySpec {
        let (grid, horizon, networks) = match approximator {
            Approximator::Tabular => (tabular_grid(), 50, NetworkSettings::default()),
            Approximator::Neural => (paper_grid(), 20, self.networks()),
        };
        let scale = match self {
            Scale::Demo => "demo",
            Scale::Paper => "paper",
        };
        let kind = match approximator {
            Approximator::Tabular => "-tabular",
            Approximator::Neural => "",
        };
        StudySpec {
            name: Some(format!("sepsis-{scale}{kind}")),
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
                rule: Default::default(),
                gate_rule: Default::default(),
            },
            ground_truth: true,
            convention: Convention::TangWiens2021,
            approximator,
            networks,
            seed,
            max_attempts: None,
            uncertainty: Default::default(),
            behavior: Default::default(),
            behavior_table: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_scales_plan_96_candidates_and_keep_24() {
        let h = ArtifactHash::parse(&"0".repeat(64)).expect("hash");
        for (scale, approximator) in [
            (Scale::Demo, Approximator::Neural),
            (Scale::Demo, Approximator::Tabular),
            (Scale::Paper, Approximator::Neural),
            (Scale::Paper, Approximator::Tabular),
        ] {
            let spec = scale.spec(approximator, h.clone(), h.clone(), 0);
            assert!(spec.networks.validate().is_ok());
            assert!(scale.describe(approximator).contains("96 candidates"));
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
