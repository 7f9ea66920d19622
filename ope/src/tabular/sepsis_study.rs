//! The reference study's tabular appendix experiment on the sepsis simulator, end to end:
//! generate run `R`'s data, build the tabular rows in a convention, and run the experiment
//! with exact ground truth.

use std::time::Instant;

use serde::Serialize;

use super::data::concat_rows;
use super::experiment::{self, ExperimentInputs, TabularReport};
use super::{Convention, TabularData, TabularError, TabularOptions, TabularRow};
use crate::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};

/// Episodes per replication block (§2.2).
pub const RUN_EPISODES: u64 = 10_000;
/// Number of replication runs (0..10).
pub const RUNS: u32 = 10;
/// `np.random.seed` of the training pool.
pub const TRAIN_SEED: u32 = 1;
/// `np.random.seed` of the validation pool.
pub const VALIDATION_SEED: u32 = 2;

/// Which data the estimators are fitted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Validation {
    /// Run R's block of the validation pool (seed 2).
    Separate,
    /// The training data itself.
    Train,
    /// Training rows followed by the separate validation rows (20,000 episodes), used for
    /// **both** FQI and the estimators: the reference's third arm pools all data instead of
    /// holding out a validation set (its FQI-value column, which depends on the training data
    /// only, differs from the other two arms, so FQI there learns from the pooled rows).
    #[serde(rename = "train+val")]
    TrainVal,
}

impl Validation {
    /// Parses `separate`, `train` or `train+val`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "separate" => Some(Validation::Separate),
            "train" => Some(Validation::Train),
            "train+val" => Some(Validation::TrainVal),
            _ => None,
        }
    }
}

/// Wall-clock seconds of each stage, for the benchmark.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimes {
    /// Building the exact MDP.
    pub mdp: f64,
    /// Simulating both pools and building the rows.
    pub data: f64,
    /// FQI, every estimator, ground truth and metrics.
    pub experiment: f64,
}

/// The experiment's inputs for one run: rows ready for the estimators.
pub struct RunData {
    /// Rows FQI learns from.
    pub train: Vec<TabularRow>,
    /// Rows the estimators are fitted on.
    pub validation: Vec<TabularRow>,
}

fn rows_of(
    mdp: &SepsisMdp,
    seed: u32,
    run: u32,
    convention: Convention,
) -> Result<Vec<TabularRow>, TabularError> {
    let dataset = sepsis::generate(
        mdp,
        &GenerateOptions {
            behavior: Behavior::Uniform,
            episodes: RUN_EPISODES,
            seed,
            skip: RUN_EPISODES * run as u64,
            convention,
        },
    )
    .map_err(|e| TabularError::InvalidModel(e.to_string()))?;
    Ok(sepsis::tabular_rows(&dataset, convention))
}

/// Generates run `run`'s training and validation rows (uniform behaviour).
pub fn run_data(
    mdp: &SepsisMdp,
    run: u32,
    validation: Validation,
    convention: Convention,
) -> Result<RunData, TabularError> {
    if run >= RUNS {
        return Err(TabularError::InvalidOption(format!(
            "run {run} out of range 0..{RUNS}"
        )));
    }
    let train = rows_of(mdp, TRAIN_SEED, run, convention)?;
    Ok(match validation {
        Validation::Train => RunData {
            validation: train.clone(),
            train,
        },
        Validation::Separate => RunData {
            validation: rows_of(mdp, VALIDATION_SEED, run, convention)?,
            train,
        },
        Validation::TrainVal => {
            let pooled = concat_rows(&train, &rows_of(mdp, VALIDATION_SEED, run, convention)?);
            RunData {
                train: pooled.clone(),
                validation: pooled,
            }
        }
    })
}

/// Runs the tabular experiment for one replication run.
pub fn run_experiment(
    run: u32,
    validation: Validation,
    convention: Convention,
    iterations: usize,
    threads: usize,
) -> Result<(TabularReport, StageTimes), TabularError> {
    let mut times = StageTimes::default();
    let clock = Instant::now();
    let mdp = SepsisMdp::new();
    times.mdp = clock.elapsed().as_secs_f64();

    let clock = Instant::now();
    let data = run_data(&mdp, run, validation, convention)?;
    let options = TabularOptions::sepsis(convention);
    let train = TabularData::new(&data.train, &options)?;
    let val = TabularData::new(&data.validation, &options)?;
    times.data = clock.elapsed().as_secs_f64();

    let clock = Instant::now();
    let true_value = |actions: &[u32]| {
        mdp.evaluate_greedy(actions)
            .map_err(|e| TabularError::InvalidModel(e.to_string()))
    };
    let inputs = ExperimentInputs {
        options: &options,
        iterations,
        true_initial: mdp.initial_distribution(),
        true_value: &true_value,
        threads,
    };
    let report = experiment::run(&train, &val, &inputs)?;
    times.experiment = clock.elapsed().as_secs_f64();
    Ok((report, times))
}
