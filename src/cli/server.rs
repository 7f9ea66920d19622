//! `opesel server`: run the coordinator on a SQLite file, or as one of several replicas on a
//! PostgreSQL database, until SIGTERM/SIGINT.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use opesel_server::dburl::DbUrl;
use opesel_server::Config;

/// Arguments of `opesel server`.
#[derive(Debug, Args)]
pub struct ServerArgs {
    /// The database: a SQLite file path or sqlite://PATH (created with its schema if missing),
    /// or postgres://USER@HOST:PORT/DB (its schema applied at start), which several
    /// coordinator replicas can share. Falls back to the OPESEL_DB environment variable, so a
    /// database password need not appear on the command line.
    #[arg(long, env = "OPESEL_DB", hide_env_values = true)]
    pub db: String,
    /// Address to listen on, e.g. 127.0.0.1:8080 (port 0 picks a free port, printed at start).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: String,
    /// Accepted bearer token; repeat to accept several (rotation). Falls back to the
    /// comma-separated OPESEL_TOKENS environment variable.
    #[arg(long = "token")]
    pub tokens: Vec<String>,
    /// A token of the worker role only (claim, heartbeat, results, artifacts); repeatable.
    /// Falls back to OPESEL_WORKER_TOKENS (comma-separated).
    #[arg(long = "worker-token")]
    pub worker_tokens: Vec<String>,
    /// A token of the client role only (datasets, studies, reports, cancel, artifacts);
    /// repeatable. Falls back to OPESEL_CLIENT_TOKENS (comma-separated).
    #[arg(long = "client-token")]
    pub client_tokens: Vec<String>,
    /// A file of tokens, one a line, so they need not appear on the command line: `TOKEN`
    /// (both roles), `worker:TOKEN` or `client:TOKEN`; blank lines and `#` comments skipped.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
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
    /// Largest dataset or artifact upload, in MiB. With artifact files (always on SQLite; on
    /// PostgreSQL with --artifact-dir) the default is 2048 and the most 65536; without them
    /// (PostgreSQL without --artifact-dir, every artifact one value of at most 10^9 bytes)
    /// the default is 512 and the most 953. Over the limit, an upload gets 413 naming it.
    #[arg(long)]
    pub max_upload_mib: Option<usize>,
    /// Directory of the artifact files: artifacts over 1 MiB are stored there, named by their
    /// SHA-256 (fsynced, verified on every read), instead of in the database. SQLite default:
    /// DB.artifacts beside the database file. PostgreSQL: none unless given (artifacts stay
    /// in the database); every replica must then see the same directory (a shared volume).
    #[arg(long)]
    pub artifact_dir: Option<PathBuf>,
    /// Largest simulation the coordinator runs itself, in episodes (answered at once with
    /// the dataset); a larger `POST /v1/datasets/simulate` becomes a job a worker runs.
    #[arg(long, default_value_t = opesel_server::config::DEFAULT_MAX_INLINE_SIMULATED_EPISODES)]
    pub max_inline_simulated_episodes: u32,
    /// Nice steps the request threads run below the database writer, which is the serial
    /// path every write takes (0 runs them at the same priority).
    #[arg(long, default_value_t = opesel_server::runtime::DEFAULT_REQUEST_THREAD_NICE,
          value_parser = clap::value_parser!(i32).range(0..=19))]
    pub request_thread_nice: i32,
    /// Skip the integrity check (`PRAGMA quick_check`) of the database at start, which reads
    /// the whole file (minutes on a very large one). A damaged file is refused without it.
    #[arg(long)]
    pub skip_quick_check: bool,
    /// Most client connections open at once (more wait in the listen backlog); capped below
    /// the process's open-file limit, which is raised to its hard limit at start.
    #[arg(long, default_value_t = 4096)]
    pub max_connections: usize,
    /// Longest wait for a request's head, in milliseconds; a keep-alive connection idle that
    /// long is closed too.
    #[arg(long, default_value_t = 20_000)]
    pub header_read_timeout_ms: u64,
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
    let mut sets = match TokenSets::gather(&args) {
        Ok(t) => t,
        Err(m) => return usage(&m),
    };
    sets.tokens.retain(|t| !t.is_empty());
    sets.worker.retain(|t| !t.is_empty());
    sets.client.retain(|t| !t.is_empty());
    if sets.tokens.is_empty() && sets.worker.is_empty() && sets.client.is_empty() {
        return usage(
            "at least one --token, --worker-token, --client-token or --token-file (or \
             OPESEL_TOKENS) is required",
        );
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
    let blob_mib = opesel_server::config::SQLITE_MAX_BLOB_BYTES >> 20;
    if args.max_connections == 0 {
        return usage("--max-connections must be at least 1");
    }
    if args.header_read_timeout_ms < 100 {
        return usage("--header-read-timeout-ms must be at least 100");
    }
    let db = match DbUrl::parse(&args.db) {
        Ok(db) => db,
        Err(e) => return usage(&e.to_string()),
    };
    let files = matches!(db, DbUrl::Sqlite(_)) || args.artifact_dir.is_some();
    let (default_mib, max_mib) = if files {
        (
            opesel_server::config::DEFAULT_FILE_UPLOAD_BYTES >> 20,
            opesel_server::config::MAX_FILE_UPLOAD_BYTES >> 20,
        )
    } else {
        (
            opesel_server::config::DEFAULT_MAX_UPLOAD_BYTES >> 20,
            blob_mib,
        )
    };
    let max_upload_mib = args.max_upload_mib.unwrap_or(default_mib);
    if max_upload_mib == 0 || max_upload_mib > max_mib {
        return usage(&if files {
            format!("--max-upload-mib must be in 1..={max_mib}")
        } else {
            format!(
                "--max-upload-mib must be in 1..={max_mib} without --artifact-dir (PostgreSQL \
                 then stores each upload as one value of at most 10^9 bytes)"
            )
        });
    }
    if let DbUrl::Sqlite(path) = &db {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            if !dir.is_dir() {
                return usage(&format!(
                    "the directory of --db {} does not exist",
                    path.display()
                ));
            }
        }
    }
    let config = Config {
        tokens: sets.tokens,
        worker_tokens: sets.worker,
        client_tokens: sets.client,
        lease_ttl_ms: args.lease_ttl_ms,
        heartbeat_interval_ms: (args.lease_ttl_ms / 4).max(250),
        default_max_attempts: args.max_attempts,
        startup_grace_ms: args.startup_grace_ms,
        max_upload_bytes: max_upload_mib.saturating_mul(1 << 20),
        artifact_dir: args.artifact_dir.clone(),
        max_inline_simulated_episodes: args.max_inline_simulated_episodes,
        drain_timeout_ms: args.drain_timeout_ms,
        skip_quick_check: args.skip_quick_check,
        max_connections: connection_limit(args.max_connections),
        header_read_timeout_ms: args.header_read_timeout_ms,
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
        // Lock, check and migrate the database before saying so: "listening" means ready.
        // A database that cannot be opened (SQLite: locked by another coordinator, damaged, a
        // schema newer than this binary; PostgreSQL: unreachable, credentials refused, newer
        // schema): one line naming the database (never its password), exit 2.
        let opened = match &db {
            DbUrl::Sqlite(path) => match opesel_server::open_exclusive(path, config).await {
                Ok(o) => o,
                Err(e) => {
                    eprintln!(
                        "error: cannot open {}: {}",
                        path.display(),
                        one_line(&e.to_string())
                    );
                    return Ok(ExitCode::from(2));
                }
            },
            DbUrl::Postgres(url) => match opesel_server::open_postgres(url, config).await {
                Ok(o) => o,
                Err(e) => {
                    eprintln!("error: {}", one_line(&e.to_string()));
                    return Ok(ExitCode::from(2));
                }
            },
        };
        let shutdown = shutdown_signal();
        // The one line a script waits for (stdout), then logs (stderr).
        println!("opesel server listening on http://{addr} (db {db})");
        tracing::info!("dashboard at http://{addr}/ (sign in with one of the tokens)");
        opened
            .serve(listener, shutdown)
            .await
            .with_context(|| format!("coordinator on {db}"))?;
        tracing::info!("coordinator stopped");
        Ok(ExitCode::SUCCESS)
    })
}

