//! `opesel server`: run the coordinator on a SQLite file until SIGTERM/SIGINT.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use opesel_server::Config;

/// Arguments of `opesel server`.
#[derive(Debug, Args)]
pub struct ServerArgs {
    /// SQLite database file (created with its schema if missing).
    #[arg(long)]
    pub db: PathBuf,
    /// Address to listen on, e.g. 127.0.0.1:8080 (port 0 picks a free port, printed at start).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: String,
    /// Accepted bearer token; repeat to accept several (rotation). Falls back to the
    /// comma-separated OPESEL_TOKENS environment variable.
    #[arg(long = "token")]
    pub tokens: Vec<String>,
    /// Lease duration in milliseconds; workers must heartbeat within it.
    #[arg(long, default_value_t = 60_000)]
    pub lease_ttl_ms: i64,
    /// Attempts per job before it is dead (unless a study says otherwise).
    #[arg(long, default_value_t = 3)]
    pub max_attempts: u32,
    /// After a start, wait this long before reclaiming expired leases.
    #[arg(long, default_value_t = 60_000)]
    pub startup_grace_ms: i64,
    /// On SIGTERM/SIGINT, how long to keep serving workers' heartbeats and results (claims
    /// are refused with 503) while jobs are still running, before closing.
    #[arg(long, default_value_t = 10_000)]
    pub drain_timeout_ms: u64,
    /// Largest dataset or artifact upload, in MiB.
    #[arg(long, default_value_t = 1024)]
    pub max_upload_mib: usize,
    /// Nice steps the request threads run below the database writer, which is the serial
    /// path every write takes (0 runs them at the same priority).
    #[arg(long, default_value_t = opesel_server::runtime::DEFAULT_REQUEST_THREAD_NICE,
          value_parser = clap::value_parser!(i32).range(0..=19))]
    pub request_thread_nice: i32,
}

/// Runs `opesel server`.
pub fn run(args: ServerArgs) -> anyhow::Result<ExitCode> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();

    let usage = |msg: &str| {
        eprintln!("error: {msg}");
        Ok(ExitCode::from(2))
    };
    let listen: SocketAddr = match args.listen.parse() {
        Ok(a) => a,
        Err(_) => {
            return usage(&format!(
                "--listen {:?} is not an address like 127.0.0.1:8080",
                args.listen
            ))
        }
    };
    let mut tokens: Vec<String> = args.tokens.iter().map(|t| t.trim().to_owned()).collect();
    if tokens.is_empty() {
        if let Ok(env) = std::env::var("OPESEL_TOKENS") {
            tokens = env.split(',').map(|t| t.trim().to_owned()).collect();
        }
    }
    tokens.retain(|t| !t.is_empty());
    if tokens.is_empty() {
        return usage("at least one --token (or OPESEL_TOKENS) is required");
    }
    if args.lease_ttl_ms < 1_000 {
        return usage("--lease-ttl-ms must be at least 1000");
    }
    if !(1..=100).contains(&args.max_attempts) {
        return usage("--max-attempts must be in 1..=100");
    }
    if args.startup_grace_ms < 0 {
        return usage("--startup-grace-ms must not be negative");
    }
    if args.max_upload_mib == 0 {
        return usage("--max-upload-mib must be at least 1");
    }
    if let Some(dir) = args.db.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            return usage(&format!(
                "the directory of --db {} does not exist",
                args.db.display()
            ));
        }
    }
    let config = Config {
        tokens,
        lease_ttl_ms: args.lease_ttl_ms,
        heartbeat_interval_ms: (args.lease_ttl_ms / 4).max(250),
        default_max_attempts: args.max_attempts,
        startup_grace_ms: args.startup_grace_ms,
        max_upload_bytes: args.max_upload_mib.saturating_mul(1 << 20),
        drain_timeout_ms: args.drain_timeout_ms,
        ..Config::default()
    };

    // The store is opened inside block_on, on this thread, so the writer keeps this thread's
    // priority while the request threads run below it (see opesel_server::runtime).
    let runtime = opesel_server::runtime::request_runtime(args.request_thread_nice)
        .context("cannot start the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        let addr = listener.local_addr().context("listener address")?;
        // The one line a script waits for (stdout), then logs (stderr).
        println!(
            "opesel server listening on http://{addr} (db {})",
            args.db.display()
        );
        tracing::info!("dashboard at http://{addr}/ (sign in with one of the tokens)");
        opesel_server::serve(&args.db, config, listener, shutdown_signal())
            .await
            .with_context(|| format!("coordinator on {}", args.db.display()))?;
        tracing::info!("coordinator stopped");
        Ok(ExitCode::SUCCESS)
    })
}

/// Resolves on the first SIGTERM or SIGINT.
async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = terminate => {},
    }
}
