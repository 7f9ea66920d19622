//! Simulations too large for the coordinator run as `generate_dataset` jobs on real worker
//! processes: `POST /v1/datasets/simulate` answers 202 with the simulation, a worker
//! simulates and uploads the dataset with its summary, and the completion registers it. The
//! dataset is the one the same request gives when the coordinator simulates it itself; the
//! coordinator's memory does not hold the dataset meanwhile; the same request names the same
//! simulation; a worker that stops mid-simulation fails it with the reason; the CLI waits for
//! it; bad input is still refused with a 422 naming the field.

use std::path::Path;
use std::time::{Duration, Instant};

use opesel_protocol::datasets::{DatasetInfo, DatasetOrigin, SimBehavior, SimulateRequest};
use opesel_protocol::simulations::{Simulation, SimulationState};
use opesel_protocol::Convention;
use opesel_server::Config;
use opesel_testkit::measure::status_kb;
use opesel_testkit::processes::{cli, start_server_at, start_worker, stdout_of};
use opesel_testkit::serve::{any_port, Served};
use serde_json::{json, Value};

const TOKEN: &str = "simulate-jobs";
/// The inline cap the coordinators under test run with (small, so the jobs stay quick).
const INLINE_CAP: u32 = 2_000;

fn request(episodes: u32, seed: u32) -> SimulateRequest {
    SimulateRequest {
        behavior: SimBehavior::EpsilonGreedy { epsilon: 0.2 },
        episodes,
        seed,
        skip: 0,
        convention: Convention::Native,
    }
}

/// POSTs `body` to `/v1/datasets/simulate`: the status and the JSON body.
async fn post_simulate(url: &str, body: &Value) -> (u16, Value) {
    let resp = reqwest::Client::new()
        .post(format!("{url}/v1/datasets/simulate"))
        .bearer_auth(TOKEN)
        .json(body)
        .send()
        .await
        .expect("the coordinator answers");
    let status = resp.status().as_u16();
    let body = resp.json::<Value>().await.expect("a JSON body");
    (status, body)
}

