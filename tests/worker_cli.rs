//! `opesel worker` as a real process: its own `/metrics` (`--metrics-listen`) reports the
//! jobs it ran and whether its circuit breaker holds claims back, and a listen address it
//! cannot take is one clear line and exit 2.

use std::net::TcpListener;
use std::time::{Duration, Instant};

use opesel_protocol::studies::{Stage1, StudyState};
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::tabular_spec;
use opesel_testkit::processes::{bin, start_server_in, start_worker};

const TOKEN: &str = "worker-cli-token";

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn scrape(url: &str) -> Option<String> {
    let resp = reqwest::get(url).await.ok()?;
    let ok = resp.status().is_success();
    let text = resp.text().await.ok()?;
    ok.then_some(text)
}

fn value_of(metrics: &str, name: &str) -> Option<u64> {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_serves_its_counters_and_breaker_state_on_metrics_listen() {
    let dir = tempfile::tempdir().unwrap();
    let (_server, url) = start_server_in(dir.path(), TOKEN);
    let addr = format!("127.0.0.1:{}", free_port());
    let _worker = start_worker(
        &url,
        TOKEN,
        &dir.path().join("cache"),
        "metrics-worker",
        &["--metrics-listen", &addr],
    );
    let metrics_url = format!("http://{addr}/metrics");

    let api = Api::new(&url, TOKEN);
    let (train, val) = api.train_and_validation(200).await.unwrap();
    let study = api
        .submit(&tabular_spec(&train, &val, 3, Stage1::Wis, 1))
        .await
        .unwrap();
    let done = api.wait(study.id, Duration::from_secs(120)).await;
    assert_eq!(done.state, StudyState::Completed, "{:?}", done.error);
    let jobs: u64 = done.jobs_by_state.values().map(|&n| n as u64).sum();

    // The worker's counters catch up with the coordinator's view.
    let started = Instant::now();
    let text = loop {
        if let Some(text) = scrape(&metrics_url).await {
            if value_of(&text, "opesel_worker_jobs_completed_total") == Some(jobs) {
                break text;
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the worker's /metrics never reported {jobs} completed jobs"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(
        value_of(&text, "opesel_worker_jobs_claimed_total"),
        Some(jobs)
    );
    assert_eq!(value_of(&text, "opesel_worker_claiming_paused"), Some(0));
    assert_eq!(
        value_of(&text, "opesel_worker_breaker_opened_total"),
        Some(0)
    );
    assert_eq!(
        value_of(&text, "opesel_worker_infrastructure_failures_total"),
        Some(0)
    );
}

#[test]
fn a_metrics_address_in_use_is_one_line_and_exit_2() {
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(bin())
        .args([
            "worker",
            "--coordinator",
            "http://127.0.0.1:9",
            "--token",
            "t",
        ])
        .args(["--cache-dir", dir.path().join("cache").to_str().unwrap()])
        .args(["--metrics-listen", &addr])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains("--metrics-listen") && errors[0].contains(&addr),
        "{stderr}"
    );
}
