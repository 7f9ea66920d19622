//! `opesel demo`: the whole service on one machine, in one process — a coordinator on a SQLite
//! file in a directory it prints, local workers talking to it over real HTTP on loopback —
//! running the paper's sepsis study from simulated data to the printed report and figures.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use opesel_protocol::studies::StudyState;
use opesel_protocol::Approximator;
use opesel_server::Config;
use opesel_worker::kinds::OpeRunner;
use opesel_worker::{Worker, WorkerConfig};
use tokio::sync::watch;

use super::study::{preset_spec, watch as watch_study, write_figures};
use crate::client::Client;
use crate::presets::Scale;
use crate::report;

/// Arguments of `opesel demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Directory of the coordinator's database, the report and the figures (created).
    #[arg(long, default_value = "opesel-demo")]
    pub dir: PathBuf,
    /// Local workers to start.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Jobs each worker runs at once [default: cores / workers, at least 1].
    #[arg(long)]
    pub concurrency: Option<usize>,
    /// Study size: `demo` (reduced, minutes) or `paper` (the paper's sizes, hours of CPU).
    #[arg(long, value_enum, default_value = "demo")]
    pub scale: Scale,
    /// Candidates and estimators: the paper's neural networks, or tables over the
    /// simulator's discrete states (seconds).
    #[arg(long, value_enum, default_value = "neural")]
    pub approximator: DemoApproximator,
    /// Replication of the simulated data (the reference's seed blocks).
    #[arg(long, default_value_t = 0)]
    pub run: u32,
    /// After the report, keep the coordinator (and its dashboard) up until Ctrl-C.
    #[arg(long)]
    pub serve: bool,
}

/// The approximator of the demo's study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemoApproximator {
    /// Neural FQI candidates, neural π̂_b and FQE (the paper's study).
    Neural,
    /// Tabular FQI candidates and tabular estimators.
    Tabular,
}

impl From<DemoApproximator> for Approximator {
    fn from(a: DemoApproximator) -> Self {
        match a {
            DemoApproximator::Neural => Approximator::Neural,
            DemoApproximator::Tabular => Approximator::Tabular,
        }
    }
}

fn usage(message: &str) -> anyhow::Result<ExitCode> {
    eprintln!("error: {message}");
    Ok(ExitCode::from(2))
}

/// A token nobody else knows: the coordinator listens on loopback only, but other local
/// users could still reach it.
fn fresh_token() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0),
    );
    h.write_u32(std::process::id());
    let a = h.finish();
    h.write_u64(a);
    format!("demo-{a:016x}{:016x}", h.finish())
}

/// Writes the demo's token where only this user can read it (the dashboard's sign-in asks
/// for it; it is never printed).
fn write_token(dir: &std::path::Path, token: &str) -> anyhow::Result<PathBuf> {
    let path = dir.join("dashboard-token");
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut file = options
        .open(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    std::io::Write::write_all(&mut file, format!("{token}\n").as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

/// Runs `opesel demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<ExitCode> {
    if args.workers == 0 {
        return usage("--workers must be at least 1");
    }
    if args.concurrency == Some(0) {
        return usage("--concurrency must be at least 1");
    }
    // Coordinator and worker logs only when asked for (RUST_LOG); the demo prints its own.
    if let Ok(filter) = tracing_subscriber::EnvFilter::try_from_default_env() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .try_init();
    }
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("cannot create {}", args.dir.display()))?;
    let dir = args.dir.canonicalize().unwrap_or(args.dir.clone());
    let db = dir.join("opesel.db");
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let concurrency = args
        .concurrency
        .unwrap_or_else(|| (cores / args.workers).max(1));

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .max_blocking_threads(args.workers * concurrency + 8)
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let started = Instant::now();
        let approximator = Approximator::from(args.approximator);
        println!("opesel demo: {}", args.scale.describe(approximator));
        println!("directory: {} (database opesel.db)", dir.display());

        let token = fresh_token();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .context("cannot listen on loopback")?;
        let url = format!("http://{}", listener.local_addr()?);
        let config = Config {
            tokens: vec![token.clone()],
            ..Config::default()
        };
        let (stop_tx, stop_rx) = watch::channel(false);
        let shutdown = |mut rx: watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|stop| *stop).await;
        };
        let server = {
            let db = db.clone();
            let stop = shutdown(stop_rx.clone());
            tokio::spawn(async move { opesel_server::serve(&db, config, listener, stop).await })
        };
        println!(
            "coordinator: {url}; {} workers × {concurrency} jobs",
            args.workers
        );
        let token_file = write_token(&dir, &token)?;
        println!(
            "dashboard: {url}/ (sign in with the token in {})",
            token_file.display()
        );

        let mut workers = Vec::new();
        for i in 0..args.workers {
            let mut wc = WorkerConfig::new(&url, &token, dir.join(format!("worker-{i}-cache")));
            wc.concurrency = concurrency;
            wc.worker_id = format!("demo-worker-{i}");
            let worker = Worker::new(wc, Arc::new(OpeRunner::new()))?;
            let stop = shutdown(stop_rx.clone());
            workers.push(tokio::spawn(async move { worker.run(stop).await }));
        }

        let outcome = drive(&url, &token, args.scale, approximator, args.run, &dir).await;
        if args.serve && outcome.is_ok() {
            println!("serving the dashboard at {url}/ until Ctrl-C");
            let _ = tokio::signal::ctrl_c().await;
        }
        let _ = stop_tx.send(true);
        for w in workers {
            match w.await {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => eprintln!("warning: a worker stopped with an error: {e}"),
                Err(e) => eprintln!("warning: a worker task failed: {e}"),
            }
        }
        match server.await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("warning: the coordinator stopped with an error: {e}"),
            Err(e) => eprintln!("warning: the coordinator task failed: {e}"),
        }
        let state = outcome?;
        println!(
            "demo finished in {:.1} s; database, report.json and figures in {}",
            started.elapsed().as_secs_f64(),
            dir.display()
        );
        Ok(if state == StudyState::Completed {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        })
    })
}

/// Simulates the data, submits the study, follows it and writes its report.
async fn drive(
    url: &str,
    token: &str,
    scale: Scale,
    approximator: Approximator,
    run: u32,
    dir: &std::path::Path,
) -> anyhow::Result<StudyState> {
    let client = Client::with_token(url, token)?;
    // The coordinator may still be opening its database: wait for it briefly.
    let t0 = Instant::now();
    let spec = loop {
        match preset_spec(&client, scale, approximator, run).await {
            Ok(spec) => break spec,
            Err(e) if t0.elapsed() < Duration::from_secs(10) => {
                tracing::debug!(%e, "coordinator not ready yet");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => return Err(e),
        }
    };
    let stage2 = spec.selection.stage2;
    let status = client.submit(&spec).await?;
    println!(
        "study {} submitted: {} candidates",
        status.id, status.candidates
    );
    let status = watch_study(&client, status.id, None).await?;
    let rep = client.report(status.id).await?;
    println!();
    print!(
        "{}",
        report::text::render(&rep, report::curves::stage2_estimator(stage2))
    );
    let json_path = dir.join("report.json");
    std::fs::write(&json_path, serde_json::to_vec_pretty(&rep)?)
        .with_context(|| format!("cannot write {}", json_path.display()))?;
    println!();
    println!("wrote {}", json_path.display());
    for path in write_figures(&rep, stage2, dir)? {
        println!("wrote {}", path.display());
    }
    if let Some(e) = &status.error {
        eprintln!("error: study {}: {e}", status.id);
    }
    Ok(status.state)
}
