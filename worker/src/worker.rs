//! The claim loop: lease jobs, keep their leases alive, run them, and deliver their outcomes.
//!
//! # Life of a job on this worker
//!
//! 1. A slot is free (at most `concurrency` jobs run at once), so the loop long-polls
//!    `POST /v1/jobs/claim`; network faults back off exponentially.
//! 2. A task is spawned for the job. It starts a heartbeat task right away, on the async
//!    runtime, so a kernel busy on its blocking thread can never starve it. A heartbeat that
//!    reports the job cancelled, or a 409 (the lease was lost), sets the job's cancel flag.
//! 3. Inputs are fetched by hash through the local [`ArtifactCache`]; the spec's dataset is
//!    loaded parsed through the [`DatasetCache`] (parsed once per worker, see
//!    [`crate::datasets`]).
//! 4. The kernel runs on a blocking thread (`spawn_blocking`) under `catch_unwind`; its thread
//!    CPU time is measured there.
//! 5. A result is made durable first, without the coordinator: its artifacts go to the local
//!    cache and the completion to the [`Outbox`]. Then the artifacts are uploaded and the
//!    completion posted, retrying until the coordinator answers 2xx or 409: a result is
//!    computed once per attempt and survives coordinator restarts (and worker restarts: a new
//!    worker on the same cache directory re-sends what it finds in the outbox).
//!    A failure is reported with its retryable classification.
//! 6. A failure of this worker's own machine (the cache directory unwritable or full) counts
//!    towards the circuit breaker ([`crate::breaker`]): after a few in a row the loop stops
//!    claiming, logs why, and probes the machine until it works again.
//!
//! # Shutdown
//!
//! When the shutdown future resolves the loop stops claiming, lets running jobs finish for up
//! to `shutdown_grace`, then cancels the rest and releases their leases (a release does not use
//! up an attempt), and waits a bounded time for pending deliveries. Undelivered results stay in
//! the outbox for the next start.

use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use opesel_protocol::jobs::{
    ClaimRequest, ClaimedJob, CompleteRequest, FailRequest, HeartbeatRequest, JobKind,
    ReleaseRequest,
};
use opesel_protocol::{ArtifactHash, JobId};
use serde::{Deserialize, Serialize};
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;
use tracing::Instrument;

use crate::backoff::{Backoff, BackoffPolicy};
use crate::breaker::{BreakerPolicy, CircuitBreaker};
use crate::cache::{artifact_hash, ArtifactCache, CacheError};
use crate::client::{ClientError, CoordinatorClient};
use crate::cputime::{JobCost, Stopwatch};
use crate::datasets::{DatasetCache, Loaded, Source};
use crate::outbox::{Outbox, OutboxError};
use crate::runner::{spec_byte_inputs, spec_dataset, JobInputs, JobOutput, JobRunner};
use crate::{CancelFlag, JobError};

/// Everything a worker needs to know to start.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Base URL of the coordinator (`http://host:port`).
    pub coordinator: String,
    /// Bearer token.
    pub token: String,
    /// Name recorded with each attempt (default: host name and pid).
    pub worker_id: String,
    /// Jobs run at once.
    pub concurrency: usize,
    /// Kinds to claim; empty means every kind.
    pub kinds: Vec<JobKind>,
    /// Where artifacts and undelivered results are kept.
    pub cache_dir: PathBuf,
    /// Long-poll wait of one claim request.
    pub claim_wait: Duration,
    /// How long running jobs may take to finish after a shutdown request before they are
    /// cancelled and released.
    pub shutdown_grace: Duration,
    /// Backoff after network faults.
    pub backoff: BackoffPolicy,
    /// Attempts to fetch one input artifact before the job fails (retryably).
    pub fetch_attempts: u32,
    /// When repeated failures of this machine pause claiming, and how it is probed.
    pub breaker: BreakerPolicy,
    /// Estimated bytes of parsed datasets kept in memory for the next job (least recently
    /// used evicted first; 0 keeps none, and every load after the first reads the binary
    /// file on disk).
    pub dataset_memory_bytes: u64,
}

/// The default [`WorkerConfig::dataset_memory_bytes`]: 1 GiB, three datasets of a million
/// steps of 48 features.
pub const DEFAULT_DATASET_MEMORY_BYTES: u64 = 1 << 30;

impl WorkerConfig {
    /// A configuration with the defaults: one job per core, every kind, 10 s long-polls, 30 s
    /// shutdown grace.
    pub fn new(coordinator: &str, token: &str, cache_dir: PathBuf) -> Self {
        Self {
            coordinator: coordinator.to_owned(),
            token: token.to_owned(),
            worker_id: default_worker_id(),
            concurrency: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            kinds: Vec::new(),
            cache_dir,
            claim_wait: Duration::from_secs(10),
            shutdown_grace: Duration::from_secs(30),
            backoff: BackoffPolicy::default(),
            fetch_attempts: 5,
            breaker: BreakerPolicy::default(),
            dataset_memory_bytes: DEFAULT_DATASET_MEMORY_BYTES,
        }
    }
}

