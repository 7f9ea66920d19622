//! Workers against a real in-process coordinator: the server crate's router on 127.0.0.1:0
//! with a fresh SQLite file per test, real HTTP in between, real kernels.
//!
//! - a small tabular study runs to completion;
//! - a worker killed mid-job: its lease expires and another worker completes the job;
//! - the coordinator restarted while a worker holds a computed result: the result is kept on
//!   disk, re-sent after the restart and recorded exactly once, without recomputing.
//!
//! Every wait is bounded in time (`DEADLINE`) and polls at a fixed period.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::jobs::{JobInfo, JobSpec, JobState};
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, Stage1, Stage2, StudyReport, StudyState, StudyStatus,
};
use opesel_protocol::StudyId;
use opesel_server::Config;
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::tabular_spec;
use opesel_testkit::serve::{any_port, Served};
use opesel_testkit::wait::until;
use opesel_worker::backoff::BackoffPolicy;
use opesel_worker::kinds::OpeRunner;
use opesel_worker::{
    CancelFlag, JobError, JobInputs, JobOutput, JobRunner, StatsSnapshot, Worker, WorkerConfig,
};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

const TOKEN: &str = "test-token";
/// Upper bound of every wait in these tests.
const DEADLINE: Duration = Duration::from_secs(20);

/// Shows the worker's and coordinator's logs of a failing test (`RUST_LOG` to change the level).
fn init_logs() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_test_writer()
        .try_init();
}

fn coordinator_config(startup_grace_ms: i64) -> Config {
    init_logs();
    Config {
        tokens: vec![TOKEN.to_owned()],
        lease_ttl_ms: 1_500,
        heartbeat_interval_ms: 250,
        reaper_interval_ms: 100,
        startup_grace_ms,
        max_claim_wait_ms: 1_000,
        // A stop with a job still running waits this long for its report.
        drain_timeout_ms: 500,
        ..Config::default()
    }
}

/// A tabular study of 4 FQI snapshots, WIS then WDR-FQE on the best 2, with ground truth.
async fn create_study(api: &Api) -> StudyStatus {
    let (train, val) = api.train_and_validation(200).await.unwrap();
    let mut spec = tabular_spec(&train, &val, 4, Stage1::Wis, 2);
    spec.name = Some("cluster test".into());
    spec.candidates = CandidateSource::FqiGrid(FqiGrid {
        layers: vec![],
        units: vec![],
        learning_rates: vec![],
        iterations: 10,
        snapshots: vec![1, 2, 5, 10],
    });
    spec.selection.stage2 = Stage2::WdrFqe;
    spec.max_attempts = Some(3);
    api.submit(&spec).await.unwrap()
}

fn worker_config(coordinator: &str, cache: &Path, id: &str, concurrency: usize) -> WorkerConfig {
    let mut config = WorkerConfig::new(coordinator, TOKEN, cache.to_owned());
    config.worker_id = id.to_owned();
    config.concurrency = concurrency;
    config.claim_wait = Duration::from_millis(500);
    config.shutdown_grace = Duration::from_secs(5);
    config.backoff = BackoffPolicy {
        base: Duration::from_millis(50),
        max: Duration::from_millis(400),
        jitter: 0.2,
    };
    config
}

/// A running worker and the switch that stops it gracefully.
struct RunningWorker {
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<StatsSnapshot, opesel_worker::WorkerError>>,
    stats: Arc<opesel_worker::WorkerStats>,
}

fn spawn_worker(config: WorkerConfig, runner: Arc<dyn JobRunner>) -> RunningWorker {
    let worker = Worker::new(config, runner).unwrap();
    let stats = worker.stats();
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(worker.run(async {
        let _ = stopped.await;
    }));
    RunningWorker { stop, task, stats }
}

impl RunningWorker {
    async fn shutdown(self) -> StatsSnapshot {
        let _ = self.stop.send(());
        tokio::time::timeout(Duration::from_secs(30), self.task)
            .await
            .expect("worker did not stop in time")
            .expect("worker task panicked")
            .expect("worker failed")
    }
}

