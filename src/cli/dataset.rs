//! `opesel dataset ...`: local dataset utilities.

use std::process::ExitCode;

use clap::{Args, Subcommand};

/// Arguments of `opesel dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    pub command: DatasetCommand,
}

/// The `opesel dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Validate a dataset file and print its size.
    Check {
        /// Path to a canonical JSON dataset.
        file: std::path::PathBuf,
    },
}

/// Runs `opesel dataset`.
pub fn run(args: DatasetArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        DatasetCommand::Check { file } => {
            let bytes = std::fs::read(&file)
                .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", file.display()))?;
            let dataset = ope::dataset::Dataset::from_json_slice(&bytes)
                .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
            println!(
                "{} episodes, feature_dim {}, n_actions {}",
                dataset.episodes.len(),
                dataset.feature_dim,
                dataset.n_actions
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
