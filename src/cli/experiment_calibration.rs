//! `opesel experiment calibration`: how often the bootstrap intervals cover the exact true
//! value, and how often each selection rule picks a near-best candidate, over many independent
//! simulated datasets (tabular approximator by default; `--approximator neural` at a reduced
//! scale).

use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};

use ope::dataset::Convention;
use ope::neural::calibration::{self as neural, NeuralCalibrationOptions};
use ope::tabular::calibration::{self, CalibrationOptions, EstimatorResult};

use super::experiment::ConventionArg;

/// Arguments of `opesel experiment calibration`.
#[derive(Debug, Args)]
pub struct CalibrationArgs {
    /// Independent datasets (seeds 0..N).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub seeds: u32,
    /// Training episodes per dataset.
    #[arg(long, default_value_t = 1_000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub train_episodes: u64,
    /// Validation episodes per dataset.
    #[arg(long, default_value_t = 1_000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub validation_episodes: u64,
    /// Behaviour policy of both datasets: random, optimal, epsilon-greedy:EPS, constant:A.
    #[arg(long, default_value = "random")]
    pub behavior: String,
    /// FQI iterations; the candidates are iterations 0..=N.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1_000))]
    pub iterations: u64,
    /// FQE iterations (a study's selection.horizon).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=1_000))]
    pub horizon: u64,
    /// Bootstrap replicates.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(10..=5_000))]
    pub replicates: u64,
    /// FQE refits on bootstrap resamples (0: none; adds the fqe_refit row).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=5_000))]
    pub fqe_refits: u64,
    /// Nominal interval level, in (0, 1).
    #[arg(long, default_value_t = 0.9)]
    pub level: f64,
    /// A pick within this of the best true value counts as good.
    #[arg(long, default_value_t = 0.05)]
    pub tolerance: f64,
    /// Data and estimator conventions.
    #[arg(long, value_enum, default_value = "native")]
    pub convention: ConventionArg,
    /// Worker threads (default: the machine's cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the full result as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Tabular FQI and estimators (default), or the neural ones at a reduced scale.
    #[arg(long, value_enum, default_value = "tabular")]
    pub approximator: CalibrationApproximator,
    /// Neural: units of the candidates' single hidden layer.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u64).range(1..=4_096))]
    pub units: u64,
    /// Neural: FQI learning rates, comma-separated (one FQI run each).
    #[arg(long, value_delimiter = ',', default_values_t = [1e-3, 1e-4])]
    pub learning_rates: Vec<f64>,
    /// Neural: FQI iterations kept as candidates, comma-separated, ascending.
    #[arg(long, value_delimiter = ',', default_values_t = [1u64, 2, 4])]
    pub snapshots: Vec<u64>,
    /// Neural: units of the behaviour, AM and FQE networks' single hidden layer.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u64).range(1..=4_096))]
    pub aux_units: u64,
    /// Neural: most epochs of every fit.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=1_000))]
    pub max_epochs: u64,
    /// Neural: AM rollout length.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1_000))]
    pub am_horizon: u64,
}

/// Which estimators the calibration measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CalibrationApproximator {
    /// Tabular FQI iterates, tabular estimators.
    Tabular,
    /// Neural FQI snapshots, neural estimators (small networks).
    Neural,
}

/// Runs `opesel experiment calibration`.
pub fn run(a: CalibrationArgs) -> anyhow::Result<ExitCode> {
    if !(a.level > 0.0 && a.level < 1.0) {
        eprintln!("error: --level must be in (0, 1), got {}", a.level);
        return Ok(ExitCode::from(2));
    }
    if !(a.tolerance.is_finite() && a.tolerance >= 0.0) || a.fqe_refits == 1 {
        eprintln!("error: --tolerance must be ≥ 0 and --fqe-refits 0 or at least 2");
        return Ok(ExitCode::from(2));
    }
    let convention = match a.convention {
        ConventionArg::TangWiens2021 => Convention::TangWiens2021,
        ConventionArg::Native => Convention::Native,
    };
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if a.approximator == CalibrationApproximator::Neural {
        return run_neural(&a, convention, threads);
    }
    let options = CalibrationOptions {
        seeds: a.seeds,
        train_episodes: a.train_episodes,
        validation_episodes: a.validation_episodes,
        behavior: a.behavior.clone(),
        iterations: a.iterations as usize,
        horizon: a.horizon as usize,
        replicates: a.replicates as usize,
        fqe_refits: a.fqe_refits as usize,
        level: a.level,
        tolerance: a.tolerance,
        convention,
        threads,
    };
    let report = calibration::run(&options).context("calibration experiment failed")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let o = &report.options;
        let head = header(
            "tabular",
            (o.seeds, o.validation_episodes, &o.behavior),
            report.candidates,
            (o.replicates, o.fqe_refits, o.level),
        );
        print!("{}", table(&head, o.tolerance, &report.estimators));
    }
    Ok(ExitCode::SUCCESS)
}

