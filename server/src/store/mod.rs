//! Durable state behind one trait, so the coordinator never sees SQL: the embedded
//! [`sqlite::SqliteStore`] and [`postgres::PgStore`], which several coordinator replicas can
//! share. A backend runs the rules of [`crate::workflow`] inside its transactions by
//! implementing [`crate::workflow::Tx`]; it decides nothing itself. `server/tests/conformance`
//! checks the guarantees below once per backend.
//!
//! # Guarantees every backend must keep
//!
//! - a successful return means the write is committed and on disk;
//! - a claim leases a job to exactly one caller: `(job, attempt)` is never handed out twice;
//! - heartbeat, complete, fail and release change nothing unless `(attempt, lease_token)` is
//!   the job's current lease ([`StoreError::StaleLease`] otherwise);
//! - a job has at most one result; re-posting the same completion returns the first response;
//! - completing a job, promoting its dependents, the two-stage gate and finishing the study
//!   commit together or not at all;
//! - the reaper only touches leases that have expired.

use std::future::Future;
use std::pin::Pin;

use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobKind, JobState, ReleaseRequest,
    ReleaseResponse,
};
use opesel_protocol::simulations::{Simulation, SimulationId};
use opesel_protocol::studies::{StudyList, StudySpec, StudyStatus};
use opesel_protocol::views::WorkerView;
use opesel_protocol::{ArtifactHash, JobId, StudyId};

use crate::report::ReportInputs;
use crate::workflow::model::Applied;

pub mod blobs;
pub mod codec;
pub mod postgres;
pub(crate) mod schema;
pub mod sqlite;

/// Errors of the store, classified so the API can pick the status code.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// No such row.
    #[error("{what} {id} not found")]
    NotFound {
        /// What was looked for.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// The lease in the request is not the job's current lease.
    #[error("{0}")]
    StaleLease(String),
    /// The job was cancelled.
    #[error("job {0} was cancelled")]
    JobCancelled(i64),
    /// The request conflicts with the stored state (e.g. a different completion).
    #[error("{0}")]
    Conflict(String),
    /// The request is well-formed but refers to something invalid.
    #[error("{field}: {message}")]
    Invalid {
        /// Path of the offending field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Stored data that cannot be read back (a bug or a damaged file, never input).
    #[error("corrupt stored data: {0}")]
    Corrupt(String),
    /// The database failed.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying migrations failed.
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The write transaction this request ran in did not commit (its effects are gone).
    #[error("write not committed: {0}")]
    Commit(String),
    /// The database file failed its integrity check at start.
    #[error("{0}")]
    Damaged(String),
    /// The database cannot take the request now (locked, connection lost): retry later.
    #[error("the database is unavailable: {0}")]
    Unavailable(String),
    /// The database (or its disk, or its size limit) is full: writes fail until space frees.
    #[error("the database is full: {0}")]
    Full(String),
    /// The database cannot be opened at start (unreachable, credentials refused, a schema
    /// newer than this binary): one line saying which.
    #[error("{0}")]
    Open(String),
}

impl StoreError {
    /// Shorthand for [`StoreError::Invalid`].
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        StoreError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Result of a store call.
pub type StoreResult<T> = Result<T, StoreError>;

/// The future a store call returns (boxed so the trait can be used as `dyn Store`).
pub type StoreFuture<'a, T> = Pin<Box<dyn Future<Output = StoreResult<T>> + Send + 'a>>;

/// A validated dataset ready to be stored.
#[derive(Debug, Clone)]
pub struct NewDataset {
    /// Everything but `created`/`created_at`, which the store fills in.
    pub info: DatasetInfo,
    /// Canonical JSON bytes (hash = `info.id`); empty when `in_file`.
    pub bytes: Vec<u8>,
    /// The bytes are the artifact file named `info.id` (already durable), not `bytes`.
    pub in_file: bool,
}

/// An artifact as the database holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoredArtifact {
    /// Its bytes, in the row.
    Inline(Vec<u8>),
    /// The row says its bytes are the file named by its hash ([`blobs`]), of this size.
    File {
        /// Its size in bytes.
        size: u64,
    },
}

/// A claim's parameters.
#[derive(Debug, Clone)]
pub struct ClaimParams {
    /// Who is claiming.
    pub worker_id: String,
    /// Kinds it accepts (empty = all).
    pub kinds: Vec<JobKind>,
}

/// What one reaper pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReapStats {
    /// Expired leases returned to `retryable`.
    pub retried: u32,
    /// Expired leases whose job had no attempt left (now `dead`).
    pub dead: u32,
}

/// What one pass over the backend's write-ahead log did (SQLite copies its WAL back into the
/// database; a backend that manages its own log reports zeros and `complete`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LogStats {
    /// Size of the log before the pass, in bytes.
    pub log_bytes_before: u64,
    /// Its size after.
    pub log_bytes_after: u64,
    /// Whether every frame was copied back (false while a reader still needs old frames).
    pub complete: bool,
    /// Whether the log was truncated (it had outgrown its size limit).
    pub truncated: bool,
}