/// `host-pid`: enough to tell workers apart in the coordinator's attempt history.
pub fn default_worker_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".to_owned());
    format!("{host}-{}", std::process::id())
}

/// Why the worker stopped with an error (as opposed to a requested shutdown).
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The cache directory is unusable.
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// The outbox is unusable.
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    /// The coordinator refused the claim for a reason retrying cannot fix (bad token, a kind
    /// it does not know): running on would only spin.
    #[error("the coordinator refuses this worker's claims: {0}")]
    ClaimRejected(ClientError),
    /// The configuration is unusable.
    #[error("invalid worker configuration: {0}")]
    Config(String),
}

/// What happened to the jobs this worker claimed, counted for logs and tests.
#[derive(Debug, Default)]
pub struct WorkerStats {
    /// Jobs leased.
    pub claimed: AtomicU64,
    /// Results the coordinator acknowledged.
    pub completed: AtomicU64,
    /// Failures the coordinator acknowledged.
    pub failed: AtomicU64,
    /// Jobs stopped because the coordinator cancelled them.
    pub cancelled: AtomicU64,
    /// Jobs released during shutdown.
    pub released: AtomicU64,
    /// Outcomes dropped on a 409 (the lease had been lost).
    pub stale: AtomicU64,
    /// Kernel runs started (a re-delivered result does not run its kernel again).
    pub kernel_runs: AtomicU64,
    /// Failures of this worker's machine (cache or outbox unwritable), jobs failed by them
    /// and results kept only in memory alike.
    pub infrastructure_failures: AtomicU64,
    /// Times the circuit breaker opened (claiming paused).
    pub breaker_opened: AtomicU64,
    /// Whether claiming is paused right now.
    pub claiming_paused: AtomicBool,
    /// Dataset loads that fetched and parsed the JSON.
    pub dataset_parses: AtomicU64,
    /// Dataset loads served by the binary file on disk.
    pub dataset_disk_hits: AtomicU64,
    /// Dataset loads served from memory.
    pub dataset_memory_hits: AtomicU64,
    /// Binary dataset files that failed their checks (removed and rebuilt).
    pub dataset_cache_rejected: AtomicU64,
    /// Wall microseconds of the loads that parsed.
    pub dataset_parse_micros: AtomicU64,
    /// Wall microseconds of the loads from disk.
    pub dataset_disk_micros: AtomicU64,
    /// Wall microseconds of the loads from memory.
    pub dataset_memory_micros: AtomicU64,
}

impl WorkerStats {
    /// A plain copy of the counters.
    pub fn snapshot(&self) -> StatsSnapshot {
        StatsSnapshot {
            claimed: self.claimed.load(Ordering::Relaxed),
            completed: self.completed.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
            cancelled: self.cancelled.load(Ordering::Relaxed),
            released: self.released.load(Ordering::Relaxed),
            stale: self.stale.load(Ordering::Relaxed),
            kernel_runs: self.kernel_runs.load(Ordering::Relaxed),
            infrastructure_failures: self.infrastructure_failures.load(Ordering::Relaxed),
            breaker_opened: self.breaker_opened.load(Ordering::Relaxed),
            claiming_paused: self.claiming_paused.load(Ordering::Relaxed),
            dataset_parses: self.dataset_parses.load(Ordering::Relaxed),
            dataset_disk_hits: self.dataset_disk_hits.load(Ordering::Relaxed),
            dataset_memory_hits: self.dataset_memory_hits.load(Ordering::Relaxed),
            dataset_cache_rejected: self.dataset_cache_rejected.load(Ordering::Relaxed),
            dataset_parse_micros: self.dataset_parse_micros.load(Ordering::Relaxed),
            dataset_disk_micros: self.dataset_disk_micros.load(Ordering::Relaxed),
            dataset_memory_micros: self.dataset_memory_micros.load(Ordering::Relaxed),
        }
    }

