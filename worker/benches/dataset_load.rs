//! A cohort-sized dataset through the service: upload, then the first and second job's load.
//!
//! Builds a seeded dataset of ROWS steps × FEATURES features (default 1,000,000 × 48, 25
//! actions, episodes of EPISODE_LEN = 20 steps, logged propensities; feature values with two
//! decimals, as clinical exports record them), starts a real coordinator on loopback (SQLite
//! in a temporary directory) and, over HTTP:
//!
//! 1. `upload_s`: `POST /v1/datasets` of its JSON, until the coordinator answers (parsed,
//!    validated, stored);
//! 2. `study_s`: `POST /v1/studies` of a logged-behaviour study scoring two uploaded Q
//!    networks (WIS, then FQE), so that jobs on the dataset exist;
//! 3. worker A (one job at a time) runs the study's first job, `fit_behavior`:
//!    `first_load_s` is its dataset load (fetch from the coordinator, hash check, JSON parse,
//!    binary file written); its second job, `wis`, gets the dataset from memory:
//!    `second_load_s`;
//! 4. worker A stops and worker B starts on the same cache directory (a restart, or a second
//!    worker process on the machine): its first job reads the binary file, `disk_load_s`.
//!
//! Load times are the workers' own (`opesel_worker_dataset_load_seconds_total` by source).
//! Prints one JSON object with those figures, the JSON and binary sizes, the ratios
//! `second_load / first_load`, `disk_load / first_load` and `first_load / upload`, and the
//! machine load (`/proc/loadavg`) before and after.
//!
//! `cargo bench --workspace --bench dataset_load` (ROWS, FEATURES, EPISODE_LEN, SEED to change
//! the dataset).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ope::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::studies::StudyStatus;
use opesel_server::Config;
use opesel_worker::kinds::OpeRunner;
use opesel_worker::{StatsSnapshot, Worker, WorkerConfig, WorkerStats};
use serde_json::json;

const TOKEN: &str = "bench";
const N_ACTIONS: usize = 25;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// xorshift64*: the seeded stream of the dataset.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `rows` steps in episodes of `len` (the last one shorter), `d` features: feature `j` is a
/// value around its own mean with two decimals; uniform logged behaviour over 25 actions;
/// reward ±1 on an episode's last step.
fn cohort(rows: usize, d: usize, len: usize, seed: u64) -> Dataset {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let means: Vec<f64> = (0..d).map(|j| (j * 37 % 150) as f64).collect();
    let mut episodes = Vec::with_capacity(rows.div_ceil(len));
    let mut left = rows;
    while left > 0 {
        let n = len.min(left);
        left -= n;
        let steps = (0..n)
            .map(|t| Step {
                features: means
                    .iter()
                    .map(|m| ((m + 10.0 * (rng.unit() - 0.5)) * 100.0).round() as f32 / 100.0)
                    .collect(),
                state: None,
                action: Some((rng.next() % N_ACTIONS as u64) as u32),
                reward: if t + 1 == n {
                    if rng.unit() < 0.8 {
                        1.0
                    } else {
                        -1.0
                    }
                } else {
                    0.0
                },
                propensity: Some(1.0 / N_ACTIONS as f64),
            })
            .collect();
        episodes.push(Episode {
            id: episodes.len() as u64,
            end: EpisodeEnd::Terminated,
            steps,
        });
    }
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: d,
        n_actions: N_ACTIONS,
        gamma: 0.99,
        n_states: None,
        feature_names: (0..d).map(|j| format!("f{j}")).collect(),
        episodes,
    }
}

fn worker(url: &str, cache: &Path, id: &str) -> Worker {
    let mut config = WorkerConfig::new(url, TOKEN, cache.to_owned());
    config.worker_id = id.to_owned();
    config.concurrency = 1;
    config.claim_wait = Duration::from_millis(200);
    // Stop at once: the running job is cancelled and released for the next worker.
    config.shutdown_grace = Duration::ZERO;
    Worker::new(config, Arc::new(OpeRunner::new())).expect("worker")
}

fn loads(s: &StatsSnapshot) -> u64 {
    s.dataset_parses + s.dataset_disk_hits + s.dataset_memory_hits
}