/// A message as one line (a driver's error may span several).
fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `--max-connections`, capped so that connections leave room under the open-file limit
/// (raised to its hard limit first) for the database and the logs.
fn connection_limit(asked: usize) -> usize {
    const RESERVED_FDS: u64 = 256;
    match opesel_server::listen::raise_fd_limit() {
        Some(fds) if (fds.saturating_sub(RESERVED_FDS) as usize) < asked => {
            let capped = (fds.saturating_sub(RESERVED_FDS) as usize).max(16);
            tracing::warn!(
                asked,
                capped,
                open_file_limit = fds,
                "--max-connections capped below the open-file limit"
            );
            capped
        }
        _ => asked,
    }
}

/// The tokens of the three kinds, from the flags, the environment and the token file.
struct TokenSets {
    tokens: Vec<String>,
    worker: Vec<String>,
    client: Vec<String>,
}

impl TokenSets {
    fn gather(args: &ServerArgs) -> Result<TokenSets, String> {
        let trimmed = |v: &[String]| v.iter().map(|t| t.trim().to_owned()).collect::<Vec<_>>();
        let env = |name: &str| -> Vec<String> {
            std::env::var(name)
                .map(|v| v.split(',').map(|t| t.trim().to_owned()).collect())
                .unwrap_or_default()
        };
        let or_env = |flags: Vec<String>, name: &str| {
            if flags.is_empty() {
                env(name)
            } else {
                flags
            }
        };
        let mut sets = TokenSets {
            tokens: or_env(trimmed(&args.tokens), "OPESEL_TOKENS"),
            worker: or_env(trimmed(&args.worker_tokens), "OPESEL_WORKER_TOKENS"),
            client: or_env(trimmed(&args.client_tokens), "OPESEL_CLIENT_TOKENS"),
        };
        if let Some(path) = &args.token_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("cannot read --token-file {}: {e}", path.display()))?;
            for (n, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let (set, token) = match line.split_once(':') {
                    Some(("worker", t)) => (&mut sets.worker, t),
                    Some(("client", t)) => (&mut sets.client, t),
                    Some((role, _))
                        if !role.is_empty()
                            && !role.contains(char::is_whitespace)
                            && role.chars().all(|c| c.is_ascii_lowercase()) =>
                    {
                        return Err(format!(
                            "--token-file {} line {}: unknown role {role:?} (worker or client)",
                            path.display(),
                            n + 1
                        ))
                    }
                    _ => (&mut sets.tokens, line),
                };
                let token = token.trim();
                if token.is_empty() {
                    return Err(format!(
                        "--token-file {} line {}: empty token",
                        path.display(),
                        n + 1
                    ));
                }
                set.push(token.to_owned());
            }
        }
        Ok(sets)
    }
}

/// Resolves on the first SIGTERM or SIGINT. The handlers are installed when this is called,
/// not when the future is first polled, so a signal sent as soon as "listening" is printed
/// is not lost (it would otherwise kill the process).
fn shutdown_signal() -> impl std::future::Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let term = signal(SignalKind::terminate());
        let int = signal(SignalKind::interrupt());
        async move {
            match (term, int) {
                (Ok(mut term), Ok(mut int)) => {
                    tokio::select! {
                        _ = term.recv() => {},
                        _ = int.recv() => {},
                    }
                }
                _ => std::future::pending::<()>().await,
            }
        }
    }
    #[cfg(not(unix))]
    async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
