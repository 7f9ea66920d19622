//! `opesel policy upload`: a candidate policy trained elsewhere, checked before it is sent.
//!
//! The file is decoded in the declared format and, with `--dataset`, checked against that
//! dataset's features and actions (an ONNX model is run on every state of it), so a policy
//! that no worker could run is refused here with the file and the problem named, not
//! discovered by a job. The bytes are then stored with
//! `PUT /v1/artifacts/{sha256}` and the hash printed: that is the `policy` of an `uploaded`
//! candidate in a study spec.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use ope::dataset::Dataset;
use ope::onnx::{OnnxOutput, OnnxPolicy};
use ope::policy::ActionTable;
use opesel_protocol::ArtifactHash;

use crate::client::{Client, ConnectArgs};

/// Arguments of `opesel policy`.
#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[command(subcommand)]
    pub command: PolicyCommand,
}

/// The `opesel policy` subcommands.
#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Check a policy file and upload it; prints its artifact hash.
    Upload(UploadArgs),
}

/// Policy file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyFormat {
    /// opesel's own Q-network bytes (`ope::nn`, see the README's "Your own data"): features
    /// in, one Q-value per action out; the policy is the greedy action.
    Opesel,
    /// Action probabilities, one row per step of `--dataset` in the order `opesel dataset
    /// states` lists: CSV with columns p0..p{A-1} (and optional episode, step columns, which
    /// are checked) or `.npy` (n_rows × n_actions, f32 or f64). Needs `--dataset`.
    ActionTable,
    /// An ONNX model from float32 features (batch, d) to what `--output` says (a d3rlpy
    /// `save_policy("policy.onnx")` export is `--output action`). Stored with that declaration.
    Onnx,
}

/// What an ONNX model's output is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnnxOutputArg {
    /// Q-values (batch, n_actions): the greedy action is the policy.
    Q,
    /// Logits (batch, n_actions): the policy is their softmax (stochastic).
    Logits,
    /// Probabilities (batch, n_actions), rows summing to 1 (stochastic).
    Probs,
    /// The action taken, (batch,) or (batch, 1), an integer in 0..n_actions.
    Action,
}

impl From<OnnxOutputArg> for OnnxOutput {
    fn from(a: OnnxOutputArg) -> Self {
        match a {
            OnnxOutputArg::Q => OnnxOutput::Q,
            OnnxOutputArg::Logits => OnnxOutput::Logits,
            OnnxOutputArg::Probs => OnnxOutput::Probs,
            OnnxOutputArg::Action => OnnxOutput::Action,
        }
    }
}

/// Arguments of `opesel policy upload`.
#[derive(Debug, Args)]
pub struct UploadArgs {
    /// The policy file.
    pub file: PathBuf,
    /// Its format.
    #[arg(long, value_enum)]
    pub format: PolicyFormat,
    /// With `--format onnx`: what the model's output is (required).
    #[arg(long, value_enum)]
    pub output: Option<OnnxOutputArg>,
    /// A stored dataset the policy must fit (feature count and action count; an ONNX model is
    /// also run on every state of it).
    #[arg(long)]
    pub dataset: Option<String>,
    /// The candidate's label; prints the spec entry `{"name": …, "policy": …}` on stderr.
    #[arg(long)]
    pub name: Option<String>,
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Runs `opesel policy`.
pub fn run(args: PolicyArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        PolicyCommand::Upload(args) => upload(args),
    }
}

fn usage(message: &str) -> anyhow::Result<ExitCode> {
    eprintln!("error: {message}");
    Ok(ExitCode::from(2))
}

/// Inputs and outputs of a decoded policy (features 0 for an action table; for an ONNX model
/// `actions` is its output width, 1 for an action).
struct PolicyShape {
    features: usize,
    actions: usize,
    onnx: Option<OnnxOutput>,
}

fn decode(format: PolicyFormat, bytes: &[u8]) -> Result<PolicyShape, String> {
    match format {
        PolicyFormat::Opesel => {
            let net = ope::nn::Mlp::from_bytes(bytes)
                .map_err(|e| format!("not an opesel network: {e}"))?;
            Ok(PolicyShape {
                features: net.shape().inputs,
                actions: net.shape().outputs,
                onnx: None,
            })
        }
        PolicyFormat::ActionTable => Err("an action table is read with its dataset".into()),
        PolicyFormat::Onnx => Err("an ONNX model is read with its output".into()),
    }
}