async fn wait_for(stats: &WorkerStats, what: &str, done: impl Fn(&StatsSnapshot) -> bool) {
    let started = Instant::now();
    while !done(&stats.snapshot()) {
        assert!(
            started.elapsed() < Duration::from_secs(1_200),
            "timed out waiting for {what}: {:?}",
            stats.snapshot()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn main() {
    let rows = env("ROWS", 1_000_000);
    let d = env("FEATURES", 48);
    let len = env("EPISODE_LEN", 20).max(1);
    let seed = env("SEED", 1) as u64;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async move {
        let load_before = loadavg();
        let dir = tempfile::tempdir().expect("tempdir");
        let t = Instant::now();
        let dataset = cohort(rows, d, len, seed);
        let body = dataset.to_json_vec();
        drop(dataset);
        let build_s = t.elapsed().as_secs_f64();

        let config = Config {
            tokens: vec![TOKEN.into()],
            startup_grace_ms: 0,
            // The canonical JSON of a larger dataset than the default run may pass the default
            // 512 MiB limit; the SQLite blob limit (1 GB) still holds.
            max_upload_bytes: (body.len() + (64 << 20))
                .max(opesel_server::config::DEFAULT_MAX_UPLOAD_BYTES),
            ..Config::default()
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let db = dir.path().join("bench.db");
        let server = tokio::spawn(async move {
            opesel_server::serve(&db, config, listener, async {
                let _ = stopped.await;
            })
            .await
            .expect("coordinator");
        });
        let http = reqwest::Client::new();

        let json_bytes = body.len();
        let t = Instant::now();
        let response = http
            .post(format!("{url}/v1/datasets"))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .expect("upload");
        let status = response.status();
        let text = response.text().await.expect("upload answer");
        let upload_s = t.elapsed().as_secs_f64();
        assert!(status.is_success(), "upload: {status} {text}");
        let info: DatasetInfo = serde_json::from_str(&text).expect("dataset info");

        let mut policies = Vec::new();
        for s in 1..=2u64 {
            let bytes =
                ope::nn::Mlp::glorot(ope::nn::MlpShape::new(d, &[16], N_ACTIONS), s).to_bytes();
            let hash = opesel_worker::cache::sha256_hex(&bytes);
            let r = http
                .put(format!("{url}/v1/artifacts/{hash}"))
                .bearer_auth(TOKEN)
                .body(bytes)
                .send()
                .await
                .expect("policy upload");
            assert!(r.status().is_success(), "policy upload: {}", r.status());
            policies.push(json!({"name": format!("q{s}"), "policy": hash}));
        }
        let spec = json!({
            "name": "dataset load bench",
            "training_dataset": info.id,
            "validation_dataset": info.id,
            "candidates": {"type": "uploaded", "policies": policies},
            "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1, "horizon": 1},
            "approximator": "neural",
            "behavior": "logged",
            "networks": {"auxiliary_hidden": [4], "auxiliary_max_epochs": 1, "patience": 1},
            "seed": seed,
        });
        let t = Instant::now();
        let response = http
            .post(format!("{url}/v1/studies"))
            .bearer_auth(TOKEN)
            .json(&spec)
            .send()
            .await
            .expect("study");
        let status = response.status();
        let text = response.text().await.expect("study answer");
        let study_s = t.elapsed().as_secs_f64();
        assert!(status.is_success(), "study: {status} {text}");
        let _study: StudyStatus = serde_json::from_str(&text).expect("study status");

        let cache = dir.path().join("worker-cache");
        let a = worker(&url, &cache, "a");
        let stats_a = a.stats();
        let (stop_a, stopped_a) = tokio::sync::oneshot::channel::<()>();
        let run_a = tokio::spawn(a.run(async {
            let _ = stopped_a.await;
        }));
        wait_for(&stats_a, "worker A's second dataset load", |s| {
            loads(s) >= 2
        })
        .await;
        let _ = stop_a.send(());
        let a = run_a.await.expect("worker A").expect("worker A ran");
        assert_eq!(a.dataset_parses, 1, "{a:?}");
        assert!(a.dataset_memory_hits >= 1, "{a:?}");
        let first_load_s = a.dataset_parse_micros as f64 / 1e6;
        let second_load_s = a.dataset_memory_micros as f64 / 1e6 / a.dataset_memory_hits as f64;

        let b = worker(&url, &cache, "b");
        let stats_b = b.stats();
        let (stop_b, stopped_b) = tokio::sync::oneshot::channel::<()>();
        let run_b = tokio::spawn(b.run(async {
            let _ = stopped_b.await;
        }));
        wait_for(&stats_b, "worker B's dataset load", |s| loads(s) >= 1).await;
        let _ = stop_b.send(());
        let b = run_b.await.expect("worker B").expect("worker B ran");
        assert_eq!((b.dataset_parses, b.dataset_disk_hits), (0, 1), "{b:?}");
        let disk_load_s = b.dataset_disk_micros as f64 / 1e6;
        let binary_bytes = std::fs::read_dir(cache.join("datasets"))
            .expect("datasets dir")
            .filter_map(|e| e.ok()?.metadata().ok())
            .map(|m| m.len())
            .sum::<u64>();

        let _ = stop.send(());
        let _ = server.await;
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "bench": "dataset_load",
                "rows": rows,
                "features": d,
                "episode_len": len,
                "json_bytes": json_bytes,
                "binary_bytes": binary_bytes,
                "build_s": build_s,
                "upload_s": upload_s,
                "study_s": study_s,
                "first_load_s": first_load_s,
                "second_load_s": second_load_s,
                "disk_load_s": disk_load_s,
                "second_load_over_first_load": second_load_s / first_load_s,
                "disk_load_over_first_load": disk_load_s / first_load_s,
                "first_load_over_upload": first_load_s / upload_s,
                "loadavg_before": load_before,
                "loadavg_after": loadavg(),
            }))
            .unwrap_or_default()
        );
    });
}
