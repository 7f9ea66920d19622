//! `opesel experiment ...`: the reference study's experiments, reproduced.

use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use serde::Serialize;

use ope::dataset::Convention;
use ope::tabular::experiment::{CandidateResult, PerMethod, TabularReport};
use ope::tabular::sepsis_study::{self, Validation};

/// Arguments of `opesel experiment`.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub command: ExperimentCommand,
}

/// The experiments.
#[derive(Debug, Subcommand)]
pub enum ExperimentCommand {
    /// The tabular early-stopping experiment: tabular FQI on run R's training data, every
    /// iterate's greedy policy scored by FQI value, WIS, AM, WDR-AM, FQE and WDR-FQE.
    Tabular(TabularArgs),
    /// The main experiment with neural candidates: the FQI grid on run R's training data,
    /// FQE, WIS, AM, WDR-FQE, FQI value and RMS-TDE on its validation data, exact true values.
    Main(super::experiment_main::MainArgs),
    /// The paper's table and figures from runs kept by `experiment main --out DIR`.
    Summarize(super::experiment_summary::SummarizeArgs),
    /// One run computed by two paths (per-row fits and merged rows, say), candidate by
    /// candidate: how alike each estimator's scores are, and each path's ρ against the truth.
    Compare(super::experiment_compare::CompareArgs),
    /// AM on one run's candidates with other seeds of its own models and other rollout
    /// horizons: how much of AM's ρ is one model seed's luck, and whether it depends on H.
    AmSensitivity(super::experiment_am::AmSensitivityArgs),
    /// Calibration of the bootstrap intervals: over many independent simulated datasets, how
    /// often each estimator's nominal interval covers the exact true value, and how often
    /// argmax, lower_bound and p_best pick a near-best candidate (tabular approximator).
    Calibration(super::experiment_calibration::CalibrationArgs),
}

/// Which data the estimators see.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ValidationArg {
    /// Run R's block of the separate validation pool (seed 2).
    Separate,
    /// The training data itself.
    Train,
    /// Training and validation pooled, for FQI and the estimators alike.
    #[value(name = "train+val")]
    TrainVal,
}

/// Data and estimator conventions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConventionArg {
    /// The reference study's conventions, quirks included.
    #[value(name = "tang-wiens-2021")]
    TangWiens2021,
    /// Nothing dropped, terminal steps masked.
    Native,
}

/// Arguments of `opesel experiment tabular`.
#[derive(Debug, Args)]
pub struct TabularArgs {
    /// Replication run (0..=9): training episodes [10000·R, 10000·R + 10000) of seed 1.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..10))]
    pub run: u32,
    /// Data the estimators are fitted on.
    #[arg(long, value_enum)]
    pub validation: ValidationArg,
    /// Data and estimator conventions.
    #[arg(long, value_enum)]
    pub convention: ConventionArg,
    /// FQI iterations; the candidates are iterations 0..=N.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub iterations: u64,
    /// Print the full result as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The JSON document of `experiment tabular --json`.
#[derive(Debug, Serialize)]
struct TabularOutput<'a> {
    run: u32,
    validation: Validation,
    convention: Convention,
    candidates: &'a [CandidateResult],
    methods: &'a PerMethod<ope::tabular::experiment::MethodMetrics>,
}

/// Runs `opesel experiment`.
pub fn run(args: ExperimentArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        ExperimentCommand::Tabular(a) => tabular(a),
        ExperimentCommand::Main(a) => super::experiment_main::run(a),
        ExperimentCommand::Summarize(a) => super::experiment_summary::run(a),
        ExperimentCommand::Compare(a) => super::experiment_compare::run(a),
        ExperimentCommand::Calibration(a) => super::experiment_calibration::run(a),
        ExperimentCommand::AmSensitivity(a) => super::experiment_am::run(a),
    }
}

fn tabular(args: TabularArgs) -> anyhow::Result<ExitCode> {
    let validation = match args.validation {
        ValidationArg::Separate => Validation::Separate,
        ValidationArg::Train => Validation::Train,
        ValidationArg::TrainVal => Validation::TrainVal,
    };
    let convention = match args.convention {
        ConventionArg::TangWiens2021 => Convention::TangWiens2021,
        ConventionArg::Native => Convention::Native,
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (report, _) = sepsis_study::run_experiment(
        args.run,
        validation,
        convention,
        args.iterations as usize,
        threads,
    )
    .context("tabular experiment failed")?;
    if args.json {
        let out = TabularOutput {
            run: args.run,
            validation,
            convention,
            candidates: &report.candidates,
            methods: &report.methods,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_table(&args, &report);
    }
    Ok(ExitCode::SUCCESS)
}

fn cell(value: Option<f64>) -> String {
    value.map_or_else(|| "-".to_string(), |v| format!("{v:.6}"))
}

fn print_table(args: &TabularArgs, report: &TabularReport) {
    let name = |v: Option<clap::builder::PossibleValue>| {
        v.map_or_else(String::new, |p| p.get_name().to_string())
    };
    println!(
        "tabular experiment: run {}, validation {}, convention {}, {} candidates",
        args.run,
        name(args.validation.to_possible_value()),
        name(args.convention.to_possible_value()),
        report.candidates.len()
    );
    print!("{:<12}", "");
    for name in PerMethod::<()>::NAMES {
        print!("{name:>11}");
    }
    println!();
    type Row = fn(&ope::tabular::experiment::MethodMetrics) -> Option<f64>;
    let rows: [(&str, Row); 7] = [
        ("MSE", |m| m.mse),
        ("Spearman", |m| m.spearman),
        ("Performance", |m| m.performance),
        ("Regret", |m| m.regret),
        ("Regret@1", |m| m.regret_at.at1),
        ("Regret@5", |m| m.regret_at.at5),
        ("Regret@10", |m| m.regret_at.at10),
    ];
    for (label, get) in rows {
        print!("{label:<12}");
        for m in report.methods.as_array() {
            print!("{:>11}", cell(get(m)));
        }
        println!();
    }
}
