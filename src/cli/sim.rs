//! `opesel sim ...`: the sepsis simulator from the command line: its exact MDP, ground-truth
//! policy values and reference-exact data generation (and `opesel sim drift`, in `sim_drift`).
//!
//! Argument values are taken as text and checked here so that every bad value (unknown
//! policy, state or action out of range, ε outside [0, 1], missing output directory) is
//! reported as one line on stderr with exit code 2.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use ope::dataset::Convention;
use ope::policy::TabularPolicy;
use ope::sepsis::{self, Behavior, SepsisMdp, GAMMA, N_ACTIONS, N_STATES};
use serde_json::json;

/// Largest `--episodes` accepted: bounds memory and the file (about 1.2 KB per episode in
/// the JSON file, a few KB in memory); the reference uses 100,000 per pool.
const MAX_EPISODES: u64 = 1_000_000;

/// Arguments of `opesel sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

/// The `opesel sim` subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Counts of states by class, the number of actions and γ.
    Mdp {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The exact value J(π) = μ0 · (I − γ P_π)^{-1} R_π of a policy.
    Value {
        /// random | optimal | epsilon-greedy:EPS | constant:A
        #[arg(long, allow_hyphen_values = true)]
        policy: String,
        /// Discount factor in [0, 1).
        #[arg(long, default_value = "0.99", allow_hyphen_values = true)]
        gamma: String,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The optimal action of each of the 1442 states (policy iteration, first maximum on ties).
    OptimalPolicy {
        /// Discount factor in [0, 1).
        #[arg(long, default_value = "0.99", allow_hyphen_values = true)]
        gamma: String,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// One row of the exact transition tensor: reward and next-state distribution.
    Row {
        /// State index in 0..1442.
        #[arg(long, allow_hyphen_values = true)]
        state: String,
        /// Action index in 0..8.
        #[arg(long, allow_hyphen_values = true)]
        action: String,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Simulate episodes with the reference's random stream and write a canonical dataset.
    Generate {
        /// random | epsilon-greedy:EPS | constant:A
        #[arg(long, allow_hyphen_values = true)]
        behavior: String,
        /// Number of episodes to write.
        #[arg(long, allow_hyphen_values = true)]
        episodes: String,
        /// Seed of the stream (numpy `np.random.seed`), 0..2^32.
        #[arg(long, allow_hyphen_values = true)]
        seed: String,
        /// Skip the first K episodes of the stream (run r of the reference uses K = 10000·r).
        #[arg(long, default_value = "0", allow_hyphen_values = true)]
        skip: String,
        /// native | tang-wiens-2021
        #[arg(long, default_value = "native")]
        convention: String,
        /// Output file (canonical JSON).
        #[arg(long)]
        out: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// A second simulated environment with continuous features and logged propensities
    /// (`ope::drift`): a dataset to try the bring-your-own path on, and optionally nine
    /// softmax candidates as action tables with their true values.
    Drift(super::sim_drift::DriftArgs),
}

/// A bad argument value: reported on one line, exit code 2.
pub(super) struct Usage(pub(super) String);

pub(super) fn parse_u64(name: &str, text: &str) -> Result<u64, Usage> {
    text.parse().map_err(|_| {
        Usage(format!(
            "--{name} must be a non-negative integer, got {text:?}"
        ))
    })
}

/// The directory `out` is to be written in exists.
pub(super) fn check_out_dir(name: &str, out: &std::path::Path) -> Result<(), Usage> {
    match out.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) if !dir.is_dir() => Err(Usage(format!(
            "--{name}: directory {} does not exist",
            dir.display()
        ))),
        _ => Ok(()),
    }
}

fn parse_gamma(text: &str) -> Result<f64, Usage> {
    match text.parse::<f64>() {
        Ok(g) if (0.0..1.0).contains(&g) => Ok(g),
        _ => Err(Usage(format!(
            "--gamma must be a number in [0, 1), got {text:?}"
        ))),
    }
}

fn parse_behavior(name: &str, text: &str) -> Result<Behavior, Usage> {
    Behavior::parse(text).map_err(|e| Usage(format!("--{name}: {e}")))
}

fn parse_convention(text: &str) -> Result<Convention, Usage> {
    match text {
        "native" => Ok(Convention::Native),
        "tang-wiens-2021" => Ok(Convention::TangWiens2021),
        _ => Err(Usage(format!(
            "--convention must be native or tang-wiens-2021, got {text:?}"
        ))),
    }
}

/// Runs `opesel sim`.
pub fn run(args: SimArgs) -> anyhow::Result<ExitCode> {
    match execute(args.command) {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(Outcome::Usage(Usage(message))) => {
            eprintln!("error: {message}");
            Ok(ExitCode::from(2))
        }
        Err(Outcome::Failed(e)) => Err(e),
    }
}

pub(super) enum Outcome {
    Usage(Usage),
    Failed(anyhow::Error),
}

impl From<Usage> for Outcome {
    fn from(u: Usage) -> Self {
        Outcome::Usage(u)
    }
}

impl From<anyhow::Error> for Outcome {
    fn from(e: anyhow::Error) -> Self {
        Outcome::Failed(e)
    }
}

impl From<sepsis::SepsisError> for Outcome {
    fn from(e: sepsis::SepsisError) -> Self {
        Outcome::Failed(e.into())
    }
}

/// Writes the command's output in one go; a closed pipe (`| head`) is not an error.
fn emit(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e).context("writing to stdout"),
        _ => Ok(()),
    }
}

