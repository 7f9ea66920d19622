//! `opesel study ...`: submit, follow, report on and cancel studies on a running coordinator.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use opesel_protocol::jobs::JobState;
use opesel_protocol::studies::{Stage, StudySpec, StudyState, StudyStatus};
use opesel_protocol::{Approximator, StudyId};

use crate::client::{Client, ConnectArgs};
use crate::presets::Scale;
use crate::report;

/// Arguments of `opesel study`.
#[derive(Debug, Args)]
pub struct StudyArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    #[command(subcommand)]
    pub command: StudyCommand,
}

/// The `opesel study` subcommands.
#[derive(Debug, Subcommand)]
pub enum StudyCommand {
    /// Submit a study spec (JSON file) or a built-in preset; prints the study id.
    Submit(SubmitArgs),
    /// Follow a study's progress (a bar per stage) until it finishes; exit 1 unless it completed.
    Watch(WatchArgs),
    /// Print a study's report (text, or --json), optionally writing its SVG figures.
    Report(ReportArgs),
    /// Cancel a study: its pending and running jobs are cancelled.
    Cancel(IdArgs),
    /// Run a failed study's dead and cancelled jobs again (what completed is kept); prints the
    /// study's new state. The coordinator refuses (409) a study that did not fail.
    Retry(IdArgs),
    /// List the coordinator's studies, newest first.
    List,
}

/// Built-in studies.
// The variant names are the CLI's preset names (`sepsis-paper`, …).
#[allow(clippy::enum_variant_names)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// The paper's sepsis study at its own sizes (neural grid, 10,000 + 10,000 episodes).
    SepsisPaper,
    /// The same study shape at the demo's reduced sizes (narrower layers, 5,000 + 5,000
    /// episodes, warm-started fits on merged rows, FQE on every candidate too).
    SepsisDemo,
    /// The demo's sizes with tabular candidates and estimators.
    SepsisDemoTabular,
}

/// Arguments of `opesel study submit`.
#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// A study spec as JSON (see `opesel_protocol::studies::StudySpec`).
    #[arg(required_unless_present = "preset", conflicts_with = "preset")]
    pub file: Option<PathBuf>,
    /// Submit a built-in study instead; its datasets are simulated on the coordinator first.
    #[arg(long, value_enum)]
    pub preset: Option<Preset>,
    /// Replication of the preset's data (seed blocks as in the reference study).
    #[arg(long, default_value_t = 0, requires = "preset")]
    pub run: u32,
    /// Follow the study after submitting it (as `study watch`).
    #[arg(long)]
    pub watch: bool,
}

/// Arguments naming one study.
#[derive(Debug, Args)]
pub struct IdArgs {
    /// The study id (a UUID).
    pub id: String,
}

/// Arguments of `opesel study watch`.
#[derive(Debug, Args)]
pub struct WatchArgs {
    /// The study id (a UUID).
    pub id: String,
    /// Give up after this many seconds (exit 1) [default: wait until the study finishes].
    #[arg(long)]
    pub timeout: Option<u64>,
}

/// Arguments of `opesel study report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The study id (a UUID).
    pub id: String,
    /// Print the report as JSON (the coordinator's `StudyReport`) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write the figures (scores_vs_truth.svg, regret_vs_alpha.svg, cost_vs_alpha.svg) here.
    #[arg(long, value_name = "DIR")]
    pub svg: Option<PathBuf>,
}

fn usage(message: &str) -> anyhow::Result<ExitCode> {
    eprintln!("error: {message}");
    Ok(ExitCode::from(2))
}

fn parse_id(s: &str) -> Result<StudyId, String> {
    s.trim()
        .parse::<StudyId>()
        .map_err(|_| format!("{s:?} is not a study id (a UUID)"))
}