/// The coordinator's storage.
pub trait Store: Send + Sync + 'static {
    /// Checks the database answers (readiness).
    fn ready(&self) -> StoreFuture<'_, ()>;

    /// Stores bytes under their (already verified) hash; idempotent.
    fn put_artifact(
        &self,
        hash: ArtifactHash,
        bytes: Vec<u8>,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo>;
    /// Records an artifact whose bytes are a durable file named by its hash ([`blobs`]), of
    /// `size` bytes; idempotent (an artifact already stored keeps its row).
    fn put_artifact_file(
        &self,
        hash: ArtifactHash,
        size: u64,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo>;
    /// Reads an artifact: its bytes, or where they are.
    fn get_artifact(&self, hash: ArtifactHash) -> StoreFuture<'_, Option<StoredArtifact>>;

    /// Stores a validated dataset (and its bytes as an artifact); idempotent.
    fn put_dataset(&self, dataset: NewDataset, now: i64) -> StoreFuture<'_, DatasetInfo>;
    /// Reads a dataset's summary.
    fn get_dataset(&self, id: ArtifactHash) -> StoreFuture<'_, Option<DatasetInfo>>;

    /// Validates the spec's references, plans the study and stores it with its jobs.
    fn create_study(&self, spec: StudySpec, now: i64) -> StoreFuture<'_, StudyId>;
    /// Finishes planning the studies a previous run stopped in the middle of planning (a
    /// store that plans a study in one transaction never leaves one); returns how many.
    fn resume_planning(&self, now: i64) -> StoreFuture<'_, u64> {
        let _ = now;
        Box::pin(async { Ok(0) })
    }
    /// A study's status and progress.
    fn study_status(&self, id: StudyId) -> StoreFuture<'_, Option<StudyStatus>>;
    /// Studies `offset..offset + limit`, newest first, with their progress and the total.
    fn list_studies(&self, limit: u32, offset: u32) -> StoreFuture<'_, StudyList>;
    /// Everything the report is computed from.
    fn report_inputs(&self, id: StudyId) -> StoreFuture<'_, Option<ReportInputs>>;
    /// Cancels a study's unfinished jobs; false when there is no such study.
    fn cancel_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, bool>;
    /// Runs a failed study's dead and cancelled jobs again; `None` when there is no such
    /// study, else how many jobs were revived.
    fn retry_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, Option<u64>>;

    /// Leases the next claimable job, if any.
    fn claim(&self, params: ClaimParams, now: i64) -> StoreFuture<'_, Applied<Option<ClaimedJob>>>;
    /// Extends a lease.
    fn heartbeat(
        &self,
        job: JobId,
        req: HeartbeatRequest,
        now: i64,
    ) -> StoreFuture<'_, HeartbeatResponse>;
    /// Records a result, promotes dependents, runs the gate, finishes the study. The flag says
    /// whether it was recorded now (false for the replay of an identical completion).
    fn complete(
        &self,
        job: JobId,
        req: CompleteRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<(CompleteResponse, bool)>>;
    /// Records a failed attempt.
    fn fail(
        &self,
        job: JobId,
        req: FailRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<FailResponse>>;
    /// Gives a job back without using up an attempt.
    fn release(
        &self,
        job: JobId,
        req: ReleaseRequest,
        now: i64,
    ) -> StoreFuture<'_, ReleaseResponse>;
    /// Returns expired leases to `retryable` or `dead`.
    fn reap_expired(&self, now: i64) -> StoreFuture<'_, Applied<ReapStats>>;
    /// Drops the bulky data of terminal jobs that finished before `finished_before` and
    /// whose study is no longer running: their specs and per-attempt error texts. Studies,
    /// candidates, scores, gate decisions, results and attempt outcomes and costs (all a
    /// report or a replayed completion reads) are kept. Returns how many jobs were pruned.
    fn prune_terminal(&self, finished_before: i64, now: i64) -> StoreFuture<'_, u64>;
    /// Keeps the backend's write-ahead log from growing without bound (SQLite: copies it back
    /// into the database, truncating it when it has outgrown its limit).
    fn compact_log(&self) -> StoreFuture<'_, LogStats>;

    /// A job's state and history.
    fn job_info(&self, job: JobId) -> StoreFuture<'_, Option<JobInfo>>;
    /// Number of jobs in each state.
    fn job_counts(&self) -> StoreFuture<'_, Vec<(JobState, u64)>>;
    /// Whether a retryable job's `retry_at` lies in `(after, upto]`: a retry that came due in
    /// that span, which no event announces (long-polling claimers look again when it did).
    fn retry_came_due(&self, after: i64, upto: i64) -> StoreFuture<'_, bool>;
    /// Workers holding a lease now or with an attempt finished at or after `since`, most
    /// recently seen first.
    fn workers(&self, since: i64) -> StoreFuture<'_, Vec<WorkerView>>;

    /// Tells the other coordinators sharing this database that jobs may have become
    /// claimable, so that their long-polling claimers look again. Returns at once; a database
    /// that one coordinator serves alone has nobody to tell.
    fn announce_jobs(&self) {}

    /// Wakes `claimers` whenever another coordinator sharing this database announced jobs
    /// ([`Store::announce_jobs`]), until the store is closed.
    fn wake_on_announcements(&self, claimers: std::sync::Arc<tokio::sync::Notify>) {
        let _ = claimers;
    }

    /// Lets queued writes commit, then closes every connection (at shutdown, so the next
    /// start finds a checkpointed file). Later calls fail.
    fn close(&self) -> StoreFuture<'_, ()>;

    /// Gives simulation `id` of `req` a `generate_dataset` job unless it has a live or
    /// completed one ([`crate::workflow::simulation::start`]); true when a job was planned.
    fn start_simulation(
        &self,
        id: SimulationId,
        req: SimulateRequest,
        now: i64,
    ) -> StoreFuture<'_, bool>;
    /// A simulation as the API shows it ([`crate::workflow::simulation::view`]).
    fn simulation(&self, id: SimulationId) -> StoreFuture<'_, Option<Simulation>>;
}