    /// Counts one dataset load.
    fn record_load(&self, loaded: &Loaded) {
        let (count, micros) = match loaded.source {
            Source::Parsed => (&self.dataset_parses, &self.dataset_parse_micros),
            Source::Disk => (&self.dataset_disk_hits, &self.dataset_disk_micros),
            Source::Memory => (&self.dataset_memory_hits, &self.dataset_memory_micros),
        };
        count.fetch_add(1, Ordering::Relaxed);
        micros.fetch_add((loaded.seconds * 1e6) as u64, Ordering::Relaxed);
        if loaded.rejected {
            self.dataset_cache_rejected.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// A copy of [`WorkerStats`] at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatsSnapshot {
    /// See [`WorkerStats::claimed`].
    pub claimed: u64,
    /// See [`WorkerStats::completed`].
    pub completed: u64,
    /// See [`WorkerStats::failed`].
    pub failed: u64,
    /// See [`WorkerStats::cancelled`].
    pub cancelled: u64,
    /// See [`WorkerStats::released`].
    pub released: u64,
    /// See [`WorkerStats::stale`].
    pub stale: u64,
    /// See [`WorkerStats::kernel_runs`].
    pub kernel_runs: u64,
    /// See [`WorkerStats::infrastructure_failures`].
    pub infrastructure_failures: u64,
    /// See [`WorkerStats::breaker_opened`].
    pub breaker_opened: u64,
    /// See [`WorkerStats::claiming_paused`].
    pub claiming_paused: bool,
    /// See [`WorkerStats::dataset_parses`].
    pub dataset_parses: u64,
    /// See [`WorkerStats::dataset_disk_hits`].
    pub dataset_disk_hits: u64,
    /// See [`WorkerStats::dataset_memory_hits`].
    pub dataset_memory_hits: u64,
    /// See [`WorkerStats::dataset_cache_rejected`].
    pub dataset_cache_rejected: u64,
    /// See [`WorkerStats::dataset_parse_micros`].
    pub dataset_parse_micros: u64,
    /// See [`WorkerStats::dataset_disk_micros`].
    pub dataset_disk_micros: u64,
    /// See [`WorkerStats::dataset_memory_micros`].
    pub dataset_memory_micros: u64,
}

/// A completion waiting in the outbox.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PendingCompletion {
    job_id: JobId,
    request: CompleteRequest,
}

/// State shared by the loop and every job task.
struct Shared {
    config: WorkerConfig,
    client: CoordinatorClient,
    cache: ArtifactCache,
    datasets: DatasetCache,
    outbox: Outbox,
    runner: Arc<dyn JobRunner>,
    stats: Arc<WorkerStats>,
    /// Pauses claiming while this machine keeps failing jobs.
    breaker: CircuitBreaker,
    /// Becomes true when running jobs must stop (the shutdown grace ran out).
    abandon: watch::Receiver<bool>,
    /// Becomes true when deliveries must give up retrying (the final deadline passed).
    give_up: watch::Receiver<bool>,
}

/// A worker, ready to run.
pub struct Worker {
    config: WorkerConfig,
    runner: Arc<dyn JobRunner>,
    stats: Arc<WorkerStats>,
}

impl Worker {
    /// A worker that runs jobs with `runner`.
    pub fn new(config: WorkerConfig, runner: Arc<dyn JobRunner>) -> Result<Self, WorkerError> {
        if config.concurrency == 0 {
            return Err(WorkerError::Config("concurrency must be at least 1".into()));
        }
        Ok(Self {
            config,
            runner,
            stats: Arc::new(WorkerStats::default()),
        })
    }

    /// The live counters (shared with the running worker).
    pub fn stats(&self) -> Arc<WorkerStats> {
        Arc::clone(&self.stats)
    }

    /// Runs until `shutdown` resolves (then shuts down gracefully) or a fatal error.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()>,
    ) -> Result<StatsSnapshot, WorkerError> {
        let client = CoordinatorClient::for_worker(
            &self.config.coordinator,
            &self.config.token,
            &self.config.worker_id,
        )
        .map_err(|e| WorkerError::Config(e.to_string()))?;
        let cache = ArtifactCache::open(&self.config.cache_dir)?;
        let datasets =
            DatasetCache::open(&self.config.cache_dir, self.config.dataset_memory_bytes)?;
        let outbox = Outbox::open(&self.config.cache_dir)?;
        let (abandon_tx, abandon) = watch::channel(false);
        let (give_up_tx, give_up) = watch::channel(false);
        let breaker = CircuitBreaker::new(self.config.breaker);
        let shared = Arc::new(Shared {
            breaker,
            config: self.config,
            client,
            cache,
            datasets,
            outbox,
            runner: self.runner,
            stats: Arc::clone(&self.stats),
            abandon,
            give_up,
        });

        let mut tasks = JoinSet::new();
        // Results computed by an earlier run of a worker on this cache directory.
        for (key, pending) in shared.outbox.load_all::<PendingCompletion>()? {
            tracing::info!(job = %pending.job_id, attempt = pending.request.attempt, "re-posting a stored result");
            let shared = Arc::clone(&shared);
            tasks.spawn(async move { deliver_completion(&shared, &key, &pending, None).await });
        }

        let outcome = claim_loop(&shared, &mut tasks, shutdown).await;

        // Stop: first let running jobs finish, then cancel and release them, then give up on
        // deliveries (their results stay in the outbox).
        let grace = shared.config.shutdown_grace;
        if !tasks.is_empty() {
            tracing::info!(running = tasks.len(), ?grace, "waiting for running jobs");
        }
        if !drain_within(&mut tasks, grace).await {
            tracing::warn!(
                running = tasks.len(),
                "grace period over: cancelling running jobs"
            );
            let _ = abandon_tx.send(true);
            if !drain_within(&mut tasks, grace.max(Duration::from_secs(5))).await {
                let _ = give_up_tx.send(true);
                if !drain_within(&mut tasks, Duration::from_secs(5)).await {
                    tasks.abort_all();
                    while tasks.join_next().await.is_some() {}
                }
            }
        }
        outcome.map(|()| shared.stats.snapshot())
    }
}

