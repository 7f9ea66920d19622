//! `opesel policy upload`: a candidate policy trained elsewhere, checked before it is sent.
//!
//! The file is decoded in the declared format and, with `--dataset`, checked against that
//! dataset's features and actions, so a policy that no worker could run is refused here with
//! the file and the problem named, not discovered by a job. The bytes are then stored with
//! `PUT /v1/artifacts/{sha256}` and the hash printed: that is the `policy` of an `uploaded`
//! candidate in a study spec.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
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
}

/// Arguments of `opesel policy upload`.
#[derive(Debug, Args)]
pub struct UploadArgs {
    /// The policy file.
    pub file: PathBuf,
    /// Its format.
    #[arg(long, value_enum)]
    pub format: PolicyFormat,
    /// A stored dataset the policy must fit (feature count and action count).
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

/// Inputs and outputs of a decoded policy.
struct PolicyShape {
    features: usize,
    actions: usize,
}

fn decode(format: PolicyFormat, bytes: &[u8]) -> Result<PolicyShape, String> {
    match format {
        PolicyFormat::Opesel => {
            let net = ope::nn::Mlp::from_bytes(bytes)
                .map_err(|e| format!("not an opesel network: {e}"))?;
            Ok(PolicyShape {
                features: net.shape().inputs,
                actions: net.shape().outputs,
            })
        }
    }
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
    let shape = decode(args.format, &bytes).map_err(|m| anyhow::anyhow!("{file}: {m}"))?;
    let info = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(async {
            if let Some(id) = &dataset {
                let d = client.dataset(id).await?;
                if shape.features != d.feature_dim as usize || shape.actions != d.n_actions as usize
                {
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
