//! `opesel worker`: run a worker that pulls jobs from a coordinator until SIGTERM/SIGINT.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use opesel_protocol::jobs::JobKind;
use opesel_worker::kinds::OpeRunner;
use opesel_worker::{Worker, WorkerConfig};

/// Arguments of `opesel worker`.
#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// Base URL of the coordinator, e.g. http://127.0.0.1:8080.
    #[arg(long)]
    pub coordinator: String,
    /// Bearer token accepted by the coordinator.
    #[arg(long, env = "OPESEL_TOKEN", hide_env_values = true)]
    pub token: String,
    /// Jobs run at once [default: the number of cores].
    #[arg(long)]
    pub concurrency: Option<usize>,
    /// Job kinds to claim, comma-separated (e.g. fqe,wdr_fqe) [default: all].
    #[arg(long, value_delimiter = ',', value_parser = parse_kind)]
    pub kinds: Vec<JobKind>,
    /// Directory of the artifact cache and of results awaiting acknowledgement.
    #[arg(long, default_value = "opesel-worker-cache")]
    pub cache_dir: PathBuf,
    /// Name recorded with each attempt [default: host name and pid].
    #[arg(long)]
    pub worker_id: Option<String>,
    /// Seconds running jobs may take to finish after SIGTERM/SIGINT before they are released.
    #[arg(long, default_value_t = 30)]
    pub grace_seconds: u64,
    /// Megabytes of parsed datasets kept in memory for the next job (least recently used
    /// evicted first; 0 keeps none and reads the binary copy on disk each time).
    #[arg(long, value_name = "MB", default_value_t = opesel_worker::DEFAULT_DATASET_MEMORY_BYTES >> 20)]
    pub dataset_memory_mb: u64,
    /// Serve this worker's counters (and whether claiming is paused) at
    /// `http://ADDR/metrics`, e.g. 127.0.0.1:9101 [default: not served].
    #[arg(long, value_name = "ADDR")]
    pub metrics_listen: Option<std::net::SocketAddr>,
}

fn parse_kind(s: &str) -> Result<JobKind, String> {
    s.parse::<JobKind>()
}

/// Runs `opesel worker`.
pub fn run(args: WorkerArgs) -> anyhow::Result<ExitCode> {
    // Logs go to stderr; RUST_LOG overrides the default level. `try_init` keeps a subscriber
    // the binary may already have installed.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    if args.concurrency == Some(0) {
        eprintln!("error: --concurrency must be at least 1");
        return Ok(ExitCode::from(2));
    }
    let mut config = WorkerConfig::new(&args.coordinator, &args.token, args.cache_dir);
    if let Some(n) = args.concurrency {
        config.concurrency = n;
    }
    if let Some(id) = args.worker_id {
        config.worker_id = id;
    }
    config.kinds = args.kinds;
    config.dataset_memory_bytes = args.dataset_memory_mb.saturating_mul(1 << 20);
    config.shutdown_grace = Duration::from_secs(args.grace_seconds);

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        // Kernels run on the blocking pool; keep at least one spare thread for cache I/O.
        .max_blocking_threads(config.concurrency + 4)
        .build()
        .context("cannot start the async runtime")?;
    let worker = Worker::new(config, Arc::new(OpeRunner::new()))?;
    if let Some(addr) = args.metrics_listen {
        let listener = match runtime.block_on(tokio::net::TcpListener::bind(addr)) {
            Ok(listener) => listener,
            Err(err) => {
                eprintln!("error: --metrics-listen {addr}: cannot listen: {err}");
                return Ok(ExitCode::from(2));
            }
        };
        tracing::info!("metrics at http://{addr}/metrics");
        let stats = worker.stats();
        runtime.spawn(async move {
            if let Err(err) = opesel_worker::metrics::serve(listener, stats).await {
                tracing::error!(%err, "the metrics listener stopped");
            }
        });
    }
    let stats = runtime.block_on(worker.run(shutdown_signal()))?;
    tracing::info!(?stats, "worker stopped");
    Ok(ExitCode::SUCCESS)
}

/// Resolves on the first SIGTERM or SIGINT.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(err) = tokio::signal::ctrl_c().await {
            tracing::error!(%err, "cannot listen for SIGINT");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(err) => {
                tracing::error!(%err, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("SIGINT: shutting down"),
        () = terminate => tracing::info!("SIGTERM: shutting down"),
    }
}
