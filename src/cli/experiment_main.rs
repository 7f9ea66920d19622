//! `opesel experiment main`: the reference study's main experiment with neural candidates
//! (spec §3.1, §4, §5): per run, the FQI grid, every neural estimator on every candidate, the
//! exact true values, and ranking/selection metrics; across runs, mean ± std.

use std::process::ExitCode;

use clap::{Args, ValueEnum};
use serde::Serialize;

use ope::dataset::Convention;
use ope::neural::experiment::{mean_std, MainConfig, RunReport, ScaleSizes, METHODS};
use ope::neural::Speedups;

use super::experiment::ConventionArg;
use super::experiment_runs::{compute_run, convention_name, speedups_name, RunStore};

/// Sizes of the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScaleArg {
    /// The paper's sizes (10k/10k episodes, K = 96, 1 × 1000 auxiliaries, H = 20): hours.
    Paper,
    /// Reduced sizes that finish a run in minutes (stated in the output).
    Quick,
    /// A seconds-long plumbing check.
    Smoke,
}

/// How one run's candidates are made: the scale, convention, FQI path and grid (shared by
/// `experiment main` and `experiment am-sensitivity`, so both build the same candidates).
#[derive(Debug, Args)]
pub struct GridArgs {
    /// Study sizes.
    #[arg(long, value_enum, default_value = "paper")]
    pub scale: ScaleArg,
    /// Data and estimator conventions [default: tang-wiens-2021 at the paper's scale, so the
    /// output compares with the paper's table; native otherwise].
    #[arg(long, value_enum)]
    pub convention: Option<ConventionArg>,
    /// Worker threads (one network per thread); defaults to the available cores.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: Option<u32>,
    /// Fit on merged count-weighted (x, a) rows (faster; changes the minibatch dynamics).
    #[arg(long)]
    pub merge_rows: bool,
    /// Start every FQI/FQE iteration from the previous network.
    #[arg(long)]
    pub warm_start: bool,
    /// Restrict the FQI grid to these layer counts (comma-separated, each one of the scale's),
    /// e.g. `--layers 1` for the 48 one-layer candidates of the paper's grid: a costly path
    /// (per-row fits) computed for part of the grid, to compare with the whole grid's run.
    #[arg(long, value_delimiter = ',', value_name = "N,...")]
    pub layers: Option<Vec<usize>>,
}

impl GridArgs {
    /// The run settings these arguments name.
    pub fn config(&self) -> anyhow::Result<MainConfig> {
        let mut sizes = match self.scale {
            ScaleArg::Paper => ScaleSizes::paper(),
            ScaleArg::Quick => ScaleSizes::quick(),
            ScaleArg::Smoke => ScaleSizes::smoke(),
        };
        if let Some(layers) = &self.layers {
            sizes = sizes
                .restricted_to_layers(layers)
                .map_err(|e| anyhow::anyhow!("--layers: {e}"))?;
        }
        Ok(MainConfig {
            sizes,
            convention: convention_of(self.scale, self.convention),
            speedups: Speedups {
                merge_rows: self.merge_rows,
                warm_start: self.warm_start,
                ..Speedups::exact()
            },
            threads: self
                .threads
                .map(|t| t as usize)
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            eps: 0.01,
        })
    }
}

/// Arguments of `opesel experiment main`.
#[derive(Debug, Args)]
pub struct MainArgs {
    /// Replication runs `A..B` (half-open, within 0..10), or a single run `A`.
    #[arg(long, value_parser = parse_runs)]
    pub runs: (u32, u32),
    /// The candidates' scale, convention, path and grid.
    #[command(flatten)]
    pub grid: GridArgs,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Keep every run as `run-N.json` in this directory (and every finished FQI setting of an
    /// unfinished run under `run-N.partial/`): runs already there are read, not recomputed, so
    /// a long reproduction can be produced over several sittings.
    #[arg(long, value_name = "DIR")]
    pub out: Option<std::path::PathBuf>,
}

fn parse_runs(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("`{s}` is not a run range: expected A..B with 0 ≤ A < B ≤ 10, or A");
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (
            a.parse::<u32>().map_err(|_| bad())?,
            b.parse::<u32>().map_err(|_| bad())?,
        ),
        None => {
            let a = s.parse::<u32>().map_err(|_| bad())?;
            (a, a + 1)
        }
    };
    if a >= b || b > 10 {
        return Err(bad());
    }
    Ok((a, b))
}

