//! The opesel coordinator: storage, the job state machine, the study planner and the REST API.
//!
//! - [`workflow`]: every rule of a job's and a study's life (leases and fencing, completion,
//!   promotion, the two-stage gate, the final choice, a dead job's cascade), written once over
//!   the transactional trait [`workflow::Tx`] that each backend implements;
//! - [`store`]: durable state behind the [`store::Store`] trait; its SQLite backend holds SQL
//!   and row mapping only (the conformance suite, `tests/conformance`, runs per backend);
//! - [`planner`]: pure functions expanding a study into jobs, the two-stage gate, selection;
//! - [`report`]: the study report, from what the store recorded;
//! - [`coordinator`]: the service tying store, clock, config and long-polling together;
//! - [`views`]: read-only views for the dashboard (dataset statistics, figures, workers);
//! - [`api`]: the axum router ([`api::app`]) and the dashboard it serves at `/`;
//! - [`clock`], [`config`], [`backoff`], [`metrics`]: the small pieces they share.
//!
//! [`serve`] runs it all until a shutdown signal.

pub mod api;
pub mod backoff;
pub mod clock;
pub mod config;
pub mod coordinator;
pub mod dblock;
pub mod dburl;
pub mod listen;
pub mod metrics;
pub mod planner;
pub mod report;
pub mod runtime;
pub mod store;
pub mod views;
pub mod workflow;

use std::future::Future;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

pub use clock::{Clock, FakeClock, SystemClock};
pub use config::Config;
pub use coordinator::Coordinator;

/// Opens the database and serves the API on `listener` until `shutdown` resolves, then shuts
/// down gracefully (see [`serve_with`]). Holds the database's lock ([`dblock`]) throughout.
pub async fn serve(
    db: &Path,
    config: Config,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let opened = open_exclusive(db, config).await?;
    opened.serve(listener, shutdown).await
}

/// A coordinator whose database is open (checked and migrated) and, for a SQLite file, locked
/// for this process (a PostgreSQL database is shared by replicas and takes no lock).
pub struct Opened {
    /// The service.
    pub coordinator: Arc<Coordinator>,
    lock: Option<dblock::DbLock>,
}

impl Opened {
    /// Serves it (see [`serve_with`]), releasing the lock once the database is closed.
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let served = serve_with(self.coordinator, listener, shutdown).await;
        drop(self.lock);
        served
    }
}

/// Takes the database's lock (refusing if another coordinator holds it), then opens it: the
/// integrity check unless `config.skip_quick_check`, then migrations. Nothing listens yet.
pub async fn open_exclusive(db: &Path, config: Config) -> Result<Opened, ServeError> {
    let lock = dblock::DbLock::acquire(db)?;
    let coordinator = Coordinator::open(db, config, Arc::new(SystemClock)).await?;
    Ok(Opened {
        coordinator,
        lock: Some(lock),
    })
}

/// Opens the PostgreSQL database at `url`, applying migrations (safe while other replicas
/// start on it too). Nothing listens yet.
pub async fn open_postgres(url: &str, config: Config) -> Result<Opened, ServeError> {
    let coordinator = Coordinator::open_postgres(url, config, Arc::new(SystemClock)).await?;
    Ok(Opened {
        coordinator,
        lock: None,
    })
}

/// Serves an already built coordinator (tests inject a fake clock this way).
///
/// When `shutdown` resolves the coordinator drains in two steps, each bounded in real time:
///
/// 1. **Reports** (`drain_timeout_ms`): new claims get 503 with `Retry-After` (long-polls
///    waiting for a job end the same way) and `/readyz` turns 503, while heartbeats,
///    completions, failures and releases are served as usual, until no lease is outstanding.
///    Nothing expires a lease because of the shutdown: a job that outlasts the drain keeps
///    its lease in the database and is reported to the restarted coordinator.
/// 2. **Connections** (`close_timeout_ms`): the listener closes, idle connections are
///    dropped and requests in flight finish; after the timeout the rest are dropped.
///
/// Then the background tasks stop and the database is closed cleanly (queued writes commit
/// first).
pub async fn serve_with(
    coordinator: Arc<Coordinator>,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let reaper = coordinator.spawn_reaper(stop_rx);
    let app = api::app(coordinator.clone());
    let (closing_tx, closing_rx) = tokio::sync::oneshot::channel::<()>();
    let c2 = coordinator.clone();
    let limits = listen::Limits {
        header_read_timeout: Duration::from_millis(coordinator.config.header_read_timeout_ms),
        max_connections: coordinator.config.max_connections,
    };
    let server = listen::serve(listener, app, limits, async move {
        shutdown.await;
        tracing::info!("shutdown requested: refusing claims, draining leases");
        c2.start_draining();
        drain_leases(&c2).await;
        let _ = closing_tx.send(());
    });
    tokio::pin!(server);
    tokio::select! {
        () = &mut server => {}
        // Sent (or dropped) once the drain of leases is over and the listener closes.
        _ = closing_rx => {
            let limit = Duration::from_millis(coordinator.config.close_timeout_ms);
            if tokio::time::timeout(limit, &mut server).await.is_err() {
                tracing::warn!(?limit, "requests still in flight after the close timeout; dropping them");
            }
        }
    }
    let _ = stop_tx.send(true);
    let _ = reaper.await;
    if let Err(e) = coordinator.close_store().await {
        tracing::warn!(error = %e, "closing the database");
    }
    tracing::info!("coordinator stopped");
    Ok(())
}

/// Waits until no job is running (every lease was reported), or `drain_timeout_ms`.
async fn drain_leases(coordinator: &Coordinator) {
    let limit = Duration::from_millis(coordinator.config.drain_timeout_ms);
    let deadline = tokio::time::Instant::now() + limit;
    loop {
        let running = match coordinator.job_counts().await {
            Ok(counts) => counts
                .iter()
                .find(|(s, _)| *s == opesel_protocol::jobs::JobState::Running)
                .map_or(0, |&(_, n)| n),
            // The database cannot tell: do not wait on it.
            Err(e) => {
                tracing::warn!(error = %e, "cannot count running jobs; not waiting for them");
                return;
            }
        };
        if running == 0 {
            return;
        }
        if tokio::time::Instant::now() >= deadline {
            tracing::info!(
                running,
                ?limit,
                "drain timeout: leases stay valid for the restarted coordinator"
            );
            return;
        }
        // A poll (a read-pool count) rather than a signal from every report: it runs only
        // while shutting down.
        tokio::time::sleep(DRAIN_POLL.min(deadline - tokio::time::Instant::now())).await;
    }
}

/// How often the drain looks whether leases are still outstanding.
const DRAIN_POLL: Duration = Duration::from_millis(50);

/// What can stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Opening the database failed.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// Another coordinator holds the database.
    #[error(transparent)]
    Locked(#[from] dblock::LockError),
    /// The listener failed.
    #[error("server i/o: {0}")]
    Io(#[from] std::io::Error),
}
