//! `opesel experiment compare A B`: one run of the main experiment computed by two paths — the
//! paper's per-row fits against merged count-weighted rows, say — candidate by candidate. Per
//! estimator it tells how alike the two paths rank the candidates they share (Spearman between
//! their scores) and how well each path ranks them against its own exact true values, so a
//! faster path can be judged by what it changes rather than trusted.
//!
//! Candidates are matched by their hyperparameters (layers, units, learning rate, FQI
//! iteration), so a run restricted to part of the grid (`experiment main --layers 1`) compares
//! with a whole-grid run on the part they share.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::bail;
use clap::Args;
use serde::Serialize;

use ope::metrics;
use ope::neural::experiment::{CandidateResult, METHODS};
use ope::neural::Speedups;

use super::experiment_runs::{convention_name, load_run, speedups_name, RunFile};

/// Arguments of `opesel experiment compare`.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// A run file (`run-N.json`) written by `opesel experiment main --out`.
    pub a: PathBuf,
    /// A run file of the same run, convention and scale, computed by another path.
    pub b: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct PathInfo {
    file: String,
    path: String,
    candidates: usize,
    command: String,
}

#[derive(Debug, Serialize)]
struct MethodComparison {
    method: &'static str,
    /// Spearman between the two paths' scores of the shared candidates.
    between_paths: Option<f64>,
    /// Spearman of path A's scores against A's true values, on the shared candidates.
    a_vs_truth: Option<f64>,
    /// The same for path B.
    b_vs_truth: Option<f64>,
    /// Regret of the candidate path A's scores pick among the shared ones (A's true values).
    a_regret1: Option<f64>,
    /// The same for path B.
    b_regret1: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Comparison {
    run: usize,
    convention: &'static str,
    a: PathInfo,
    b: PathInfo,
    shared: usize,
    /// Spearman between the two paths' true values (the same hyperparameters train different
    /// networks on different paths).
    truth_between_paths: Option<f64>,
    truth_mean_abs_difference: f64,
    methods: Vec<MethodComparison>,
}

type CandidateKey = (usize, usize, u64, usize);

fn key(c: &CandidateResult) -> CandidateKey {
    (c.layers, c.units, c.learning_rate.to_bits(), c.iteration)
}

fn path_info(file: &Path, run: &RunFile) -> PathInfo {
    PathInfo {
        file: file.display().to_string(),
        path: speedups_name(&Speedups {
            merge_rows: run.key.merge_rows,
            warm_start: run.key.warm_start,
            ..Speedups::exact()
        }),
        candidates: run.settings.iter().map(|s| s.candidates.len()).sum(),
        command: run.provenance.command.clone(),
    }
}

/// Spearman, or nothing when it is undefined (a constant column, a non-finite score).
fn rho(x: &[f64], y: &[f64]) -> Option<f64> {
    metrics::spearman(x, y).ok().filter(|r| r.is_finite())
}

fn compare(a_file: &Path, a: &RunFile, b_file: &Path, b: &RunFile) -> anyhow::Result<Comparison> {
    if a.run != b.run {
        bail!(
            "{} is run {} and {} is run {}: compare one run's two paths",
            a_file.display(),
            a.run,
            b_file.display(),
            b.run
        );
    }
    if a.key.scale != b.key.scale || a.key.convention != b.key.convention || a.key.eps != b.key.eps
    {
        bail!(
            "{} and {} differ in scale, convention or ε ({:?} vs {:?}): their data or estimators differ",
            a_file.display(),
            b_file.display(),
            (&a.key.scale, a.key.convention, a.key.eps),
            (&b.key.scale, b.key.convention, b.key.eps)
        );
    }
    let in_b: HashMap<CandidateKey, &CandidateResult> = b
        .settings
        .iter()
        .flat_map(|s| &s.candidates)
        .map(|c| (key(c), c))
        .collect();
    let pairs: Vec<(&CandidateResult, &CandidateResult)> = a
        .settings
        .iter()
        .flat_map(|s| &s.candidates)
        .filter_map(|c| in_b.get(&key(c)).map(|d| (c, *d)))
        .collect();
    if pairs.len() < 2 {
        bail!(
            "{} and {} share {} candidate(s): nothing to rank",
            a_file.display(),
            b_file.display(),
            pairs.len()
        );
    }
    let truth_a: Vec<f64> = pairs.iter().map(|(c, _)| c.true_value).collect();
    let truth_b: Vec<f64> = pairs.iter().map(|(_, d)| d.true_value).collect();
    let methods = METHODS
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let sa: Vec<f64> = pairs.iter().map(|(c, _)| c.scores[m]).collect();
            let sb: Vec<f64> = pairs.iter().map(|(_, d)| d.scores[m]).collect();
            MethodComparison {
                method: name,
                between_paths: rho(&sa, &sb),
                a_vs_truth: rho(&truth_a, &sa),
                b_vs_truth: rho(&truth_b, &sb),
                a_regret1: metrics::regret(&truth_a, &sa).ok(),
                b_regret1: metrics::regret(&truth_b, &sb).ok(),
            }
        })
        .collect();
    let diff = truth_a
        .iter()
        .zip(&truth_b)
        .map(|(x, y)| (x - y).abs())
        .sum::<f64>()
        / pairs.len() as f64;
    Ok(Comparison {
        run: a.run,
        convention: convention_name(a.key.convention),
        a: path_info(a_file, a),
        b: path_info(b_file, b),
        shared: pairs.len(),
        truth_between_paths: rho(&truth_a, &truth_b),
        truth_mean_abs_difference: diff,
        methods,
    })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "—".to_string(), |x| format!("{x:.digits$}"))
}

fn print(c: &Comparison) {
    println!("run {}, convention {}", c.run, c.convention);
    for (label, p) in [("A", &c.a), ("B", &c.b)] {
        println!(
            "{label}: {} — {}, {} candidates",
            p.file, p.path, p.candidates
        );
    }
    println!(
        "{} candidates in both (matched by layers, units, learning rate and FQI iteration); \
         their true values: Spearman between the paths {}, mean |A − B| {:.4}",
        c.shared,
        fmt(c.truth_between_paths, 3),
        c.truth_mean_abs_difference
    );
    println!(
        "{:<10}{:>16}{:>14}{:>14}{:>12}{:>12}",
        "method", "A vs B scores", "ρ A", "ρ B", "regret@1 A", "regret@1 B"
    );
    for m in &c.methods {
        println!(
            "{:<10}{:>16}{:>14}{:>14}{:>12}{:>12}",
            m.method,
            fmt(m.between_paths, 3),
            fmt(m.a_vs_truth, 3),
            fmt(m.b_vs_truth, 3),
            fmt(m.a_regret1, 4),
            fmt(m.b_regret1, 4)
        );
    }
}

/// Runs `opesel experiment compare`.
pub fn run(args: CompareArgs) -> anyhow::Result<ExitCode> {
    let a = load_run(&args.a)?;
    let b = load_run(&args.b)?;
    let c = compare(&args.a, &a, &args.b, &b)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&c)?);
    } else {
        print(&c);
    }
    Ok(ExitCode::SUCCESS)
}