#[derive(Debug, Serialize)]
struct Summary {
    method: &'static str,
    spearman_mean: f64,
    spearman_std: f64,
    regret1_mean: f64,
    regret1_std: f64,
    regret5_mean: f64,
    regret5_std: f64,
    regret10_mean: f64,
    regret10_std: f64,
}

#[derive(Debug, Serialize)]
struct Output<'a> {
    sizes: &'a ScaleSizes,
    description: String,
    convention: Convention,
    speedups: SpeedupsOut,
    threads: usize,
    runs: &'a [RunReport],
    summary: Vec<Summary>,
    two_stage: Vec<(usize, f64, f64)>,
    average_score_regret: (f64, f64),
    average_rank_regret: (f64, f64),
}

#[derive(Debug, Serialize)]
struct SpeedupsOut {
    distinct_rows: bool,
    merge_rows: bool,
    warm_start: bool,
}

/// The convention of a run: the one asked for, else the paper's at the paper's scale (so its
/// output compares with the published table) and the native one at the reduced scales.
fn convention_of(scale: ScaleArg, asked: Option<ConventionArg>) -> Convention {
    match asked {
        Some(ConventionArg::TangWiens2021) => Convention::TangWiens2021,
        Some(ConventionArg::Native) => Convention::Native,
        None if scale == ScaleArg::Paper => Convention::TangWiens2021,
        None => Convention::Native,
    }
}

