//! Heartbeats stay fast while the largest study the coordinator accepts is submitted.
//!
//! A real `opesel server` process on SQLite, over real HTTP: eight holders each keep a job
//! leased and heartbeat it every 20 ms while a study of 4,998 jobs (1,665 uploaded candidates,
//! AM then FQE, WIS and WDR-FQE everywhere: the 5,000-job limit) is submitted, three times.
//! Planning it must not hold the single writer so long that heartbeats queue behind it: the
//! p99 of the heartbeats sent while a submission is under way stays under 100 ms.
//!
//! The study is planned in steps, each a transaction of its own, so the same test kills the
//! coordinator (SIGKILL) once the file shows one more such study half planned, starts it again on the
//! file, and checks that the study was finished with exactly the jobs, states and
//! dependencies of one planned without interruption.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use opesel_testkit::client::Api;
use opesel_testkit::fixtures::{policy_net, sim};
use opesel_testkit::processes::start_server;

const TOKEN: &str = "heartbeat-latency-token";
/// The bound the hardening issue sets on heartbeat p99 while a maximal study is submitted.
const P99_BOUND: Duration = Duration::from_millis(100);
const HOLDERS: usize = 8;
const ROUNDS: usize = 3;
/// Candidates of the maximal study: 3 jobs each plus WIS and two auxiliary fits (4,998), and
/// one stage-2 slot the limit counts, make 4,999 of the 5,000 allowed.
const CANDIDATES: usize = 1_665;

