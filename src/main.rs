//! The `opesel` command line: one binary for the coordinator, the workers, the simulator and
//! the experiments. Each subcommand lives in its own module under `cli/`.

mod cli;
mod client;
mod presets;
mod report;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
