//! The opesel coordinator: storage, the job state machine, the study planner and the REST API.
//!
//! - [`store`]: durable state behind the [`store::Store`] trait (SQLite backend), with the
//!   lease/fencing state machine and the transactional DAG promotion;
//! - [`planner`]: pure functions expanding a study into jobs, the two-stage gate, selection;
//! - [`report`]: the study report, from what the store recorded;
//! - [`coordinator`]: the service tying store, clock, config and long-polling together;
//! - [`api`]: the axum router ([`api::app`]);
//! - [`clock`], [`config`], [`backoff`], [`metrics`]: the small pieces they share.
//!
//! [`serve`] runs it all until a shutdown signal.

pub mod api;
pub mod backoff;
pub mod clock;
pub mod config;
pub mod coordinator;
pub mod metrics;
pub mod planner;
pub mod report;
pub mod store;

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

pub use clock::{Clock, FakeClock, SystemClock};
pub use config::Config;
pub use coordinator::Coordinator;

/// Opens the database and serves the API on `listener` until `shutdown` resolves; then stops
/// granting leases, drains in-flight requests and closes the database.
pub async fn serve(
    db: &Path,
    config: Config,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let coordinator = Coordinator::open(db, config, Arc::new(SystemClock)).await?;
    serve_with(coordinator, listener, shutdown).await
}

/// Serves an already built coordinator (tests inject a fake clock this way).
pub async fn serve_with(
    coordinator: Arc<Coordinator>,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let reaper = coordinator.spawn_reaper(stop_rx);
    let app = api::app(coordinator.clone()).into_make_service_with_connect_info::<SocketAddr>();
    let c2 = coordinator.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown.await;
            c2.start_draining();
        })
        .await?;
    let _ = stop_tx.send(true);
    let _ = reaper.await;
    Ok(())
}

/// What can stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Opening the database failed.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// The listener failed.
    #[error("server i/o: {0}")]
    Io(#[from] std::io::Error),
}
