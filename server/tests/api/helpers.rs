//! The test harness: spawn a coordinator, talk to it, and a scripted worker.

use std::path::PathBuf;
use std::sync::Arc;

use reqwest::StatusCode;
use serde_json::{json, Value};

use opesel_protocol::jobs::{
    CandidateScore, ClaimResponse, ClaimedJob, CompleteRequest, JobResult, JobSpec, TrainedPolicy,
};
use opesel_protocol::ArtifactHash;
use opesel_server::config::{Backoff, Config};
use opesel_server::coordinator::sha256_hex;
pub use opesel_server::Clock;
use opesel_server::{Coordinator, FakeClock};
use opesel_testkit::fixtures::policy_net;
use opesel_testkit::serve::{any_port, Served};

pub const TOKEN: &str = "test-token";
/// A token of the worker role only.
pub const WORKER_TOKEN: &str = "worker-token";
/// A token of the client role only.
pub const CLIENT_TOKEN: &str = "client-token";

thread_local! {
    /// Where this thread's log lines go, while a test captures them.
    static CAPTURED: std::cell::RefCell<Option<Arc<std::sync::Mutex<Vec<u8>>>>> =
        const { std::cell::RefCell::new(None) };
}

/// Writes a log line to the capture of the thread that logs it, if any.
struct ThreadCapture;

impl std::io::Write for ThreadCapture {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        CAPTURED.with(|c| {
            if let Some(c) = &*c.borrow() {
                c.lock().unwrap().extend_from_slice(buf);
            }
        });
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// One global subscriber for the whole test binary, installed before any server logs (a
/// per-test `set_default` races with callsites first hit on other threads). Lines go to the
/// capture of the logging thread, so a single-threaded test sees only its own server's.
fn init_logs() {
    static ONCE: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::new("opesel_server=debug"))
            .with_writer(|| ThreadCapture)
            .with_ansi(false)
            .try_init();
    });
}

/// Starts capturing the log lines of this thread (and so, in a `#[tokio::test]` on the
/// default single-threaded runtime, of the servers it spawns).
pub fn capture_logs() -> Arc<std::sync::Mutex<Vec<u8>>> {
    init_logs();
    let buf = Arc::new(std::sync::Mutex::new(Vec::new()));
    CAPTURED.with(|c| *c.borrow_mut() = Some(buf.clone()));
    buf
}
pub const T0: i64 = 1_700_000_000_000;
pub const TTL: i64 = 10_000;

pub fn test_config() -> Config {
    Config {
        tokens: vec![TOKEN.into(), "rotated-token".into()],
        worker_tokens: vec![WORKER_TOKEN.into()],
        client_tokens: vec![CLIENT_TOKEN.into()],
        lease_ttl_ms: TTL,
        heartbeat_interval_ms: TTL / 4,
        default_max_attempts: 3,
        backoff: Backoff {
            base_ms: 1_000,
            max_ms: 60_000,
            jitter: 0.25,
            seed: 42,
        },
        // A retry is due to its own worker at once here: the preference for another worker
        // is a guarantee of the store conformance suite.
        retry_elsewhere_ms: 0,
        // The background reaper stays out of the way; tests call `reap()` themselves.
        reaper_interval_ms: 3_600_000,
        startup_grace_ms: 0,
        max_claim_wait_ms: 2_000,
        max_upload_bytes: 8 << 20,
        artifact_dir: None,
        inline_artifact_bytes: opesel_server::config::DEFAULT_INLINE_ARTIFACT_BYTES,
        max_body_bytes: 256 << 10,
        max_simulated_episodes: 10_000,
        // Every simulation of these tests runs inside the coordinator; simulate.rs plans jobs.
        max_inline_simulated_episodes: 10_000,
        max_simulation_cost: 100_000_000,
        max_write_batch: 64,
        flush_claims: false,
        retention_ms: 24 * 3_600_000,
        // Tests call `maintain()` themselves.
        maintenance_interval_ms: 3_600_000,
        wal_size_limit_bytes: 256 << 10,
        // Real time; a drain normally ends as soon as no lease is outstanding.
        drain_timeout_ms: 30_000,
        close_timeout_ms: 5_000,
        max_db_bytes: None,
        skip_quick_check: false,
        max_lease_expiries: 10,
        one_step_scores: true,
        header_read_timeout_ms: 20_000,
        max_connections: 4_096,
    }
}