/// The neural calibration at the scale the flags give.
fn run_neural(
    a: &CalibrationArgs,
    convention: Convention,
    threads: usize,
) -> anyhow::Result<ExitCode> {
    if a.learning_rates
        .iter()
        .any(|lr| !(lr.is_finite() && *lr > 0.0 && *lr <= 10.0))
        || a.snapshots.is_empty()
        || a.snapshots.windows(2).any(|w| w[1] <= w[0])
        || a.snapshots.iter().any(|&k| k == 0 || k > 1_000)
    {
        eprintln!(
            "error: --learning-rates must be in (0, 10] and --snapshots strictly ascending in \
             1..=1000"
        );
        return Ok(ExitCode::from(2));
    }
    let options = NeuralCalibrationOptions {
        seeds: a.seeds,
        train_episodes: a.train_episodes,
        validation_episodes: a.validation_episodes,
        behavior: a.behavior.clone(),
        units: a.units as usize,
        learning_rates: a.learning_rates.clone(),
        snapshots: a.snapshots.iter().map(|&k| k as usize).collect(),
        aux_units: a.aux_units as usize,
        max_epochs: a.max_epochs as usize,
        horizon: a.horizon as usize,
        am_horizon: a.am_horizon as usize,
        replicates: a.replicates as usize,
        fqe_refits: a.fqe_refits as usize,
        epsilon: 0.01,
        level: a.level,
        tolerance: a.tolerance,
        convention,
        threads,
    };
    let report = neural::run(&options).context("neural calibration experiment failed")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let o = &report.options;
        let head = header(
            "neural",
            (o.seeds, o.validation_episodes, &o.behavior),
            report.candidates,
            (o.replicates, o.fqe_refits, o.level),
        );
        print!("{}", table(&head, o.tolerance, &report.estimators));
    }
    Ok(ExitCode::SUCCESS)
}

/// The table's first line: what was run.
fn header(
    approximator: &str,
    (seeds, episodes, behavior): (u32, u64, &str),
    candidates: usize,
    (replicates, refits, level): (usize, usize, f64),
) -> String {
    format!(
        "calibration ({approximator}): {seeds} datasets × {episodes} validation episodes \
         ({behavior} behaviour), {candidates} candidates, {replicates} replicates{}, nominal \
         {:.0} % intervals",
        if refits > 0 {
            format!(", {refits} FQE refits")
        } else {
            String::new()
        },
        level * 100.0
    )
}

/// The report as a table: one row per estimator, coverage then the rules' good-pick rates.
pub fn table(header: &str, tolerance: f64, estimators: &[EstimatorResult]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(out, "{header}");
    let _ =
        writeln!(
        out,
        "{:<10} {:<24} {:>9} {:>10} {:>9} {:>9}   picks within {} of the best: {:>7} {:>11} {:>7}",
        "estimator", "bootstrap", "coverage", "mean width", "mean |e|", "bias", tolerance,
        "argmax", "lower_bound", "p_best"
    );
    for e in estimators {
        let rate = |name: &str| {
            e.rules
                .iter()
                .find(|x| x.rule == name)
                .map_or_else(|| "-".into(), |x| format!("{:.0} %", x.good_rate * 100.0))
        };
        let _ = writeln!(
            out,
            "{:<10} {:<24} {:>7.1} % {:>10.4} {:>9.4} {:>+9.4}   {:>31} {:>7} {:>11} {:>7}",
            e.estimator,
            e.bootstrap,
            e.coverage * 100.0,
            e.mean_width,
            e.mean_abs_error,
            e.mean_bias,
            "",
            rate("argmax"),
            rate("lower_bound"),
            rate("p_best"),
        );
    }
    out
}