/// An action table file (CSV or `.npy`, by extension) read and checked against `data`'s
/// steps, as the canonical artifact.
fn action_table(path: &Path, bytes: &[u8], data: &Dataset) -> Result<ActionTable, String> {
    let npy = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let (n_actions, probs, ids) = if npy {
        let file = npyz::NpyFile::new(bytes).map_err(|e| format!("not a .npy array: {e}"))?;
        let shape = file.shape().to_vec();
        let [rows, cols] = shape[..] else {
            return Err(format!("shape {shape:?}, expected (n_rows, n_actions)"));
        };
        let probs: Vec<f64> = match file.dtype() {
            npyz::DType::Plain(t)
                if t.type_char() == npyz::TypeChar::Float && t.size_field() == 8 =>
            {
                file.into_vec::<f64>().map_err(|e| e.to_string())?
            }
            npyz::DType::Plain(t)
                if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 =>
            {
                file.into_vec::<f32>()
                    .map_err(|e| e.to_string())?
                    .into_iter()
                    .map(f64::from)
                    .collect()
            }
            other => {
                return Err(format!(
                    "dtype {}, expected float32 or float64",
                    other.descr()
                ))
            }
        };
        if probs.len() as u64 != rows * cols {
            return Err(format!("{} values for shape {shape:?}", probs.len()));
        }
        (cols as usize, probs, None)
    } else {
        let text = std::str::from_utf8(bytes).map_err(|_| "not UTF-8 text".to_owned())?;
        read_table_csv(text)?
    };
    if n_actions != data.n_actions {
        return Err(format!(
            "{n_actions} action columns, the dataset has {} actions",
            data.n_actions
        ));
    }
    let rows = probs.len() / n_actions.max(1);
    if rows != data.n_steps() {
        return Err(format!(
            "{rows} rows, the dataset has {} steps (one row per step, in the order `opesel \
             dataset states` lists)",
            data.n_steps()
        ));
    }
    if let Some(ids) = ids {
        let order = data
            .episodes
            .iter()
            .flat_map(|e| (0..e.steps.len() as u64).map(move |t| (e.id, t)));
        for (r, (got, want)) in ids.iter().zip(order).enumerate() {
            if *got != want {
                return Err(format!(
                    "line {}: episode {}, step {} where the dataset has episode {}, step {}",
                    r + 2,
                    got.0,
                    got.1,
                    want.0,
                    want.1
                ));
            }
        }
    }
    ActionTable::new(n_actions, probs).map_err(|e| e.replacen("row ", "table row ", 1))
}

/// `(n_actions, probabilities, (episode, step) of each row when those columns exist)`.
type TableCsv = (usize, Vec<f64>, Option<Vec<(u64, u64)>>);

fn read_table_csv(text: &str) -> Result<TableCsv, String> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err("empty file: a header p0,p1,… is required".into());
    };
    let names: Vec<&str> = header
        .trim_start_matches('\u{feff}')
        .split(',')
        .map(str::trim)
        .collect();
    let mut p_cols = Vec::new();
    for k in 0.. {
        match names.iter().position(|n| *n == format!("p{k}")) {
            Some(pos) => p_cols.push(pos),
            None => break,
        }
    }
    if p_cols.is_empty() {
        return Err("no columns p0, p1, …".into());
    }
    let col = |name: &str| names.iter().position(|n| *n == name);
    let (episode, step) = (col("episode"), col("step"));
    if episode.is_some() != step.is_some() {
        return Err("give both episode and step columns, or neither".into());
    }
    let mut probs = Vec::new();
    let mut ids = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(format!(
                "line {}: {} fields, the header has {}",
                i + 1,
                fields.len(),
                names.len()
            ));
        }
        for (k, &pos) in p_cols.iter().enumerate() {
            let v: f64 = fields[pos].parse().map_err(|_| {
                format!(
                    "line {}, column p{k}: {:?} is not a number",
                    i + 1,
                    fields[pos]
                )
            })?;
            probs.push(v);
        }
        if let (Some(e), Some(s)) = (episode, step) {
            let int = |pos: usize, name: &str| {
                fields[pos].parse::<u64>().map_err(|_| {
                    format!(
                        "line {}, column {name}: {:?} is not an integer",
                        i + 1,
                        fields[pos]
                    )
                })
            };
            ids.push((int(e, "episode")?, int(s, "step")?));
        }
    }
    Ok((p_cols.len(), probs, episode.map(|_| ids)))
}

