//! `opesel dataset ...`: local dataset utilities.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use ope::dataset::{CsvColumns, CsvOptions, Dataset, EpisodeEnd, FeatureColumns, NpzOptions};
use opesel_protocol::datasets::{DatasetInfo, SimBehavior, SimulateRequest};
use opesel_protocol::{ArtifactHash, Convention};

use crate::client::{Client, ConnectArgs};

/// Arguments of `opesel dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    pub command: DatasetCommand,
}

/// The `opesel dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Validate a dataset file (canonical JSON, CSV, Parquet or .npz) and print its size.
    ///
    /// Exit status: 0 when valid, 1 when the file is unreadable or invalid (one-line error on
    /// stderr naming the place), 2 on a usage error.
    Check(CheckArgs),
    /// Upload a dataset file (canonical JSON, CSV, Parquet or .npz) to a coordinator; prints its id.
    ///
    /// The file is validated locally first, then sent in the canonical format; the
    /// coordinator names it by the SHA-256 of those bytes (uploading it again is harmless).
    Upload(UploadArgs),
    /// Have a coordinator simulate a sepsis dataset; prints its id.
    Simulate(SimulateArgs),
    /// Split a stored dataset by episode into training and validation datasets; prints the
    /// two new ids (training first).
    Split(SplitArgs),
    /// List the states of a stored dataset in the order an action-table candidate gives its
    /// rows: one CSV row per step, episode by episode (action-less final steps included).
    States(StatesArgs),
}

/// Arguments of `opesel dataset states`.
#[derive(Debug, Args)]
pub struct StatesArgs {
    /// The stored dataset.
    pub id: String,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Arguments of `opesel dataset split`.
#[derive(Debug, Args)]
pub struct SplitArgs {
    /// The stored dataset to split.
    pub id: String,
    /// Fraction of the episodes that go to the validation part, in (0, 1).
    #[arg(long)]
    pub validation: f64,
    /// Seed of the shuffle that picks the validation episodes (same seed, same split).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// Print both datasets' summaries as JSON (`{"training": …, "validation": …}`).
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `opesel dataset check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub source: SourceArgs,
    /// Print the summary as one JSON object instead of a sentence.
    #[arg(long)]
    pub json: bool,
}

/// A dataset file and what a CSV or `.npz` file cannot say about itself.
#[derive(Debug, Args)]
pub struct SourceArgs {
    /// Path to the dataset: `.json` (canonical format), `.csv` (one row per step), `.parquet`
    /// (the same table as Parquet) or `.npz` (d3rlpy/Minari arrays: observations, actions,
    /// rewards, terminals, timeouts).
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
    #[command(flatten)]
    pub columns: ColumnArgs,
}

/// The column mapping of a CSV or Parquet export. Giving any of these reads the file as an export:
/// columns not mapped are ignored, the step column need only increase within an episode, and
/// the end column may hold a done flag (1/0, true/false).
#[derive(Debug, Args, Default)]
pub struct ColumnArgs {
    /// Column of the episode id (default `episode`).
    #[arg(long)]
    pub episode_col: Option<String>,
    /// Column of the step index (default `step`).
    #[arg(long)]
    pub step_col: Option<String>,
    /// Column of the action (default `action`).
    #[arg(long)]
    pub action_col: Option<String>,
    /// Column of the reward (default `reward`).
    #[arg(long)]
    pub reward_col: Option<String>,
    /// Column of the logged behaviour probability of the step's action.
    #[arg(long)]
    pub propensity_col: Option<String>,
    /// Column saying how an episode ended: terminated/truncated or a done flag on its last row.
    #[arg(long)]
    pub end_col: Option<String>,
    /// Column of the discrete state index.
    #[arg(long)]
    pub state_col: Option<String>,
    /// Feature columns: a comma-separated list (`HR,SysBP,Lactate`), in that order, or one
    /// prefix ending in `*` (`'lab_*'`) for every column starting with it, in file order.
    #[arg(long, value_delimiter = ',')]
    pub feature_cols: Vec<String>,
}

impl ColumnArgs {
    /// The mapping, or `None` when no flag was given (the native format); `Err` for a usage
    /// error.
    fn mapping(&self) -> Result<Option<CsvColumns>, String> {
        let any_role = [
            &self.episode_col,
            &self.step_col,
            &self.action_col,
            &self.reward_col,
            &self.propensity_col,
            &self.end_col,
            &self.state_col,
        ]
        .iter()
        .any(|c| c.is_some());
        if !any_role && self.feature_cols.is_empty() {
            return Ok(None);
        }
        let features = match self.feature_cols.as_slice() {
            [] => FeatureColumns::Prefix("f".into()),
            [one] if one.ends_with('*') => {
                FeatureColumns::Prefix(one.trim_end_matches('*').to_owned())
            }
            list => {
                if let Some(bad) = list.iter().find(|c| c.is_empty() || c.contains('*')) {
                    return Err(format!(
                        "--feature-cols {bad:?}: give column names, or one prefix ending in *"
                    ));
                }
                FeatureColumns::List(list.to_vec())
            }
        };
        Ok(Some(CsvColumns {
            episode: self.episode_col.clone(),
            step: self.step_col.clone(),
            action: self.action_col.clone(),
            reward: self.reward_col.clone(),
            propensity: self.propensity_col.clone(),
            end: self.end_col.clone(),
            state: self.state_col.clone(),
            features,
        }))
    }
}

/// Arguments of `opesel dataset upload`.
#[derive(Debug, Args)]
pub struct UploadArgs {
    #[command(flatten)]
    pub source: SourceArgs,
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// Print the coordinator's dataset summary as JSON instead of the id.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `opesel dataset simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Behaviour policy: `uniform`, `epsilon-greedy:EPS` (e.g. epsilon-greedy:0.1) or
    /// `constant:ACTION`.
    #[arg(long, default_value = "uniform", value_parser = parse_behavior)]
    pub behavior: SimBehavior,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: u32,
    /// Seed of the reference RNG stream (the reference uses 1 for training, 2 for validation).
    #[arg(long)]
    pub seed: u32,
    /// Episodes of the stream to skip first (10000·r for replication r).
    #[arg(long, default_value_t = 0)]
    pub skip: u64,
    /// How episodes become steps.
    #[arg(long, value_enum, default_value = "native")]
    pub convention: ConventionArg,
    /// Longest wait, in seconds, for a simulation the coordinator runs as a job (too large
    /// to simulate at once); without it, wait until it is done or failed.
    #[arg(long)]
    pub timeout: Option<u64>,
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// Print the coordinator's dataset summary as JSON instead of the id.
    #[arg(long)]
    pub json: bool,
}

/// Data conventions (as in `opesel sim generate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConventionArg {
    /// Nothing dropped, terminal steps masked.
    Native,
    /// The reference study's conventions.
    #[value(name = "tang-wiens-2021")]
    TangWiens2021,
}

