//! Contention: concurrent claimers never share a (job, attempt), and a mixed load of claims,
//! heartbeats and completions sees no SQLITE_BUSY and no 5xx.

use std::collections::HashSet;
use std::sync::Arc;

use reqwest::StatusCode;

use crate::helpers::*;

async fn many_available(k: u32) -> (Arc<TestApp>, String) {
    let app = TestApp::spawn().await;
    let val = app.simulate(10, 2).await;
    let spec = uploaded_am_study(&app, &val, k, 3).await;
    let study = create_study(&app, &spec).await;
    // Fit the AM models: all k AM jobs become available at once.
    let fit = app.claim("setup").await.unwrap();
    let (r, a) = scripted_result(&app, &fit).await;
    assert_eq!(app.complete(&fit, r, a).await.0, StatusCode::OK);
    (Arc::new(app), study)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_claimers_never_share_a_job_attempt() {
    let k = 120;
    let (app, _) = many_available(k).await;
    let mut tasks = Vec::new();
    for w in 0..16 {
        let app = app.clone();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some(job) = app.claim(&format!("w{w}")).await {
                got.push((job.job_id.0, job.attempt));
            }
            got
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let unique: HashSet<_> = all.iter().collect();
    assert_eq!(unique.len(), all.len(), "a (job, attempt) was leased twice");
    assert_eq!(
        all.len(),
        k as usize,
        "every available job leased exactly once"
    );
    assert_eq!(app.metric("opesel_jobs{state=\"running\"}").await, k as f64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mixed_load_sees_no_busy_errors() {
    let k = 150;
    let (app, study) = many_available(k).await;
    let mut tasks = Vec::new();
    for w in 0..16 {
        let app = app.clone();
        tasks.push(tokio::spawn(async move {
            let mut n = 0;
            while let Some(job) = app.claim(&format!("w{w}")).await {
                for _ in 0..2 {
                    let (s, v) = app.heartbeat(&job).await;
                    assert_eq!(s, StatusCode::OK, "{v}");
                }
                let (r, a) = scripted_result(&app, &job).await;
                let (s, v) = app.complete(&job, r, a).await;
                assert_eq!(s, StatusCode::OK, "{v}");
                // A status read in the middle of the write load.
                let (s, _) = app
                    .get(&format!("/v1/studies/{}", job.study_id.unwrap()))
                    .await;
                assert_eq!(s, StatusCode::OK);
                n += 1;
            }
            n
        }));
    }
    let mut done = 0;
    for t in tasks {
        done += t.await.unwrap();
    }
    // k AM jobs, then the gate's 3 FQE jobs (claimed by whoever was still polling, or now).
    done += drain(&app, "tail").await.len();
    assert_eq!(done, k as usize + 3);
    let (_, st) = app.get(&format!("/v1/studies/{study}")).await;
    assert_eq!(st["state"], "completed", "{st}");
    assert_eq!(app.metric("opesel_sqlite_busy_total").await, 0.0);
    assert_eq!(app.metric("opesel_server_errors_total").await, 0.0);
}