fn p(sorted: &[Duration], q: f64) -> Duration {
    let i = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// One heartbeat as sent: when it left and how long its answer took.
type Beat = (Instant, Duration);

async fn heartbeat_loop(
    api: Arc<Api>,
    job: Value,
    stop: Arc<AtomicBool>,
    out: Arc<Mutex<Vec<Beat>>>,
) {
    let id = job["job_id"].as_i64().unwrap();
    let body = json!({"attempt": job["attempt"], "lease_token": job["lease_token"]});
    while !stop.load(Ordering::Relaxed) {
        let sent = Instant::now();
        let r = api
            .post_json(&format!("/v1/jobs/{id}/heartbeat"), &body)
            .await;
        let took = sent.elapsed();
        let r = r.unwrap_or_else(|e| panic!("heartbeat of job {id}: {e}"));
        assert_eq!(r["cancelled"], false, "{r}");
        out.lock().unwrap().push((sent, took));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A study's jobs as the database holds them: key → (state, keys of what it waits for).
type Graph = BTreeMap<String, (String, BTreeSet<String>)>;

async fn graph(db: &Path, study: &str) -> Graph {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .unwrap();
    let rows: Vec<(String, String, Option<String>)> = sqlx::query_as(
        "SELECT j.job_key, j.state, o.job_key FROM jobs j
         LEFT JOIN job_deps d ON d.job_id = j.id LEFT JOIN jobs o ON o.id = d.depends_on
         WHERE j.study_id = ?1",
    )
    .bind(study)
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    let mut g = Graph::new();
    for (key, state, dep) in rows {
        let e = g.entry(key).or_insert_with(|| (state, BTreeSet::new()));
        e.1.extend(dep);
    }
    g
}

/// Studies whose planning has not finished.
async fn half_planned(db: &Path) -> Vec<(String, i64)> {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .unwrap();
    let rows = sqlx::query_as(
        "SELECT s.id, (SELECT COUNT(*) FROM jobs j WHERE j.study_id = s.id) FROM studies s
         WHERE s.plan_next IS NOT NULL",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    rows
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn heartbeats_stay_under_100_ms_while_a_maximal_study_is_submitted() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("coordinator.db");
    let (mut server, url) = start_server(&db, TOKEN, &dir.path().join("server.log"));
    let mut api = Api::new(&url, TOKEN);
    // Submissions take seconds on a loaded machine; heartbeats are timed, not timed out.
    api.http = reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap();
    let api = Arc::new(api);
    let val = api.simulate(&sim(30, 2)).await.unwrap();

    let policy = api.put_artifact(policy_net(1)).await.unwrap();
    let study = |k: usize, seed: u32, extra: Value| {
        let policies: Vec<Value> = (0..k)
            .map(|i| json!({"name": format!("p{i}"), "policy": policy}))
            .collect();
        json!({
            "training_dataset": val.id,
            "validation_dataset": val.id,
            "candidates": {"type": "uploaded", "policies": policies},
            "selection": {"stage1": "am", "stage2": "fqe", "alpha": 1, "extra_estimators": extra},
            "seed": seed,
        })
    };

    // Jobs to hold: one small study per holder, each with its own AM fit available.
    for h in 0..HOLDERS {
        api.post_json("/v1/studies", &study(1, h as u32, json!([])))
            .await
            .unwrap();
    }
    let mut held = Vec::new();
    for h in 0..HOLDERS {
        let r = api
            .post_json(
                "/v1/jobs/claim",
                &json!({"worker_id": format!("holder-{h}")}),
            )
            .await
            .unwrap();
        assert!(!r["job"].is_null(), "holder {h} got no job: {r}");
        held.push(r["job"].clone());
    }
    let stop = Arc::new(AtomicBool::new(false));
    let beats = Arc::new(Mutex::new(Vec::new()));
    let loops: Vec<_> = held
        .into_iter()
        .map(|job| {
            tokio::spawn(heartbeat_loop(
                api.clone(),
                job,
                stop.clone(),
                beats.clone(),
            ))
        })
        .collect();

    // A quiet second first: the heartbeats' own latency on this machine, for the record.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let quiet: Vec<Duration> = beats.lock().unwrap().iter().map(|b| b.1).collect();

    let mut windows = Vec::new();
    let mut first = None;
    for round in 0..ROUNDS {
        // Its own seed each round, so its auxiliary fits are its own too.
        let big = study(CANDIDATES, 100 + round as u32, json!(["wis", "wdr_fqe"]));
        let start = Instant::now();
        let created = api.post_json("/v1/studies", &big).await.unwrap();
        let end = Instant::now();
        windows.push((start, end));
        let id = created["id"].as_str().unwrap().to_owned();
        first.get_or_insert(id.clone());
        let status = api.get_json(&format!("/v1/studies/{id}")).await.unwrap();
        let jobs: u64 = status["jobs_by_state"]
            .as_object()
            .map(|m| m.values().filter_map(Value::as_u64).sum())
            .unwrap_or(0);
        eprintln!(
            "round {round}: study of {jobs} jobs submitted in {:?}",
            end - start
        );
        assert_eq!(jobs, 3 * CANDIDATES as u64 + 3, "{status}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    stop.store(true, Ordering::Relaxed);
    for l in loops {
        l.await.unwrap();
    }

    let mut quiet = quiet;
    quiet.sort();
    let beats: Vec<Beat> = beats.lock().unwrap().clone();
    let mut during: Vec<Duration> = beats
        .iter()
        .filter(|(sent, _)| windows.iter().any(|(s, e)| sent >= s && sent <= e))
        .map(|b| b.1)
        .collect();
    during.sort();
    assert!(
        during.len() >= 20,
        "only {} heartbeats during the submissions",
        during.len()
    );
    let line = |name: &str, v: &[Duration]| {
        eprintln!(
            "{name}: {} heartbeats, p50 {:?}, p99 {:?}, max {:?}",
            v.len(),
            p(v, 0.5),
            p(v, 0.99),
            v[v.len() - 1]
        )
    };
    line("quiet", &quiet);
    line("during submission", &during);
    // Where the slowest heartbeats' time went: the coordinator logs every write batch that
    // held the writer for long (its run and commit time, how long its oldest request waited).
    let t0 = windows[0].0;
    let slow: Vec<String> = beats
        .iter()
        .filter(|b| b.1 >= P99_BOUND)
        .map(|(sent, took)| format!("{:?}+{took:?}", *sent - t0))
        .collect();
    eprintln!("heartbeats of {P99_BOUND:?} or more (sent after the first submission began + took): {slow:?}");
    let log = std::fs::read_to_string(dir.path().join("server.log")).unwrap_or_default();
    for l in log
        .lines()
        .filter(|l| l.contains("slow write batch") && l.contains("WARN"))
    {
        eprintln!("  {l}");
    }
    assert!(
        p(&during, 0.99) < P99_BOUND,
        "heartbeat p99 {:?} while a maximal study was submitted (bound {P99_BOUND:?})",
        p(&during, 0.99)
    );

    // A crash in the middle of planning: killed once the plan is under way, as soon as the
    // file shows the study with some of its jobs but not all wired.
    let submit = {
        let api = api.clone();
        let big = study(CANDIDATES, 200, json!(["wis", "wdr_fqe"]));
        tokio::spawn(async move { api.post_json("/v1/studies", &big).await })
    };
    let watching = Instant::now();
    while !half_planned(&db).await.iter().any(|(_, jobs)| *jobs > 0) {
        assert!(
            watching.elapsed() < Duration::from_secs(120),
            "the fourth study never showed up half planned"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.0.kill().unwrap();
    server.0.wait().unwrap();
    assert!(
        submit.await.unwrap().is_err(),
        "the submission outlived its coordinator"
    );
    let left = half_planned(&db).await;
    assert_eq!(left.len(), 1, "killed mid-plan: {left:?}");
    let (crashed, jobs_then) = left[0].clone();
    eprintln!("killed with {jobs_then} of the study's jobs inserted");
    // Started again on the file, the coordinator finishes the plan before it listens.
    let (_server, url) = start_server(&db, TOKEN, &dir.path().join("server-2.log"));
    assert!(half_planned(&db).await.is_empty());
    let resumed = graph(&db, &crashed).await;
    let reference = graph(&db, first.as_deref().unwrap()).await;
    assert_eq!(resumed.len(), 3 * CANDIDATES + 3);
    assert_eq!(
        resumed, reference,
        "the resumed plan differs from an uninterrupted one"
    );
    let api = Api::new(&url, TOKEN);
    let status = api
        .get_json(&format!("/v1/studies/{crashed}"))
        .await
        .unwrap();
    assert_eq!(status["state"], "running", "{status}");
}