/// Waits for every task to end, for at most `limit`; true if they all ended.
async fn drain_within(tasks: &mut JoinSet<()>, limit: Duration) -> bool {
    let all = async {
        while let Some(joined) = tasks.join_next().await {
            if let Err(err) = joined {
                if err.is_panic() {
                    tracing::error!(%err, "a job task panicked");
                }
            }
        }
    };
    tokio::time::timeout(limit, all).await.is_ok()
}

async fn claim_loop(
    shared: &Arc<Shared>,
    tasks: &mut JoinSet<()>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), WorkerError> {
    tokio::pin!(shutdown);
    let slots = Arc::new(Semaphore::new(shared.config.concurrency));
    let mut backoff = Backoff::new(shared.config.backoff, seed_from(&shared.config.worker_id));
    let request = ClaimRequest {
        worker_id: shared.config.worker_id.clone(),
        kinds: shared.config.kinds.clone(),
        wait_ms: shared.config.claim_wait.as_millis() as u64,
    };
    loop {
        // Forget finished tasks so the set does not grow without bound.
        while let Some(joined) = tasks.try_join_next() {
            if let Err(err) = joined {
                tracing::error!(%err, "a job task ended abnormally");
            }
        }
        let permit = tokio::select! {
            biased;
            () = &mut shutdown => return Ok(()),
            permit = Arc::clone(&slots).acquire_owned() => match permit {
                Ok(p) => p,
                Err(_) => return Ok(()),
            },
        };
        if shared.breaker.open_reason().is_some()
            && !probe_until_healthy(shared, &mut shutdown).await
        {
            return Ok(());
        }
        // A claim in flight is not abandoned on shutdown: the coordinator may already have
        // leased a job for it, which is then released at once rather than left to expire.
        let claim = shared.client.claim(&request);
        tokio::pin!(claim);
        let early = tokio::select! {
            biased;
            answer = &mut claim => Some(answer),
            () = &mut shutdown => None,
        };
        let (answer, stopping) = match early {
            Some(answer) => (answer, false),
            None => (claim.await, true),
        };
        match answer {
            Ok(response) => {
                backoff.reset();
                if let Some(job) = response.job {
                    shared.stats.claimed.fetch_add(1, Ordering::Relaxed);
                    if stopping {
                        release(shared, &job).await;
                        return Ok(());
                    }
                    let shared = Arc::clone(shared);
                    let span = tracing::info_span!(
                        "job",
                        id = %job.job_id,
                        kind = %job.kind,
                        attempt = job.attempt
                    );
                    tasks.spawn(
                        async move {
                            run_job(&shared, job).await;
                            drop(permit);
                        }
                        .instrument(span),
                    );
                } else if stopping {
                    return Ok(());
                }
            }
            Err(err) if err.is_transient() => {
                if stopping {
                    return Ok(());
                }
                // At least the wait the coordinator asked for (it sends one while draining).
                let delay = backoff
                    .next_delay()
                    .max(err.retry_after().unwrap_or_default());
                tracing::warn!(%err, ?delay, "claim failed; backing off");
                tokio::select! {
                    () = &mut shutdown => return Ok(()),
                    () = tokio::time::sleep(delay) => {}
                }
            }
            Err(err) => return Err(WorkerError::ClaimRejected(err)),
        }
    }
}

/// Called with the breaker open: probes this machine on the breaker's backoff schedule until
/// a probe succeeds (then closes the breaker and returns true) or shutdown is asked for
/// (returns false). No job is claimed meanwhile.
async fn probe_until_healthy(
    shared: &Arc<Shared>,
    shutdown: &mut std::pin::Pin<&mut impl Future<Output = ()>>,
) -> bool {
    let mut schedule = Backoff::new(
        shared.config.breaker.probe,
        seed_from(&shared.config.worker_id),
    );
    loop {
        let delay = schedule.next_delay();
        tokio::select! {
            biased;
            () = shutdown.as_mut() => return false,
            () = tokio::time::sleep(delay) => {}
        }
        let cache = shared.cache.clone();
        let outbox = shared.outbox.clone();
        let probed = tokio::task::spawn_blocking(move || {
            cache.probe().map_err(|e| e.to_string())?;
            outbox.probe().map_err(|e| e.to_string())
        })
        .await
        .unwrap_or_else(|e| Err(format!("probe task failed: {e}")));
        match probed {
            Ok(()) => {
                shared.breaker.close();
                shared.stats.claiming_paused.store(false, Ordering::Relaxed);
                tracing::info!("the cache directory works again: resuming claims");
                return true;
            }
            Err(reason) => {
                shared.breaker.record_failure(&reason);
                tracing::warn!(%reason, next_probe = ?schedule.clone().next_delay(), "claiming still paused: this machine cannot store results");
            }
        }
    }
}