/// Runs `opesel study`.
pub fn run(args: StudyArgs) -> anyhow::Result<ExitCode> {
    let client = match Client::new(&args.connect) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        match args.command {
            StudyCommand::Submit(a) => submit(&client, a).await,
            StudyCommand::Watch(a) => {
                let id = match parse_id(&a.id) {
                    Ok(id) => id,
                    Err(e) => return usage(&e),
                };
                let timeout = a.timeout.map(Duration::from_secs);
                let status = watch(&client, id, timeout).await?;
                Ok(exit_for(&status))
            }
            StudyCommand::Report(a) => {
                let id = match parse_id(&a.id) {
                    Ok(id) => id,
                    Err(e) => return usage(&e),
                };
                report_cmd(&client, id, a.json, a.svg.as_deref()).await
            }
            StudyCommand::Cancel(a) => {
                let id = match parse_id(&a.id) {
                    Ok(id) => id,
                    Err(e) => return usage(&e),
                };
                let status = client.cancel(id).await?;
                println!("study {}: {}", status.id, state_name(status.state));
                Ok(ExitCode::SUCCESS)
            }
            StudyCommand::Retry(a) => {
                let id = match parse_id(&a.id) {
                    Ok(id) => id,
                    Err(e) => return usage(&e),
                };
                let status = client.retry(id).await?;
                println!("study {}: {}", status.id, state_name(status.state));
                Ok(ExitCode::SUCCESS)
            }
            StudyCommand::List => {
                let list = client.list().await?;
                for s in list.studies {
                    println!(
                        "{}  {:<9}  {:>4} candidates  {}",
                        s.id,
                        state_name(s.state),
                        s.candidates,
                        s.name.unwrap_or_default()
                    );
                }
                Ok(ExitCode::SUCCESS)
            }
        }
    })
}

/// The state's wire name.
pub fn state_name(s: StudyState) -> &'static str {
    match s {
        StudyState::Running => "running",
        StudyState::Completed => "completed",
        StudyState::Failed => "failed",
        StudyState::Cancelled => "cancelled",
    }
}

fn exit_for(status: &StudyStatus) -> ExitCode {
    if status.state == StudyState::Completed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Reads a study spec file, with the file and the serde path of a bad field in the message.
fn read_spec(path: &Path) -> anyhow::Result<StudySpec> {
    let file = path.display();
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("cannot read {file}: {e}"))?;
    serde_json::from_slice(&bytes).map_err(|e| anyhow::anyhow!("{file}: not a study spec: {e}"))
}

/// Simulates a preset's datasets on the coordinator and builds its spec.
pub async fn preset_spec(
    client: &Client,
    scale: Scale,
    approximator: Approximator,
    run: u32,
) -> anyhow::Result<StudySpec> {
    let (train, val) = scale.datasets(run);
    let train = client.simulate(&train).await?;
    let val = client.simulate(&val).await?;
    Ok(scale.spec(approximator, train.id, val.id, run as u64))
}

async fn submit(client: &Client, args: SubmitArgs) -> anyhow::Result<ExitCode> {
    let spec = match (&args.file, args.preset) {
        (Some(path), _) => read_spec(path)?,
        (None, Some(preset)) => {
            let (scale, approximator) = match preset {
                Preset::SepsisPaper => (Scale::Paper, Approximator::Neural),
                Preset::SepsisDemo => (Scale::Demo, Approximator::Neural),
                Preset::SepsisDemoTabular => (Scale::Demo, Approximator::Tabular),
            };
            eprintln!("{}", scale.describe(approximator));
            preset_spec(client, scale, approximator, args.run).await?
        }
        (None, None) => return usage("give a spec FILE or --preset"),
    };
    let status = client.submit(&spec).await?;
    // The id alone on stdout, so scripts can capture it.
    println!("{}", status.id);
    if args.watch {
        let status = watch(client, status.id, None).await?;
        return Ok(exit_for(&status));
    }
    Ok(ExitCode::SUCCESS)
}

const STAGES: [(Stage, &str); 6] = [
    (Stage::Train, "train candidates"),
    (Stage::Aux, "auxiliary models"),
    (Stage::Stage1, "stage 1"),
    (Stage::Stage2, "stage 2"),
    (Stage::Extra, "extra estimators"),
    (Stage::Truth, "ground truth"),
];

