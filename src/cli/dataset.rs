//! `opesel dataset ...`: local dataset utilities.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Subcommand, ValueEnum};
use ope::dataset::{CsvOptions, Dataset, EpisodeEnd};

/// Arguments of `opesel dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    pub command: DatasetCommand,
}

/// The `opesel dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Validate a dataset file (canonical JSON or CSV) and print its size.
    ///
    /// Exit status: 0 when valid, 1 when the file is unreadable or invalid (one-line error on
    /// stderr naming the place), 2 on a usage error.
    Check(CheckArgs),
}

/// Arguments of `opesel dataset check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Path to the dataset: `.json` (canonical format) or `.csv` (one row per step).
    pub file: PathBuf,
    /// File format, when the extension does not say it.
    #[arg(long, value_enum)]
    pub format: Option<Format>,
    /// Number of actions (CSV only: the canonical JSON carries it).
    #[arg(long)]
    pub n_actions: Option<usize>,
    /// Discount factor γ in [0, 1] (CSV only).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Number of discrete states, when the CSV has a `state` column (CSV only).
    #[arg(long)]
    pub n_states: Option<usize>,
    /// Print the summary as one JSON object instead of a sentence.
    #[arg(long)]
    pub json: bool,
}

/// Dataset file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// The canonical JSON format.
    Json,
    /// CSV, one row per step.
    Csv,
}

/// Runs `opesel dataset`.
pub fn run(args: DatasetArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        DatasetCommand::Check(args) => check(args),
    }
}

/// A usage error: one line on stderr and exit status 2, like clap's own.
fn usage(message: &str) -> anyhow::Result<ExitCode> {
    eprintln!("error: {message}");
    Ok(ExitCode::from(2))
}

fn format_of(path: &Path) -> Option<Format> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "json" => Some(Format::Json),
        "csv" => Some(Format::Csv),
        _ => None,
    }
}

fn check(args: CheckArgs) -> anyhow::Result<ExitCode> {
    let Some(format) = args.format.or_else(|| format_of(&args.file)) else {
        return usage(&format!(
            "cannot tell the format of {}: name it .json or .csv, or pass --format",
            args.file.display()
        ));
    };
    let file = args.file.display();
    let dataset = match format {
        Format::Json => {
            if args.n_actions.is_some() || args.gamma.is_some() || args.n_states.is_some() {
                return usage(
                    "--n-actions, --gamma and --n-states are for CSV files: a JSON dataset \
                     declares them itself",
                );
            }
            let bytes = std::fs::read(&args.file)
                .map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
            Dataset::from_json_slice(&bytes).map_err(|e| anyhow::anyhow!("{file}: {e}"))?
        }
        Format::Csv => {
            let (Some(n_actions), Some(gamma)) = (args.n_actions, args.gamma) else {
                return usage("a CSV dataset needs --n-actions and --gamma");
            };
            let reader = std::fs::File::open(&args.file)
                .map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
            let options = CsvOptions {
                n_actions,
                gamma,
                n_states: args.n_states,
            };
            Dataset::from_csv_reader(reader, options).map_err(|e| anyhow::anyhow!("{file}: {e}"))?
        }
    };
    let terminated = dataset
        .episodes
        .iter()
        .filter(|e| e.end == EpisodeEnd::Terminated)
        .count();
    let episodes = dataset.episodes.len();
    let steps = dataset.n_steps();
    let transitions = dataset.transitions().len();
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "episodes": episodes,
                "steps": steps,
                "transitions": transitions,
                "terminated": terminated,
                "truncated": episodes - terminated,
                "feature_dim": dataset.feature_dim,
                "n_actions": dataset.n_actions,
                "gamma": dataset.gamma,
                "n_states": dataset.n_states,
            })
        );
    } else {
        println!(
            "{file}: valid; {episodes} episodes ({terminated} terminated, {} truncated), \
             {steps} steps, {transitions} transitions, feature_dim {}, n_actions {}, gamma {}",
            episodes - terminated,
            dataset.feature_dim,
            dataset.n_actions,
            dataset.gamma
        );
    }
    Ok(ExitCode::SUCCESS)
}