fn execute(command: SimCommand) -> Result<(), Outcome> {
    use std::fmt::Write;
    let mut o = String::new();
    match command {
        SimCommand::Mdp { json } => {
            let mdp = SepsisMdp::new();
            let [death, discharge, non_terminating, absorbing] = mdp.class_counts();
            if json {
                o = format!(
                    "{}\n",
                    json!({
                        "death_type": death,
                        "discharge_type": discharge,
                        "non_terminating": non_terminating,
                        "absorbing": absorbing,
                        "total": N_STATES,
                        "n_actions": N_ACTIONS,
                        "gamma": GAMMA,
                    })
                );
            } else {
                let _ = writeln!(o, "class             states");
                let _ = writeln!(o, "death-type        {death:>6}");
                let _ = writeln!(o, "discharge-type    {discharge:>6}");
                let _ = writeln!(o, "non-terminating   {non_terminating:>6}");
                let _ = writeln!(o, "absorbing         {absorbing:>6}");
                let _ = writeln!(o, "total             {N_STATES:>6}");
                let _ = writeln!(o, "actions {N_ACTIONS}, gamma {GAMMA}");
            }
        }
        SimCommand::Value {
            policy,
            gamma,
            json,
        } => {
            let gamma = parse_gamma(&gamma)?;
            let behavior = parse_behavior("policy", &policy)?;
            let mdp = SepsisMdp::new();
            // "optimal" is the optimum for the γ being evaluated; ε-greedy is built around the
            // benchmark's π* (γ = 0.99) as the reference does.
            let table = if policy == "optimal" {
                TabularPolicy::from_greedy_actions(&mdp.optimal_policy(gamma)?, N_ACTIONS)
                    .context("optimal policy table")?
            } else {
                behavior.table(&mdp)?
            };
            let value = mdp.evaluate(&table, gamma)?;
            if json {
                o = format!(
                    "{}\n",
                    json!({ "policy": policy, "gamma": gamma, "value": value })
                );
            } else {
                let _ = writeln!(o, "policy {policy}, gamma {gamma}: J = {value:.16}");
            }
        }
        SimCommand::OptimalPolicy { gamma, json } => {
            let gamma = parse_gamma(&gamma)?;
            let actions = SepsisMdp::new().optimal_policy(gamma)?;
            if json {
                o = format!("{}\n", json!({ "actions": actions }));
            } else {
                let _ = writeln!(o, "state  action");
                for (s, a) in actions.iter().enumerate() {
                    let _ = writeln!(o, "{s:>5}  {a}");
                }
            }
        }
        SimCommand::Row {
            state,
            action,
            json,
        } => {
            let s = parse_u64("state", &state)?;
            let a = parse_u64("action", &action)?;
            let (s, a) = SepsisMdp::check_state_action(s, a).map_err(|e| Usage(e.to_string()))?;
            let mdp = SepsisMdp::new();
            let row = mdp.transition_row(s, a);
            let reward = mdp.reward(s, a);
            if json {
                let next: Vec<serde_json::Value> =
                    row.iter().map(|&(t, p)| json!([t, p])).collect();
                o = format!(
                    "{}\n",
                    json!({ "state": s, "action": a, "reward": reward, "next": next })
                );
            } else {
                let _ = writeln!(o, "state {s}, action {a}, reward {reward}");
                let _ = writeln!(o, "next   probability");
                for &(t, p) in row {
                    let _ = writeln!(o, "{t:>4}   {p:.17}");
                }
            }
        }
        SimCommand::Generate {
            behavior,
            episodes,
            seed,
            skip,
            convention,
            out,
            json,
        } => {
            let behavior = parse_behavior("behavior", &behavior)?;
            let episodes = parse_u64("episodes", &episodes)?;
            if episodes > MAX_EPISODES {
                return Err(Usage(format!("--episodes must be at most {MAX_EPISODES}")).into());
            }
            let seed = parse_u64("seed", &seed)?;
            let seed = u32::try_from(seed)
                .map_err(|_| Usage(format!("--seed must be below 2^32, got {seed}")))?;
            let skip = parse_u64("skip", &skip)?;
            let convention = parse_convention(&convention)?;
            check_out_dir("out", &out)?;
            let mdp = SepsisMdp::new();
            let raw = sepsis::simulate(&mdp, &behavior, seed, skip, episodes)?;
            let summary = sepsis::summarize(&raw);
            let dataset = sepsis::to_dataset(&raw, convention);
            drop(raw);
            std::fs::write(&out, dataset.to_json_vec())
                .with_context(|| format!("cannot write {}", out.display()))?;
            if json {
                o = format!(
                    "{}\n",
                    json!({
                        "episodes": summary.episodes,
                        "sim_steps": summary.sim_steps,
                        "tabular_rows": summary.tabular_rows,
                        "nn_rows": summary.nn_rows,
                        "deaths": summary.deaths,
                        "discharges": summary.discharges,
                        "truncated": summary.truncated,
                    })
                );
            } else {
                let _ = writeln!(o, "wrote {}", out.display());
                let _ = writeln!(o, "episodes      {}", summary.episodes);
                let _ = writeln!(o, "sim steps     {}", summary.sim_steps);
                let _ = writeln!(o, "tabular rows  {}", summary.tabular_rows);
                let _ = writeln!(o, "nn rows       {}", summary.nn_rows);
                let _ = writeln!(o, "deaths        {}", summary.deaths);
                let _ = writeln!(o, "discharges    {}", summary.discharges);
                let _ = writeln!(o, "truncated     {}", summary.truncated);
            }
        }
        SimCommand::Drift(args) => o = super::sim_drift::execute(args)?,
    }
    emit(&o)?;
    Ok(())
}