/// Jobs of a stage that will not change again.
fn finished(by_state: &std::collections::BTreeMap<JobState, u32>) -> u32 {
    by_state
        .iter()
        .filter(|(s, _)| s.is_terminal())
        .map(|(_, n)| n)
        .sum()
}

/// Polls the study and draws one progress bar per stage (jobs finished / planned, ETA) until
/// the study leaves `running`; returns its last status. Bars draw on stderr when it is a
/// terminal; otherwise one line per change of the counts is printed there instead.
pub async fn watch(
    client: &Client,
    id: StudyId,
    timeout: Option<Duration>,
) -> anyhow::Result<StudyStatus> {
    let start = Instant::now();
    let interactive = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let multi = MultiProgress::with_draw_target(if interactive {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    });
    let style =
        ProgressStyle::with_template("{prefix:>17} [{bar:32}] {pos:>4}/{len:<4} {msg} ETA {eta}")
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar());
    let mut bars: Vec<(Stage, ProgressBar)> = Vec::new();
    let mut last_line = String::new();
    loop {
        let status = client.status(id).await?;
        for sp in &status.stages {
            let bar = match bars.iter().find(|(s, _)| *s == sp.stage) {
                Some((_, b)) => b.clone(),
                None => {
                    let name = STAGES
                        .iter()
                        .find(|(s, _)| *s == sp.stage)
                        .map_or("jobs", |(_, n)| n);
                    let b = multi.add(ProgressBar::new(sp.total as u64));
                    b.set_style(style.clone());
                    b.set_prefix(name);
                    bars.push((sp.stage, b.clone()));
                    b
                }
            };
            bar.set_length(sp.total as u64);
            bar.set_position(finished(&sp.by_state) as u64);
            let running = sp.by_state.get(&JobState::Running).copied().unwrap_or(0);
            let retry = sp.by_state.get(&JobState::Retryable).copied().unwrap_or(0);
            let mut msg = format!("{running} running");
            if retry > 0 {
                msg.push_str(&format!(", {retry} retrying"));
            }
            bar.set_message(msg);
        }
        if !interactive {
            let line: Vec<String> = status
                .stages
                .iter()
                .map(|sp| {
                    let name = STAGES
                        .iter()
                        .find(|(s, _)| *s == sp.stage)
                        .map_or("jobs", |(_, n)| n);
                    format!("{name} {}/{}", finished(&sp.by_state), sp.total)
                })
                .collect();
            let line = line.join(", ");
            if line != last_line {
                eprintln!("study {id}: {line}");
                last_line = line;
            }
        }
        if status.state != StudyState::Running {
            for (_, b) in &bars {
                b.finish();
            }
            let secs = start.elapsed().as_secs_f64();
            match &status.error {
                Some(e) => eprintln!(
                    "study {id} {} after {secs:.1} s: {e}",
                    state_name(status.state)
                ),
                None => eprintln!("study {id} {} after {secs:.1} s", state_name(status.state)),
            }
            return Ok(status);
        }
        if let Some(t) = timeout {
            if start.elapsed() >= t {
                for (_, b) in &bars {
                    b.abandon();
                }
                anyhow::bail!(
                    "study {id} still running after {} s (--timeout)",
                    t.as_secs()
                );
            }
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// Writes the report's figures into `dir` (created if missing); returns the written paths.
pub fn write_figures(
    report: &opesel_protocol::studies::StudyReport,
    stage2: opesel_protocol::studies::Stage2,
    dir: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    for fig in report::svg::figures(report, report::curves::stage2_estimator(stage2)) {
        let path = dir.join(fig.file_name);
        std::fs::write(&path, fig.svg)
            .with_context(|| format!("cannot write {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

async fn report_cmd(
    client: &Client,
    id: StudyId,
    json: bool,
    svg: Option<&Path>,
) -> anyhow::Result<ExitCode> {
    let status = client.status(id).await?;
    let rep = client.report(id).await?;
    let stage2 = status.spec.selection.stage2;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!(
            "{}",
            report::text::render(&rep, report::curves::stage2_estimator(stage2))
        );
    }
    if let Some(dir) = svg {
        for path in write_figures(&rep, stage2, dir)? {
            eprintln!("wrote {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
