//! The store factory: one harness per backend, able to restart its coordinator on the same
//! data. PostgreSQL runs on the test kit's throwaway cluster, a fresh database per harness;
//! without PostgreSQL installed its tests print one line saying they were skipped (with
//! `CI=true` they fail instead).

use std::sync::Arc;

use opesel_server::config::{Backoff, Config};
use opesel_server::{Coordinator, FakeClock};

/// A backend the suite runs against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// One SQLite file in a temporary directory.
    Sqlite,
    /// A fresh database on the test kit's PostgreSQL cluster.
    Postgres,
}

/// Expands each guarantee into one test per backend:
/// `conformance! { async fn name(h: Harness) { … } }`.
#[macro_export]
macro_rules! conformance {
    ($(async fn $name:ident($h:ident : Harness) $body:block)*) => {
        $(
            mod $name {
                #[allow(unused_imports)]
                use super::*;

                async fn body(mut $h: $crate::backends::Harness) {
                    let _ = &mut $h;
                    $body
                }

                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn sqlite() {
                    body($crate::backends::Harness::open($crate::backends::Backend::Sqlite).await)
                        .await;
                }

                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn postgres() {
                    // Without PostgreSQL installed: one line says it was skipped (CI fails).
                    let Some(db) = opesel_testkit::postgres::postgres_or_skip() else {
                        return;
                    };
                    body($crate::backends::Harness::on_postgres(db).await).await;
                }
            }
        )*
    };
}

/// Start of the fake clock.
pub const T0: i64 = 1_700_000_000_000;
/// Lease TTL of the suite.
pub const TTL: i64 = 10_000;

/// The suite's settings: short leases, a seeded backoff, no background loops.
pub fn config() -> Config {
    Config {
        lease_ttl_ms: TTL,
        heartbeat_interval_ms: TTL / 4,
        default_max_attempts: 3,
        backoff: Backoff {
            base_ms: 1_000,
            max_ms: 60_000,
            jitter: 0.25,
            seed: 42,
        },
        reaper_interval_ms: 3_600_000,
        startup_grace_ms: 0,
        max_claim_wait_ms: 0,
        maintenance_interval_ms: 3_600_000,
        retention_ms: 3_600_000,
        ..Config::default()
    }
}

/// A coordinator over one backend's fresh database.
pub struct Harness {
    /// Which backend.
    pub backend: Backend,
    /// The coordinator under test.
    pub c: Arc<Coordinator>,
    /// Its clock.
    pub clock: FakeClock,
    /// Its settings.
    pub config: Config,
    dir: tempfile::TempDir,
    /// The PostgreSQL database (dropped with the harness).
    pg: Option<opesel_testkit::postgres::Database>,
}

impl Harness {
    /// A fresh database on `backend`, with the suite's settings.
    pub async fn open(backend: Backend) -> Harness {
        Self::open_with(backend, config()).await
    }

    /// A fresh database on `backend` with these settings.
    pub async fn open_with(backend: Backend, config: Config) -> Harness {
        let pg = match backend {
            Backend::Sqlite => None,
            Backend::Postgres => Some(
                opesel_testkit::postgres::fresh_database().expect("a fresh PostgreSQL database"),
            ),
        };
        Self::build(backend, pg, config).await
    }

    /// A harness on this fresh PostgreSQL database, with the suite's settings.
    pub async fn on_postgres(db: opesel_testkit::postgres::Database) -> Harness {
        Self::build(Backend::Postgres, Some(db), config()).await
    }

    async fn build(
        backend: Backend,
        pg: Option<opesel_testkit::postgres::Database>,
        config: Config,
    ) -> Harness {
        let dir = tempfile::tempdir().expect("tempdir");
        let clock = FakeClock::new(T0);
        let c = Self::coordinator(&dir, pg.as_ref(), &config, &clock).await;
        Harness {
            backend,
            c,
            clock,
            config,
            dir,
            pg,
        }
    }

    async fn coordinator(
        dir: &tempfile::TempDir,
        pg: Option<&opesel_testkit::postgres::Database>,
        config: &Config,
        clock: &FakeClock,
    ) -> Arc<Coordinator> {
        match pg {
            None => Coordinator::open(
                &dir.path().join("coordinator.db"),
                config.clone(),
                Arc::new(clock.clone()),
            )
            .await
            .expect("open the SQLite store"),
            Some(db) => {
                Coordinator::open_postgres(db.url(), config.clone(), Arc::new(clock.clone()))
                    .await
                    .expect("open the PostgreSQL store")
            }
        }
    }

    /// Restarts the coordinator with an artifact directory of its own (kept across restarts)
    /// and artifacts above `inline_max` bytes stored there as files; returns the directory.
    pub async fn use_artifact_files(&mut self, inline_max: usize) -> std::path::PathBuf {
        let dir = self.dir.path().join("artifacts");
        self.config.artifact_dir = Some(dir.clone());
        self.config.inline_artifact_bytes = inline_max;
        self.restart().await;
        dir
    }

    /// Closes the coordinator and opens a new one on the same data (a restart).
    pub async fn restart(&mut self) {
        self.c.close_store().await.expect("close");
        self.c = Self::coordinator(&self.dir, self.pg.as_ref(), &self.config, &self.clock).await;
    }
}
