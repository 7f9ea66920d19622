//! `opesel experiment calibration`: how often the bootstrap intervals cover the exact true
//! value, and how often each selection rule picks a near-best candidate, over many independent
//! simulated datasets (tabular approximator).

use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use ope::dataset::Convention;
use ope::tabular::calibration::{self, CalibrationOptions, CalibrationReport};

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
        convention: match a.convention {
            ConventionArg::TangWiens2021 => Convention::TangWiens2021,
            ConventionArg::Native => Convention::Native,
        },
        threads: a
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
    };
    let report = calibration::run(&options).context("calibration experiment failed")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    Ok(ExitCode::SUCCESS)
}

/// The report as a table: one row per estimator, coverage then the rules' good-pick rates.
pub fn table(r: &CalibrationReport) -> String {
    use std::fmt::Write;
    let o = &r.options;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "calibration: {} datasets × {} validation episodes ({} behaviour), {} candidates, \
         {} replicates{}, nominal {:.0} % intervals",
        o.seeds,
        o.validation_episodes,
        o.behavior,
        r.candidates,
        o.replicates,
        if o.fqe_refits > 0 {
            format!(", {} FQE refits", o.fqe_refits)
        } else {
            String::new()
        },
        o.level * 100.0
    );
    let _ =
        writeln!(
        out,
        "{:<10} {:<24} {:>9} {:>10} {:>9} {:>9}   picks within {} of the best: {:>7} {:>11} {:>7}",
        "estimator", "bootstrap", "coverage", "mean width", "mean |e|", "bias", o.tolerance,
        "argmax", "lower_bound", "p_best"
    );
    for e in &r.estimators {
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