fn upload(args: UploadArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let dataset = match args.dataset.as_deref().map(ArtifactHash::parse).transpose() {
        Ok(d) => d,
        Err(e) => return usage(&format!("--dataset: {e}")),
    };
    let file = args.file.display();
    let bytes =
        std::fs::read(&args.file).map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
    if args.format == PolicyFormat::ActionTable && dataset.is_none() {
        return usage("an action table needs --dataset: its rows are that dataset's steps");
    }
    let onnx_output =
        match (args.format, args.output) {
            (PolicyFormat::Onnx, Some(o)) => Some(OnnxOutput::from(o)),
            (PolicyFormat::Onnx, None) => return usage(
                "an ONNX model needs --output q|logits|probs|action (a d3rlpy save_policy export \
                 is `action`)",
            ),
            (_, Some(_)) => return usage("--output is for --format onnx"),
            (_, None) => None,
        };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let (bytes, shape) = match (&dataset, onnx_output) {
        (_, Some(output)) => {
            let model = OnnxPolicy::from_model(&bytes, output)
                .map_err(|e| anyhow::anyhow!("{file}: not a usable ONNX policy: {e}"))?;
            if let Some(id) = &dataset {
                let data = runtime.block_on(async {
                    let raw = client.artifact(id).await?;
                    Dataset::from_json_slice(&raw).map_err(|e| anyhow::anyhow!("dataset {id}: {e}"))
                })?;
                model
                    .check_on(&data)
                    .map_err(|e| anyhow::anyhow!("{file}: does not fit dataset {id}: {e}"))?;
            }
            let shape = PolicyShape {
                features: model.inputs(),
                actions: model.width(),
                onnx: Some(output),
            };
            (ope::onnx::artifact(output, &bytes), shape)
        }
        _ => match (&dataset, args.format) {
            (Some(id), PolicyFormat::ActionTable) => {
                let data = runtime.block_on(async {
                    let raw = client.artifact(id).await?;
                    Dataset::from_json_slice(&raw).map_err(|e| anyhow::anyhow!("dataset {id}: {e}"))
                })?;
                let table = action_table(&args.file, &bytes, &data)
                    .map_err(|m| anyhow::anyhow!("{file}: {m}"))?;
                let shape = PolicyShape {
                    features: 0,
                    actions: table.n_actions,
                    onnx: None,
                };
                (table.to_bytes(), shape)
            }
            _ => {
                let shape =
                    decode(args.format, &bytes).map_err(|m| anyhow::anyhow!("{file}: {m}"))?;
                (bytes, shape)
            }
        },
    };
    let info = runtime.block_on(async {
        if let Some(id) = dataset
            .as_ref()
            .filter(|_| shape.features > 0 && shape.onnx.is_none())
        {
            let d = client.dataset(id).await?;
            if shape.features != d.feature_dim as usize || shape.actions != d.n_actions as usize {
                anyhow::bail!(
                    "{file}: the policy maps {} features to {} actions, dataset {id} has {} \
                         features and {} actions",
                    shape.features,
                    shape.actions,
                    d.feature_dim,
                    d.n_actions
                );
            }
        }
        Ok(client.put_artifact(bytes).await?)
    })?;
    println!("{}", info.sha256);
    match &args.name {
        Some(name) => eprintln!(
            "{}",
            serde_json::json!({"name": name, "policy": info.sha256})
        ),
        None if shape.onnx.is_some() => eprintln!(
            "ONNX policy {}: {} features → {} ({}), {} bytes{}",
            info.sha256,
            shape.features,
            match shape.onnx {
                Some(OnnxOutput::Action) => "an action".to_owned(),
                Some(o) => format!("{} {}", shape.actions, o.name()),
                None => String::new(),
            },
            if shape.onnx.is_some_and(OnnxOutput::is_stochastic) {
                "stochastic"
            } else {
                "greedy"
            },
            info.bytes,
            if info.created {
                ""
            } else {
                " (already stored)"
            }
        ),
        None if shape.features == 0 => eprintln!(
            "action table {}: {} actions, {} bytes{}",
            info.sha256,
            shape.actions,
            info.bytes,
            if info.created {
                ""
            } else {
                " (already stored)"
            }
        ),
        None => eprintln!(
            "policy {}: {} features → {} actions, {} bytes{}",
            info.sha256,
            shape.features,
            shape.actions,
            info.bytes,
            if info.created {
                ""
            } else {
                " (already stored)"
            }
        ),
    }
    Ok(ExitCode::SUCCESS)
}
