//! A measurement, not a unit test (ignored by default): 1,000 idle workers long-polling one
//! `opesel server` process on loopback, on SQLite and on PostgreSQL, then 1,000 jobs arriving
//! at once.
//!
//! Per backend: the coordinator process's resident memory (from /proc: before the workers,
//! with the 1,000 parked, and its peak), its CPU while they only wait, and the latency from the
//! request that made the jobs available to each worker's claim answer (p50, p99, max). Every
//! job is claimed exactly once. The PostgreSQL cluster is the test kit's with `fsync`,
//! `full_page_writes` and `synchronous_commit` on, so a claim's commit is durable as on SQLite.
//!
//! `cargo test --release --test idle_workers -- --ignored --nocapture` (WORKERS=n to change
//! the number of workers; prints one JSON object).

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use opesel_protocol::jobs::{ClaimResponse, CompleteRequest, JobKind, JobResult};
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::{policy_net, sim, uploaded_am_spec};
use opesel_testkit::measure::{
    cpu_seconds as process_cpu_seconds, latency_summary_ms, load_average, postgres_cpu_seconds,
    status_kb, Reaped,
};
use opesel_testkit::processes::{start_server_logging, Proc};
use serde_json::json;
use tokio::sync::Mutex;

const TOKEN: &str = "idle-workers";
/// How long each claim waits for a job (the worker's default long-poll is 10 s).
const WAIT_MS: u64 = 10_000;
/// How long the parked workers are watched before the jobs arrive.
const IDLE: Duration = Duration::from_secs(10);
/// Upper bound of every phase.
const PHASE_LIMIT: Duration = Duration::from_secs(120);

fn rss_mib(pid: u32) -> Option<f64> {
    status_kb(pid, "VmRSS").map(|kb| kb / 1024.0)
}

/// CPU seconds (user + system) the process has used.
fn cpu_seconds(pid: u32) -> f64 {
    process_cpu_seconds(&pid.to_string()).unwrap_or(0.0)
}

/// CPU seconds of a PostgreSQL cluster: its postmaster (with the children it has reaped) and
/// its live backends.
fn cluster_cpu_seconds(data_dir: &Path) -> f64 {
    postgres_cpu_seconds(data_dir, Reaped::Counted).unwrap_or(f64::NAN)
}

/// A study of `n` uploaded candidates with AM as stage 1: its one `fit_am_models` job is
/// available at once, and completing it makes the `n` AM jobs available together.
async fn am_study(api: &Api, n: usize) -> serde_json::Value {
    let val = api.simulate(&sim(20, 2)).await.unwrap();
    let mut policies = Vec::new();
    for i in 0..n {
        policies.push(api.put_artifact(policy_net(i as u64)).await.unwrap());
    }
    let mut spec = uploaded_am_spec(&val.id, &policies, 1);
    spec.name = Some("idle-workers".into());
    let status = api.submit(&spec).await.unwrap();
    json!({ "id": status.id })
}

