//! The coordinator service: the store plus the clock, configuration, counters and the
//! wake-up signal for long-polling claimers. Handlers call into this; it owns no HTTP.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::sync::{watch, Notify};

use ope::policy::{CandidateArtifact, ProblemShape};
use opesel_protocol::datasets::{DatasetInfo, DatasetOrigin, SimBehavior, SimulateRequest};
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimRequest, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest,
    FailResponse, HeartbeatRequest, HeartbeatResponse, JobInfo, JobState, ReleaseRequest,
    ReleaseResponse,
};
use opesel_protocol::studies::{BehaviorSource, CandidateSource, Estimator, Stage1, StudySpec};
use opesel_protocol::studies::{StudyList, StudyReport, StudyStatus};
use opesel_protocol::views::{DatasetStats, WorkerList, WorkerView};
use opesel_protocol::JobId;
use opesel_protocol::{Approximator, ArtifactHash, Convention, StudyId};

use crate::clock::Clock;
use crate::config::Config;
use crate::metrics::Metrics;
use crate::store::blobs::{BlobError, Blobs, Intake, Received, SpillTo, Staged};
use crate::store::postgres::PgStore;
use crate::store::sqlite::{SqliteStore, StoreSettings};
use crate::store::{
    ClaimParams, LogStats, NewDataset, ReapStats, Store, StoreError, StoreResult, StoredArtifact,
};
use crate::views::dataset::{dataset_stats, StatsCache};
use crate::views::sightings::Sightings;
use crate::workflow::claims::retry_due_spans;
use crate::workflow::Rules;

mod simulate;
pub use simulate::Simulated;

/// Why a dataset upload or simulation was refused.
#[derive(Debug, thiserror::Error)]
pub enum DatasetRejection {
    /// The dataset is malformed or invalid (`code`/`field` from `ope`'s validation).
    #[error("{message}")]
    Invalid {
        /// Stable code (`invalid_json`, `invalid_dataset`, …).
        code: &'static str,
        /// What is wrong.
        message: String,
        /// Where.
        field: Option<String>,
    },
    /// The dataset's canonical form is over the upload limit.
    #[error("the dataset is over the limit of {limit} bytes")]
    TooLarge {
        /// The limit, in bytes.
        limit: usize,
    },
    /// Storing failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// What one maintenance pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaintenanceStats {
    /// Terminal jobs whose bulky data was pruned.
    pub pruned_jobs: u64,
    /// The pass over the write-ahead log.
    pub log: LogStats,
}

/// How often the long-polling claimers of one coordinator look for retries that came due (the
/// one way a job becomes claimable that no event announces).
pub const RETRY_LOOK_PERIOD: Duration = Duration::from_millis(250);

/// The last look for retries that came due.
#[derive(Debug, Default)]
struct RetryLook {
    /// When it was taken (real time: the period is a transport concern).
    at: Option<std::time::Instant>,
    /// The coordinator's clock it looked up to; the next look starts after it.
    upto: Option<i64>,
}

/// Shared state of a running coordinator.
pub struct Coordinator {
    /// Durable state; only the coordinator talks to it.
    store: Arc<dyn Store>,
    /// The time source of every lease and backoff decision.
    pub clock: Arc<dyn Clock>,
    /// Tunables.
    pub config: Config,
    /// Event counters.
    pub metrics: Arc<Metrics>,
    /// Woken whenever jobs may have become claimable (here, or through another coordinator
    /// sharing the database).
    jobs_ready: Arc<Notify>,
    /// Clock time at start; the reaper waits `startup_grace_ms` after it.
    started_at: i64,
    /// Set on shutdown: new claims are refused so in-flight work can drain.
    draining: AtomicBool,
    /// The last look for retries that came due, shared by the long-polling claimers so that
    /// one look per period serves them all.
    retry_look: Mutex<RetryLook>,
    /// The sepsis MDP, built on first use (simulation needs π* for ε-greedy behaviour).
    sepsis: OnceLock<Arc<ope::sepsis::SepsisMdp>>,
    /// When each worker last claimed (idle workers hold no lease).
    sightings: Sightings,
    /// Statistics of the datasets looked at last.
    dataset_stats: StatsCache,
    /// Mean discounted return of each dataset a report has asked about.
    behavior_values: Mutex<HashMap<ArtifactHash, f64>>,
    /// Whether each uploaded policy a report has asked about is deterministic.
    deterministic: Mutex<HashMap<ArtifactHash, bool>>,
    /// The directory of artifact files (large artifacts), when one is in use.
    blobs: Option<Arc<Blobs>>,
}

/// An artifact's bytes for a download.
pub enum ArtifactBody {
    /// In memory (it was stored in the database).
    Bytes(Vec<u8>),
    /// A file, streamed in chunks and verified on the way ([`Blobs::stream`]): the stream
    /// ends with an error instead of its last chunk if the bytes do not match their hash.
    Stream {
        /// Its size in bytes.
        size: u64,
        /// The chunks.
        chunks: tokio::sync::mpsc::Receiver<std::io::Result<Vec<u8>>>,
    },
}

/// The artifact directory of a SQLite database without `--artifact-dir`: `<db>.artifacts`.
pub fn default_artifact_dir(db: &Path) -> std::path::PathBuf {
    let mut name = db.as_os_str().to_owned();
    name.push(".artifacts");
    std::path::PathBuf::from(name)
}

impl From<BlobError> for StoreError {
    fn from(e: BlobError) -> Self {
        match e {
            BlobError::Full(m) => StoreError::Full(m),
            BlobError::TooLarge { limit } => {
                StoreError::invalid("body", format!("over the limit of {limit} bytes"))
            }
            other => StoreError::Corrupt(other.to_string()),
        }
    }
}

