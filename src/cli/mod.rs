//! Argument parsing and dispatch for the `opesel` binary.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// opesel: pick the best offline-RL policy by off-policy evaluation, without running any.
#[derive(Debug, Parser)]
#[command(name = "opesel", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// Every subcommand of the binary.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check a dataset file (canonical JSON, CSV, Parquet or .npz), upload, simulate or split one.
    Dataset(dataset::DatasetArgs),
    /// Run a worker: claim jobs from a coordinator and run them until SIGTERM/SIGINT.
    Worker(worker::WorkerArgs),
    /// The simulators: the sepsis MDP (exact values, reference-exact data generation) and the
    /// drift environment (continuous features, logged propensities).
    Sim(sim::SimArgs),
    /// Reproduce the reference study's experiments.
    Experiment(experiment::ExperimentArgs),
    /// The whole service in one process: coordinator, local workers and the paper's study.
    Demo(demo::DemoArgs),
    /// Submit, follow, report on and cancel studies on a running coordinator.
    Study(study::StudyArgs),
    /// Run the coordinator: job store, study planner and REST API on a SQLite file.
    Server(server::ServerArgs),
    /// Upload a candidate policy trained elsewhere, checked first; prints its artifact hash.
    Policy(policy::PolicyArgs),
}

mod dataset;
mod dataset_parquet;
mod demo;
#[cfg(test)]
mod deploy_tests;
mod experiment;
mod experiment_am;
mod experiment_calibration;
mod experiment_compare;
mod experiment_main;
mod experiment_runs;
mod experiment_summary;
mod policy;
mod server;
mod sim;
mod sim_drift;
mod study;
mod worker;

/// Runs the parsed command; the returned exit code lets commands report usage errors (2).
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Dataset(args) => dataset::run(args),
        Command::Worker(args) => worker::run(args),
        Command::Sim(args) => sim::run(args),
        Command::Experiment(args) => experiment::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Study(args) => study::run(args),
        Command::Server(args) => server::run(args),
        Command::Policy(args) => policy::run(args),
    }
}