/// Counts a failure of this machine towards the breaker; opens it (pausing claims) after
/// the breaker's threshold of them in a row.
fn infrastructure_failure(shared: &Shared, reason: &str) {
    shared
        .stats
        .infrastructure_failures
        .fetch_add(1, Ordering::Relaxed);
    if shared.breaker.record_failure(reason) {
        shared.stats.breaker_opened.fetch_add(1, Ordering::Relaxed);
        shared.stats.claiming_paused.store(true, Ordering::Relaxed);
        tracing::error!(
            %reason,
            threshold = shared.config.breaker.threshold,
            "claiming paused: this machine failed jobs repeatedly; probing it until it works again"
        );
    }
}

/// A seed for backoff jitter that differs between workers (so they do not retry in step) and
/// is reproducible for a given worker id.
fn seed_from(worker_id: &str) -> u64 {
    worker_id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// What the heartbeat task learned about the lease.
#[derive(Debug, Default)]
struct LeaseWatch {
    /// The coordinator reported the job cancelled.
    cancelled: AtomicBool,
    /// The coordinator answered 409: the lease belongs to someone else now.
    lost: AtomicBool,
    /// The worker is shutting down and gave up on the job.
    abandoned: AtomicBool,
}

impl LeaseWatch {
    fn dropped(&self) -> bool {
        self.cancelled.load(Ordering::Acquire) || self.lost.load(Ordering::Acquire)
    }
}

/// Runs one claimed job to a delivered outcome. Never panics on job input.
async fn run_job(shared: &Arc<Shared>, job: ClaimedJob) {
    let started = Instant::now();
    let cancel = CancelFlag::new();
    let watch = Arc::new(LeaseWatch::default());
    let (stop_tx, stop_rx) = watch::channel(false);
    let heartbeat = tokio::spawn(heartbeat_loop(
        Arc::clone(shared),
        job.clone(),
        cancel.clone(),
        Arc::clone(&watch),
        stop_rx,
    ));
    let outcome = match fetch_inputs(shared, &job, &cancel).await {
        Ok((inputs, load_cpu)) => {
            // Parsing the dataset is part of what the job costs, as when the kernel did it.
            let (result, mut cost) = compute(shared, &job, inputs, &cancel).await;
            cost.cpu_seconds += load_cpu;
            (result, cost)
        }
        Err(err) => (
            Err(err),
            JobCost {
                cpu_seconds: 0.0,
                wall_seconds: 0.0,
            },
        ),
    };
    let (result, cost) = outcome;
    let wall_seconds = started.elapsed().as_secs_f64();

    if watch.cancelled.load(Ordering::Acquire) {
        tracing::info!(job = %job.job_id, "job cancelled by the coordinator; dropping it");
        shared.stats.cancelled.fetch_add(1, Ordering::Relaxed);
    } else if watch.lost.load(Ordering::Acquire) {
        tracing::warn!(job = %job.job_id, "lease lost; dropping the job");
        shared.stats.stale.fetch_add(1, Ordering::Relaxed);
    } else {
        match result {
            Ok(output) => {
                complete(shared, &job, output, cost.cpu_seconds, wall_seconds, &watch).await
            }
            Err(JobError::Cancelled) => release(shared, &job).await,
            Err(err) => fail(shared, &job, &err, cost.cpu_seconds, wall_seconds).await,
        }
    }
    let _ = stop_tx.send(true);
    let _ = heartbeat.await;
}

/// Keeps the lease alive until told to stop; turns "cancelled", "lease lost" and "worker
/// abandons the job" into the job's cancel flag.
async fn heartbeat_loop(
    shared: Arc<Shared>,
    job: ClaimedJob,
    cancel: CancelFlag,
    watch: Arc<LeaseWatch>,
    mut stop: watch::Receiver<bool>,
) {
    // A third of the lease at most, so two heartbeats in a row may be lost before the lease
    // lapses; the coordinator's suggestion if it is shorter.
    let third = Duration::from_millis(job.lease_ttl_ms / 3);
    let suggested = Duration::from_millis(job.heartbeat_interval_ms);
    let interval = if suggested.is_zero() {
        third
    } else {
        suggested.min(third)
    }
    .max(Duration::from_millis(20));
    let request = HeartbeatRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
    };
    let mut abandon = shared.abandon.clone();
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            changed = abandon.changed(), if !watch.abandoned.load(Ordering::Acquire) => {
                if changed.is_err() || *abandon.borrow() {
                    watch.abandoned.store(true, Ordering::Release);
                    cancel.cancel();
                }
                continue;
            }
            () = tokio::time::sleep(interval) => {}
        }
        match shared.client.heartbeat(job.job_id, &request).await {
            Ok(answer) if answer.cancelled => {
                watch.cancelled.store(true, Ordering::Release);
                cancel.cancel();
                return;
            }
            Ok(_) => {}
            Err(ClientError::Conflict { code, message }) => {
                tracing::warn!(job = %job.job_id, %code, %message, "heartbeat rejected");
                if code == opesel_protocol::error::codes::JOB_CANCELLED {
                    watch.cancelled.store(true, Ordering::Release);
                } else {
                    watch.lost.store(true, Ordering::Release);
                }
                cancel.cancel();
                return;
            }
            // The coordinator may be restarting; the lease (or the restart grace) covers a
            // few missed beats, and the next one retries.
            Err(err) => tracing::warn!(job = %job.job_id, %err, "heartbeat failed"),
        }
    }
}