/// The real kernels, except that the first job waits at a gate: the test decides when it may
/// finish. The wait is bounded and honours the cancel flag like any kernel.
struct GatedRunner {
    inner: OpeRunner,
    first: AtomicBool,
    /// Set when the gated job has started.
    started: Arc<AtomicBool>,
    /// Opened by the test.
    gate: Arc<AtomicBool>,
    runs: AtomicUsize,
}

impl GatedRunner {
    fn new() -> (Arc<GatedRunner>, Arc<AtomicBool>, Arc<AtomicBool>) {
        let started = Arc::new(AtomicBool::new(false));
        let gate = Arc::new(AtomicBool::new(false));
        let runner = Arc::new(GatedRunner {
            inner: OpeRunner::new(),
            first: AtomicBool::new(true),
            started: Arc::clone(&started),
            gate: Arc::clone(&gate),
            runs: AtomicUsize::new(0),
        });
        (runner, started, gate)
    }
}

/// Spawns a worker with `config` whose first job holds until its gate opens, and returns once
/// that job has started: the worker, its runner (which counts the kernel runs) and the gate.
async fn held_in_first_job(
    config: WorkerConfig,
) -> (RunningWorker, Arc<GatedRunner>, Arc<AtomicBool>) {
    let (gated, started, gate) = GatedRunner::new();
    let worker = spawn_worker(config, Arc::clone(&gated) as Arc<dyn JobRunner>);
    until(DEADLINE, "the worker's first job to start", || {
        started.load(Ordering::SeqCst)
    })
    .await;
    (worker, gated, gate)
}

