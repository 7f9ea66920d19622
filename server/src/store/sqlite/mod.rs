//! The SQLite backend: one file in WAL mode, one writer connection, a pool of readers.
//!
//! # Locking model
//!
//! - Every write goes through the single-connection `writer` pool, so writers never contend
//!   for the SQLite write lock among themselves and `SQLITE_BUSY` cannot arise between them.
//! - Every multi-statement write is a `BEGIN IMMEDIATE` transaction: it takes the write lock
//!   up front, so a read-then-write inside it can never fail with a deferred-upgrade
//!   `SQLITE_BUSY`, and what it read stays true until it commits.
//! - Single-statement writes (claim, heartbeat) run in autocommit mode; one statement is
//!   atomic on its own.
//! - Readers use a separate read-only pool; in WAL mode they see the last committed snapshot
//!   and never block the writer. Read handlers keep their transactions short.
//! - `synchronous = FULL`: a commit returns only once the WAL is fsynced, so a 2xx means the
//!   write survives a power loss.
//!
//! Every statement carries a comment on its locking and fencing assumption.

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};

use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobState, ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::studies::{StudySpec, StudyStatus, StudySummary};
use opesel_protocol::{ArtifactHash, JobId, StudyId};

use super::{ClaimParams, NewDataset, ReapStats, Store, StoreError, StoreFuture, StoreResult};
use crate::config::Backoff;
use crate::metrics::Metrics;
use crate::report::ReportInputs;

mod artifacts;
mod jobs;
mod studies;

/// Scheduling settings the store applies inside its transactions.
#[derive(Debug, Clone)]
pub struct StoreSettings {
    /// Lease duration granted by claims and heartbeats.
    pub lease_ttl_ms: i64,
    /// Heartbeat period suggested to workers.
    pub heartbeat_interval_ms: i64,
    /// Attempts per job unless the study says otherwise.
    pub default_max_attempts: u32,
    /// Retry schedule.
    pub backoff: Backoff,
}

/// The SQLite store.
pub struct SqliteStore {
    writer: SqlitePool,
    reader: SqlitePool,
    settings: StoreSettings,
    metrics: Arc<Metrics>,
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
            .pragma("journal_size_limit", "67108864");
        // The writer opens first and switches the file to WAL: a read-only connection could not.
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(
                base.clone()
                    .create_if_missing(true)
                    .journal_mode(SqliteJournalMode::Wal),
            )
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(base.read_only(true))
            .await?;
        Ok(SqliteStore {
            writer,
            reader,
            settings,
            metrics,
        })
    }

    /// Closes both pools (checkpointing the WAL).
    pub async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }

    /// Starts a write transaction that holds the write lock from its first statement.
    async fn begin_write(&self) -> StoreResult<Transaction<'static, Sqlite>> {
        Ok(self.writer.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Counts busy errors on the way out, so the metric proves the single-writer claim.
    fn observe<T>(&self, r: StoreResult<T>) -> StoreResult<T> {
        if let Err(e) = &r {
            if e.is_busy() {
                Metrics::add(&self.metrics.sqlite_busy, 1);
            }
        }
        r
    }
}

/// Parses stored JSON, mapping failure to [`StoreError::Corrupt`].
fn from_json<T: serde::de::DeserializeOwned>(what: &str, s: &str) -> StoreResult<T> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}

/// Serializes for storage (cannot fail for our types; mapped to Corrupt just in case).
fn to_json<T: serde::Serialize>(v: &T) -> StoreResult<String> {
    serde_json::to_string(v).map_err(|e| StoreError::Corrupt(format!("serialize: {e}")))
}

fn parse_state(s: &str) -> StoreResult<JobState> {
    JobState::from_str(s).map_err(StoreError::Corrupt)
}

fn parse_hash(s: &str) -> StoreResult<ArtifactHash> {
    ArtifactHash::parse(s).map_err(|e| StoreError::Corrupt(e.to_string()))
}