/// Locks one of the coordinator's caches. A poisoned cache only holds finished values: keep
/// using it.
fn lock<T>(cache: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    cache
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The content hash of bytes.
pub fn sha256_hex(bytes: &[u8]) -> ArtifactHash {
    let digest: [u8; 32] = Sha256::digest(bytes).into();
    ArtifactHash::from_digest(&digest)
}

impl Coordinator {
    /// Opens the SQLite store at `db` (applying migrations) and builds the service.
    pub async fn open(db: &Path, config: Config, clock: Arc<dyn Clock>) -> StoreResult<Arc<Self>> {
        let metrics = Arc::new(Metrics::default());
        let settings = StoreSettings {
            lease_ttl_ms: config.lease_ttl_ms,
            heartbeat_interval_ms: config.heartbeat_interval_ms,
            default_max_attempts: config.default_max_attempts,
            max_lease_expiries: config.max_lease_expiries,
            backoff: config.backoff,
            retry_elsewhere_ms: config.retry_elsewhere_ms,
            max_write_batch: config.max_write_batch,
            wal_size_limit_bytes: config.wal_size_limit_bytes,
            max_db_pages: config.max_db_bytes.map(|b| (b / 4096).max(16)),
            skip_quick_check: config.skip_quick_check,
            one_step_scores: config.one_step_scores,
        };
        let store = SqliteStore::open(db, settings, metrics.clone()).await?;
        let dir = config
            .artifact_dir
            .clone()
            .unwrap_or_else(|| default_artifact_dir(db));
        let blobs = open_blobs(&dir, &config, false, &metrics)?;
        let now = clock.now_ms();
        let this = Self::assemble(Arc::new(store), config, clock, metrics, Some(blobs));
        this.store.resume_planning(now).await?;
        Ok(this)
    }

    /// Opens the PostgreSQL database at `url` (applying migrations; several coordinators may
    /// share it) and builds the service.
    pub async fn open_postgres(
        url: &str,
        config: Config,
        clock: Arc<dyn Clock>,
    ) -> StoreResult<Arc<Self>> {
        let metrics = Arc::new(Metrics::default());
        let rules = Rules {
            lease_ttl_ms: config.lease_ttl_ms,
            heartbeat_interval_ms: config.heartbeat_interval_ms,
            default_max_attempts: config.default_max_attempts,
            max_lease_expiries: config.max_lease_expiries,
            backoff: config.backoff,
            retry_elsewhere_ms: config.retry_elsewhere_ms,
            one_step_scores: config.one_step_scores,
        };
        let store = PgStore::open(
            url,
            rules,
            config.max_write_batch,
            config.flush_claims,
            metrics.clone(),
        )
        .await?;
        let blobs = match &config.artifact_dir {
            Some(dir) => Some(open_blobs(dir, &config, true, &metrics)?),
            None => None,
        };
        Ok(Self::assemble(
            Arc::new(store),
            config,
            clock,
            metrics,
            blobs,
        ))
    }

    /// Builds the service over any store, its artifacts all in the store (no files).
    pub fn with_store(
        store: Arc<dyn Store>,
        config: Config,
        clock: Arc<dyn Clock>,
        metrics: Arc<Metrics>,
    ) -> Arc<Self> {
        Self::assemble(store, config, clock, metrics, None)
    }

    fn assemble(
        store: Arc<dyn Store>,
        config: Config,
        clock: Arc<dyn Clock>,
        metrics: Arc<Metrics>,
        blobs: Option<Arc<Blobs>>,
    ) -> Arc<Self> {
        let started_at = clock.now_ms();
        let jobs_ready = Arc::new(Notify::new());
        store.wake_on_announcements(jobs_ready.clone());
        Arc::new(Coordinator {
            store,
            clock,
            config,
            metrics,
            jobs_ready,
            started_at,
            draining: AtomicBool::new(false),
            retry_look: Mutex::new(RetryLook::default()),
            sepsis: OnceLock::new(),
            sightings: Sightings::default(),
            dataset_stats: StatsCache::default(),
            behavior_values: Mutex::new(HashMap::new()),
            deterministic: Mutex::new(HashMap::new()),
            blobs,
        })
    }

    /// Now, by the coordinator's clock.
    pub fn now(&self) -> i64 {
        self.clock.now_ms()
    }

    /// Wakes long-polling claimers, here and on the other coordinators sharing the database.
    pub fn notify_jobs(&self) {
        self.jobs_ready.notify_waiters();
        self.store.announce_jobs();
    }

    /// Stops granting new leases (shutdown); heartbeats and results are still accepted.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        // Only this coordinator's claimers need to see it.
        self.jobs_ready.notify_waiters();
    }

    /// Whether the coordinator is shutting down.
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Claims a job, waiting up to `wait_ms` (capped) for one to become available.
    ///
    /// The wait is in real time (it is a transport concern); which jobs are claimable and the
    /// lease expiry use the coordinator's clock. A waiter claims again only when woken: by
    /// every event that can make a job claimable (here, or announced by another coordinator),
    /// and by a retry whose time has come, which one waiter per [`RETRY_LOOK_PERIOD`] looks
    /// for on behalf of all (so a thousand idle claimers cost one cheap read per period, not
    /// a thousand claims).
    pub async fn claim(&self, req: ClaimRequest) -> StoreResult<Option<ClaimedJob>> {
        let wait = Duration::from_millis(req.wait_ms.min(self.config.max_claim_wait_ms));
        let deadline = tokio::time::Instant::now() + wait;
        self.sightings.saw(&req.worker_id, self.now());
        let params = ClaimParams {
            worker_id: req.worker_id,
            kinds: req.kinds,
        };
        loop {
            if self.is_draining() {
                return Ok(None);
            }
            // Register interest before looking, so a notification between the look and the
            // wait is not lost.
            let notified = self.jobs_ready.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let claimed = self.store.claim(params.clone(), self.now()).await?;
            claimed.effects.record(&self.metrics);
            if let Some(job) = claimed.value {
                Metrics::add(&self.metrics.claims, 1);
                return Ok(Some(job));
            }
            loop {
                let now = tokio::time::Instant::now();
                if now >= deadline {
                    return Ok(None);
                }
                let nap = (deadline - now).min(RETRY_LOOK_PERIOD);
                if tokio::time::timeout(nap, notified.as_mut()).await.is_ok() {
                    break;
                }
                if self.retry_came_due().await {
                    break;
                }
            }
        }
    }

    /// Looks for retries that came due since the last look, unless another waiter looked less
    /// than [`RETRY_LOOK_PERIOD`] ago; when one did, wakes every waiter (this one claims again
    /// by the answer).
    async fn retry_came_due(&self) -> bool {
        let now = self.now();
        let after = {
            let mut look = self.retry_look.lock().unwrap_or_else(|e| e.into_inner());
            let real = std::time::Instant::now();
            if look
                .at
                .is_some_and(|at| real.duration_since(at) < RETRY_LOOK_PERIOD)
            {
                return false;
            }
            look.at = Some(real);
            // The first look covers every retry due so far.
            let after = look.upto.unwrap_or(i64::MIN).min(now);
            look.upto = Some(now);
            after
        };
        // A retry comes due for the other workers first and for its last worker later: both.
        for (from, to) in retry_due_spans(self.config.retry_elsewhere_ms, after, now) {
            match self.store.retry_came_due(from, to).await {
                Ok(true) => {
                    self.jobs_ready.notify_waiters();
                    return true;
                }
                Ok(false) => {}
                Err(e) => {
                    // A claim says what is wrong with the store; this look is only a hint.
                    tracing::debug!(error = %e, "looking for retries that came due");
                    return false;
                }
            }
        }
        false
    }

    /// Extends a lease (the holder of a cancelled job learns it here).
    pub async fn heartbeat(
        &self,
        job: JobId,
        req: HeartbeatRequest,
    ) -> StoreResult<HeartbeatResponse> {
        let r = self.store.heartbeat(job, req, self.now()).await;
        self.count_fenced(r)
    }

    /// Records a completion (its dependents, the gate, the study's end), then wakes claimers
    /// when it made jobs available. Counters are recorded after the commit.
    pub async fn complete(
        &self,
        job: JobId,
        req: CompleteRequest,
    ) -> StoreResult<CompleteResponse> {
        let applied = self.count_fenced(self.store.complete(job, req, self.now()).await)?;
        applied.effects.record(&self.metrics);
        let (resp, fresh) = applied.value;
        if fresh {
            Metrics::add(&self.metrics.completions, 1);
            Metrics::add(&self.metrics.promotions, resp.promoted as u64);
        }
        if resp.promoted > 0 {
            self.notify_jobs();
        }
        Ok(resp)
    }

    /// Records a failed attempt; wakes claimers when the job is retryable.
    pub async fn fail(&self, job: JobId, req: FailRequest) -> StoreResult<FailResponse> {
        let applied = self.count_fenced(self.store.fail(job, req, self.now()).await)?;
        applied.effects.record(&self.metrics);
        if applied.value.state == JobState::Retryable {
            self.notify_jobs();
        }
        Ok(applied.value)
    }

    /// Gives a job back without using up an attempt; wakes claimers.
    pub async fn release(&self, job: JobId, req: ReleaseRequest) -> StoreResult<ReleaseResponse> {
        let resp = self.count_fenced(self.store.release(job, req, self.now()).await)?;
        self.notify_jobs();
        Ok(resp)
    }

    /// Counts a write refused by the lease fence.
    fn count_fenced<T>(&self, r: StoreResult<T>) -> StoreResult<T> {
        if let Err(StoreError::StaleLease(_) | StoreError::JobCancelled(_)) = &r {
            Metrics::add(&self.metrics.fenced_writes, 1);
        }
        r
    }

    /// Cancels a study's unfinished jobs; false when there is no such study.
    pub async fn cancel_study(&self, id: StudyId) -> StoreResult<bool> {
        self.store.cancel_study(id, self.now()).await
    }

    /// Runs a failed study's dead and cancelled jobs again (see [`crate::workflow::retry`]);
    /// `None` when there is no such study, else how many jobs run again. Claimers waiting on
    /// a long poll are woken.
    pub async fn retry_study(&self, id: StudyId) -> StoreResult<Option<u64>> {
        let revived = self.store.retry_study(id, self.now()).await?;
        if revived.is_some() {
            self.notify_jobs();
        }
        Ok(revived)
    }

    /// Checks the database answers and no artifact file was found damaged (readiness).
    pub async fn ready(&self) -> StoreResult<()> {
        self.store.ready().await?;
        match self.blobs.as_ref().and_then(|b| b.damage()) {
            Some(damage) => Err(StoreError::Damaged(damage)),
            None => Ok(()),
        }
    }

    /// Number of jobs in each state.
    pub async fn job_counts(&self) -> StoreResult<Vec<(JobState, u64)>> {
        self.store.job_counts().await
    }

    /// A job's state and history.
    pub async fn job_info(&self, job: JobId) -> StoreResult<Option<JobInfo>> {
        self.store.job_info(job).await
    }

    /// Stores bytes under their (already verified) hash; idempotent. Above the inline
    /// threshold, with an artifact directory, they become a file.
    pub async fn put_artifact(
        &self,
        hash: ArtifactHash,
        bytes: Vec<u8>,
    ) -> StoreResult<ArtifactInfo> {
        match &self.blobs {
            Some(blobs) if bytes.len() > blobs.inline_max() => {
                let size = bytes.len() as u64;
                let (b, h) = (blobs.clone(), hash.clone());
                tokio::task::spawn_blocking(move || b.write_bytes(&h, &bytes))
                    .await
                    .map_err(|e| StoreError::Corrupt(format!("artifact file task: {e}")))??;
                self.store.put_artifact_file(hash, size, self.now()).await
            }
            _ => self.store.put_artifact(hash, bytes, self.now()).await,
        }
    }

    /// Where an upload's bytes go as they arrive: memory up to the inline threshold, then a
    /// file in the artifact directory (without one, memory up to the upload limit, which
    /// then stays below what the database holds in one value).
    pub fn artifact_intake(&self) -> Intake {
        let to = match &self.blobs {
            Some(b) => SpillTo::Artifact(b.clone()),
            None => SpillTo::Memory,
        };
        Intake::new(to, self.config.max_upload_bytes as u64)
    }

    /// Where a dataset upload's raw body goes before it is parsed: a scratch file (in the
    /// artifact directory, else the system's temporary directory), never memory.
    pub fn scratch_intake(&self) -> Intake {
        let dir = match &self.blobs {
            Some(b) => b.dir().to_owned(),
            None => std::env::temp_dir(),
        };
        Intake::new(SpillTo::Scratch(dir), self.config.max_upload_bytes as u64)
    }

    /// Stores an upload received by [`Coordinator::artifact_intake`] whose hash the caller
    /// has checked: a file is installed under its hash (durable) before its row is written.
    pub async fn put_received(&self, received: Received) -> StoreResult<ArtifactInfo> {
        match received {
            Received::Memory(bytes, hash) => self.store.put_artifact(hash, bytes, self.now()).await,
            Received::File(staged) => {
                let size = staged.size;
                let hash = tokio::task::spawn_blocking(move || staged.install())
                    .await
                    .map_err(|e| StoreError::Corrupt(format!("artifact file task: {e}")))??;
                self.store.put_artifact_file(hash, size, self.now()).await
            }
        }
    }

    /// Stores a validated dataset (and its bytes as an artifact); idempotent.
    pub async fn put_dataset(&self, dataset: NewDataset) -> StoreResult<DatasetInfo> {
        let dataset = self.to_file_if_large(dataset).await?;
        self.store.put_dataset(dataset, self.now()).await
    }

    /// A dataset whose canonical bytes are above the inline threshold, as a file (with an
    /// artifact directory).
    async fn to_file_if_large(&self, mut dataset: NewDataset) -> StoreResult<NewDataset> {
        let Some(blobs) = &self.blobs else {
            return Ok(dataset);
        };
        if dataset.in_file || dataset.bytes.len() <= blobs.inline_max() {
            return Ok(dataset);
        }
        let (b, h) = (blobs.clone(), dataset.info.id.clone());
        let bytes = std::mem::take(&mut dataset.bytes);
        tokio::task::spawn_blocking(move || b.write_bytes(&h, &bytes))
            .await
            .map_err(|e| StoreError::Corrupt(format!("artifact file task: {e}")))??;
        dataset.in_file = true;
        Ok(dataset)
    }

    /// An artifact's bytes (a file is read whole and verified against its hash).
    pub async fn get_artifact(&self, hash: ArtifactHash) -> StoreResult<Option<Vec<u8>>> {
        self.read_artifact(hash).await
    }

    async fn read_artifact(&self, hash: ArtifactHash) -> StoreResult<Option<Vec<u8>>> {
        match self.store.get_artifact(hash.clone()).await? {
            None => Ok(None),
            Some(StoredArtifact::Inline(bytes)) => Ok(Some(bytes)),
            Some(StoredArtifact::File { size }) => {
                let blobs = self.blobs_for(&hash)?;
                let bytes = tokio::task::spawn_blocking(move || blobs.read_verified(&hash, size))
                    .await
                    .map_err(|e| StoreError::Corrupt(format!("artifact file task: {e}")))??;
                Ok(Some(bytes))
            }
        }
    }

    /// An artifact for a download: its bytes, or a verified stream of its file.
    pub async fn open_artifact(&self, hash: ArtifactHash) -> StoreResult<Option<ArtifactBody>> {
        match self.store.get_artifact(hash.clone()).await? {
            None => Ok(None),
            Some(StoredArtifact::Inline(bytes)) => Ok(Some(ArtifactBody::Bytes(bytes))),
            Some(StoredArtifact::File { size }) => {
                let chunks = self.blobs_for(&hash)?.stream(&hash, size)?;
                Ok(Some(ArtifactBody::Stream { size, chunks }))
            }
        }
    }

    fn blobs_for(&self, hash: &ArtifactHash) -> StoreResult<Arc<Blobs>> {
        self.blobs.clone().ok_or_else(|| {
            StoreError::Corrupt(format!(
                "artifact {hash} is stored as a file, but this coordinator has no artifact \
                 directory (--artifact-dir)"
            ))
        })
    }

    /// A dataset's summary.
    pub async fn get_dataset(&self, id: ArtifactHash) -> StoreResult<Option<DatasetInfo>> {
        self.store.get_dataset(id).await
    }

    /// A study's status and progress.
    pub async fn study_status(&self, id: StudyId) -> StoreResult<Option<StudyStatus>> {
        self.store.study_status(id).await
    }

    /// A page of the studies, newest first.
    pub async fn list_studies(&self, limit: u32, offset: u32) -> StoreResult<StudyList> {
        self.store.list_studies(limit, offset).await
    }

    /// Everything a study's report is computed from.
    pub async fn report_inputs(
        &self,
        id: StudyId,
    ) -> StoreResult<Option<crate::report::ReportInputs>> {
        self.store.report_inputs(id).await
    }

    /// The study's report: [`crate::report::build`] on what the store recorded, with what the
    /// coordinator reads beside it: the behaviour policy's own value, and whether each
    /// candidate is deterministic (where ε-softening was applied).
    pub async fn study_report(&self, id: StudyId) -> StoreResult<Option<StudyReport>> {
        let Some(inputs) = self.store.report_inputs(id).await? else {
            return Ok(None);
        };
        let mut report = crate::report::build(&inputs);
        report.behavior_value = self.behavior_value(&inputs.spec.validation_dataset).await?;
        let mut deterministic = Vec::with_capacity(inputs.candidates.len());
        for c in &inputs.candidates {
            deterministic.push(match (&inputs.spec.candidates, &c.policy) {
                // Trained candidates are greedy policies, before and after training.
                (CandidateSource::FqiGrid(_), _) => Some(true),
                (CandidateSource::Uploaded { .. }, Some(policy)) => {
                    self.is_deterministic(policy).await?
                }
                (CandidateSource::Uploaded { .. }, None) => None,
            });
        }
        crate::report::set_softening(&mut report, inputs.spec.selection.epsilon, &deterministic);
        Ok(Some(report))
    }

    /// Whether an uploaded policy is deterministic (`ope::policy::is_stochastic_artifact`),
    /// read once per artifact and remembered: artifacts never change. `None` when it is not
    /// stored.
    async fn is_deterministic(&self, policy: &ArtifactHash) -> StoreResult<Option<bool>> {
        if let Some(d) = lock(&self.deterministic).get(policy) {
            return Ok(Some(*d));
        }
        let Some(bytes) = self.read_artifact(policy.clone()).await? else {
            return Ok(None);
        };
        let deterministic =
            tokio::task::spawn_blocking(move || !ope::policy::is_stochastic_artifact(&bytes))
                .await
                .map_err(|e| StoreError::Corrupt(format!("policy kind task failed: {e}")))?;
        lock(&self.deterministic).insert(policy.clone(), deterministic);
        Ok(Some(deterministic))
    }

    /// Lets queued writes commit, then closes the store (at shutdown).
    pub async fn close_store(&self) -> StoreResult<()> {
        self.store.close().await
    }

    /// One reaper pass, unless still within the startup grace period.
    pub async fn reap(&self) -> StoreResult<ReapStats> {
        let now = self.now();
        if now < self.started_at + self.config.startup_grace_ms {
            return Ok(ReapStats::default());
        }
        let reaped = self.store.reap_expired(now).await?;
        reaped.effects.record(&self.metrics);
        let stats = reaped.value;
        if stats.retried > 0 {
            self.notify_jobs();
        }
        Ok(stats)
    }

    /// One maintenance pass: prunes the bulky data of terminal jobs of finished studies older
    /// than `retention_ms` (see [`Store::prune_terminal`] for what is kept), then checkpoints
    /// the WAL so it cannot grow without bound.
    pub async fn maintain(&self) -> StoreResult<MaintenanceStats> {
        let now = self.now();
        let pruned_jobs = self
            .store
            .prune_terminal(now.saturating_sub(self.config.retention_ms), now)
            .await?;
        Metrics::add(&self.metrics.pruned_jobs, pruned_jobs);
        let log = self.store.compact_log().await?;
        Ok(MaintenanceStats { pruned_jobs, log })
    }

    /// Runs the reaper every `reaper_interval_ms` and maintenance every
    /// `maintenance_interval_ms` until `shutdown` turns true.
    pub fn spawn_reaper(
        self: &Arc<Self>,
        mut shutdown: watch::Receiver<bool>,
    ) -> tokio::task::JoinHandle<()> {
        let this = self.clone();
        tokio::spawn(async move {
            let every = |ms: u64| {
                let mut t = tokio::time::interval(Duration::from_millis(ms.max(1)));
                t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                t
            };
            let mut reap = every(this.config.reaper_interval_ms);
            let mut maintain = every(this.config.maintenance_interval_ms);
            loop {
                tokio::select! {
                    _ = reap.tick() => {
                        if let Err(e) = this.reap().await {
                            tracing::warn!(error = %e, "reaper pass failed");
                        }
                    }
                    _ = maintain.tick() => {
                        match this.maintain().await {
                            Ok(m) => tracing::debug!(?m, "maintenance pass"),
                            Err(e) => tracing::warn!(error = %e, "maintenance pass failed"),
                        }
                    }
                    _ = shutdown.changed() => return,
                }
                if *shutdown.borrow() {
                    return;
                }
            }
        })
    }

    /// The workers seen in the last `window_ms`: those holding leases or with attempts
    /// finished in the window (from the store) and those that only claimed (from memory).
    pub async fn workers(&self, window_ms: i64) -> StoreResult<WorkerList> {
        let now = self.now();
        let since = now.saturating_sub(window_ms);
        let mut workers = self.store.workers(since).await?;
        for (id, at) in self.sightings.since(since) {
            match workers.iter_mut().find(|w| w.worker_id == id) {
                Some(w) => w.last_seen_at = w.last_seen_at.max(at),
                None => workers.push(WorkerView {
                    worker_id: id,
                    last_seen_at: at,
                    last_heartbeat_at: None,
                    running: Vec::new(),
                    attempts_completed: 0,
                    attempts_failed: 0,
                    cpu_seconds: 0.0,
                }),
            }
        }
        workers.sort_by(|a, b| {
            b.last_seen_at
                .cmp(&a.last_seen_at)
                .then(a.worker_id.cmp(&b.worker_id))
        });
        Ok(WorkerList { since, workers })
    }

    /// A dataset's statistics (None when there is no such dataset), computed from its stored
    /// bytes on a blocking thread and cached.
    pub async fn dataset_stats(&self, id: ArtifactHash) -> StoreResult<Option<Arc<DatasetStats>>> {
        if let Some(s) = self.dataset_stats.get(&id) {
            return Ok(Some(s));
        }
        if self.store.get_dataset(id.clone()).await?.is_none() {
            return Ok(None);
        }
        let Some(bytes) = self.read_artifact(id.clone()).await? else {
            return Ok(None);
        };
        let stats = tokio::task::spawn_blocking(move || {
            ope::dataset::Dataset::from_json_slice(&bytes).map(|d| dataset_stats(&d))
        })
        .await
        .map_err(|e| StoreError::Corrupt(format!("dataset statistics task: {e}")))?
        .map_err(|e| StoreError::Corrupt(format!("stored dataset {id}: {e}")))?;
        let stats = Arc::new(stats);
        self.dataset_stats.put(id, stats.clone());
        Ok(Some(stats))
    }

    /// Validates an uploaded dataset (its raw body in a scratch file from
    /// [`Coordinator::scratch_intake`]) and stores its canonical JSON under its content hash.
    pub async fn upload_dataset(&self, raw: Staged) -> Result<DatasetInfo, DatasetRejection> {
        // Parsing (from the file, buffered: never a copy of the body in memory), writing the
        // canonical form (to a file when large), hashing it and freeing the parsed episodes
        // all take time in proportion to the size: none of it runs on the async runtime.
        let to = match &self.blobs {
            Some(b) => SpillTo::Artifact(b.clone()),
            None => SpillTo::Memory,
        };
        let limit = self.config.max_upload_bytes as u64;
        let parsed = tokio::task::spawn_blocking(move || canonical_of_upload(&raw, to, limit))
            .await
            .map_err(|e| StoreError::Corrupt(format!("validation task failed: {e}")))??;
        let (info, canonical) = parsed;
        match canonical {
            Received::Memory(bytes, _) => {
                self.store_dataset(NewDataset {
                    info,
                    bytes,
                    in_file: false,
                })
                .await
            }
            Received::File(staged) => {
                tokio::task::spawn_blocking(move || staged.install())
                    .await
                    .map_err(|e| StoreError::Corrupt(format!("artifact file task: {e}")))?
                    .map_err(StoreError::from)?;
                self.store_dataset(NewDataset {
                    info,
                    bytes: Vec::new(),
                    in_file: true,
                })
                .await
            }
        }
    }

    /// Checks a simulation request and turns it into the simulator's options: episodes within
    /// `max_simulated_episodes`, the dataset's worst-case size
    /// ([`ope::sepsis::convert::json_size_bound`]) within the largest artifact the store holds
    /// ([`Coordinator::largest_artifact_bytes`]), the stream it walks within
    /// `max_simulation_cost`, and a valid behaviour. Whether it then runs here or on a worker,
    /// a request refused here is refused with a 422 naming the field.
    pub fn simulation_options(
        &self,
        req: &SimulateRequest,
    ) -> Result<ope::sepsis::convert::GenerateOptions, DatasetRejection> {
        let invalid = |field: &str, message: String| DatasetRejection::Invalid {
            code: opesel_protocol::error::codes::INVALID_INPUT,
            message,
            field: Some(field.to_owned()),
        };
        if req.episodes == 0 || req.episodes > self.config.max_simulated_episodes {
            return Err(invalid(
                "episodes",
                format!("must be in 1..={}", self.config.max_simulated_episodes),
            ));
        }
        let convention = match req.convention {
            Convention::Native => ope::dataset::Convention::Native,
            Convention::TangWiens2021 => ope::dataset::Convention::TangWiens2021,
        };
        // Refused before anything is simulated: the bound holds whatever the stream gives.
        let limit = self.largest_artifact_bytes();
        let bound = ope::sepsis::convert::json_size_bound(u64::from(req.episodes), convention);
        if bound > limit {
            return Err(invalid(
                "episodes",
                format!(
                    "{} episodes may make a dataset of up to {bound} bytes (each of at most {} \
                     steps), over the limit of {limit} bytes; at most {} episodes are sure to \
                     fit",
                    req.episodes,
                    ope::sepsis::convert::max_episode_steps(convention),
                    ope::sepsis::convert::episodes_within(limit, convention),
                ),
            ));
        }
        let cost = simulation_cost(req);
        if cost > self.config.max_simulation_cost {
            return Err(invalid(
                "skip",
                format!(
                    "the simulation costs skip + {EPISODE_COST} × episodes = {cost} episode \
                     steps of the stream; this coordinator simulates at most {} per request",
                    self.config.max_simulation_cost
                ),
            ));
        }
        let behavior = match req.behavior {
            SimBehavior::Uniform => ope::sepsis::Behavior::Uniform,
            SimBehavior::EpsilonGreedy { epsilon } => {
                if !(epsilon.is_finite() && (0.0..=1.0).contains(&epsilon)) {
                    return Err(invalid(
                        "behavior.epsilon",
                        "must be a number in [0, 1]".into(),
                    ));
                }
                ope::sepsis::Behavior::EpsilonGreedy(epsilon)
            }
            SimBehavior::Constant { action } => {
                if action >= 8 {
                    return Err(invalid("behavior.action", "must be in 0..8".into()));
                }
                ope::sepsis::Behavior::Constant(action)
            }
        };
        Ok(ope::sepsis::convert::GenerateOptions {
            behavior,
            episodes: req.episodes as u64,
            seed: req.seed,
            skip: req.skip,
            convention,
        })
    }

    /// Generates a dataset with the sepsis simulator (on a blocking thread) and stores it,
    /// inside the coordinator whatever its size: [`Coordinator::simulate`] does so only up to
    /// `max_inline_simulated_episodes` and plans a job beyond. What it may cost is bounded
    /// before anything runs ([`Coordinator::simulation_options`]).
    pub async fn simulate_dataset(
        &self,
        req: SimulateRequest,
    ) -> Result<DatasetInfo, DatasetRejection> {
        let options = self.simulation_options(&req)?;
        let invalid = |field: &str, message: String| DatasetRejection::Invalid {
            code: opesel_protocol::error::codes::INVALID_INPUT,
            message,
            field: Some(field.to_owned()),
        };
        let mdp = self
            .sepsis
            .get_or_init(|| Arc::new(ope::sepsis::SepsisMdp::new()))
            .clone();
        // Dropped with this future when the client goes away: the simulation then stops
        // within a few milliseconds instead of running to its end for nobody.
        let cancel = CancelOnDrop(ope::nn::CancelToken::new());
        let token = cancel.0.clone();
        let running = Running::start(self.metrics.clone());
        let origin = DatasetOrigin::Simulated {
            request: req.clone(),
        };
        // Simulating, serializing, hashing and freeing the episodes all run on a blocking
        // thread, never on the async runtime.
        let generated = tokio::task::spawn_blocking(move || {
            let _running = running;
            let generated = ope::sepsis::convert::generate_cancellable(&mdp, &options, &token);
            generated.map(|d| NewDataset::of(&d, d.to_json_vec(), origin))
        });
        let generated = {
            let abandoned = AbandonedCount(&self.metrics, &cancel.0);
            let generated = generated.await;
            std::mem::forget(abandoned);
            generated
        }
        .map_err(|e| StoreError::Corrupt(format!("simulation task failed: {e}")))?;
        drop(cancel);
        let new = generated.map_err(|e| invalid("behavior", e.to_string()))?;
        // The bound checked above makes this unreachable; kept as the store's own guard.
        if new.bytes.len() as u64 > self.largest_artifact_bytes() {
            return Err(invalid(
                "episodes",
                format!(
                    "the dataset is {} bytes, over the limit of {} bytes; simulate fewer \
                     episodes",
                    new.bytes.len(),
                    self.largest_artifact_bytes()
                ),
            ));
        }
        self.store_dataset(new).await
    }

    /// Checks what a study needs of its datasets' contents (the store checks references),
    /// then creates it. Only a logged-behaviour study reads a dataset here: every step with an
    /// action of its validation data must carry a propensity, or the study is refused with a
    /// 422 naming `behavior` and the first step without one.
    pub async fn create_study(&self, spec: StudySpec) -> StoreResult<StudyId> {
        // The spec's own rules first (the store plans it again inside its transaction), so a
        // bad spec is reported as such before any content is read.
        crate::planner::plan(&spec).map_err(|e| StoreError::invalid(e.field, e.message))?;
        self.check_uploaded_policies(&spec).await?;
        if spec.behavior == BehaviorSource::Logged {
            let id = spec.validation_dataset.clone();
            let table = match &spec.behavior_table {
                None => None,
                Some(t) => Some(self.read_artifact(t.clone()).await?.ok_or_else(|| {
                    StoreError::invalid("behavior_table", format!("artifact {t} was not uploaded"))
                })?),
            };
            // A missing dataset is reported by the store, with its field.
            if let Some(bytes) = self.read_artifact(id.clone()).await? {
                let checked = tokio::task::spawn_blocking(move || {
                    let data = ope::dataset::Dataset::from_json_slice(&bytes)
                        .map_err(|e| ("behavior", e.to_string()))?;
                    match table {
                        Some(t) => ope::policy::ActionTable::behaviour_of(&t, &data)
                            .map(|_| ())
                            .map_err(|m| ("behavior_table", m)),
                        None => data.transition_propensities().map(|_| ()).map_err(|e| {
                            let place = e.field().map(|f| format!(" at {f}")).unwrap_or_default();
                            ("behavior", format!("{place}: {e}"))
                        }),
                    }
                })
                .await
                .map_err(|e| StoreError::Corrupt(format!("propensity check failed: {e}")))?;
                if let Err((field, message)) = checked {
                    return Err(StoreError::invalid(
                        field,
                        format!("validation dataset {id}{message}"),
                    ));
                }
            }
        }
        // Planned on a task of its own: a client that leaves does not stop the plan halfway.
        let store = self.store.clone();
        let now = self.now();
        tokio::spawn(async move { store.create_study(spec, now).await })
            .await
            .map_err(|e| StoreError::Corrupt(format!("study creation task failed: {e}")))?
    }

    /// The mean discounted return of a stored dataset's episodes (the behaviour policy's own
    /// value), computed once per dataset and remembered: datasets never change.
    pub async fn behavior_value(&self, id: &ArtifactHash) -> StoreResult<Option<f64>> {
        if let Some(v) = self.lock_values().get(id) {
            return Ok(Some(*v));
        }
        let Some(bytes) = self.read_artifact(id.clone()).await? else {
            return Ok(None);
        };
        let value = tokio::task::spawn_blocking(move || {
            ope::dataset::Dataset::from_json_slice(&bytes)
                .ok()
                .map(|d| d.mean_discounted_return())
        })
        .await
        .map_err(|e| StoreError::Corrupt(format!("behaviour value task failed: {e}")))?;
        if let Some(v) = value {
            self.lock_values().insert(id.clone(), v);
        }
        Ok(value)
    }

    fn lock_values(&self) -> std::sync::MutexGuard<'_, HashMap<ArtifactHash, f64>> {
        lock(&self.behavior_values)
    }

    /// Decodes every uploaded candidate and checks it fits the validation dataset, so that a
    /// policy no worker could run is refused now (422 naming `candidates.policies[i].policy`,
    /// the policy and the problem) instead of failing a job later. An ONNX model is loaded and
    /// run on every state of the dataset (its input width, output width or action range, and
    /// finite outputs checked, on a blocking thread). Missing datasets and artifacts are left
    /// to the store, which names them.
    async fn check_uploaded_policies(&self, spec: &StudySpec) -> StoreResult<()> {
        let CandidateSource::Uploaded { policies } = &spec.candidates else {
            return Ok(());
        };
        let Some(data) = self
            .store
            .get_dataset(spec.validation_dataset.clone())
            .await?
        else {
            return Ok(());
        };
        let problem = ProblemShape {
            n_actions: data.n_actions as usize,
            feature_dim: data.feature_dim as usize,
            n_states: data.n_states.map(|n| n as usize),
            n_steps: Some(data.steps as usize),
        };
        let sel = &spec.selection;
        let uses_am = sel.stage1 == Stage1::Am || sel.extra_estimators.contains(&Estimator::Am);
        let tabular = spec.approximator == Approximator::Tabular;
        // ONNX candidates are run on every state of the validation dataset, read once.
        let mut states: Option<Arc<ope::dataset::Dataset>> = None;
        for (i, p) in policies.iter().enumerate() {
            let Some(bytes) = self.read_artifact(p.policy.clone()).await? else {
                continue;
            };
            let refuse = |problem: String| {
                StoreError::invalid(
                    format!("candidates.policies[{i}].policy"),
                    format!(
                        "policy {:?} ({}) does not fit validation dataset {}: {problem}",
                        p.name, p.policy, spec.validation_dataset
                    ),
                )
            };
            if ope::onnx::is_onnx(&bytes) {
                if tabular {
                    return Err(refuse(
                        "ONNX models are scored by the neural estimators (approximator: neural)"
                            .into(),
                    ));
                }
                let data = match &states {
                    Some(d) => d.clone(),
                    None => {
                        let Some(raw) = self.read_artifact(spec.validation_dataset.clone()).await?
                        else {
                            return Ok(());
                        };
                        let data = tokio::task::spawn_blocking(move || {
                            ope::dataset::Dataset::from_json_slice(&raw).map(Arc::new)
                        })
                        .await
                        .map_err(|e| StoreError::Corrupt(format!("dataset read failed: {e}")))?
                        .map_err(|e| StoreError::Corrupt(format!("stored dataset: {e}")))?;
                        states = Some(data.clone());
                        data
                    }
                };
                let native = spec.convention == Convention::Native;
                let refits = spec.uncertainty.fqe_refits > 0;
                let checked = tokio::task::spawn_blocking(move || {
                    let model = ope::onnx::OnnxPolicy::from_artifact(&bytes)
                        .map_err(|e| format!("not a usable ONNX policy: {e}"))?;
                    if model.is_stochastic() && !native {
                        return Err(format!(
                            "a stochastic ONNX policy (`{}` output) needs the native convention",
                            model.output().name()
                        ));
                    }
                    if model.is_stochastic() && refits {
                        return Err(format!(
                            "FQE refits take greedy candidates; a stochastic ONNX policy (`{}` \
                             output) is scored without them: set uncertainty.fqe_refits to 0",
                            model.output().name()
                        ));
                    }
                    model.check_on(&data).map_err(|e| e.to_string())
                })
                .await
                .map_err(|e| StoreError::Corrupt(format!("ONNX policy check failed: {e}")))?;
                checked.map_err(refuse)?;
                continue;
            }
            match CandidateArtifact::decode(tabular, &bytes, problem) {
                Err(problem) => return Err(refuse(problem)),
                Ok(CandidateArtifact::Table(_)) => {
                    let why = if tabular {
                        Some("action tables are scored by the neural estimators (approximator: neural)")
                    } else if uses_am {
                        Some(
                            "AM rolls a policy out in its fitted model, reaching states an \
                             action table does not cover: score tables with WIS, FQE and WDR",
                        )
                    } else if spec.convention != Convention::Native {
                        Some("action tables need the native convention")
                    } else if spec.ground_truth {
                        Some("ground truth evaluates policies on every simulator state, which an action table does not cover")
                    } else if spec.uncertainty.fqe_refits > 0 {
                        Some(
                            "FQE refits fit on resamples of the validation episodes, whose steps \
                             an action table (one row per validation step) does not follow: \
                             set uncertainty.fqe_refits to 0",
                        )
                    } else {
                        None
                    };
                    if let Some(why) = why {
                        return Err(refuse(why.to_owned()));
                    }
                }
                Ok(_) => {}
            }
        }
        Ok(())
    }

    async fn store_dataset(&self, new: NewDataset) -> Result<DatasetInfo, DatasetRejection> {
        Ok(self.put_dataset(new).await?)
    }
}