/// Fetches every input through the cache, verifying hashes, and loads the dataset parsed
/// through the dataset cache; also returns the CPU seconds the dataset load took.
async fn fetch_inputs(
    shared: &Arc<Shared>,
    job: &ClaimedJob,
    cancel: &CancelFlag,
) -> Result<(JobInputs, f64), JobError> {
    let mut inputs = JobInputs::new();
    let mut load_cpu = 0.0;
    if let Some(hash) = spec_dataset(&job.spec) {
        cancel.check()?;
        // The JSON is not kept in the artifact cache: the dataset cache's binary file is the
        // local copy.
        let loaded = shared
            .datasets
            .load(&hash, || fetch_artifact(shared, &hash, cancel, false))
            .await?;
        shared.stats.record_load(&loaded);
        tracing::debug!(%hash, source = loaded.source.as_str(), seconds = loaded.seconds, "dataset loaded");
        load_cpu = loaded.cpu_seconds;
        inputs.insert_dataset(hash, loaded.dataset);
    }
    for hash in spec_byte_inputs(&job.spec) {
        cancel.check()?;
        let bytes = fetch_artifact(shared, &hash, cancel, true).await?;
        inputs.insert(hash, Arc::new(bytes));
    }
    Ok((inputs, load_cpu))
}

/// The verified bytes of `hash`: from the artifact cache, else from the coordinator (then
/// kept in the artifact cache when `keep`).
async fn fetch_artifact(
    shared: &Arc<Shared>,
    hash: &ArtifactHash,
    cancel: &CancelFlag,
    keep: bool,
) -> Result<Vec<u8>, JobError> {
    let cache = shared.cache.clone();
    let key = hash.clone();
    let cached = tokio::task::spawn_blocking(move || cache.get(&key))
        .await
        .map_err(|e| JobError::Internal(format!("cache read task failed: {e}")))?;
    match cached {
        Ok(Some(bytes)) => return Ok(bytes),
        Ok(None) => {}
        Err(err) => tracing::warn!(%err, "artifact cache unreadable; fetching"),
    }
    let mut backoff = Backoff::new(shared.config.backoff, seed_from(hash.as_str()));
    let mut corrupt_copies = 0;
    for attempt in 1..=shared.config.fetch_attempts.max(1) {
        cancel.check()?;
        match shared.client.get_artifact(hash).await {
            Ok(bytes) => {
                if artifact_hash(&bytes) != *hash {
                    corrupt_copies += 1;
                    if corrupt_copies >= 2 {
                        return Err(JobError::InvalidInput(format!(
                            "artifact {hash} is corrupt: the coordinator's copy does not match its hash"
                        )));
                    }
                    continue;
                }
                if !keep {
                    return Ok(bytes);
                }
                let cache = shared.cache.clone();
                let key = hash.clone();
                let (bytes, stored) = tokio::task::spawn_blocking(move || {
                    let stored = cache.put_verified(&key, &bytes);
                    (bytes, stored)
                })
                .await
                .map_err(|e| JobError::Internal(format!("cache write task failed: {e}")))?;
                if let Err(err) = stored {
                    tracing::warn!(%err, "cannot cache an artifact; continuing without");
                }
                return Ok(bytes);
            }
            Err(ClientError::Rejected { status: 404, .. }) => {
                return Err(JobError::InvalidInput(format!(
                    "input artifact {hash} does not exist on the coordinator"
                )))
            }
            Err(err) if err.is_transient() && attempt < shared.config.fetch_attempts => {
                let delay = backoff.next_delay();
                tracing::warn!(%hash, %err, ?delay, "artifact fetch failed; retrying");
                tokio::time::sleep(delay).await;
            }
            Err(err) => {
                return Err(JobError::Internal(format!(
                    "cannot fetch artifact {hash}: {err}"
                )))
            }
        }
    }
    Err(JobError::Internal(format!("cannot fetch artifact {hash}")))
}

/// Runs the kernel on a blocking thread, catching panics and measuring its cost.
async fn compute(
    shared: &Arc<Shared>,
    job: &ClaimedJob,
    inputs: JobInputs,
    cancel: &CancelFlag,
) -> (Result<JobOutput, JobError>, JobCost) {
    shared.stats.kernel_runs.fetch_add(1, Ordering::Relaxed);
    let runner = Arc::clone(&shared.runner);
    let spec = job.spec.clone();
    let cancel = cancel.clone();
    let handle = tokio::task::spawn_blocking(move || {
        let watch = Stopwatch::start();
        let result =
            std::panic::catch_unwind(AssertUnwindSafe(|| runner.run(&spec, &inputs, &cancel)))
                .unwrap_or_else(|payload| Err(JobError::from_panic(payload.as_ref())));
        (result, watch.stop())
    });
    match handle.await {
        Ok(done) => done,
        Err(err) => (
            Err(JobError::Panicked(format!("kernel thread failed: {err}"))),
            JobCost {
                cpu_seconds: 0.0,
                wall_seconds: 0.0,
            },
        ),
    }
}

