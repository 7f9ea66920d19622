//! `opesel sim drift`: data that is not the sepsis simulator's, to try the bring-your-own path
//! on. `ope::drift`'s environment (continuous features, a softmax behaviour whose probability
//! of every logged action is written as the step's propensity) is sampled to a canonical
//! dataset file; with `--candidates DIR` the nine softmax candidates of
//! `DriftPolicy::near_candidates` are written beside it as action-table CSVs (the layout
//! `opesel policy upload --format action-table` reads) with their Monte Carlo true values, so
//! a study's ranking can be checked against the truth. The default shape, 21 features and 8
//! actions, is that of the committed ONNX fixtures, which can be uploaded as candidates too.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use ope::drift::{DriftEnv, DriftPolicy};
use serde_json::json;

use super::sim::{check_out_dir, parse_u64, Usage};

/// Largest `--episodes` accepted (the sepsis generator's bound).
const MAX_EPISODES: u64 = 1_000_000;
/// Largest `--features` accepted.
const MAX_FEATURES: u64 = 4096;
/// Largest `--actions` accepted.
const MAX_ACTIONS: u64 = 256;
/// Largest `--rollouts` accepted per candidate.
const MAX_ROLLOUTS: u64 = 10_000_000;

/// Arguments of `opesel sim drift`.
#[derive(Debug, Args)]
pub struct DriftArgs {
    /// Number of episodes to write.
    #[arg(long, allow_hyphen_values = true)]
    pub episodes: String,
    /// Seed of the episodes.
    #[arg(long, allow_hyphen_values = true)]
    pub seed: String,
    /// Number of features (21, with --actions 8, fits the ONNX fixtures).
    #[arg(long, default_value = "21", allow_hyphen_values = true)]
    pub features: String,
    /// Number of actions, at least 2.
    #[arg(long, default_value = "8", allow_hyphen_values = true)]
    pub actions: String,
    /// Seed of the environment's reward weights, drifts and costs.
    #[arg(long, default_value = "1", allow_hyphen_values = true)]
    pub env_seed: String,
    /// Output file (canonical JSON, every acted step with its logged propensity).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the nine softmax candidates as action tables of the data
    /// (`softmax-0.csv` … `softmax-8.csv`) and their true values (`truth.json`) here.
    #[arg(long)]
    pub candidates: Option<PathBuf>,
    /// Monte Carlo rollouts per true value (its standard error is printed).
    #[arg(long, default_value = "100000", allow_hyphen_values = true)]
    pub rollouts: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn bounded(name: &str, text: &str, min: u64, max: u64) -> Result<u64, Usage> {
    let v = parse_u64(name, text)?;
    if !(min..=max).contains(&v) {
        return Err(Usage(format!("--{name} must be in {min}..={max}, got {v}")));
    }
    Ok(v)
}

/// The action table of `policy` on `data` as CSV: `episode,step,p0..p{A-1}`, one row per step
/// in the order `opesel dataset states` lists (f64 written to round-trip exactly).
fn table_csv(policy: &DriftPolicy, data: &ope::dataset::Dataset) -> String {
    let mut out = String::from("episode,step");
    for a in 0..data.n_actions {
        let _ = write!(out, ",p{a}");
    }
    out.push('\n');
    for e in &data.episodes {
        for (t, s) in e.steps.iter().enumerate() {
            let _ = write!(out, "{},{t}", e.id);
            for p in policy.probs(&s.features) {
                let _ = write!(out, ",{p}");
            }
            out.push('\n');
        }
    }
    out
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Runs `opesel sim drift`; the text to print.
pub fn execute(args: DriftArgs) -> Result<String, super::sim::Outcome> {
    let episodes = bounded("episodes", &args.episodes, 1, MAX_EPISODES)?;
    let seed = parse_u64("seed", &args.seed)?;
    let features = bounded("features", &args.features, 1, MAX_FEATURES)?;
    let actions = bounded("actions", &args.actions, 2, MAX_ACTIONS)?;
    let env_seed = parse_u64("env-seed", &args.env_seed)?;
    let rollouts = bounded("rollouts", &args.rollouts, 2, MAX_ROLLOUTS)?;
    check_out_dir("out", &args.out)?;
    if let Some(dir) = &args.candidates {
        if !dir.is_dir() {
            return Err(Usage(format!(
                "--candidates: directory {} does not exist",
                dir.display()
            ))
            .into());
        }
    }
    let env = DriftEnv::new(features as usize, actions as usize, env_seed);
    let behaviour = DriftPolicy::behaviour(&env);
    let data = env.sample(&behaviour, episodes as usize, seed);
    write(&args.out, &data.to_json_vec())?;
    let rollouts = rollouts as usize;
    let value = env.value(&behaviour, rollouts, 0);
    let mut candidates = Vec::new();
    if let Some(dir) = &args.candidates {
        for (k, (beta, policy)) in DriftPolicy::near_candidates(&env).iter().enumerate() {
            let file = format!("softmax-{k}.csv");
            write(&dir.join(&file), table_csv(policy, &data).as_bytes())?;
            candidates.push((file, *beta, env.value(policy, rollouts, 1 + k as u64)));
        }
    }
    let candidates_json: Vec<serde_json::Value> = candidates
        .iter()
        .map(|(file, beta, v)| {
            json!({
                "file": file,
                "beta": beta,
                "value": v.mean,
                "standard_error": v.standard_error,
            })
        })
        .collect();
    if let Some(dir) = &args.candidates {
        let truth = json!({
            "gamma": env.gamma,
            "rollouts": rollouts,
            "behavior": { "value": value.mean, "standard_error": value.standard_error },
            "candidates": candidates_json,
        });
        write(&dir.join("truth.json"), format!("{truth:#}\n").as_bytes())?;
    }
    let steps = data.n_steps();
    if args.json {
        return Ok(format!(
            "{}\n",
            json!({
                "episodes": episodes,
                "steps": steps,
                "features": features,
                "actions": actions,
                "gamma": env.gamma,
                "behavior_value": value.mean,
                "behavior_standard_error": value.standard_error,
                "candidates": candidates_json,
            })
        ));
    }
    let mut o = String::new();
    let _ = writeln!(o, "wrote {}", args.out.display());
    let _ = writeln!(o, "episodes      {episodes}");
    let _ = writeln!(o, "steps         {steps}");
    let _ = writeln!(
        o,
        "features      {features}, actions {actions}, gamma {}",
        env.gamma
    );
    let _ = writeln!(
        o,
        "behaviour     {:.4} ± {:.4} (Monte Carlo, {rollouts} rollouts)",
        value.mean, value.standard_error
    );
    if let Some(dir) = &args.candidates {
        let _ = writeln!(o, "candidates    {} (truth.json)", dir.display());
        for (file, beta, v) in &candidates {
            let _ = writeln!(
                o,
                "  {file}  beta {beta:>4}  {:.4} ± {:.4}",
                v.mean, v.standard_error
            );
        }
    }
    Ok(o)
}
