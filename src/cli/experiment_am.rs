//! `opesel experiment am-sensitivity`: AM on one run's candidates with other seeds of its own
//! two networks and other rollout horizons. The reproduction's AM ranks candidates below the
//! paper's; this is the measurement `results/paper-main/README.md` reasons from (how much of
//! AM's ρ is one model seed's luck, and whether its ranking depends on H, which the paper's
//! did not).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use serde::Serialize;

use ope::neural::experiment::am_sensitivity::{am_sensitivity, ActionsAt, AmSensitivity};
use ope::neural::experiment::{mean_std, prepare_run, ScaleSizes};

use super::experiment_main::GridArgs;
use super::experiment_runs::{convention_name, speedups_name};

/// Arguments of `opesel experiment am-sensitivity`.
#[derive(Debug, Args)]
pub struct AmSensitivityArgs {
    /// Replication run (0..=9).
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..10))]
    pub run: u32,
    /// The candidates' scale, convention, path and grid (as in `experiment main`).
    #[command(flatten)]
    pub grid: GridArgs,
    /// Seeds of AM's models (initialisation and shuffles; 0 is the main experiment's).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0,1,2,3,4",
        value_name = "S,..."
    )]
    pub seeds: Vec<u64>,
    /// Where rollouts take the candidate's action (comma-separated): `network`, the paper's
    /// greedy action at the continuous state; `nearest-state`, its action at the nearest real
    /// state (the policy the true value evaluates).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "network",
        value_name = "AT,..."
    )]
    pub actions_at: Vec<ActionsAtArg>,
    /// Rollout horizons [default: the paper's sensitivity grid 1,5,10,20,50].
    #[arg(long, value_delimiter = ',', value_name = "H,...")]
    pub horizons: Option<Vec<usize>>,
    /// Write the whole study (every candidate's score in every cell) as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Where rollouts take the candidate's action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ActionsAtArg {
    /// The network's greedy action at the continuous rollout state (the paper's).
    Network,
    /// The greedy action at the nearest real state.
    NearestState,
}

impl From<ActionsAtArg> for ActionsAt {
    fn from(a: ActionsAtArg) -> Self {
        match a {
            ActionsAtArg::Network => ActionsAt::Network,
            ActionsAtArg::NearestState => ActionsAt::NearestState,
        }
    }
}

#[derive(Debug, Serialize)]
struct Output<'a> {
    format: &'static str,
    command: String,
    build_commit: Option<&'static str>,
    sizes: &'a ScaleSizes,
    convention: &'static str,
    path: String,
    seconds: f64,
    study: &'a AmSensitivity,
}

/// Runs `opesel experiment am-sensitivity`.
pub fn run(args: AmSensitivityArgs) -> anyhow::Result<ExitCode> {
    let cfg = args.grid.config()?;
    let horizons = args
        .horizons
        .clone()
        .unwrap_or_else(|| vec![1, 5, 10, 20, 50]);
    if args.seeds.is_empty() {
        bail!("--seeds: give at least one seed");
    }
    if let Some(h) = horizons.iter().find(|h| **h == 0 || **h > 1000) {
        bail!("--horizons: {h} is not a horizon (1 to 1000 steps)");
    }
    eprintln!(
        "{}; convention {}; {}; AM seeds {:?}, horizons {:?}",
        cfg.sizes.describe(),
        convention_name(cfg.convention),
        speedups_name(&cfg.speedups),
        args.seeds,
        horizons
    );
    let t = std::time::Instant::now();
    let ctx = prepare_run(args.run as usize, &cfg).context("preparing the run")?;
    let mut actions_at: Vec<ActionsAt> = Vec::new();
    for a in &args.actions_at {
        if !actions_at.contains(&(*a).into()) {
            actions_at.push((*a).into());
        }
    }
    let study = am_sensitivity(&ctx, &cfg, &args.seeds, &actions_at, &horizons)
        .context("the AM sensitivity study failed")?;
    let out = Output {
        format: "opesel-am-sensitivity/1",
        command: std::iter::once("opesel".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        build_commit: option_env!("OPESEL_BUILD_COMMIT"),
        sizes: &cfg.sizes,
        convention: convention_name(cfg.convention),
        path: speedups_name(&cfg.speedups),
        seconds: t.elapsed().as_secs_f64(),
        study: &study,
    };
    let json = serde_json::to_string_pretty(&out)?;
    if let Some(path) = &args.out {
        std::fs::write(path, format!("{json}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        for at in &actions_at {
            print_table(&study, &args.seeds, *at, &horizons);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_table(study: &AmSensitivity, seeds: &[u64], at: ActionsAt, horizons: &[usize]) {
    let where_ = match at {
        ActionsAt::Network => "the network's action at each rollout state",
        ActionsAt::NearestState => "the action at the nearest real state",
    };
    println!(
        "AM on run {}'s {} candidates, {where_}: Spearman ρ (regret@1) per model seed and horizon",
        study.run,
        study.candidates.len()
    );
    print!("{:<8}", "seed");
    for h in horizons {
        print!("{:>18}", format!("H = {h}"));
    }
    println!();
    let cell = |s: u64, h: usize| {
        study
            .cells
            .iter()
            .find(|c| c.seed == s && c.horizon == h && c.actions_at == at)
    };
    for &s in seeds {
        print!("{s:<8}");
        for &h in horizons {
            let text = cell(s, h).map_or_else(String::new, |c| {
                let rho = c.spearman.map_or_else(|| "-".into(), |r| format!("{r:.3}"));
                format!("{rho} ({:.3})", c.regret1)
            });
            print!("{text:>18}");
        }
        println!();
    }
    print!("{:<8}", "mean±sd");
    for &h in horizons {
        let rhos: Vec<f64> = seeds
            .iter()
            .filter_map(|&s| cell(s, h).and_then(|c| c.spearman))
            .collect();
        let (m, sd) = mean_std(&rhos);
        print!("{:>18}", format!("{m:.3} ± {sd:.3}"));
    }
    println!();
}