fn parse_behavior(s: &str) -> Result<SimBehavior, String> {
    let (name, arg) = match s.split_once(':') {
        Some((n, a)) => (n, Some(a)),
        None => (s, None),
    };
    match (name, arg) {
        ("uniform", None) => Ok(SimBehavior::Uniform),
        ("epsilon-greedy", Some(a)) => match a.parse::<f64>() {
            Ok(epsilon) if (0.0..=1.0).contains(&epsilon) => {
                Ok(SimBehavior::EpsilonGreedy { epsilon })
            }
            _ => Err(format!("epsilon {a:?} must be a number in [0, 1]")),
        },
        ("constant", Some(a)) => match a.parse::<u32>() {
            Ok(action) if action < 8 => Ok(SimBehavior::Constant { action }),
            _ => Err(format!("action {a:?} must be an integer in 0..8")),
        },
        _ => Err(format!(
            "{s:?} is not uniform, epsilon-greedy:EPS or constant:ACTION"
        )),
    }
}

/// Dataset file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// The canonical JSON format.
    Json,
    /// CSV, one row per step.
    Csv,
    /// NumPy `.npz` arrays in the d3rlpy/Minari layout.
    Npz,
    /// Parquet, read as the CSV table it holds (same columns, same mapping flags).
    Parquet,
}

/// Runs `opesel dataset`.
pub fn run(args: DatasetArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        DatasetCommand::Check(args) => check(args),
        DatasetCommand::Upload(args) => upload(args),
        DatasetCommand::Simulate(args) => simulate(args),
        DatasetCommand::Split(args) => split(args),
        DatasetCommand::States(args) => states(args),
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
        "npz" => Some(Format::Npz),
        "parquet" | "pq" => Some(Format::Parquet),
        _ => None,
    }
}

