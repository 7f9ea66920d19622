//! The SQLite backend: one file in WAL mode, one writer connection, a pool of readers.
//!
//! # Locking model
//!
//! - Every write goes through the single write connection, owned by the group-commit writer
//!   task ([`writer`]): writers never contend for the SQLite write lock among themselves, so
//!   `SQLITE_BUSY` cannot arise between them.
//! - The writer runs the requests queued at one moment, in order, inside ONE
//!   `BEGIN IMMEDIATE … COMMIT`, each request inside its own `SAVEPOINT`. `BEGIN IMMEDIATE`
//!   takes the write lock up front, so a read-then-write inside a request can never fail with
//!   a deferred-upgrade `SQLITE_BUSY`, and what a request read stays true until the commit:
//!   every request behaves as its own serializable transaction, run in the writer's order.
//! - A request that fails is rolled back to its savepoint: its writes are undone, the other
//!   requests of its batch are not affected. If the batch itself cannot commit, every request
//!   in it gets an error and none of its effects survive.
//! - A request is answered only after its batch's `COMMIT` returned. With
//!   `synchronous = FULL` the commit returns only once the WAL is fsynced, so a 2xx still
//!   means the write survives a power loss; the fsync is shared by the whole batch.
//! - Readers use a separate read-only pool; in WAL mode they see the last committed snapshot
//!   and never block the writer. Read handlers keep their transactions short.
//! - Checkpoints run on a third connection that writes no rows ([`Store::checkpoint`], from
//!   the maintenance loop): a PASSIVE checkpoint runs beside the writer; only when the WAL
//!   has outgrown `wal_size_limit_bytes` (a long reader pinned it) does a TRUNCATE one hold
//!   off the writer, for at most its 100 ms busy timeout, so the writer's `BEGIN IMMEDIATE`
//!   waits in its own busy handler and never reports `SQLITE_BUSY`. SQLite's automatic
//!   checkpoints on commit stay on.
//!
//! Every statement carries a comment on its locking and fencing assumption; "the write lock"
//! and "the same transaction" there mean the request's savepoint inside the batch.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection, Row, SqliteConnection};

use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobState, ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::simulations::{Simulation, SimulationId};
use opesel_protocol::studies::{StudyList, StudySpec, StudyStatus};
use opesel_protocol::views::WorkerView;
use opesel_protocol::{ArtifactHash, JobId, StudyId};

use super::schema::version_error_line;
use super::{
    ClaimParams, LogStats, NewDataset, ReapStats, Store, StoreError, StoreFuture, StoreResult,
    StoredArtifact,
};
use crate::config::Backoff;
use crate::metrics::Metrics;
use crate::report::ReportInputs;
use crate::workflow::{self, model::Applied, Effects, Rules};

mod artifacts;
mod claims;
mod errors;
mod maintenance;
mod planning;
mod reads;
mod rows;
mod simulations;
mod tx;
mod views;
mod writer;

use tx::SqliteTx;
pub(crate) use writer::WriteCtx;
use writer::{Atomicity, WriteFuture, Writer};

/// Scheduling settings the store applies inside its transactions.
#[derive(Debug, Clone)]
pub struct StoreSettings {
    /// Lease duration granted by claims and heartbeats.
    pub lease_ttl_ms: i64,
    /// Heartbeat period suggested to workers.
    pub heartbeat_interval_ms: i64,
    /// Attempts per job unless the study says otherwise.
    pub default_max_attempts: u32,
    /// Lease expiries per job that do not use up an attempt.
    pub max_lease_expiries: u32,
    /// Retry schedule.
    pub backoff: Backoff,
    /// How long after its retry time a job is offered to its last worker
    /// ([`Rules::retry_elsewhere_ms`]).
    pub retry_elsewhere_ms: i64,
    /// Most write requests per group-committed transaction (at least 1).
    pub max_write_batch: usize,
    /// Size the write-ahead log is truncated to when it is reset (`journal_size_limit`), and
    /// above which a checkpoint truncates it.
    pub wal_size_limit_bytes: u64,
    /// Largest size of the database file, in pages of 4 KiB (`max_page_count`); writes that
    /// would grow it further fail as a full disk does. `None`: SQLite's own limit.
    pub max_db_pages: Option<u64>,
    /// Skip `PRAGMA quick_check` at open (it reads the whole file: minutes on a huge one).
    pub skip_quick_check: bool,
    /// Record plain score completions in one step ([`Rules::one_step_scores`]).
    pub one_step_scores: bool,
}

