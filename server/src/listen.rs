//! The accept loop: HTTP/1.1 connections with a header-read timeout and a connection limit.
//!
//! `axum::serve` has neither, so a client that opens connections and sends partial requests
//! can hold them forever and run the process out of file descriptors. Here:
//!
//! - **Header-read timeout** (`header_read_timeout_ms`): a request's head must arrive within
//!   it, counted from when the connection starts waiting for one; the same clock closes a
//!   keep-alive connection that stays idle between requests that long. A long-poll claim is
//!   not affected (its head has arrived; the wait is the handler's).
//! - **Connection limit** (`max_connections`): at the limit the loop stops accepting (new
//!   connections wait in the kernel's backlog) and says so once in the log, until one closes.
//! - **File descriptors**: [`raise_fd_limit`] lifts the soft limit to the hard one at start,
//!   where allowed.
//!
//! Shutdown is graceful as before: when `shutdown` resolves the listener closes, idle
//! connections close, and requests in flight finish; the returned future completes when the
//! last connection is done.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;

/// Connection settings of the accept loop.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Longest wait for a request's head (also the idle time of a keep-alive connection).
    pub header_read_timeout: Duration,
    /// Most connections open at once.
    pub max_connections: usize,
}

/// Serves `app` on `listener` until `shutdown` resolves, then waits for the open connections
/// to finish.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: Limits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    let graceful = GracefulShutdown::new();
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let mut at_limit = false;
    tokio::pin!(shutdown);
    loop {
        let permit = match slots.clone().try_acquire_owned() {
            Ok(p) => {
                at_limit = false;
                p
            }
            Err(_) => {
                if !at_limit {
                    tracing::warn!(
                        limit = limits.max_connections,
                        "connection limit reached; new connections wait until one closes"
                    );
                    at_limit = true;
                }
                tokio::select! {
                    p = slots.clone().acquire_owned() => match p {
                        Ok(p) => p,
                        Err(_) => break,
                    },
                    _ = &mut shutdown => break,
                }
            }
        };
        let (stream, _addr) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    accept_error(e).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(app.clone());
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder
            .timer(TokioTimer::new())
            .header_read_timeout(limits.header_read_timeout)
            .keep_alive(true);
        let conn = builder.serve_connection(TokioIo::new(stream), service);
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            if let Err(e) = conn.await {
                tracing::debug!(error = %e, "connection ended with an error");
            }
            drop(permit);
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// Connection-level accept errors are the peer's and are skipped; others (out of file
/// descriptors) are logged and retried after a pause, as hyper did.
async fn accept_error(e: std::io::Error) {
    use std::io::ErrorKind::{ConnectionAborted, ConnectionRefused, ConnectionReset};
    if matches!(
        e.kind(),
        ConnectionRefused | ConnectionAborted | ConnectionReset
    ) {
        return;
    }
    tracing::error!(error = %e, "accept failed; retrying in 1 s");
    tokio::time::sleep(Duration::from_secs(1)).await;
}

/// Raises the soft limit on open files to the hard limit (a process may always do that) and
/// returns the soft limit in effect, if known.
#[cfg(target_os = "linux")]
pub fn raise_fd_limit() -> Option<u64> {
    use rustix::process::{getrlimit, setrlimit, Resource};
    let mut limit = getrlimit(Resource::Nofile);
    if let (Some(cur), Some(max)) = (limit.current, limit.maximum) {
        if cur < max {
            limit.current = Some(max);
            if let Err(e) = setrlimit(Resource::Nofile, limit) {
                tracing::info!(error = %e, "cannot raise the open-file limit");
                return Some(cur);
            }
            tracing::info!(from = cur, to = max, "raised the open-file limit");
            return Some(max);
        }
        return Some(cur);
    }
    limit.current
}

/// Raises the soft limit on open files (not supported here: a no-op).
#[cfg(not(target_os = "linux"))]
pub fn raise_fd_limit() -> Option<u64> {
    None
}