/// Reads and validates a dataset file; `Ok(Err(message))` is a usage error (exit 2).
fn load(source: &SourceArgs) -> anyhow::Result<Result<Dataset, String>> {
    let Some(format) = source.format.or_else(|| format_of(&source.file)) else {
        return Ok(Err(format!(
            "cannot tell the format of {}: name it .json, .csv, .parquet or .npz, or pass \
             --format",
            source.file.display()
        )));
    };
    let file = source.file.display();
    let columns = match source.columns.mapping() {
        Ok(c) => c,
        Err(message) => return Ok(Err(message)),
    };
    if columns.is_some() && !matches!(format, Format::Csv | Format::Parquet) {
        return Ok(Err(
            "the column flags (--episode-col, --feature-cols, …) are for CSV and Parquet files"
                .into(),
        ));
    }
    let dataset = match format {
        Format::Json => {
            if source.n_actions.is_some() || source.gamma.is_some() || source.n_states.is_some() {
                return Ok(Err(
                    "--n-actions, --gamma and --n-states are for CSV files: a JSON dataset \
                     declares them itself"
                        .into(),
                ));
            }
            let bytes = std::fs::read(&source.file)
                .map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
            Dataset::from_json_slice(&bytes).map_err(|e| anyhow::anyhow!("{file}: {e}"))?
        }
        Format::Csv => {
            let (Some(n_actions), Some(gamma)) = (source.n_actions, source.gamma) else {
                return Ok(Err("a CSV dataset needs --n-actions and --gamma".into()));
            };
            let reader = std::fs::File::open(&source.file)
                .map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
            let options = CsvOptions {
                n_actions,
                gamma,
                n_states: source.n_states,
            };
            match &columns {
                None => Dataset::from_csv_reader(reader, options),
                Some(columns) => Dataset::from_csv_reader_mapped(reader, options, columns),
            }
            .map_err(|e| anyhow::anyhow!("{file}: {e}"))?
        }
        Format::Parquet => {
            let (Some(n_actions), Some(gamma)) = (source.n_actions, source.gamma) else {
                return Ok(Err("a Parquet dataset needs --n-actions and --gamma".into()));
            };
            let options = CsvOptions {
                n_actions,
                gamma,
                n_states: source.n_states,
            };
            super::dataset_parquet::read(&source.file, options, columns.as_ref())
                .map_err(|message| anyhow::anyhow!(message))?
        }
        Format::Npz => {
            let (Some(n_actions), Some(gamma)) = (source.n_actions, source.gamma) else {
                return Ok(Err("an .npz dataset needs --n-actions and --gamma".into()));
            };
            if source.n_states.is_some() {
                return Ok(Err("--n-states is for CSV files with a state column".into()));
            }
            let reader = std::fs::File::open(&source.file)
                .map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
            let options = NpzOptions { n_actions, gamma };
            Dataset::from_npz_reader(std::io::BufReader::new(reader), options)
                .map_err(|e| anyhow::anyhow!("{file}: {e}"))?
        }
    };
    Ok(Ok(dataset))
}

fn check(args: CheckArgs) -> anyhow::Result<ExitCode> {
    let dataset = match load(&args.source)? {
        Ok(d) => d,
        Err(message) => return usage(&message),
    };
    let file = args.source.file.display();
    let terminated = dataset
        .episodes
        .iter()
        .filter(|e| e.end == EpisodeEnd::Terminated)
        .count();
    let episodes = dataset.episodes.len();
    let steps = dataset.n_steps();
    let transitions = dataset.transitions().len();
    let logged = dataset
        .episodes
        .iter()
        .flat_map(|e| &e.steps)
        .filter(|s| s.propensity.is_some())
        .count();
    if args.json {
        let mut summary = serde_json::json!({
            "episodes": episodes,
            "steps": steps,
            "transitions": transitions,
            "terminated": terminated,
            "truncated": episodes - terminated,
            "feature_dim": dataset.feature_dim,
            "n_actions": dataset.n_actions,
            "gamma": dataset.gamma,
            "n_states": dataset.n_states,
        });
        // Present only when the data has them, so plain summaries keep their shape.
        if !dataset.feature_names.is_empty() {
            summary["feature_names"] = serde_json::json!(dataset.feature_names);
        }
        if logged > 0 {
            summary["logged_propensities"] = serde_json::json!(logged);
        }
        println!("{summary}");
    } else {
        println!(
            "{file}: valid; {episodes} episodes ({terminated} terminated, {} truncated), \
             {steps} steps, {transitions} transitions, feature_dim {}, n_actions {}, gamma {}",
            episodes - terminated,
            dataset.feature_dim,
            dataset.n_actions,
            dataset.gamma
        );
        if !dataset.feature_names.is_empty() {
            println!("features: {}", dataset.feature_names.join(", "));
        }
        if logged > 0 {
            println!("logged propensities on {logged} steps");
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_info(info: &DatasetInfo, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(info)?);
    } else {
        // The id alone on stdout, so scripts can capture it; the summary on stderr.
        println!("{}", info.id);
        eprintln!(
            "dataset {}: {} episodes, {} steps{}",
            info.id,
            info.episodes,
            info.steps,
            if info.created {
                ""
            } else {
                " (already stored)"
            }
        );
    }
    Ok(())
}

fn block_on<T>(f: impl std::future::Future<Output = anyhow::Result<T>>) -> anyhow::Result<T> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(f)
}