impl StoreSettings {
    /// The scheduling part, which the workflow applies.
    pub fn rules(&self) -> Rules {
        Rules {
            lease_ttl_ms: self.lease_ttl_ms,
            heartbeat_interval_ms: self.heartbeat_interval_ms,
            default_max_attempts: self.default_max_attempts,
            max_lease_expiries: self.max_lease_expiries,
            backoff: self.backoff,
            retry_elsewhere_ms: self.retry_elsewhere_ms,
            one_step_scores: self.one_step_scores,
        }
    }
}

/// The SQLite store.
pub struct SqliteStore {
    writer: Writer,
    reader: SqlitePool,
    /// A writable connection that only ever checkpoints, so a checkpoint never waits for the
    /// writer's batches (a passive one runs beside them).
    checkpointer: tokio::sync::Mutex<Option<SqliteConnection>>,
    /// The write-ahead log file, measured by [`Store::checkpoint`].
    wal_path: PathBuf,
    ctx: Arc<WriteCtx>,
}

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

impl SqliteStore {
    /// Opens (creating if missing) the database file and applies pending migrations.
    pub async fn open(
        path: &Path,
        settings: StoreSettings,
        metrics: Arc<Metrics>,
    ) -> StoreResult<SqliteStore> {
        let base = SqliteConnectOptions::new()
            .filename(path)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            .synchronous(SqliteSynchronous::Full)
            .pragma(
                "journal_size_limit",
                settings.wal_size_limit_bytes.to_string(),
            );
        // The writer opens first and switches the file to WAL: a read-only connection could
        // not. Migrations run on a short-lived pool of that one connection (the migrator
        // takes a pool), which is then handed to the writer task.
        let writable = base
            .clone()
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal);
        let setup = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(writable.clone())
            .await?;
        if !settings.skip_quick_check {
            quick_check(&setup, path).await?;
        }
        if let Err(e) = MIGRATOR.run(&setup).await {
            let latest = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
            return Err(
                match version_error_line(&path.display().to_string(), latest, &e) {
                    Some(line) => StoreError::Open(line),
                    None => e.into(),
                },
            );
        }
        setup.close().await;
        let writable = match settings.max_db_pages {
            Some(pages) => writable.pragma("max_page_count", pages.to_string()),
            None => writable,
        };
        let conn = writable.connect().await?;
        // A short busy timeout: a truncating checkpoint holds off writers while it waits for
        // readers, so it gives up quickly (and is retried next time) rather than stall them.
        let checkpointer = base
            .clone()
            .busy_timeout(Duration::from_millis(100))
            .connect()
            .await?;
        let mut wal_path = path.as_os_str().to_owned();
        wal_path.push("-wal");
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(base.read_only(true))
            .await?;
        let ctx = Arc::new(WriteCtx {
            rules: settings.rules(),
            settings,
            metrics,
            health: Health::default(),
        });
        Ok(SqliteStore {
            writer: Writer::spawn(conn, ctx.clone()).map_err(sqlx::Error::Io)?,
            reader,
            checkpointer: tokio::sync::Mutex::new(Some(checkpointer)),
            wal_path: wal_path.into(),
            ctx,
        })
    }

    /// Lets queued writes commit, then closes the readers and the writer, and empties the
    /// WAL.
    ///
    /// SQLite checkpoints on close only when the closing connection is the file's last one,
    /// and a read-only connection never does. A reader whose close sqlx finishes in the
    /// background, or another process reading the file, would leave the log behind; so the
    /// last step is an explicit truncating checkpoint (retried briefly while such a reader
    /// is inside a read).
    pub async fn close(&self) {
        self.writer.close().await;
        self.reader.close().await;
        if let Some(mut conn) = self.checkpointer.lock().await.take() {
            for _ in 0..20 {
                let r = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
                    .fetch_one(&mut conn)
                    .await;
                match r.and_then(|row| row.try_get::<i64, _>(0)) {
                    Ok(0) | Err(_) => break,
                    Ok(_busy) => tokio::time::sleep(Duration::from_millis(50)).await,
                }
            }
            let _ = conn.close().await;
        }
    }

    fn wal_bytes(&self) -> u64 {
        std::fs::metadata(&self.wal_path)
            .map(|m| m.len())
            .unwrap_or(0)
    }

    /// Runs `op` on the write connection inside a group-committed transaction (see
    /// [`writer`]); returns once it is committed.
    async fn write<T, F>(&self, atomicity: Atomicity, op: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
            + Send
            + 'static,
    {
        let r = self.observe(self.writer.write(atomicity, op).await);
        if r.is_ok() {
            self.ctx.health.write_succeeded();
        }
        r
    }

    /// [`SqliteStore::write`] for background work (a step of planning a study): it runs in a
    /// batch of its own, after the requests queued before it ([`Writer::write_background`]).
    async fn write_background<T, F>(&self, atomicity: Atomicity, op: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
            + Send
            + 'static,
    {
        let r = self.observe(self.writer.write_background(atomicity, op).await);
        if r.is_ok() {
            self.ctx.health.write_succeeded();
        }
        r
    }

    /// Counts busy errors on the way out, so the metric proves the single-writer claim, and
    /// notes a full disk or a damaged file for readiness.
    fn observe<T>(&self, r: StoreResult<T>) -> StoreResult<T> {
        r.map_err(|e| {
            if errors::is_busy(&e) {
                Metrics::add(&self.ctx.metrics.sqlite_busy, 1);
            }
            if errors::is_full(&e) {
                self.ctx.health.write_failed();
            }
            if errors::is_malformed(&e) {
                self.ctx.health.damaged();
            }
            errors::classify(e)
        })
    }
}

/// Refuses a file that fails `PRAGMA quick_check` (a damaged page would otherwise surface as
/// a 500 on whichever request first reads it).
async fn quick_check(pool: &SqlitePool, path: &Path) -> StoreResult<()> {
    let damaged = |detail: String| {
        StoreError::Damaged(format!(
            "the database file {} is damaged ({detail}); restore it from a backup, or pass \
             --skip-quick-check to serve it as it is",
            path.display()
        ))
    };
    let rows = sqlx::query("PRAGMA quick_check(20)")
        .fetch_all(pool)
        .await
        .map_err(|e| damaged(format!("quick_check failed: {e}")))?;
    let found: Vec<String> = rows
        .iter()
        .filter_map(|r| r.try_get::<String, _>(0).ok())
        .filter(|line| line != "ok")
        .collect();
    if found.is_empty() {
        Ok(())
    } else {
        Err(damaged(format!("quick_check: {}", found.join("; "))))
    }
}

/// What readiness knows of the file beyond "it answers": whether writes are failing for want
/// of space (until the next write succeeds) and whether a damaged page was seen (until a
/// restart, which checks the file).
#[derive(Debug, Default)]
pub(crate) struct Health {
    /// Milliseconds since the Unix epoch of the last write that failed for space; 0 when the
    /// last write after it succeeded.
    full_since: std::sync::atomic::AtomicU64,
    damaged: std::sync::atomic::AtomicBool,
}

/// How long after a write failed for space readiness stays down unless a write succeeds: long
/// enough for a balancer to notice, short enough that a quiet coordinator becomes ready again
/// once space may have been freed (its next write tells).
const FULL_NOT_READY_MS: u64 = 30_000;

fn wall_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_millis() as u64)
        .max(1)
}