pub struct TestApp {
    pub base: String,
    pub client: reqwest::Client,
    pub clock: FakeClock,
    pub coordinator: Arc<Coordinator>,
    pub db: PathBuf,
    pub config: Config,
    _dir: Arc<tempfile::TempDir>,
    served: Served,
}

impl TestApp {
    pub async fn spawn() -> TestApp {
        Self::spawn_with(test_config()).await
    }

    pub async fn spawn_with(config: Config) -> TestApp {
        let dir = Arc::new(tempfile::tempdir().expect("tempdir"));
        let db = dir.path().join("coordinator.db");
        Self::start(dir, db, config, FakeClock::new(T0)).await
    }

    async fn start(
        dir: Arc<tempfile::TempDir>,
        db: PathBuf,
        config: Config,
        clock: FakeClock,
    ) -> TestApp {
        init_logs();
        let coordinator = Coordinator::open(&db, config.clone(), Arc::new(clock.clone()))
            .await
            .expect("open coordinator");
        let served = Served::with(coordinator.clone(), any_port()).await;
        TestApp {
            base: served.url(),
            client: reqwest::Client::new(),
            clock,
            coordinator,
            db,
            config,
            _dir: dir,
            served,
        }
    }

    /// Kills the server abruptly (no drain, no close) and starts a new one on the same file,
    /// with the clock moved on by `downtime_ms` and the given startup grace.
    pub async fn crash_and_restart(mut self, downtime_ms: i64, grace_ms: i64) -> TestApp {
        self.served.abort().await;
        self.reopen(downtime_ms, grace_ms).await
    }

    /// Starts a new server on the same file once the old one has stopped (crashed, or shut
    /// down with [`TestApp::begin_shutdown`]), with the clock moved on by `downtime_ms` and
    /// the given startup grace.
    pub async fn reopen(self, downtime_ms: i64, grace_ms: i64) -> TestApp {
        let TestApp {
            clock,
            db,
            mut config,
            _dir,
            coordinator,
            ..
        } = self;
        drop(coordinator);
        clock.advance(downtime_ms);
        config.startup_grace_ms = grace_ms;
        Self::start(_dir, db, config, clock).await
    }

    /// Asks the server to shut down gracefully (what SIGTERM does) and returns once it is
    /// draining.
    pub async fn begin_shutdown(&self) {
        self.served.begin_stop();
        while !self.coordinator.is_draining() {
            tokio::task::yield_now().await;
        }
    }

    /// Waits (at most `limit`, real time) for the server to return after [`begin_shutdown`].
    pub async fn stopped(&mut self, limit: std::time::Duration) -> Result<(), String> {
        self.served.stopped(limit).await
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    pub async fn send(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Vec<u8>>,
    ) -> (StatusCode, Value) {
        let mut rb = self
            .client
            .request(method, self.url(path))
            .bearer_auth(TOKEN);
        if let Some(b) = body {
            rb = rb.header("content-type", "application/json").body(b);
        }
        let resp = rb.send().await.expect("request");
        let status = resp.status();
        let bytes = resp.bytes().await.expect("body");
        let v = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        (status, v)
    }

    pub async fn post(&self, path: &str, body: &Value) -> (StatusCode, Value) {
        self.send(
            reqwest::Method::POST,
            path,
            Some(serde_json::to_vec(body).unwrap()),
        )
        .await
    }

    pub async fn get(&self, path: &str) -> (StatusCode, Value) {
        self.send(reqwest::Method::GET, path, None).await
    }

    pub async fn put_artifact(&self, bytes: &[u8]) -> ArtifactHash {
        let h = sha256_hex(bytes);
        let resp = self
            .client
            .put(self.url(&format!("/v1/artifacts/{h}")))
            .bearer_auth(TOKEN)
            .body(bytes.to_vec())
            .send()
            .await
            .expect("put");
        assert!(
            resp.status().is_success(),
            "artifact upload: {}",
            resp.status()
        );
        h
    }

    /// Simulates a small sepsis dataset and returns its id.
    pub async fn simulate(&self, episodes: u32, seed: u32) -> String {
        let (s, v) = self
            .post(
                "/v1/datasets/simulate",
                &json!({"behavior": {"type": "uniform"}, "episodes": episodes, "seed": seed}),
            )
            .await;
        assert!(s.is_success(), "simulate: {s} {v}");
        v["id"].as_str().expect("id").to_owned()
    }

    pub async fn claim(&self, worker: &str) -> Option<ClaimedJob> {
        let (s, v) = self
            .post("/v1/jobs/claim", &json!({"worker_id": worker}))
            .await;
        assert_eq!(s, StatusCode::OK, "claim: {v}");
        let r: ClaimResponse = serde_json::from_value(v).expect("claim response");
        r.job
    }

    pub async fn complete(
        &self,
        job: &ClaimedJob,
        result: JobResult,
        artifacts: Vec<ArtifactHash>,
    ) -> (StatusCode, Value) {
        let req = CompleteRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            idempotency_key: format!("{}-{}", job.job_id, job.attempt),
            result,
            artifacts,
            cpu_seconds: 1.5,
            wall_seconds: 2.0,
        };
        self.post(
            &format!("/v1/jobs/{}/complete", job.job_id),
            &serde_json::to_value(req).unwrap(),
        )
        .await
    }