/// Runs `opesel experiment main`.
pub fn run(args: MainArgs) -> anyhow::Result<ExitCode> {
    let cfg = args.grid.config()?;
    let (sizes, convention, speedups, threads) =
        (cfg.sizes.clone(), cfg.convention, cfg.speedups, cfg.threads);
    eprintln!(
        "{}; convention {}; {}",
        sizes.describe(),
        convention_name(convention),
        speedups_name(&speedups)
    );
    let store = args
        .out
        .as_deref()
        .map(|dir| RunStore::open(dir, &cfg))
        .transpose()?;
    let mut reports = Vec::new();
    for r in args.runs.0..args.runs.1 {
        let t = std::time::Instant::now();
        let rep = match &store {
            Some(store) => store.run(r as usize, &cfg)?,
            None => compute_run(r as usize, &cfg, Vec::new(), |_| Ok(()), |_, _| Ok(()))?.report,
        };
        eprintln!("run {r} done in {:.1} s", t.elapsed().as_secs_f64());
        if !args.json {
            print_run(&rep);
        }
        reports.push(rep);
    }
    let summary: Vec<Summary> = METHODS
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let col = |f: &dyn Fn(&RunReport) -> f64| {
                mean_std(&reports.iter().map(f).collect::<Vec<_>>())
            };
            let sp = col(&|r| r.methods[m].spearman.unwrap_or(f64::NAN));
            let r1 = col(&|r| r.methods[m].regret1);
            let r5 = col(&|r| r.methods[m].regret5);
            let r10 = col(&|r| r.methods[m].regret10);
            Summary {
                method: name,
                spearman_mean: sp.0,
                spearman_std: sp.1,
                regret1_mean: r1.0,
                regret1_std: r1.1,
                regret5_mean: r5.0,
                regret5_std: r5.1,
                regret10_mean: r10.0,
                regret10_std: r10.1,
            }
        })
        .collect();
    let two_stage: Vec<(usize, f64, f64)> = sizes
        .alphas()
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let (m, s) = mean_std(&reports.iter().map(|r| r.two_stage[i].1).collect::<Vec<_>>());
            (*a, m, s)
        })
        .collect();
    let avg_score = mean_std(
        &reports
            .iter()
            .map(|r| r.average_score_regret)
            .collect::<Vec<_>>(),
    );
    let avg_rank = mean_std(
        &reports
            .iter()
            .map(|r| r.average_rank_regret)
            .collect::<Vec<_>>(),
    );
    if args.json {
        let out = Output {
            sizes: &sizes,
            description: sizes.describe(),
            convention,
            speedups: SpeedupsOut {
                distinct_rows: speedups.distinct_rows,
                merge_rows: speedups.merge_rows,
                warm_start: speedups.warm_start,
            },
            threads,
            runs: &reports,
            summary,
            two_stage,
            average_score_regret: avg_score,
            average_rank_regret: avg_rank,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}; convention {}",
            sizes.describe(),
            convention_name(convention)
        );
        println!("across {} run(s), mean ± std (population):", reports.len());
        println!(
            "{:<9}{:>18}{:>18}{:>18}{:>18}",
            "method", "spearman", "regret@1", "regret@5", "regret@10"
        );
        for s in &summary {
            println!(
                "{:<9}{:>18}{:>18}{:>18}{:>18}",
                s.method,
                format!("{:.3} ± {:.3}", s.spearman_mean, s.spearman_std),
                format!("{:.4} ± {:.4}", s.regret1_mean, s.regret1_std),
                format!("{:.4} ± {:.4}", s.regret5_mean, s.regret5_std),
                format!("{:.4} ± {:.4}", s.regret10_mean, s.regret10_std),
            );
        }
        for (a, m, s) in &two_stage {
            println!("two-stage WIS→FQE α = {a:<3} regret {m:.4} ± {s:.4}");
        }
        println!(
            "average score (WIS+FQE) regret {:.4} ± {:.4}",
            avg_score.0, avg_score.1
        );
        println!(
            "average rank  (WIS+FQE) regret {:.4} ± {:.4}",
            avg_rank.0, avg_rank.1
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn print_run(r: &RunReport) {
    println!("run {} (K = {}):", r.run, r.k);
    println!(
        "  {:<9}{:>10}{:>10}{:>10}{:>10}",
        "method", "spearman", "regret@1", "regret@5", "regret@10"
    );
    for m in &r.methods {
        let sp = m
            .spearman
            .map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
        println!(
            "  {:<9}{:>10}{:>10.4}{:>10.4}{:>10.4}",
            m.method, sp, m.regret1, m.regret5, m.regret10
        );
    }
    let ts: Vec<String> = r
        .two_stage
        .iter()
        .map(|(a, g)| format!("α={a}: {g:.4}"))
        .collect();
    println!("  two-stage WIS→FQE regret {}", ts.join(", "));
    println!(
        "  average-score regret {:.4}, average-rank regret {:.4}",
        r.average_score_regret, r.average_rank_regret
    );
    println!(
        "  seconds: data {:.1}, FQI grid {:.1}, shared models {:.1}, estimators {:.1}, truth {:.1}",
        r.seconds.data,
        r.seconds.fqi,
        r.seconds.shared_models,
        r.seconds.estimators,
        r.seconds.truth
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_scale_defaults_to_the_papers_convention() {
        assert_eq!(
            convention_of(ScaleArg::Paper, None),
            Convention::TangWiens2021
        );
        assert_eq!(
            convention_of(ScaleArg::Paper, Some(ConventionArg::Native)),
            Convention::Native
        );
        assert_eq!(convention_of(ScaleArg::Quick, None), Convention::Native);
        assert_eq!(convention_of(ScaleArg::Smoke, None), Convention::Native);
    }
}