/// One backend's figures.
/// `pg_data`: the data directory of the PostgreSQL cluster serving the coordinator, whose CPU
/// is counted beside the coordinator's.
async fn measure(
    server: &Proc,
    url: &str,
    workers: usize,
    pg_data: Option<&Path>,
) -> serde_json::Value {
    let pid = server.0.id();
    let api = Api::new(url, TOKEN);
    let rss_start = rss_mib(pid);
    am_study(&api, workers).await;
    // The driver holds the fit job until the workers are parked.
    let fit = api
        .post_json(
            "/v1/jobs/claim",
            &json!({"worker_id": "driver", "kinds": [JobKind::FitAmModels], "wait_ms": 0}),
        )
        .await
        .unwrap();
    let fit: ClaimResponse = serde_json::from_value(fit).unwrap();
    let fit = fit.job.expect("the fit job");
    let rss_before_workers = rss_mib(pid);

    let client = reqwest::Client::builder()
        .timeout(Duration::from_millis(WAIT_MS) + Duration::from_secs(30))
        .build()
        .unwrap();
    // Set just before the request that makes the jobs available.
    let arrival: Arc<Mutex<Option<Instant>>> = Arc::new(Mutex::new(None));
    let stop_at = Instant::now() + PHASE_LIMIT * 2;
    let mut tasks = Vec::new();
    for w in 0..workers {
        let (client, url, arrival) = (client.clone(), url.to_owned(), arrival.clone());
        tasks.push(tokio::spawn(async move {
            let body =
                json!({"worker_id": format!("idle-{w}"), "kinds": ["am"], "wait_ms": WAIT_MS});
            let mut empty = 0u32;
            while Instant::now() < stop_at {
                let r = client
                    .post(format!("{url}/v1/jobs/claim"))
                    .bearer_auth(TOKEN)
                    .json(&body)
                    .send()
                    .await;
                let r: ClaimResponse = match r {
                    Ok(r) if r.status().is_success() => r.json().await.expect("claim body"),
                    Ok(r) => panic!("claim: {}", r.status()),
                    Err(e) => panic!("claim: {e}"),
                };
                let got = Instant::now();
                match r.job {
                    Some(job) => {
                        let t0 = arrival.lock().await.expect("a job before the arrival");
                        return Some((job.job_id.0, got.duration_since(t0), empty));
                    }
                    None => empty += 1,
                }
            }
            None
        }));
    }
    // Parked: every worker has asked once (the coordinator lists the workers it has seen).
    let parked_start = Instant::now();
    loop {
        let list = api.get_json("/v1/workers").await.unwrap();
        let seen = list["workers"]
            .as_array()
            .map(|w| {
                w.iter()
                    .filter(|w| w["worker_id"].as_str().unwrap_or("").starts_with("idle-"))
                    .count()
            })
            .unwrap_or(0);
        if seen >= workers {
            break;
        }
        assert!(
            parked_start.elapsed() < PHASE_LIMIT,
            "{seen} of {workers} workers seen"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let parked_after = parked_start.elapsed();
    let cpu0 = cpu_seconds(pid);
    let pg_cpu0 = pg_data.map(cluster_cpu_seconds);
    tokio::time::sleep(IDLE).await;
    let idle_cpu = (cpu_seconds(pid) - cpu0) / IDLE.as_secs_f64();
    let idle_pg_cpu = pg_data
        .zip(pg_cpu0)
        .map(|(d, c0)| (cluster_cpu_seconds(d) - c0) / IDLE.as_secs_f64());
    let rss_parked = rss_mib(pid);

    // The jobs arrive: the fit job's completion makes every AM job available at once.
    let model = b"am-model".to_vec();
    let hash = api.put_artifact(model).await.unwrap();
    let complete = serde_json::to_value(CompleteRequest {
        attempt: fit.attempt,
        lease_token: fit.lease_token,
        idempotency_key: fit.lease_token.to_string(),
        result: JobResult::FitAmModels { model: hash },
        artifacts: vec![],
        cpu_seconds: 0.01,
        wall_seconds: 0.01,
    })
    .unwrap();
    *arrival.lock().await = Some(Instant::now());
    api.post_json(&format!("/v1/jobs/{}/complete", fit.job_id.0), &complete)
        .await
        .unwrap();
    let mut latencies = Vec::new();
    let mut ids = BTreeSet::new();
    let mut empty_answers = 0u64;
    for t in tasks {
        let (id, latency, empty) = t
            .await
            .expect("a worker task")
            .expect("every worker got a job");
        assert!(ids.insert(id), "job {id} claimed twice");
        latencies.push(latency);
        empty_answers += u64::from(empty);
    }
    json!({
        "workers": workers,
        "rss_mib": {
            "at_start": rss_start,
            "with_the_study_before_workers": rss_before_workers,
            "with_workers_parked": rss_parked,
            "peak": status_kb(pid, "VmHWM").map(|kb| kb / 1024.0),
        },
        "seconds_until_all_parked": parked_after.as_secs_f64(),
        "idle_cpu_utilisation": idle_cpu,
        "idle_cpu_utilisation_of_postgres": idle_pg_cpu,
        "empty_claim_answers_while_idle": empty_answers,
        "claim_latency_after_arrival_ms": latency_summary_ms(&mut latencies),
        "jobs_claimed": ids.len(),
    })
}

fn run_backend(
    db: &str,
    dir: &Path,
    name: &str,
    workers: usize,
    pg_data: Option<&Path>,
) -> serde_json::Value {
    let (server, url) = start_server_logging(
        db,
        "127.0.0.1:0",
        TOKEN,
        // Leases outlast the run: the driver holds the fit job while the workers wait.
        &["--lease-ttl-ms", "600000"],
        &dir.join(format!("{name}.log")),
        "warn",
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let r = rt.block_on(measure(&server, &url, workers, pg_data));
    drop(server);
    r
}

/// A cluster with durable commits, as the claim-throughput bench runs it.
fn durable_cluster() -> opesel_testkit::postgres::Cluster {
    let cluster = opesel_testkit::postgres::Cluster::start().expect("a PostgreSQL cluster");
    cluster.make_durable().expect("durable commits");
    cluster
}

#[test]
#[ignore = "a measurement of a few minutes: run with --ignored --nocapture"]
fn thousand_idle_workers_long_polling_one_coordinator() {
    let workers: usize = std::env::var("WORKERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    let dir = tempfile::tempdir().unwrap();
    let sqlite_db = dir.path().join("opesel.db");
    let sqlite = run_backend(
        sqlite_db.to_str().unwrap(),
        dir.path(),
        "sqlite",
        workers,
        None,
    );
    let postgres = match opesel_testkit::postgres::find_binaries() {
        Ok(_) => {
            let cluster = durable_cluster();
            let db = cluster.create_database().unwrap();
            let data = cluster.dir().join("data");
            run_backend(db.url(), dir.path(), "postgres", workers, Some(&data))
        }
        Err(e) => json!(format!("left out: {e}")),
    };
    let out = json!({
        "measurement": "idle_workers",
        "claim_wait_ms": WAIT_MS,
        "idle_seconds": IDLE.as_secs(),
        "sqlite": sqlite,
        "postgres": postgres,
        "load_average_1m": load_average(),
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap());
}