fn upload(args: UploadArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let dataset = match load(&args.source)? {
        Ok(d) => d,
        Err(message) => return usage(&message),
    };
    let info = block_on(async { Ok(client.upload_dataset(dataset.to_json_vec()).await?) })?;
    print_info(&info, args.json)?;
    Ok(ExitCode::SUCCESS)
}

fn simulate(args: SimulateArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    if args.episodes == 0 {
        return usage("--episodes must be at least 1");
    }
    let request = SimulateRequest {
        behavior: args.behavior,
        episodes: args.episodes,
        seed: args.seed,
        skip: args.skip,
        convention: match args.convention {
            ConventionArg::Native => Convention::Native,
            ConventionArg::TangWiens2021 => Convention::TangWiens2021,
        },
    };
    let timeout = args.timeout.map(std::time::Duration::from_secs);
    // A large simulation runs as a job on a worker: say where it is on stderr while waiting,
    // so stdout stays the id (or the JSON) alone.
    let progress = |s: &opesel_protocol::simulations::Simulation| {
        eprintln!(
            "simulation {} {} (job {}, {} episodes on a worker)",
            s.id,
            crate::client::state_name(s.state),
            s.job_id,
            s.request.episodes
        );
    };
    let info = block_on(async { Ok(client.simulate_with(&request, timeout, progress).await?) })?;
    print_info(&info, args.json)?;
    Ok(ExitCode::SUCCESS)
}

fn split(args: SplitArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let id = match ArtifactHash::parse(&args.id) {
        Ok(id) => id,
        Err(e) => return usage(&format!("dataset id {:?}: {e}", args.id)),
    };
    if !(args.validation > 0.0 && args.validation < 1.0) {
        return usage("--validation must be a fraction in (0, 1)");
    }
    let (train, val) = block_on(async {
        let bytes = client.artifact(&id).await?;
        let dataset =
            Dataset::from_json_slice(&bytes).map_err(|e| anyhow::anyhow!("dataset {id}: {e}"))?;
        let (train, val) = dataset
            .split_episodes(args.validation, args.seed)
            .map_err(|e| anyhow::anyhow!("dataset {id}: {e}"))?;
        let train = client.upload_dataset(train.to_json_vec()).await?;
        let val = client.upload_dataset(val.to_json_vec()).await?;
        Ok((train, val))
    })?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "training": train,
                "validation": val,
            }))?
        );
    } else {
        println!("{}", train.id);
        println!("{}", val.id);
        eprintln!(
            "training {}: {} episodes; validation {}: {} episodes",
            train.id, train.episodes, val.id, val.episodes
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn states(args: StatesArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let id = match ArtifactHash::parse(&args.id) {
        Ok(id) => id,
        Err(e) => return usage(&format!("dataset id {:?}: {e}", args.id)),
    };
    let data = block_on(async {
        let bytes = client.artifact(&id).await?;
        Dataset::from_json_slice(&bytes).map_err(|e| anyhow::anyhow!("dataset {id}: {e}"))
    })?;
    use std::io::Write as _;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let names: Vec<String> = if data.feature_names.is_empty() {
        (0..data.feature_dim).map(|k| format!("f{k}")).collect()
    } else {
        data.feature_names.clone()
    };
    writeln!(out, "row,episode,step,action,{}", names.join(","))?;
    let mut row = 0usize;
    for e in &data.episodes {
        for (t, s) in e.steps.iter().enumerate() {
            let action = s.action.map(|a| a.to_string()).unwrap_or_default();
            let features: Vec<String> = s.features.iter().map(|v| v.to_string()).collect();
            writeln!(out, "{row},{},{t},{action},{}", e.id, features.join(","))?;
            row += 1;
        }
    }
    out.flush()?;
    Ok(ExitCode::SUCCESS)
}
