//! The built-in studies: the reference paper's sepsis study at its own sizes, and a reduced
//! scale of the same shape (96 neural FQI grid candidates, WIS → FQE with α = 24, ground
//! truth) that runs in minutes on 2 cores. Either scale also exists with tabular models (FQI's
//! 96 snapshots as the candidates). `opesel study submit --preset` and `opesel demo` both use
//! these, so the two cannot drift apart.
//!
//! The demo's reduction keeps every fit trained until early stopping can end it: narrower
//! layers (the paper's two 2 × 1000 configurations alone would need most of an hour), each FQI
//! and FQE iteration warm-started from the previous network, identical rows merged, and a
//! shorter patience. It also runs FQE on every candidate as an extra estimator, so its report
//! shows the paper's comparison (WIS alone, FQE alone, two-stage for every α).

use clap::ValueEnum;
use opesel_protocol::datasets::{SimBehavior, SimulateRequest};
use opesel_protocol::networks::NetworkSettings;
use opesel_protocol::studies::{
    CandidateSource, Estimator, FqiGrid, SelectionPlan, Stage1, Stage2, StudySpec,
};
use opesel_protocol::{Approximator, ArtifactHash, Convention};

/// How big a built-in study is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Scale {
    /// Reduced sizes that finish in minutes on 2 cores: the paper's grid shape on narrower
    /// layers ([`DEMO_UNITS`]), 5,000 + 5,000 episodes, warm-started fits on merged rows of
    /// at most [`DEMO_FQI_MAX_EPOCHS`] epochs (FQI) and [`DEMO_AUXILIARY_MAX_EPOCHS`]
    /// (π̂_b, FQE) with patience [`DEMO_PATIENCE`]; FQE on every candidate too.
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
/// Hidden widths of the demo's FQI grid (the paper: 100, 200, 500, 1000).
pub const DEMO_UNITS: [u32; 4] = [50, 100, 200, 400];
/// Most epochs of each FQI fit at the demo scale (the paper: 100 with early stopping).
pub const DEMO_FQI_MAX_EPOCHS: u32 = 20;
/// Most epochs of each fit of π̂_b and of FQE's Q̂ at the demo scale (the paper: 100).
pub const DEMO_AUXILIARY_MAX_EPOCHS: u32 = 5;
/// Early-stopping patience of every fit at the demo scale (the paper: 10).
pub const DEMO_PATIENCE: u32 = 3;