/// Makes the result durable (artifacts in the local cache, the completion in the outbox),
/// then delivers it. Nothing here needs the coordinator, so a result computed while the
/// coordinator is down is kept.
async fn complete(
    shared: &Arc<Shared>,
    job: &ClaimedJob,
    output: JobOutput,
    cpu_seconds: f64,
    wall_seconds: f64,
    watch: &LeaseWatch,
) {
    let cache = shared.cache.clone();
    let items = output.artifacts.items().to_vec();
    // The local copies are what delivery uploads; dependent jobs on this worker (wdr_fqe after
    // fqe) reuse them too.
    let cached = tokio::task::spawn_blocking(move || {
        items
            .iter()
            .try_for_each(|(hash, bytes)| cache.put_verified(hash, bytes))
    })
    .await;
    let cached = match cached {
        Ok(result) => result.map_err(|e| e.to_string()),
        Err(err) => Err(err.to_string()),
    };
    if let Err(err) = cached {
        // Without a local copy the result cannot be kept safely; another attempt recomputes it
        // (on another worker, if this machine keeps failing: the breaker stops our claims).
        let error = JobError::Infrastructure(format!("cannot store the output artifacts: {err}"));
        infrastructure_failure(shared, &error.to_string());
        fail(shared, job, &error, cpu_seconds, wall_seconds).await;
        return;
    }
    let pending = PendingCompletion {
        job_id: job.job_id,
        request: CompleteRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            idempotency_key: uuid::Uuid::new_v4().to_string(),
            artifacts: output.artifacts.hashes(),
            result: output.result,
            cpu_seconds,
            wall_seconds,
        },
    };
    let key = format!("job-{}-attempt-{}", job.job_id, job.attempt);
    let outbox = shared.outbox.clone();
    let (k, p) = (key.clone(), pending.clone());
    match tokio::task::spawn_blocking(move || outbox.save(&k, &p)).await {
        // The result is durable on this machine: it works.
        Ok(Ok(())) => shared.breaker.record_success(),
        Ok(Err(err)) => {
            tracing::error!(%err, "cannot store the result on disk; delivering from memory");
            infrastructure_failure(
                shared,
                &format!("cannot store a result in the outbox: {err}"),
            );
        }
        Err(err) => tracing::error!(%err, "outbox task failed; delivering from memory"),
    }
    deliver_completion(shared, &key, &pending, Some(watch)).await;
}

/// How a delivery attempt ended.
enum Delivery {
    /// The coordinator recorded the result.
    Recorded,
    /// The result can never be recorded (stale lease, cancelled job, refused); forget it.
    Refused,
    /// The worker is stopping; the record stays in the outbox for the next start.
    Postponed,
}

/// Uploads a stored completion's artifacts from the local cache, then posts it, until the
/// coordinator acknowledges or rejects it; then removes it from the outbox. Gives up only when
/// the job was dropped (`watch`) or the worker's final shutdown deadline passed.
async fn deliver_completion(
    shared: &Arc<Shared>,
    key: &str,
    pending: &PendingCompletion,
    watch: Option<&LeaseWatch>,
) {
    let mut backoff = Backoff::new(shared.config.backoff, seed_from(key));
    let outcome = 'deliver: {
        for hash in &pending.request.artifacts {
            match upload_artifact(shared, hash, &mut backoff, watch).await {
                Delivery::Recorded => backoff.reset(),
                other => break 'deliver other,
            }
        }
        post_completion(shared, pending, &mut backoff, watch).await
    };
    match outcome {
        Delivery::Postponed => {}
        Delivery::Recorded | Delivery::Refused => {
            if let Err(err) = shared.outbox.remove(key) {
                tracing::warn!(%err, "cannot remove a finished result from the outbox");
            }
        }
    }
}

/// Whether delivery must stop: the job was dropped or the final deadline passed.
fn stop_delivering(shared: &Shared, watch: Option<&LeaseWatch>) -> Option<Delivery> {
    if watch.is_some_and(LeaseWatch::dropped) {
        Some(Delivery::Refused)
    } else if *shared.give_up.borrow() {
        Some(Delivery::Postponed)
    } else {
        None
    }
}

async fn backoff_sleep(shared: &Shared, backoff: &mut Backoff) {
    let mut give_up = shared.give_up.clone();
    tokio::select! {
        _ = give_up.changed() => {}
        () = tokio::time::sleep(backoff.next_delay()) => {}
    }
}