impl Health {
    fn write_failed(&self) {
        self.full_since
            .store(wall_ms(), std::sync::atomic::Ordering::Relaxed);
    }

    fn write_succeeded(&self) {
        self.full_since
            .store(0, std::sync::atomic::Ordering::Relaxed);
    }

    fn damaged(&self) {
        self.damaged
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Why the store is not ready, if it is not.
    fn problem(&self) -> Option<StoreError> {
        if self.damaged.load(std::sync::atomic::Ordering::Relaxed) {
            return Some(StoreError::Damaged(
                "a damaged database page was read (database disk image is malformed); \
                 restart to check the file"
                    .into(),
            ));
        }
        let full = self.full_since.load(std::sync::atomic::Ordering::Relaxed);
        if full != 0 && wall_ms().saturating_sub(full) < FULL_NOT_READY_MS {
            return Some(StoreError::Commit(
                "writes are failing: database or disk is full".into(),
            ));
        }
        None
    }
}

impl Store for SqliteStore {
    fn ready(&self) -> StoreFuture<'_, ()> {
        Box::pin(async move {
            if let Some(problem) = self.ctx.health.problem() {
                return Err(problem);
            }
            // Read pool only; proves the file opens and the schema is there.
            let r = sqlx::query("SELECT COUNT(*) FROM _sqlx_migrations")
                .fetch_one(&self.reader)
                .await;
            self.observe(r.map_err(StoreError::from))?;
            Ok(())
        })
    }