impl Store for SqliteStore {
    fn ready(&self) -> StoreFuture<'_, ()> {
        Box::pin(async move {
            // Read pool only; proves the file opens and the schema is there.
            sqlx::query("SELECT COUNT(*) FROM _sqlx_migrations")
                .fetch_one(&self.reader)
                .await?;
            Ok(())
        })
    }

    fn put_artifact(
        &self,
        hash: ArtifactHash,
        bytes: Vec<u8>,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo> {
        Box::pin(async move {
            let r = artifacts::put_artifact(self, hash, bytes, now).await;
            self.observe(r)
        })
    }

    fn get_artifact(&self, hash: ArtifactHash) -> StoreFuture<'_, Option<Vec<u8>>> {
        Box::pin(async move { self.observe(artifacts::get_artifact(self, hash).await) })
    }

    fn put_dataset(&self, dataset: NewDataset, now: i64) -> StoreFuture<'_, DatasetInfo> {
        Box::pin(async move { self.observe(artifacts::put_dataset(self, dataset, now).await) })
    }

    fn get_dataset(&self, id: ArtifactHash) -> StoreFuture<'_, Option<DatasetInfo>> {
        Box::pin(async move { self.observe(artifacts::get_dataset(&self.reader, &id).await) })
    }

    fn create_study(&self, spec: StudySpec, now: i64) -> StoreFuture<'_, StudyId> {
        Box::pin(async move { self.observe(studies::create_study(self, spec, now).await) })
    }

    fn study_status(&self, id: StudyId) -> StoreFuture<'_, Option<StudyStatus>> {
        Box::pin(async move { self.observe(studies::study_status(self, id).await) })
    }

    fn list_studies(&self, limit: u32) -> StoreFuture<'_, Vec<StudySummary>> {
        Box::pin(async move { self.observe(studies::list_studies(self, limit).await) })
    }

    fn report_inputs(&self, id: StudyId) -> StoreFuture<'_, Option<ReportInputs>> {
        Box::pin(async move { self.observe(studies::report_inputs(self, id).await) })
    }

    fn cancel_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, bool> {
        Box::pin(async move { self.observe(studies::cancel_study(self, id, now).await) })
    }

    fn claim(&self, params: ClaimParams, now: i64) -> StoreFuture<'_, Option<ClaimedJob>> {
        Box::pin(async move { self.observe(jobs::claim(self, params, now).await) })
    }

    fn heartbeat(
        &self,
        job: JobId,
        req: HeartbeatRequest,
        now: i64,
    ) -> StoreFuture<'_, HeartbeatResponse> {
        Box::pin(async move { self.observe(jobs::heartbeat(self, job, req, now).await) })
    }

    fn complete(
        &self,
        job: JobId,
        req: CompleteRequest,
        now: i64,
    ) -> StoreFuture<'_, CompleteResponse> {
        Box::pin(async move { self.observe(jobs::complete(self, job, req, now).await) })
    }

    fn fail(&self, job: JobId, req: FailRequest, now: i64) -> StoreFuture<'_, FailResponse> {
        Box::pin(async move { self.observe(jobs::fail(self, job, req, now).await) })
    }

    fn release(
        &self,
        job: JobId,
        req: ReleaseRequest,
        now: i64,
    ) -> StoreFuture<'_, ReleaseResponse> {
        Box::pin(async move { self.observe(jobs::release(self, job, req, now).await) })
    }

    fn reap_expired(&self, now: i64) -> StoreFuture<'_, ReapStats> {
        Box::pin(async move { self.observe(jobs::reap_expired(self, now).await) })
    }

    fn job_info(&self, job: JobId) -> StoreFuture<'_, Option<JobInfo>> {
        Box::pin(async move { self.observe(jobs::job_info(self, job).await) })
    }

    fn job_counts(&self) -> StoreFuture<'_, Vec<(JobState, u64)>> {
        Box::pin(async move { self.observe(jobs::job_counts(self).await) })
    }
}