async fn upload_artifact(
    shared: &Arc<Shared>,
    hash: &ArtifactHash,
    backoff: &mut Backoff,
    watch: Option<&LeaseWatch>,
) -> Delivery {
    let cache = shared.cache.clone();
    let key = hash.clone();
    let bytes = match tokio::task::spawn_blocking(move || cache.get(&key)).await {
        Ok(Ok(Some(bytes))) => bytes,
        other => {
            tracing::error!(%hash, ?other, "output artifact lost from the cache; dropping the result");
            return Delivery::Refused;
        }
    };
    loop {
        if let Some(stop) = stop_delivering(shared, watch) {
            return stop;
        }
        match shared.client.put_artifact(hash, bytes.clone()).await {
            Ok(_) => return Delivery::Recorded,
            Err(err) if err.is_transient() => {
                tracing::warn!(%hash, %err, "artifact upload failed; retrying");
                backoff_sleep(shared, backoff).await;
            }
            Err(err) => {
                // The coordinator refuses the artifact itself (too large, say); computing it
                // again would give the same bytes. The lease then expires and the job is
                // retried up to its attempt limit, each failure recorded.
                tracing::error!(%hash, %err, "output artifact refused; dropping the result");
                return Delivery::Refused;
            }
        }
    }
}

async fn post_completion(
    shared: &Arc<Shared>,
    pending: &PendingCompletion,
    backoff: &mut Backoff,
    watch: Option<&LeaseWatch>,
) -> Delivery {
    loop {
        if let Some(stop) = stop_delivering(shared, watch) {
            return stop;
        }
        match shared
            .client
            .complete(pending.job_id, &pending.request)
            .await
        {
            Ok(answer) => {
                tracing::info!(job = %pending.job_id, promoted = answer.promoted, "result recorded");
                shared.stats.completed.fetch_add(1, Ordering::Relaxed);
                return Delivery::Recorded;
            }
            Err(ClientError::Conflict { code, message }) => {
                tracing::warn!(job = %pending.job_id, %code, %message, "result refused; dropping it");
                if code == opesel_protocol::error::codes::JOB_CANCELLED {
                    shared.stats.cancelled.fetch_add(1, Ordering::Relaxed);
                } else {
                    shared.stats.stale.fetch_add(1, Ordering::Relaxed);
                }
                return Delivery::Refused;
            }
            Err(err) if err.is_transient() => {
                tracing::warn!(job = %pending.job_id, %err, "cannot deliver the result yet");
                backoff_sleep(shared, backoff).await;
            }
            Err(err) => {
                // A 4xx other than 409 means this worker built a result the coordinator cannot
                // accept (a protocol mismatch): keeping it would retry forever.
                tracing::error!(job = %pending.job_id, %err, "result rejected; dropping it");
                return Delivery::Refused;
            }
        }
    }
}

/// Reports a failed attempt, retrying network faults a bounded number of times (an unreported
/// failure is not lost: the lease expires and the coordinator retries the job).
async fn fail(
    shared: &Arc<Shared>,
    job: &ClaimedJob,
    error: &JobError,
    cpu_seconds: f64,
    wall_seconds: f64,
) {
    tracing::warn!(job = %job.job_id, code = error.code(), %error, "job failed");
    let request = FailRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        message: error.to_string(),
        retryable: error.retryable(),
        cpu_seconds: Some(cpu_seconds),
        wall_seconds: Some(wall_seconds),
    };
    let (client, request, id) = (&shared.client, &request, job.job_id);
    let reported = with_bounded_retry(shared, id, move || client.fail(id, request)).await;
    if reported {
        shared.stats.failed.fetch_add(1, Ordering::Relaxed);
    }
}

/// Gives a job back without using up an attempt.
async fn release(shared: &Arc<Shared>, job: &ClaimedJob) {
    let request = ReleaseRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
    };
    let (client, request, id) = (&shared.client, &request, job.job_id);
    if with_bounded_retry(shared, id, move || client.release(id, request)).await {
        tracing::info!(job = %job.job_id, "job released");
        shared.stats.released.fetch_add(1, Ordering::Relaxed);
    }
}

/// Retries a call on transient faults, at most 8 times or until the give-up deadline; true
/// if the coordinator acknowledged it.
async fn with_bounded_retry<T, F, Fut>(shared: &Arc<Shared>, job: JobId, mut call: F) -> bool
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, ClientError>>,
{
    let mut backoff = Backoff::new(shared.config.backoff, job.0 as u64);
    for _ in 0..8 {
        if *shared.give_up.borrow() {
            return false;
        }
        match call().await {
            Ok(_) => return true,
            Err(err) if err.is_transient() => tokio::time::sleep(backoff.next_delay()).await,
            Err(err) => {
                tracing::warn!(%job, %err, "report refused");
                if matches!(err, ClientError::Conflict { .. }) {
                    shared.stats.stale.fetch_add(1, Ordering::Relaxed);
                }
                return false;
            }
        }
    }
    false
}