async fn get_simulation(url: &str, id: &str) -> Simulation {
    let resp = reqwest::Client::new()
        .get(format!("{url}/v1/simulations/{id}"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .expect("the coordinator answers");
    assert_eq!(resp.status(), 200, "GET /v1/simulations/{id}");
    resp.json().await.expect("a simulation")
}

/// Reads the simulation until it is `want` (panics on another final state or after `limit`).
async fn wait_for(url: &str, id: &str, want: SimulationState, limit: Duration) -> Simulation {
    let start = Instant::now();
    loop {
        let s = get_simulation(url, id).await;
        if s.state == want {
            return s;
        }
        assert!(
            !s.state.is_terminal(),
            "simulation {id} ended {:?}, not {want:?}: {s:?}",
            s.state
        );
        assert!(
            start.elapsed() < limit,
            "simulation {id} still {:?} after {limit:?}",
            s.state
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn rss_kb(pid: u32, field: &str) -> f64 {
    status_kb(pid, field).unwrap_or_else(|| panic!("{field} of process {pid}"))
}

fn start_server(dir: &Path, name: &str, cap: u32) -> (opesel_testkit::processes::Proc, String) {
    let cap = cap.to_string();
    start_server_at(
        dir.join(format!("{name}.db"))
            .to_str()
            .expect("a UTF-8 path"),
        "127.0.0.1:0",
        TOKEN,
        &["--max-inline-simulated-episodes", &cap],
        &dir.join(format!("{name}.log")),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_simulation_runs_on_a_worker_and_gives_the_inline_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (server, url) = start_server(dir.path(), "jobs", INLINE_CAP);
    let pid = server.0.id();
    let _worker = start_worker(&url, TOKEN, &dir.path().join("cache"), "sim-worker", &[]);
    let req = request(40_000, 7);
    let body = serde_json::to_value(&req).unwrap();

    let before = rss_kb(pid, "VmRSS");
    let (status, first) = post_simulate(&url, &body).await;
    assert_eq!(
        status, 202,
        "a simulation above the inline cap is a job: {first}"
    );
    let first: Simulation = serde_json::from_value(first).unwrap();
    assert!(first.created, "{first:?}");
    assert!(
        matches!(
            first.state,
            SimulationState::Pending | SimulationState::Running
        ),
        "{first:?}"
    );
    assert_eq!(first.request, req);
    let id = first.id.to_string();
    let done = wait_for(&url, &id, SimulationState::Done, Duration::from_secs(300)).await;
    let dataset = done
        .dataset
        .clone()
        .expect("a done simulation has its dataset");
    assert_eq!(dataset.episodes, 40_000);
    assert_eq!(
        dataset.origin,
        DatasetOrigin::Simulated {
            request: req.clone()
        }
    );
    // The coordinator never held the episodes: its peak over the run stays below what the
    // dataset's JSON alone weighs (the worker uploads the bytes, the store writes them),
    // and what it keeps afterwards is a fraction of that.
    let peak = rss_kb(pid, "VmHWM");
    let after = rss_kb(pid, "VmRSS");
    let bytes_kb = dataset.bytes as f64 / 1024.0;
    eprintln!(
        "coordinator RSS {before:.0} kB before, {after:.0} kB after, peak {peak:.0} kB; \
         dataset {bytes_kb:.0} kB"
    );
    assert!(
        after - before < bytes_kb / 2.0,
        "RSS grew {:.0} kB for a {bytes_kb:.0} kB dataset",
        after - before
    );
    // The upload streams to the artifact file, so even the peak stays well below the JSON.
    assert!(
        peak - before < bytes_kb / 4.0,
        "RSS peaked {:.0} kB above its start for a {bytes_kb:.0} kB dataset",
        peak - before
    );

    // The same request again: the same simulation and dataset, nothing planned.
    let (status, again) = post_simulate(&url, &body).await;
    assert_eq!(status, 202, "{again}");
    let again: Simulation = serde_json::from_value(again).unwrap();
    assert_eq!(
        (again.id.clone(), again.job_id, again.state),
        (done.id.clone(), done.job_id, SimulationState::Done)
    );
    assert!(!again.created);
    assert_eq!(again.dataset.as_ref().map(|d| &d.id), Some(&dataset.id));
    let stored: DatasetInfo = reqwest::Client::new()
        .get(format!("{url}/v1/datasets/{}", dataset.id))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!((stored.episodes, stored.steps), (40_000, dataset.steps));

    // The CLI waits for a simulation run as a job and prints the dataset id.
    let out = cli(
        &url,
        TOKEN,
        &[
            "dataset",
            "simulate",
            "--behavior",
            "epsilon-greedy:0.2",
            "--episodes",
            "40000",
            "--seed",
            "7",
        ],
    );
    assert_eq!(stdout_of(&out), dataset.id.to_string());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&format!("simulation {id} done")),
        "{stderr}"
    );

    // The same request simulated inside a coordinator whose cap is raised: the same dataset.
    let (_inline, inline_url) = start_server(dir.path(), "inline", 1_000_000);
    let (status, inline) = post_simulate(&inline_url, &body).await;
    assert_eq!(status, 201, "{inline}");
    let inline: DatasetInfo = serde_json::from_value(inline).unwrap();
    assert_eq!(
        (&inline.id, inline.episodes, inline.steps, inline.bytes),
        (&dataset.id, dataset.episodes, dataset.steps, dataset.bytes)
    );
    assert_eq!(
        (inline.feature_dim, inline.n_actions, inline.n_states),
        (dataset.feature_dim, dataset.n_actions, dataset.n_states)
    );
    assert_eq!(inline.gamma.to_bits(), dataset.gamma.to_bits());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_naming_the_field_before_any_job() {
    let dir = tempfile::tempdir().unwrap();
    let (_server, url) = start_server(dir.path(), "refusals", INLINE_CAP);
    let large = serde_json::to_value(request(50_000, 1)).unwrap();
    let cases = [
        (
            json!({ "behavior": { "type": "epsilon_greedy", "epsilon": 2.0 }, "episodes": 50_000, "seed": 1 }),
            "behavior.epsilon",
        ),
        (
            json!({ "behavior": { "type": "constant", "action": 9 }, "episodes": 50_000, "seed": 1 }),
            "behavior.action",
        ),
        // Its worst-case JSON is over the largest artifact the store holds.
        (
            json!({ "behavior": { "type": "uniform" }, "episodes": 900_000, "seed": 1 }),
            "episodes",
        ),
        (
            json!({ "behavior": { "type": "uniform" }, "episodes": 50_000, "seed": 1, "skip": 100_000_000_000u64 }),
            "skip",
        ),
    ];
    for (body, field) in cases {
        let (status, answer) = post_simulate(&url, &body).await;
        assert_eq!(status, 422, "{body}: {answer}");
        assert_eq!(answer["error"]["field"], field, "{body}: {answer}");
    }
    let mut unknown = large.clone();
    unknown["episdoes"] = json!(3);
    let (status, answer) = post_simulate(&url, &unknown).await;
    assert_eq!(status, 422, "{answer}");
    assert!(
        answer["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .contains("episdoes"),
        "{answer}"
    );
    // No job was planned for any of them.
    let jobs = opesel_testkit::client::Api::new(&url, TOKEN)
        .jobs()
        .await
        .unwrap();
    assert!(jobs.is_empty(), "{jobs:?}");
    // An id that names no simulation.
    let resp = reqwest::Client::new()
        .get(format!("{url}/v1/simulations/{}", "ab".repeat(32)))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 404);
    let resp = reqwest::Client::new()
        .get(format!("{url}/v1/simulations/nope"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);
}

/// A worker that stops heartbeating mid-simulation (frozen with SIGSTOP, as a machine that
/// hangs) loses its lease; with no lease expiry allowed, the job is dead and the simulation
/// failed with the reason. Asked for again, it runs anew and a healthy worker finishes it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_lost_mid_simulation_fails_it_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config {
        tokens: vec![TOKEN.into()],
        // Long enough to outlast the store's write of the uploaded dataset (one blob on
        // SQLite's single writer, which heartbeats queue behind), short enough to expire soon.
        lease_ttl_ms: 10_000,
        heartbeat_interval_ms: 1_000,
        reaper_interval_ms: 200,
        startup_grace_ms: 0,
        max_lease_expiries: 0,
        max_inline_simulated_episodes: INLINE_CAP,
        ..Config::default()
    };
    let served = Served::open(&dir.path().join("lost.db"), config, any_port()).await;
    let url = served.url();
    let frozen = start_worker(&url, TOKEN, &dir.path().join("c1"), "frozen", &[]);
    let body = serde_json::to_value(request(150_000, 3)).unwrap();
    let (status, first) = post_simulate(&url, &body).await;
    assert_eq!(status, 202, "{first}");
    let first: Simulation = serde_json::from_value(first).unwrap();
    let id = first.id.to_string();
    wait_for(&url, &id, SimulationState::Running, Duration::from_secs(60)).await;
    let pid = frozen.0.id().to_string();
    let stopped = std::process::Command::new("kill")
        .args(["-STOP", &pid])
        .status()
        .unwrap();
    assert!(stopped.success());
    let failed = wait_for(&url, &id, SimulationState::Failed, Duration::from_secs(60)).await;
    let reason = failed.error.clone().unwrap_or_default();
    assert!(
        reason.contains("stopped heartbeating") && reason.contains("frozen"),
        "{failed:?}"
    );
    assert!(failed.dataset.is_none());
    drop(frozen);

    // Asked for again: the same simulation on a new job, which a healthy worker completes.
    let (status, again) = post_simulate(&url, &body).await;
    assert_eq!(status, 202, "{again}");
    let again: Simulation = serde_json::from_value(again).unwrap();
    assert_eq!(again.id, first.id);
    assert!(again.created && again.job_id != first.job_id, "{again:?}");
    assert_eq!(again.state, SimulationState::Pending);
    let _healthy = start_worker(&url, TOKEN, &dir.path().join("c2"), "healthy", &[]);
    let done = wait_for(&url, &id, SimulationState::Done, Duration::from_secs(300)).await;
    assert_eq!(done.dataset.map(|d| d.episodes), Some(150_000));
    served.stop().await;
}