/// The paper's FQI grid on the given widths: 2 × 4 × 2 configurations × 6 snapshots = 96.
fn neural_grid(units: &[u32]) -> FqiGrid {
    FqiGrid {
        layers: vec![1, 2],
        units: units.to_vec(),
        learning_rates: vec![1e-3, 1e-4],
        // The paper ran 50 iterations but only kept snapshots up to 32; later iterations
        // cannot change earlier snapshots, so the candidates are the same.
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
            // Merged (x, a) rows make an epoch on sepsis's one-hot features ~10× cheaper; warm
            // starts let each iteration continue from the last, so a few epochs per fit are
            // enough for early stopping to end most of them.
            Scale::Demo => NetworkSettings {
                fqi_max_epochs: DEMO_FQI_MAX_EPOCHS,
                auxiliary_max_epochs: DEMO_AUXILIARY_MAX_EPOCHS,
                patience: DEMO_PATIENCE,
                merge_rows: true,
                warm_start: true,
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
            (Scale::Demo, Approximator::Neural) => {
                let [u0, u1, u2, u3] = DEMO_UNITS;
                format!(
                    "scale demo (reduced): the paper's study shape — neural FQI grid (layers \
                     {{1, 2}} × units {{{u0}, {u1}, {u2}, {u3}}} × lr {{1e-3, 1e-4}} × snapshots \
                     {{1, 2, 4, 8, 16, 32}} = {CANDIDATES} candidates), WIS → FQE (1 × 1000, \
                     H = 20) with α = {ALPHA}, FQE also on all {CANDIDATES} for the comparison, \
                     exact ground truth; REDUCED: units {{{u0}, {u1}, {u2}, {u3}}} (paper \
                     {{100, 200, 500, 1000}}), {e} + {e} episodes (paper 10,000 + 10,000), \
                     every FQI and FQE iteration warm-started from the previous network (paper: \
                     fresh), at most {DEMO_FQI_MAX_EPOCHS} epochs per FQI fit and \
                     {DEMO_AUXILIARY_MAX_EPOCHS} per behaviour-model and FQE fit with \
                     early-stopping patience {DEMO_PATIENCE} (paper 100 and 10), identical \
                     (x, a) rows merged into weighted rows (paper: per row) (the paper's sizes: \
                     --scale paper)"
                )
            }
            (Scale::Demo, Approximator::Tabular) => format!(
                "scale demo (reduced), tabular: {e} training + {e} validation \
                 uniform-behaviour episodes; tabular FQI, 95 iterations, snapshots 0..=95 as the \
                 {CANDIDATES} candidates; WIS → FQE (50 iterations) with α = {ALPHA}, FQE also \
                 on all {CANDIDATES} for the comparison; exact ground truth (the paper's neural \
                 study: --scale paper)"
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
            Approximator::Neural => match self {
                Scale::Demo => (neural_grid(&DEMO_UNITS), 20, self.networks()),
                Scale::Paper => (neural_grid(&[100, 200, 500, 1000]), 20, self.networks()),
            },
        };
        // The demo's report shows the paper's comparison, which needs FQE on every candidate.
        let extra_estimators = match self {
            Scale::Demo => vec![Estimator::Fqe],
            Scale::Paper => Vec::new(),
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
                extra_estimators,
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

    /// The demo's candidates are trained, not stopped after a fixed handful of epochs: with
    /// the demo's own network settings, FQI on (a slice of) its training data lets early
    /// stopping end fits, and the fits that run longest reach the epoch limit only because
    /// their loss still falls. Fails when the epoch limit leaves early stopping no room (the
    /// former 2 epochs per fit under patience 10).
    #[test]
    fn demo_fqi_fits_run_until_early_stopping_can_end_them() {
        use ope::sepsis::convert::{generate, GenerateOptions};
        use opesel_protocol::jobs::TrainCandidatesSpec;

        let h = ArtifactHash::parse(&"0".repeat(64)).expect("hash");
        let spec = Scale::Demo.spec(Approximator::Neural, h.clone(), h.clone(), 0);
        let n = &spec.networks;
        assert!(
            n.fqi_max_epochs > n.patience,
            "a fit must be able to run past its patience for early stopping to act"
        );
        let CandidateSource::FqiGrid(grid) = &spec.candidates else {
            panic!("grid expected");
        };
        let (train, _) = Scale::Demo.datasets(0);
        let data = generate(
            &ope::sepsis::SepsisMdp::new(),
            &GenerateOptions {
                behavior: ope::sepsis::Behavior::Uniform,
                episodes: 1_000,
                seed: train.seed,
                skip: train.skip,
                convention: ope::dataset::Convention::TangWiens2021,
            },
        )
        .expect("simulated data");
        let max = n.fqi_max_epochs as usize;
        let mut stopped = 0;
        let mut fits = 0;
        for &learning_rate in &grid.learning_rates {
            let job = TrainCandidatesSpec {
                dataset: h.clone(),
                convention: spec.convention,
                approximator: Approximator::Neural,
                layers: 1,
                units: grid.units[0],
                learning_rate,
                iterations: grid.iterations,
                snapshots: grid.snapshots.clone(),
                candidates: (0..grid.snapshots.len() as u32).collect(),
                seed: 0,
                networks: n.clone(),
            };
            let run = opesel_worker::kinds::fqi_run(
                &job,
                data.clone(),
                &opesel_worker::CancelFlag::new(),
            )
            .expect("FQI runs");
            assert_eq!(run.epochs.len() as u32, grid.iterations + 1);
            assert!(run.epochs.iter().all(|&e| e >= 1 && e <= max));
            fits += run.epochs.len();
            stopped += run.epochs.iter().filter(|&&e| e < max).count();
            if learning_rate == 1e-3 {
                assert!(
                    run.epochs.iter().filter(|&&e| e < max).count() * 2 > run.epochs.len(),
                    "early stopping ends most lr 1e-3 fits: epochs {:?}",
                    run.epochs
                );
            }
        }
        assert!(stopped > 0, "early stopping never fired in {fits} fits");
    }
}