    fn put_artifact(
        &self,
        hash: ArtifactHash,
        bytes: Vec<u8>,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, _| {
            Box::pin(artifacts::put_artifact(conn, hash, bytes, now))
        }))
    }

    fn put_artifact_file(
        &self,
        hash: ArtifactHash,
        size: u64,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, _| {
            Box::pin(async move { artifacts::put_artifact_file(conn, &hash, size, now).await })
        }))
    }

    fn get_artifact(&self, hash: ArtifactHash) -> StoreFuture<'_, Option<StoredArtifact>> {
        Box::pin(async move { self.observe(artifacts::get_artifact(&self.reader, hash).await) })
    }

    fn put_dataset(&self, dataset: NewDataset, now: i64) -> StoreFuture<'_, DatasetInfo> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, _| {
            Box::pin(artifacts::put_dataset(conn, dataset, now))
        }))
    }

    fn get_dataset(&self, id: ArtifactHash) -> StoreFuture<'_, Option<DatasetInfo>> {
        Box::pin(async move { self.observe(artifacts::get_dataset(&self.reader, &id).await) })
    }

    fn create_study(&self, spec: StudySpec, now: i64) -> StoreFuture<'_, StudyId> {
        Box::pin(self.create_study_in_steps(spec, now))
    }

    fn resume_planning(&self, now: i64) -> StoreFuture<'_, u64> {
        Box::pin(self.resume_planning_now(now))
    }

    fn study_status(&self, id: StudyId) -> StoreFuture<'_, Option<StudyStatus>> {
        Box::pin(async move { self.observe(reads::study_status(&self.reader, id).await) })
    }

    fn list_studies(&self, limit: u32, offset: u32) -> StoreFuture<'_, StudyList> {
        Box::pin(
            async move { self.observe(views::list_studies(&self.reader, limit, offset).await) },
        )
    }

    fn report_inputs(&self, id: StudyId) -> StoreFuture<'_, Option<ReportInputs>> {
        Box::pin(async move { self.observe(reads::report_inputs(&self.reader, id).await) })
    }

    fn cancel_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, bool> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, _| {
            Box::pin(
                async move { workflow::cascade::cancel_study(&mut SqliteTx(conn), id, now).await },
            )
        }))
    }

    fn retry_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, Option<u64>> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, ctx| {
            Box::pin(async move {
                // Its jobs not wired yet would look ready: retried once the plan is whole.
                if planning::is_planning(conn, &id.to_string()).await? {
                    return Err(StoreError::Conflict(format!(
                        "study {id} is still being planned: retry it once its plan is complete"
                    )));
                }
                workflow::retry::retry_study(&mut SqliteTx(conn), &ctx.rules, id, now).await
            })
        }))
    }

    fn claim(&self, params: ClaimParams, now: i64) -> StoreFuture<'_, Applied<Option<ClaimedJob>>> {
        Box::pin(async move { self.observe(self.writer.claim(params, now).await) })
    }

    fn heartbeat(
        &self,
        job: JobId,
        req: HeartbeatRequest,
        now: i64,
    ) -> StoreFuture<'_, HeartbeatResponse> {
        // One fenced UPDATE; when it matches nothing, only reads follow.
        Box::pin(self.write(Atomicity::NothingOnError, move |conn, ctx| {
            Box::pin(async move {
                workflow::leases::heartbeat(&mut SqliteTx(conn), &ctx.rules, job, &req, now).await
            })
        }))
    }

    fn complete(
        &self,
        job: JobId,
        req: CompleteRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<(CompleteResponse, bool)>> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, ctx| {
            Box::pin(async move {
                let mut fx = Effects::default();
                let tx = &mut SqliteTx(conn);
                let value =
                    workflow::completion::complete(tx, &ctx.rules, &mut fx, job, &req, now).await?;
                Ok(Applied { value, effects: fx })
            })
        }))
    }

    fn fail(
        &self,
        job: JobId,
        req: FailRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<FailResponse>> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, ctx| {
            Box::pin(async move {
                let mut fx = Effects::default();
                let tx = &mut SqliteTx(conn);
                let value = workflow::leases::fail(tx, &ctx.rules, &mut fx, job, &req, now).await?;
                Ok(Applied { value, effects: fx })
            })
        }))
    }

    fn release(
        &self,
        job: JobId,
        req: ReleaseRequest,
        now: i64,
    ) -> StoreFuture<'_, ReleaseResponse> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, _| {
            Box::pin(
                async move { workflow::leases::release(&mut SqliteTx(conn), job, &req, now).await },
            )
        }))
    }

    fn reap_expired(&self, now: i64) -> StoreFuture<'_, Applied<ReapStats>> {
        Box::pin(async move {
            // One bounded batch per write request, so a large backlog of expired leases never
            // holds up other writers for long.
            let mut stats = ReapStats::default();
            let mut effects = Effects::default();
            loop {
                let (batch, fx, more) = self
                    .write(Atomicity::Savepoint, move |conn, ctx| {
                        Box::pin(async move {
                            let mut fx = Effects::default();
                            let tx = &mut SqliteTx(conn);
                            let (stats, more) =
                                workflow::leases::reap_batch(tx, &ctx.rules, &mut fx, now).await?;
                            Ok((stats, fx, more))
                        })
                    })
                    .await?;
                stats.retried += batch.retried;
                stats.dead += batch.dead;
                effects.absorb(fx);
                if !more {
                    return Ok(Applied {
                        value: stats,
                        effects,
                    });
                }
            }
        })
    }

    fn prune_terminal(&self, finished_before: i64, now: i64) -> StoreFuture<'_, u64> {
        Box::pin(async move {
            let mut pruned = 0;
            loop {
                let (n, more) = self
                    .write(Atomicity::Savepoint, move |conn, _| {
                        Box::pin(maintenance::prune_terminal_batch(
                            conn,
                            finished_before,
                            now,
                        ))
                    })
                    .await?;
                pruned += n;
                if !more {
                    return Ok(pruned);
                }
            }
        })
    }

    fn compact_log(&self) -> StoreFuture<'_, LogStats> {
        Box::pin(async move {
            let mut guard = self.checkpointer.lock().await;
            let conn = guard
                .as_mut()
                .ok_or_else(|| StoreError::Commit("the store is closed".into()))?;
            let before = self.wal_bytes();
            let truncate = before > self.ctx.settings.wal_size_limit_bytes;
            // PASSIVE copies what no reader still needs, beside the writer. TRUNCATE (only
            // when the log has outgrown its limit) also waits, up to this connection's short
            // busy timeout, for readers and the writer, then empties the file; its "busy"
            // answer just means "not this time".
            let sql = if truncate {
                "PRAGMA wal_checkpoint(TRUNCATE)"
            } else {
                "PRAGMA wal_checkpoint(PASSIVE)"
            };
            let r = sqlx::query(sql).fetch_one(&mut *conn).await;
            let r = self.observe(r.map_err(StoreError::from))?;
            let busy: i64 = r.try_get(0)?;
            let log: i64 = r.try_get(1)?;
            let copied: i64 = r.try_get(2)?;
            Ok(LogStats {
                log_bytes_before: before,
                log_bytes_after: self.wal_bytes(),
                complete: busy == 0 && log == copied,
                truncated: truncate && busy == 0,
            })
        })
    }

    fn job_info(&self, job: JobId) -> StoreFuture<'_, Option<JobInfo>> {
        Box::pin(async move { self.observe(reads::job_info(&self.reader, job).await) })
    }

    fn job_counts(&self) -> StoreFuture<'_, Vec<(JobState, u64)>> {
        Box::pin(async move { self.observe(reads::job_counts(&self.reader).await) })
    }

    fn retry_came_due(&self, after: i64, upto: i64) -> StoreFuture<'_, bool> {
        Box::pin(
            async move { self.observe(reads::retry_came_due(&self.reader, after, upto).await) },
        )
    }

    fn workers(&self, since: i64) -> StoreFuture<'_, Vec<WorkerView>> {
        Box::pin(async move { self.observe(views::workers(&self.reader, since).await) })
    }

    fn close(&self) -> StoreFuture<'_, ()> {
        Box::pin(async move {
            SqliteStore::close(self).await;
            Ok(())
        })
    }

    fn start_simulation(
        &self,
        id: SimulationId,
        req: SimulateRequest,
        now: i64,
    ) -> StoreFuture<'_, bool> {
        Box::pin(self.write(Atomicity::Savepoint, move |conn, ctx| {
            Box::pin(async move {
                let attempts = ctx.rules.default_max_attempts;
                workflow::simulation::start(&mut SqliteTx(conn), attempts, &id, &req, now).await
            })
        }))
    }

    fn simulation(&self, id: SimulationId) -> StoreFuture<'_, Option<Simulation>> {
        Box::pin(async move { self.observe(simulations::simulation(&self.reader, &id).await) })
    }
}