    pub async fn fail(
        &self,
        job: &ClaimedJob,
        message: &str,
        retryable: bool,
    ) -> (StatusCode, Value) {
        self.post(
            &format!("/v1/jobs/{}/fail", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": job.lease_token,
                    "message": message, "retryable": retryable}),
        )
        .await
    }

    pub async fn heartbeat(&self, job: &ClaimedJob) -> (StatusCode, Value) {
        self.post(
            &format!("/v1/jobs/{}/heartbeat", job.job_id),
            &json!({"attempt": job.attempt, "lease_token": job.lease_token}),
        )
        .await
    }

    pub async fn job(&self, id: i64) -> Value {
        let (s, v) = self.get(&format!("/v1/jobs/{id}")).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        v
    }

    /// The `/metrics` page.
    pub async fn metrics_text(&self) -> String {
        self.client
            .get(self.url("/metrics"))
            .bearer_auth(TOKEN)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    pub async fn metric(&self, name: &str) -> f64 {
        let text = self.metrics_text().await;
        text.lines()
            .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("metric {name} missing in\n{text}"))
    }
}

/// A deterministic stand-in score: the scripted worker's "estimate" of candidate k.
pub fn fake_score(kind: &str, k: u32) -> f64 {
    match kind {
        // WIS likes high indices, with a tie between 10 and 11.
        "wis" => (k.min(10)) as f64 / 10.0,
        "am" => -(k as f64),
        "fqe" => ((k * 7) % 5) as f64,
        "wdr_fqe" => ((k * 3) % 4) as f64,
        _ => 0.0,
    }
}

/// The true value the scripted ground-truth job reports.
pub fn fake_truth(k: u32) -> f64 {
    ((k * 5) % 11) as f64 / 10.0
}

