//! A coordinator served in the test's own process: the server crate's router on a loopback
//! port, real HTTP in between. Started on a database file ([`Served::open`], as
//! `opesel server` does) or on a coordinator the test holds ([`Served::with`], to reach its
//! clock or its store), stopped gracefully ([`Served::stop`]) or killed ([`Served::abort`]).

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use opesel_server::{Config, Coordinator};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// A coordinator serving on loopback until stopped.
pub struct Served {
    addr: SocketAddr,
    stop: Mutex<Option<oneshot::Sender<()>>>,
    task: JoinHandle<Result<(), String>>,
}

/// Any free loopback port.
pub fn any_port() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 0))
}

impl Served {
    /// Opens `db` as `opesel server` does (lock, check, migrations) and serves it on `addr`
    /// (port 0 for any; the address of a stopped coordinator to restart it there).
    pub async fn open(db: &Path, config: Config, addr: SocketAddr) -> Served {
        let db = db.to_owned();
        Self::spawn(addr, move |listener, shutdown| async move {
            opesel_server::serve(&db, config, listener, shutdown)
                .await
                .map_err(|e| e.to_string())
        })
        .await
    }

    /// Serves a coordinator the test opened itself on `addr`.
    pub async fn with(coordinator: Arc<Coordinator>, addr: SocketAddr) -> Served {
        Self::spawn(addr, move |listener, shutdown| async move {
            opesel_server::serve_with(coordinator, listener, shutdown)
                .await
                .map_err(|e| e.to_string())
        })
        .await
    }

    /// Binds `addr`, retrying briefly so that a restart can take the port its predecessor
    /// just released, and runs `serve` on it until a stop is asked for. A dropped sender (the
    /// test ended) is not a stop.
    async fn spawn<F, Fut>(addr: SocketAddr, serve: F) -> Served
    where
        F: FnOnce(
            tokio::net::TcpListener,
            std::pin::Pin<Box<dyn Future<Output = ()> + Send>>,
        ) -> Fut,
        Fut: Future<Output = Result<(), String>> + Send + 'static,
    {
        let started = Instant::now();
        let listener = loop {
            match tokio::net::TcpListener::bind(addr).await {
                Ok(l) => break l,
                Err(err) if started.elapsed() < Duration::from_secs(10) => {
                    eprintln!("bind {addr}: {err}; retrying");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                Err(err) => panic!("cannot bind {addr}: {err}"),
            }
        };
        let addr = listener.local_addr().expect("a bound address");
        let (stop, stopped) = oneshot::channel::<()>();
        let shutdown = Box::pin(async move {
            if stopped.await.is_err() {
                std::future::pending::<()>().await;
            }
        });
        let task = tokio::spawn(serve(listener, shutdown));
        Served {
            addr,
            stop: Mutex::new(Some(stop)),
            task,
        }
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Asks for a graceful stop (what SIGTERM does) without waiting for it.
    pub fn begin_stop(&self) {
        let stop = self.stop.lock().expect("the stop sender").take();
        if let Some(stop) = stop {
            let _ = stop.send(());
        }
    }

    /// Waits (at most `limit`) for the server to return after [`Served::begin_stop`].
    pub async fn stopped(&mut self, limit: Duration) -> Result<(), String> {
        match tokio::time::timeout(limit, &mut self.task).await {
            Ok(joined) => joined.map_err(|e| e.to_string())?,
            Err(_) => Err(format!("the server did not stop within {limit:?}")),
        }
    }

    /// Graceful stop: no new connections, in-flight requests drained, database closed.
    /// Panics if it fails or takes more than 30 s.
    pub async fn stop(mut self) {
        self.begin_stop();
        self.stopped(Duration::from_secs(30))
            .await
            .expect("the coordinator stops cleanly");
    }

    /// Kills the server abruptly (no drain, no close) and waits until its task is gone.
    pub async fn abort(&mut self) {
        self.task.abort();
        let _ = (&mut self.task).await;
    }
}
