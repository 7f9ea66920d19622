//! `opesel study retry` on real processes: a study fails because a worker reports its first
//! job as failing for good (over real HTTP, as a worker build with a bug would); the CLI
//! retries it, a real `opesel worker` finishes it, and the study completes with the failed job's
//! attempt history kept. Retrying a study that did not fail is one line and a non-zero exit.

use std::process::Output;
use std::time::Duration;

use opesel_protocol::jobs::{ClaimRequest, ClaimResponse, FailRequest, JobInfo};
use opesel_protocol::studies::{Stage1, StudyState};
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::tabular_spec;
use opesel_testkit::processes::{self, start_server_in, start_worker};

const TOKEN: &str = "retry-token";

/// The CLI against the coordinator at `url`, with this test's token.
fn cli(url: &str, args: &[&str]) -> Output {
    processes::cli(url, TOKEN, args)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_study_is_retried_from_the_cli_and_completes() {
    let dir = tempfile::tempdir().unwrap();
    let (_server, url) = start_server_in(dir.path(), TOKEN);
    let api = Api::new(&url, TOKEN);
    let (train, val) = api.train_and_validation(200).await.unwrap();
    let study = api
        .submit(&tabular_spec(&train, &val, 3, Stage1::Wis, 1))
        .await
        .unwrap();

    // A broken worker: claims the first job and reports it as failing for good.
    let request = ClaimRequest {
        worker_id: "broken-build".into(),
        kinds: vec![],
        wait_ms: 5_000,
    };
    let claim: ClaimResponse = serde_json::from_value(
        api.post_json("/v1/jobs/claim", &serde_json::to_value(&request).unwrap())
            .await
            .unwrap(),
    )
    .unwrap();
    let job = claim.job.expect("a job to claim");
    let fail = FailRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        message: "kernel bug in this build".into(),
        retryable: false,
        cpu_seconds: None,
        wall_seconds: None,
    };
    api.post_json(
        &format!("/v1/jobs/{}/fail", job.job_id),
        &serde_json::to_value(&fail).unwrap(),
    )
    .await
    .unwrap();
    let failed = api.status(study.id).await.unwrap();
    assert_eq!(failed.state, StudyState::Failed);

    // Retried from the CLI, then run by a real worker.
    let id = study.id.to_string();
    let out = cli(&url, &["study", "retry", &id]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        format!("study {id}: running")
    );
    let _worker = start_worker(&url, TOKEN, &dir.path().join("cache"), "fixed-build", &[]);
    let done = api.wait(study.id, Duration::from_secs(120)).await;
    assert_eq!(done.state, StudyState::Completed, "{:?}", done.error);
    assert!(done.chosen.is_some());
    let info: JobInfo = serde_json::from_value(
        api.get_json(&format!("/v1/jobs/{}", job.job_id))
            .await
            .unwrap(),
    )
    .unwrap();
    let history: Vec<(&str, Option<&str>)> = info
        .attempts
        .iter()
        .map(|a| (a.outcome.as_str(), a.worker_id.as_deref()))
        .collect();
    assert_eq!(
        history,
        [
            ("failed", Some("broken-build")),
            ("completed", Some("fixed-build"))
        ]
    );

    // A completed study is not retried: the coordinator's 409 message, one line, exit 1.
    let out = cli(&url, &["study", "retry", &id]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("only a failed study can be retried"), "{err}");
}