/// What one simulated episode costs, in skipped episodes: generating an episode also
/// converts, serializes, hashes and stores it.
pub const EPISODE_COST: u64 = 4;

/// The cost of a simulation request in skipped-episode units (`skip + EPISODE_COST ·
/// episodes`), which bounds the coordinator CPU it takes (about 1.5 µs per unit).
pub fn simulation_cost(req: &SimulateRequest) -> u64 {
    req.skip
        .saturating_add(EPISODE_COST.saturating_mul(u64::from(req.episodes)))
}

/// Counts a simulation in `simulations_running` for as long as it is alive (it moves into
/// the blocking task, so the gauge says whether the CPU is still being spent).
struct Running(Arc<Metrics>);

impl Running {
    fn start(metrics: Arc<Metrics>) -> Running {
        Metrics::add(&metrics.simulations_running, 1);
        Running(metrics)
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.0
            .simulations_running
            .fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Cancels its token when dropped.
struct CancelOnDrop(ope::nn::CancelToken);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

/// Counts a simulation whose request future was dropped before it finished (the client
/// left); forgotten when it finishes.
struct AbandonedCount<'a>(&'a Metrics, &'a ope::nn::CancelToken);

impl Drop for AbandonedCount<'_> {
    fn drop(&mut self) {
        self.1.cancel();
        Metrics::add(&self.0.simulations_abandoned, 1);
        tracing::info!("simulation stopped: its client left");
    }
}

impl NewDataset {
    /// The row to store for a validated dataset `d` whose canonical bytes are `bytes`: its id
    /// is their SHA-256, its summary read off `d` (creation time and `created` are the
    /// store's to fill).
    pub fn of(d: &ope::dataset::Dataset, bytes: Vec<u8>, origin: DatasetOrigin) -> NewDataset {
        let info = dataset_info(d, sha256_hex(&bytes), bytes.len() as u64, origin);
        NewDataset {
            info,
            bytes,
            in_file: false,
        }
    }
}

/// The summary of a validated dataset `d` whose canonical bytes hash to `id` and number
/// `size` (creation time and `created` are the store's to fill).
fn dataset_info(
    d: &ope::dataset::Dataset,
    id: ArtifactHash,
    size: u64,
    origin: DatasetOrigin,
) -> DatasetInfo {
    DatasetInfo {
        id,
        episodes: d.episodes.len() as u64,
        steps: d.n_steps() as u64,
        // Validation bounds these far below u32::MAX; saturate rather than wrap regardless.
        feature_dim: u32::try_from(d.feature_dim).unwrap_or(u32::MAX),
        n_actions: u32::try_from(d.n_actions).unwrap_or(u32::MAX),
        n_states: d.n_states.map(|n| u32::try_from(n).unwrap_or(u32::MAX)),
        gamma: d.gamma,
        bytes: size,
        origin,
        created_at: 0,
        created: false,
    }
}

/// Opens the artifact directory `dir` (see [`Blobs::open`]).
fn open_blobs(
    dir: &Path,
    config: &Config,
    shared: bool,
    metrics: &Arc<Metrics>,
) -> StoreResult<Arc<Blobs>> {
    Blobs::open(dir, config.inline_artifact_bytes, shared, metrics.clone())
        .map(Arc::new)
        .map_err(|e| {
            StoreError::Open(format!(
                "cannot use the artifact directory {}: {e}",
                dir.display()
            ))
        })
}

/// Parses an uploaded dataset from its scratch file and writes its canonical form into
/// `to` (on a blocking thread): its summary and the canonical bytes, or why it was refused.
fn canonical_of_upload(
    raw: &Staged,
    to: SpillTo,
    limit: u64,
) -> Result<(DatasetInfo, Received), DatasetRejection> {
    let path = raw.path();
    let open = || std::fs::File::open(path).map(|f| std::io::BufReader::with_capacity(1 << 20, f));
    let read_failed =
        |e: std::io::Error| StoreError::Corrupt(format!("reading the uploaded dataset: {e}"));
    let d = ope::dataset::Dataset::from_json_reader(open)
        .map_err(read_failed)?
        .map_err(|e| DatasetRejection::Invalid {
            code: e.code(),
            message: e.to_string(),
            field: e.field(),
        })?;
    // The canonical form can be longer than what was sent (`1` becomes `1.0`); it is what
    // is stored, so it is what the limit holds.
    let mut spill = crate::store::blobs::Spill::new(to, limit);
    let written = d.write_json(std::io::BufWriter::with_capacity(64 << 10, &mut spill));
    if written.is_err() {
        return Err(match spill.finish() {
            Err(BlobError::TooLarge { limit }) => DatasetRejection::TooLarge {
                limit: limit as usize,
            },
            Err(e) => StoreError::from(e).into(),
            Ok(_) => StoreError::Corrupt("writing the canonical dataset failed".into()).into(),
        });
    }
    let canonical = spill.finish().map_err(|e| match e {
        BlobError::TooLarge { limit } => DatasetRejection::TooLarge {
            limit: limit as usize,
        },
        e => StoreError::from(e).into(),
    })?;
    let (id, size) = match &canonical {
        Received::Memory(bytes, hash) => (hash.clone(), bytes.len() as u64),
        Received::File(staged) => (
            staged
                .hash
                .clone()
                .ok_or_else(|| StoreError::Corrupt("an unhashed canonical dataset".into()))?,
            staged.size,
        ),
    };
    let info = dataset_info(&d, id, size, DatasetOrigin::Uploaded);
    drop(d);
    Ok((info, canonical))
}