impl JobRunner for GatedRunner {
    fn run(
        &self,
        spec: &JobSpec,
        inputs: &JobInputs,
        cancel: &CancelFlag,
    ) -> Result<JobOutput, JobError> {
        self.runs.fetch_add(1, Ordering::SeqCst);
        if self.first.swap(false, Ordering::SeqCst) {
            self.started.store(true, Ordering::SeqCst);
            let until = Instant::now() + DEADLINE;
            while !self.gate.load(Ordering::SeqCst) {
                cancel.check()?;
                if Instant::now() > until {
                    return Err(JobError::Internal("gate never opened".into()));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        self.inner.run(spec, inputs, cancel)
    }
}

fn outbox_len(cache: &Path) -> usize {
    std::fs::read_dir(cache.join("outbox"))
        .map(|d| d.count())
        .unwrap_or(0)
}

/// The coordinator's database file in a test's directory.
fn db_in(dir: &tempfile::TempDir) -> PathBuf {
    dir.path().join("coordinator.db")
}

/// A coordinator (with `startup_grace_ms`) on a fresh SQLite file in a new directory, where
/// the workers' caches go too; a client of it; and the small study, submitted.
async fn start(startup_grace_ms: i64) -> (tempfile::TempDir, Served, Api, StudyStatus) {
    let dir = tempfile::tempdir().unwrap();
    let config = coordinator_config(startup_grace_ms);
    let coordinator = Served::open(&db_in(&dir), config, any_port()).await;
    let api = Api::new(&coordinator.url(), TOKEN);
    let study = create_study(&api).await;
    (dir, coordinator, api, study)
}

/// Checks the properties every finished test study must have.
async fn assert_study_complete(api: &Api, id: StudyId) {
    let status = api.wait(id, DEADLINE).await;
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
    let gate = status.gate.expect("gate decision");
    assert_eq!(gate.kept.len(), 2);
    let chosen = status.chosen.expect("chosen policy");
    assert!(gate.kept.contains(&chosen.candidate));
    let report: StudyReport = api.get(&format!("/v1/studies/{id}/report")).await.unwrap();
    assert_eq!(report.candidates.len(), 4);
    for c in &report.candidates {
        let truth = c.true_value.expect("true value");
        assert!(
            truth.is_finite() && (-1.0..=1.0).contains(&truth),
            "{truth}"
        );
    }
    // Pruned candidates × (fqe, wdr_fqe) were never run.
    assert_eq!(report.compute.stage2_jobs_avoided, 4);
    assert!(report.compute.cpu_seconds_total > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_runs_a_small_study_to_completion() {
    let (dir, coordinator, api, study) = start(0).await;

    let worker = spawn_worker(
        worker_config(&coordinator.url(), &dir.path().join("cache"), "w1", 2),
        Arc::new(OpeRunner::new()),
    );
    assert_study_complete(&api, study.id).await;
    let stats = worker.shutdown().await;

    let jobs = api.jobs().await.unwrap();
    assert!(!jobs.is_empty());
    for job in &jobs {
        assert_eq!(
            job.state,
            JobState::Completed,
            "{} {:?}",
            job.key,
            job.last_error
        );
        assert_eq!(job.attempt, 1, "{} ran more than once", job.key);
        let cpu = job.attempts[0].cpu_seconds.expect("cpu seconds reported");
        let wall = job.attempts[0].wall_seconds.expect("wall seconds reported");
        assert!(
            cpu >= 0.0 && wall >= 0.0 && cpu <= wall + 0.05,
            "{}: {cpu} {wall}",
            job.key
        );
    }
    assert_eq!(stats.completed, jobs.len() as u64);
    assert_eq!(stats.kernel_runs, jobs.len() as u64);
    assert_eq!(stats.failed + stats.stale + stats.released, 0);
    assert_eq!(outbox_len(&dir.path().join("cache")), 0);
    coordinator.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_workers_job_is_leased_again_and_completed_by_another() {
    let (dir, coordinator, api, study) = start(0).await;

    // Worker A takes one job and hangs in it; then it is killed (its task dropped: no
    // heartbeat, no report, ever again).
    let (a, _, gate) = held_in_first_job(worker_config(
        &coordinator.url(),
        &dir.path().join("cache-a"),
        "killed",
        1,
    ))
    .await;
    a.task.abort();
    let _ = a.task.await;
    let a_stats = a.stats.snapshot();
    assert_eq!((a_stats.claimed, a_stats.completed), (1, 0));

    // Worker B finishes the study, including A's job once its lease has expired.
    let b = spawn_worker(
        worker_config(
            &coordinator.url(),
            &dir.path().join("cache-b"),
            "survivor",
            2,
        ),
        Arc::new(OpeRunner::new()),
    );
    assert_study_complete(&api, study.id).await;
    let b_stats = b.shutdown().await;
    gate.store(true, Ordering::SeqCst);

    let jobs = api.jobs().await.unwrap();
    let reclaimed: Vec<&JobInfo> = jobs.iter().filter(|j| j.attempt > 1).collect();
    assert_eq!(reclaimed.len(), 1, "exactly A's job ran twice");
    let job = reclaimed[0];
    assert_eq!(job.state, JobState::Completed);
    assert_eq!(job.attempts.len(), 2);
    assert_eq!(job.attempts[0].worker_id.as_deref(), Some("killed"));
    assert_eq!(job.attempts[0].outcome, "expired");
    assert_eq!(job.attempts[1].worker_id.as_deref(), Some("survivor"));
    assert_eq!(job.attempts[1].outcome, "completed");
    assert!(job.result.is_some());
    assert!(jobs.iter().all(|j| j.state == JobState::Completed));
    assert_eq!(b_stats.completed, jobs.len() as u64);
    coordinator.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_computed_while_the_coordinator_restarts_arrives_exactly_once() {
    // A long restart grace: the lease lapses during the downtime, and the result must still be
    // accepted when it arrives after the restart.
    let (dir, coordinator, api, study) = start(30_000).await;
    let addr = coordinator.addr();
    let cache = dir.path().join("cache");

    let (worker, gated, gate) =
        held_in_first_job(worker_config(&coordinator.url(), &cache, "w1", 1)).await;

    // The coordinator goes down while the job computes; the job then finishes, and its result
    // waits on disk.
    coordinator.stop().await;
    gate.store(true, Ordering::SeqCst);
    until(DEADLINE, "the result to reach the outbox", || {
        outbox_len(&cache) == 1
    })
    .await;
    tokio::time::sleep(Duration::from_millis(2_000)).await; // longer than the lease
    assert_eq!(
        outbox_len(&cache),
        1,
        "the result is kept until acknowledged"
    );

    let coordinator = Served::open(&db_in(&dir), coordinator_config(30_000), addr).await;
    assert_study_complete(&api, study.id).await;
    let stats = worker.shutdown().await;

    let jobs = api.jobs().await.unwrap();
    for job in &jobs {
        assert_eq!(job.state, JobState::Completed, "{}", job.key);
        assert_eq!(job.attempt, 1, "{} was leased again", job.key);
        assert_eq!(job.attempts.len(), 1, "{}: one recorded attempt", job.key);
    }
    // Each job's kernel ran once: the held result was re-sent, not recomputed.
    assert_eq!(gated.runs.load(Ordering::SeqCst), jobs.len());
    assert_eq!(stats.kernel_runs, jobs.len() as u64);
    assert_eq!(stats.completed, jobs.len() as u64);
    assert_eq!(stats.stale, 0);
    assert_eq!(outbox_len(&cache), 0);
    coordinator.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_releases_a_job_that_outlasts_the_grace_period() {
    let (dir, coordinator, api, study) = start(0).await;

    let mut config = worker_config(
        &coordinator.url(),
        &dir.path().join("cache-a"),
        "leaving",
        1,
    );
    config.shutdown_grace = Duration::from_millis(300);
    let (a, _, _gate) = held_in_first_job(config).await;
    let stopping = Instant::now();
    let a_stats = a.shutdown().await;
    assert!(
        stopping.elapsed() < Duration::from_secs(5),
        "shutdown took {:?}",
        stopping.elapsed()
    );
    assert_eq!((a_stats.released, a_stats.completed), (1, 0));

    // The released job is available at once (no lease to wait out) and another worker
    // finishes the study.
    let b = spawn_worker(
        worker_config(&coordinator.url(), &dir.path().join("cache-b"), "next", 2),
        Arc::new(OpeRunner::new()),
    );
    assert_study_complete(&api, study.id).await;
    b.shutdown().await;
    let jobs = api.jobs().await.unwrap();
    let released: Vec<&JobInfo> = jobs
        .iter()
        .filter(|j| j.attempts.iter().any(|a| a.outcome == "released"))
        .collect();
    assert_eq!(released.len(), 1);
    assert_eq!(
        released[0].attempts[0].worker_id.as_deref(),
        Some("leaving")
    );
    assert_eq!(released[0].state, JobState::Completed);
    coordinator.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_study_stops_its_running_job_promptly() {
    let (dir, coordinator, api, study) = start(0).await;

    let (worker, _, _gate) = held_in_first_job(worker_config(
        &coordinator.url(),
        &dir.path().join("cache"),
        "w1",
        1,
    ))
    .await;
    let status: StudyStatus = api
        .post(
            &format!("/v1/studies/{}/cancel", study.id),
            &serde_json::json!({}),
        )
        .await
        .unwrap();
    assert_eq!(status.state, StudyState::Cancelled);
    // The next heartbeat (every 250 ms) tells the worker; the kernel sees its cancel flag.
    let stats = Arc::clone(&worker.stats);
    let cancelled_at = Instant::now();
    until(DEADLINE, "the worker to drop the cancelled job", || {
        stats.cancelled.load(Ordering::SeqCst) == 1
    })
    .await;
    assert!(cancelled_at.elapsed() < Duration::from_secs(3));
    let final_stats = worker.shutdown().await;
    assert_eq!(final_stats.completed, 0);
    let jobs = api.jobs().await.unwrap();
    assert!(
        jobs.iter().all(|j| j.state == JobState::Cancelled),
        "{:?}",
        jobs.iter().map(|j| (&j.key, j.state)).collect::<Vec<_>>()
    );
    coordinator.stop().await;
}

/// The real kernels, but the first job breaks the worker's cache directory (a regular file
/// where `artifacts/` was: writes then fail with ENOTDIR, also for root), as a disk that turns
/// read-only or fills up under a running worker would.
struct BreakingRunner {
    inner: OpeRunner,
    cache: PathBuf,
    broken: AtomicBool,
}

impl JobRunner for BreakingRunner {
    fn run(
        &self,
        spec: &JobSpec,
        inputs: &JobInputs,
        cancel: &CancelFlag,
    ) -> Result<JobOutput, JobError> {
        if !self.broken.swap(true, Ordering::SeqCst) {
            let artifacts = self.cache.join("artifacts");
            std::fs::remove_dir_all(&artifacts).unwrap();
            std::fs::write(&artifacts, b"the disk failed").unwrap();
        }
        self.inner.run(spec, inputs, cancel)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_whose_disk_fails_stops_claiming_and_the_study_completes_elsewhere() {
    let (dir, coordinator, api, study) = start(0).await;

    // Worker A breaks its own cache during its first job. Two infrastructure failures in a
    // row open its breaker; the study allows three attempts per job, so A alone cannot kill
    // a job.
    let cache_a = dir.path().join("cache-a");
    let mut config_a = worker_config(&coordinator.url(), &cache_a, "broken-disk", 1);
    config_a.breaker.threshold = 2;
    config_a.breaker.probe = BackoffPolicy {
        base: Duration::from_millis(50),
        max: Duration::from_millis(200),
        jitter: 0.2,
    };
    let a = spawn_worker(
        config_a,
        Arc::new(BreakingRunner {
            inner: OpeRunner::new(),
            cache: cache_a.clone(),
            broken: AtomicBool::new(false),
        }),
    );
    // The breaker opens before the second failure's report returns: wait for both.
    until(
        DEADLINE,
        "worker A to pause its claims and report its failures",
        || {
            let s = a.stats.snapshot();
            s.claiming_paused && s.failed >= 2
        },
    )
    .await;
    let paused = a.stats.snapshot();
    assert_eq!(paused.breaker_opened, 1);
    assert_eq!(paused.claimed, 2, "A claimed only until its breaker opened");
    assert_eq!(paused.failed, 2);
    assert_eq!(paused.completed, 0);
    assert!(paused.infrastructure_failures >= 2);
    assert_eq!(
        api.status(study.id).await.unwrap().state,
        StudyState::Running,
        "a broken worker must not fail the study"
    );

    // A healthy worker finishes the study; A claims nothing meanwhile (still broken).
    let b = spawn_worker(
        worker_config(
            &coordinator.url(),
            &dir.path().join("cache-b"),
            "healthy",
            2,
        ),
        Arc::new(OpeRunner::new()),
    );
    assert_study_complete(&api, study.id).await;
    let during = a.stats.snapshot();
    assert_eq!(during.claimed, 2, "A must not claim while its disk fails");
    assert!(during.claiming_paused);
    let jobs = api.jobs().await.unwrap();
    assert!(jobs.iter().all(|j| j.state == JobState::Completed));
    let failed_on_a: Vec<_> = jobs
        .iter()
        .flat_map(|j| &j.attempts)
        .filter(|a| a.worker_id.as_deref() == Some("broken-disk"))
        .collect();
    assert_eq!(failed_on_a.len(), 2);
    for attempt in failed_on_a {
        assert_eq!(attempt.outcome, "failed");
        let error = attempt.error.as_deref().unwrap_or_default();
        assert!(error.contains("worker infrastructure"), "{error}");
    }

    // The disk is repaired: A's probe succeeds and it claims again.
    std::fs::remove_file(cache_a.join("artifacts")).unwrap();
    std::fs::create_dir(cache_a.join("artifacts")).unwrap();
    until(DEADLINE, "worker A to resume claiming", || {
        !a.stats.snapshot().claiming_paused
    })
    .await;
    assert_eq!(a.stats.snapshot().breaker_opened, 1);
    b.shutdown().await;
    a.shutdown().await;
    coordinator.stop().await;
}

/// The real kernels, and each job run a second time on inputs without the worker's parsed
/// dataset (its JSON bytes instead, parsed by the kernel as before there was a cache): the
/// two outputs must be byte-identical.
struct ComparingRunner {
    inner: OpeRunner,
    /// The canonical JSON of every dataset the test uploaded, by id.
    json: std::collections::HashMap<opesel_protocol::ArtifactHash, Vec<u8>>,
    compared: AtomicUsize,
    mismatches: std::sync::Mutex<Vec<String>>,
}

impl JobRunner for ComparingRunner {
    fn run(
        &self,
        spec: &JobSpec,
        inputs: &JobInputs,
        cancel: &CancelFlag,
    ) -> Result<JobOutput, JobError> {
        let cached = self.inner.run(spec, inputs, cancel);
        let mut plain = JobInputs::new();
        for hash in opesel_worker::runner::spec_byte_inputs(spec) {
            plain.insert(hash.clone(), Arc::new(inputs.bytes(&hash)?.to_vec()));
        }
        if let Some(hash) = opesel_worker::runner::spec_dataset(spec) {
            let json = self.json.get(&hash).expect("an uploaded dataset").clone();
            plain.insert(hash, Arc::new(json));
        }
        let uncached = self.inner.run(spec, &plain, cancel);
        let show = |r: &Result<JobOutput, JobError>| match r {
            Ok(out) => format!(
                "{} {:?}",
                serde_json::to_string(&out.result).unwrap(),
                out.artifacts.items()
            ),
            Err(e) => format!("error {e}"),
        };
        self.compared.fetch_add(1, Ordering::SeqCst);
        if show(&cached) != show(&uncached) {
            self.mismatches.lock().unwrap().push(format!(
                "{}: {} vs {}",
                spec.kind(),
                show(&cached),
                show(&uncached)
            ));
        }
        cached
    }
}

/// A continuous dataset with logged propensities: `episodes` episodes of 3 to 7 steps, 6
/// features, 3 actions, reward ±1 at the end (seeded).
fn continuous_dataset(seed: u64, episodes: u64) -> ope::dataset::Dataset {
    use ope::dataset::{Dataset, Episode, EpisodeEnd, Step};
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    Dataset {
        schema_version: ope::dataset::SCHEMA_VERSION,
        feature_dim: 6,
        n_actions: 3,
        gamma: 0.9,
        n_states: None,
        feature_names: Vec::new(),
        episodes: (0..episodes)
            .map(|id| {
                let len = 3 + next() % 5;
                Episode {
                    id,
                    end: EpisodeEnd::Truncated,
                    steps: (0..len)
                        .map(|t| Step {
                            features: (0..6)
                                .map(|_| (next() % 2001) as f32 / 1000.0 - 1.0)
                                .collect(),
                            state: None,
                            action: Some((next() % 3) as u32),
                            reward: if t + 1 == len {
                                [1.0, -1.0][(next() % 2) as usize]
                            } else {
                                0.0
                            },
                            propensity: Some(1.0 / 3.0),
                        })
                        .collect(),
                }
            })
            .collect(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_parses_a_dataset_once_and_rebuilds_a_corrupt_cached_copy() {
    let dir = tempfile::tempdir().unwrap();
    let coordinator = Served::open(&db_in(&dir), coordinator_config(0), any_port()).await;
    let api = Api::new(&coordinator.url(), TOKEN);
    let dataset = continuous_dataset(3, 150);
    let info: DatasetInfo = api.post("/v1/datasets", &dataset).await.unwrap();
    let json = dataset.to_json_vec();
    assert_eq!(info.id.as_str(), opesel_worker::cache::sha256_hex(&json));
    let mut policies = Vec::new();
    for seed in 1..=3u64 {
        let bytes = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(6, &[4], 3), seed).to_bytes();
        let hash = api.put_artifact(bytes).await.unwrap();
        policies.push(serde_json::json!({"name": format!("q{seed}"), "policy": hash}));
    }
    let spec = |seed: u64| {
        serde_json::json!({
            "name": format!("parse once {seed}"),
            "training_dataset": info.id,
            "validation_dataset": info.id,
            "candidates": {"type": "uploaded", "policies": policies},
            "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 2, "horizon": 2},
            "approximator": "neural",
            "behavior": "logged",
            "networks": {"auxiliary_hidden": [4], "auxiliary_max_epochs": 2, "patience": 1},
            "seed": seed,
        })
    };
    let runner = Arc::new(ComparingRunner {
        inner: OpeRunner::new(),
        json: [(info.id.clone(), json.clone())].into_iter().collect(),
        compared: AtomicUsize::new(0),
        mismatches: std::sync::Mutex::new(Vec::new()),
    });
    let cache = dir.path().join("cache");
    let run_study = |seed: u64| {
        let (api, runner, url, cache, spec) =
            (&api, &runner, coordinator.url(), &cache, spec(seed));
        async move {
            let study: StudyStatus = api.post("/v1/studies", &spec).await.unwrap();
            let worker = spawn_worker(worker_config(&url, cache, "w", 1), runner.clone());
            let status = api.wait(study.id, DEADLINE).await;
            assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
            worker.shutdown().await
        }
    };

    // The first study: its first job parses the dataset, every later one gets it from memory.
    let first = run_study(1).await;
    let loads = first.dataset_parses + first.dataset_disk_hits + first.dataset_memory_hits;
    assert_eq!(first.dataset_parses, 1, "{first:?}");
    assert!(
        loads >= 3,
        "fit_behavior, wis and fqe jobs load it: {first:?}"
    );
    assert_eq!(loads, first.kernel_runs, "{first:?}");
    assert_eq!(first.dataset_memory_hits, loads - 1, "{first:?}");
    assert_eq!(first.dataset_cache_rejected, 0);
    let text = opesel_worker::metrics::render(&first);
    assert!(
        text.contains("opesel_worker_dataset_loads_total{source=\"parse\"} 1\n"),
        "{text}"
    );
    let file = cache
        .join("datasets")
        .join(format!("{}.v1.bin", info.id.as_str()));
    let good = std::fs::read(&file).unwrap();
    assert!(
        good.len() < json.len(),
        "the binary form is the compact one"
    );

    // A worker restarted on the same directory reads the binary file, parsing nothing.
    let second = run_study(2).await;
    assert_eq!(
        (second.dataset_parses, second.dataset_disk_hits),
        (0, 1),
        "{second:?}"
    );

    // The file corrupted on disk: detected, removed, re-fetched, re-parsed and rebuilt.
    let mut bad = good.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x40;
    std::fs::write(&file, &bad).unwrap();
    let third = run_study(3).await;
    assert_eq!(
        (
            third.dataset_cache_rejected,
            third.dataset_parses,
            third.dataset_disk_hits
        ),
        (1, 1, 0),
        "{third:?}"
    );
    assert_eq!(std::fs::read(&file).unwrap(), good, "rebuilt as it was");

    // Every job gave the same bytes as the same job on the dataset parsed from its JSON.
    assert!(runner.compared.load(Ordering::SeqCst) >= 6);
    let mismatches = runner.mismatches.lock().unwrap().clone();
    assert!(mismatches.is_empty(), "{mismatches:?}");
    coordinator.stop().await;
}
