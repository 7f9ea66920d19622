//! `opesel experiment summarize DIR`: the paper's table from kept runs of the main experiment
//! (mean ± std over runs of Spearman ρ and regret@1/5/10 per estimator, beside the paper's
//! published ρ), the two-stage regret and measured compute by α, and the paper's figures.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use serde::Serialize;

use ope::metrics;
use ope::neural::experiment::{mean_std, RunReport, METHODS};

use super::experiment_runs::{convention_name, load_runs, RunFile};
use crate::report::experiment_svg::{self, AlphaCurve, ScorePanel};

/// The paper's Spearman ρ (mean, std over its 10 runs), [`METHODS`] order (spec §5).
pub const PAPER_SPEARMAN: [(f64, f64); 6] = [
    (0.89, 0.05),
    (0.74, 0.06),
    (0.66, 0.08),
    (0.64, 0.07),
    (0.29, 0.09),
    (0.27, 0.10),
];

/// Arguments of `opesel experiment summarize`.
#[derive(Debug, Args)]
pub struct SummarizeArgs {
    /// Directory of `run-N.json` files written by `opesel experiment main --out`.
    pub dir: PathBuf,
    /// Where to write the figures [default: DIR].
    #[arg(long, value_name = "DIR")]
    pub svg: Option<PathBuf>,
    /// The run drawn in the score-against-truth figure [default: the first kept].
    #[arg(long)]
    pub figure_run: Option<usize>,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct MethodRow {
    method: &'static str,
    spearman: (f64, f64),
    paper_spearman: (f64, f64),
    regret1: (f64, f64),
    regret5: (f64, f64),
    regret10: (f64, f64),
}

#[derive(Debug, Serialize)]
struct AlphaRow {
    alpha: usize,
    regret: (f64, f64),
    cpu_seconds: (f64, f64),
    relative_cost: (f64, f64),
    paper_relative_cost: f64,
}

#[derive(Debug, Serialize)]
struct Summary {
    runs: Vec<usize>,
    sizes: String,
    convention: &'static str,
    merge_rows: bool,
    warm_start: bool,
    commands: Vec<String>,
    methods: Vec<MethodRow>,
    alphas: Vec<AlphaRow>,
}

/// Two-stage regret and measured CPU-seconds of one run for α: WIS on every candidate, then FQE
/// on the α with the highest WIS scores (none for α = 1, which is WIS alone).
fn two_stage_point(file: &RunFile, report: &RunReport, alpha: usize) -> anyhow::Result<(f64, f64)> {
    let (fqe, wis) = (&report.scores[0], &report.scores[1]);
    let regret = metrics::regret_of(&report.true_values, metrics::two_stage(wis, fqe, alpha)?)?;
    let cands: Vec<_> = file.settings.iter().flat_map(|s| &s.candidates).collect();
    let mut cpu: f64 = cands.iter().map(|c| c.seconds[1]).sum();
    if alpha > 1 {
        cpu += metrics::top_n(wis, alpha)?
            .iter()
            .map(|&i| cands[i].seconds[0])
            .sum::<f64>();
    }
    Ok((regret, cpu))
}

/// Runs `opesel experiment summarize`.
pub fn run(args: SummarizeArgs) -> anyhow::Result<ExitCode> {
    let files = load_runs(&args.dir)?;
    let sizes = files[0].key.sizes(files[0].run)?;
    let reports: Vec<RunReport> = files
        .iter()
        .map(|f| f.report(&sizes))
        .collect::<anyhow::Result<_>>()?;
    let k = reports[0].k;
    let over_runs =
        |f: &dyn Fn(&RunReport) -> f64| mean_std(&reports.iter().map(f).collect::<Vec<_>>());
    let methods: Vec<MethodRow> = METHODS
        .iter()
        .enumerate()
        .map(|(m, name)| MethodRow {
            method: name,
            spearman: over_runs(&|r| r.methods[m].spearman.unwrap_or(f64::NAN)),
            paper_spearman: PAPER_SPEARMAN[m],
            regret1: over_runs(&|r| r.methods[m].regret1),
            regret5: over_runs(&|r| r.methods[m].regret5),
            regret10: over_runs(&|r| r.methods[m].regret10),
        })
        .collect();
    let mut curve = Vec::new();
    let mut cost = Vec::new();
    let mut alphas = Vec::new();
    for alpha in 1..=k {
        let pts = files
            .iter()
            .zip(&reports)
            .map(|(f, r)| two_stage_point(f, r, alpha))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let fqe_all: Vec<f64> = files
            .iter()
            .map(|f| {
                f.settings
                    .iter()
                    .flat_map(|s| &s.candidates)
                    .map(|c| c.seconds[0])
                    .sum()
            })
            .collect();
        let regret = mean_std(&pts.iter().map(|p| p.0).collect::<Vec<_>>());
        let cpu = mean_std(&pts.iter().map(|p| p.1).collect::<Vec<_>>());
        let rel = mean_std(
            &pts.iter()
                .zip(&fqe_all)
                .map(|(p, all)| p.1 / all)
                .collect::<Vec<_>>(),
        );
        curve.push((alpha, regret.0, regret.1));
        cost.push((alpha, rel.0, rel.1));
        if sizes.alphas().contains(&alpha) {
            alphas.push(AlphaRow {
                alpha,
                regret,
                cpu_seconds: cpu,
                relative_cost: rel,
                paper_relative_cost: metrics::two_stage_relative_cost(alpha, k)?,
            });
        }
    }
    let mut commands: Vec<String> = files.iter().map(|f| f.provenance.command.clone()).collect();
    commands.dedup();
    let summary = Summary {
        runs: files.iter().map(|f| f.run).collect(),
        sizes: files[0].key.sizes.clone(),
        convention: convention_name(files[0].key.convention),
        merge_rows: files[0].key.merge_rows,
        warm_start: files[0].key.warm_start,
        commands,
        methods,
        alphas,
    };

    let svg_dir = args.svg.clone().unwrap_or_else(|| args.dir.clone());
    std::fs::create_dir_all(&svg_dir)
        .with_context(|| format!("cannot create {}", svg_dir.display()))?;
    let fig_run = args.figure_run.unwrap_or(files[0].run);
    let Some(fi) = files.iter().position(|f| f.run == fig_run) else {
        bail!(
            "--figure-run {fig_run}: no run-{fig_run}.json in {}",
            args.dir.display()
        );
    };
    let panels: Vec<ScorePanel<'_>> = METHODS
        .iter()
        .enumerate()
        .map(|(m, name)| ScorePanel {
            method: name,
            spearman: reports[fi].methods[m].spearman,
            points: reports[fi]
                .true_values
                .iter()
                .copied()
                .zip(reports[fi].scores[m].iter().copied())
                .collect(),
        })
        .collect();
    let figures = [
        (
            "scores_vs_truth.svg",
            experiment_svg::scores_vs_truth(fig_run, &panels),
        ),
        (
            "regret_vs_alpha.svg",
            experiment_svg::regret_vs_alpha(&AlphaCurve { points: curve }, files.len()),
        ),
        (
            "cost_vs_alpha.svg",
            experiment_svg::cost_vs_alpha(&AlphaCurve { points: cost }, k),
        ),
    ];
    for (name, svg) in &figures {
        let p = svg_dir.join(name);
        std::fs::write(&p, svg).with_context(|| format!("cannot write {}", p.display()))?;
    }

    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
        eprintln!(
            "figures: {}",
            figures
                .iter()
                .map(|(n, _)| svg_dir.join(n).display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn pm((m, s): (f64, f64), digits: usize) -> String {
    format!("{m:.digits$} ± {s:.digits$}")
}

fn print_summary(s: &Summary) {
    println!("{}", s.sizes);
    println!(
        "convention {}; merge rows {}; warm start {}; runs {:?}",
        s.convention, s.merge_rows, s.warm_start, s.runs
    );
    for c in &s.commands {
        println!("command: {c}");
    }
    println!(
        "mean ± std over {} run(s) (population std, as the paper):",
        s.runs.len()
    );
    println!(
        "{:<9}{:>15}{:>15}{:>8}{:>17}{:>17}{:>17}",
        "method", "spearman", "paper", "Δρ", "regret@1", "regret@5", "regret@10"
    );
    for m in &s.methods {
        let d = m.spearman.0 - m.paper_spearman.0;
        println!(
            "{:<9}{:>15}{:>15}{:>+8.2}{:>17}{:>17}{:>17}{}",
            m.method,
            pm(m.spearman, 3),
            pm(m.paper_spearman, 2),
            d,
            pm(m.regret1, 4),
            pm(m.regret5, 4),
            pm(m.regret10, 4),
            if d.abs() > 0.05 {
                "  (differs by > 0.05)"
            } else {
                ""
            }
        );
    }
    println!("two-stage WIS → FQE:");
    println!(
        "{:>5}{:>18}{:>20}{:>18}{:>14}",
        "α", "regret", "CPU-s", "cost / FQE-all", "paper's cost"
    );
    for a in &s.alphas {
        println!(
            "{:>5}{:>18}{:>20}{:>18}{:>14.3}",
            a.alpha,
            pm(a.regret, 4),
            pm(a.cpu_seconds, 1),
            pm(a.relative_cost, 3),
            a.paper_relative_cost
        );
    }
}