/// Computes a plausible result for any claimed job, uploading the artifacts it names.
pub async fn scripted_result(app: &TestApp, job: &ClaimedJob) -> (JobResult, Vec<ArtifactHash>) {
    let blob = |tag: &str| format!("{tag}-{}-{}", job.job_id, job.attempt).into_bytes();
    match &job.spec {
        JobSpec::TrainCandidates(t) => {
            let mut policies = Vec::new();
            let mut arts = Vec::new();
            for &c in &t.candidates {
                let h = app.put_artifact(&blob(&format!("policy{c}"))).await;
                arts.push(h.clone());
                policies.push(TrainedPolicy {
                    candidate: c,
                    policy: h,
                });
            }
            (JobResult::TrainCandidates { policies }, arts)
        }
        JobSpec::FitBehavior(_) => {
            let h = app.put_artifact(&blob("behavior")).await;
            (JobResult::FitBehavior { model: h.clone() }, vec![h])
        }
        JobSpec::FitAmModels(_) => {
            let h = app.put_artifact(&blob("am")).await;
            (JobResult::FitAmModels { model: h.clone() }, vec![h])
        }
        JobSpec::Wis(w) => (
            JobResult::Wis {
                scores: w
                    .candidates
                    .iter()
                    .map(|c| CandidateScore {
                        candidate: c.candidate,
                        score: fake_score("wis", c.candidate),
                        uncertainty: None,
                    })
                    .collect(),
                undefined: vec![],
            },
            vec![],
        ),
        JobSpec::Am(a) => (
            JobResult::Am {
                score: Some(fake_score("am", a.candidate.candidate)),
                uncertainty: None,
                undefined: None,
            },
            vec![],
        ),
        JobSpec::Fqe(f) => {
            let h = app.put_artifact(&blob("q")).await;
            (
                JobResult::Fqe {
                    score: Some(fake_score("fqe", f.candidate.candidate)),
                    q_model: h.clone(),
                    uncertainty: None,
                    undefined: None,
                },
                vec![h],
            )
        }
        JobSpec::WdrFqe(w) => (
            JobResult::WdrFqe {
                score: Some(fake_score("wdr_fqe", w.candidate.candidate)),
                uncertainty: None,
                undefined: None,
            },
            vec![],
        ),
        JobSpec::GroundTruth(g) => (
            JobResult::GroundTruth {
                values: g
                    .candidates
                    .iter()
                    .map(|c| CandidateScore {
                        candidate: c.candidate,
                        score: fake_truth(c.candidate),
                        uncertainty: None,
                    })
                    .collect(),
            },
            vec![],
        ),
        // Refit b of candidate k: FQE's stand-in score, spread by the replicate.
        JobSpec::FqeRefit(r) => (
            JobResult::FqeRefit {
                replicate: r.replicate,
                score: fake_score("fqe", r.candidate.candidate) + 0.01 * f64::from(r.replicate),
            },
            vec![],
        ),
        JobSpec::GenerateDataset(_) => panic!("studies never plan generate_dataset"),
    }
}

/// Claims and completes jobs until none is claimable; returns the kinds completed in order.
pub async fn drain(app: &TestApp, worker: &str) -> Vec<String> {
    let mut done = Vec::new();
    while let Some(job) = app.claim(worker).await {
        let (result, arts) = scripted_result(app, &job).await;
        let (s, v) = app.complete(&job, result, arts).await;
        assert_eq!(s, StatusCode::OK, "complete {}: {v}", job.kind);
        done.push(job.kind.to_string());
    }
    done
}

/// A small FQI-grid study spec: 2 configurations × 6 snapshots = 12 candidates.
pub fn grid_study(train: &str, val: &str, alpha: u32, stage2: &str, ground_truth: bool) -> Value {
    json!({
        "name": "grid",
        "training_dataset": train,
        "validation_dataset": val,
        "candidates": {"type": "fqi_grid", "layers": [1], "units": [10, 20], "learning_rates": [0.001],
                       "iterations": 32, "snapshots": [1, 2, 4, 8, 16, 32]},
        "selection": {"stage1": "wis", "stage2": stage2, "alpha": alpha},
        "ground_truth": ground_truth,
    })
}

/// A study over `k` uploaded policies with AM as stage 1 (so k jobs become available together
/// once the AM models are fitted).
pub async fn uploaded_am_study(app: &TestApp, val: &str, k: u32, alpha: u32) -> Value {
    let mut policies = Vec::new();
    for i in 0..k {
        // Real networks of the simulator's shape: the coordinator decodes uploaded
        // candidates against the validation data when the study is created.
        let h = app.put_artifact(&policy_net(u64::from(i))).await;
        policies.push(json!({"name": format!("p{i}"), "policy": h}));
    }
    json!({
        "training_dataset": val,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": policies},
        "selection": {"stage1": "am", "stage2": "fqe", "alpha": alpha},
    })
}

pub async fn create_study(app: &TestApp, spec: &Value) -> String {
    let (s, v) = app.post("/v1/studies", spec).await;
    assert_eq!(s, StatusCode::CREATED, "create study: {v}");
    v["id"].as_str().unwrap().to_owned()
}
