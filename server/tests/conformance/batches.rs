//! Group commit: many workers claiming and completing at once share transactions (on SQLite
//! the writer's batches, on PostgreSQL the claim and completion batches), and every guarantee
//! of a request run alone still holds: no job handed out twice, every result recorded once,
//! a fenced completion refused without undoing the others of its batch, the study's gate and
//! end decided as when the requests come one by one.

use std::collections::BTreeSet;
use std::sync::atomic::Ordering::Relaxed;

use opesel_protocol::jobs::{ClaimedJob, FailRequest, JobKind, JobState};
use opesel_protocol::studies::StudyState;
use opesel_server::store::StoreError;
use uuid::Uuid;

use crate::backends::Harness;
use crate::conformance;
use crate::fixtures::{claim, completion, study};

/// Concurrent workers.
const WORKERS: usize = 16;

conformance! {
    // 16 workers claim and complete a study of 40 candidates (40 AM jobs, then the gate's 4
    // FQE jobs) at once; one job in five first gets a completion by a wrong lease. The
    // requests were committed in batches of more than one, each job was handed out and
    // recorded once, every wrong completion was fenced, and the study chose as it would alone.
    async fn batched_claims_and_completions_keep_every_guarantee(h: Harness) {
        let n = 40;
        let scores: Vec<f64> = (0..n).map(|i| i as f64 / n as f64).collect();
        let id = study(&h.c, n, 4).await;
        let fit = claim(&h.c, "setup").await.expect("the AM fit");
        h.c.complete(fit.job_id, completion(&fit, &scores)).await.unwrap();
        let (batches, requests) = (h.c.metrics.write_batches.load(Relaxed),
            h.c.metrics.write_batch_requests.load(Relaxed));
        let completions = h.c.metrics.completions.load(Relaxed);
        let mut tasks = Vec::new();
        for w in 0..WORKERS {
            let (c, scores) = (h.c.clone(), scores.clone());
            tasks.push(tokio::spawn(async move {
                let (mut got, mut fenced) = (Vec::new(), 0);
                loop {
                    let Some(job) = claim(&c, &format!("w{w}")).await else {
                        let s = c.study_status(id).await.unwrap().unwrap();
                        if s.state != StudyState::Running {
                            return (got, fenced);
                        }
                        // The gate's FQE jobs come with the last AM completion.
                        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
                        continue;
                    };
                    if job.job_id.0 % 5 == 0 {
                        let mut stale = completion(&job, &scores);
                        stale.lease_token = Uuid::new_v4();
                        let r = c.complete(job.job_id, stale).await;
                        assert!(matches!(r, Err(StoreError::StaleLease(_))), "{r:?}");
                        fenced += 1;
                    }
                    let done = c.complete(job.job_id, completion(&job, &scores)).await.unwrap();
                    assert_eq!(done.state, JobState::Completed);
                    got.push((job.job_id, job.attempt, job.kind));
                }
            }));
        }
        let (mut all, mut fenced) = (Vec::new(), 0);
        for t in tasks {
            let (got, f) = t.await.unwrap();
            all.extend(got);
            fenced += f;
        }
        let unique: BTreeSet<_> = all.iter().map(|(j, a, _)| (j.0, *a)).collect();
        assert_eq!(unique.len(), all.len(), "a job was handed out twice");
        assert_eq!(all.len(), n + 4, "40 AM and 4 FQE jobs, each once");
        assert!(all.iter().all(|(_, a, _)| *a == 1), "no lease was lost");
        assert_eq!(all.iter().filter(|(_, _, k)| *k == JobKind::Fqe).count(), 4);
        assert_eq!(h.c.metrics.completions.load(Relaxed) - completions, (n + 4) as u64);
        assert_eq!(h.c.metrics.fenced_writes.load(Relaxed), fenced);
        for (job, _, _) in &all {
            let info = h.c.job_info(*job).await.unwrap().unwrap();
            assert_eq!((info.state, info.attempts.len()), (JobState::Completed, 1));
        }
        let s = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Completed);
        assert_eq!(s.gate.expect("the gate ran").kept, vec![39, 38, 37, 36]);
        assert_eq!(s.chosen.expect("a choice").candidate, 39);
        // Group commit took place: more requests than transactions.
        let batches = h.c.metrics.write_batches.load(Relaxed) - batches;
        let requests = h.c.metrics.write_batch_requests.load(Relaxed) - requests;
        assert!(batches > 0 && requests > batches,
            "{requests} requests in {batches} batched transactions");
    }

    // Claims that wait at once (on PostgreSQL one statement for all of them) take what claims
    // one after the other would. 16 workers at once get the 16 first AM jobs, each once; then
    // a retry is due for everyone but its last worker, and 15 claimers at once, four of them
    // that worker: the retry goes to another of them (its second attempt), never to it, and
    // the others get the next 14 jobs in order.
    async fn claims_together_take_the_first_jobs_and_hold_a_retry_back_from_its_worker(
        h: Harness
    ) {
        let n = 40;
        let scores = vec![0.5; n];
        study(&h.c, n, 1).await;
        let fit = claim(&h.c, "setup").await.expect("the AM fit");
        h.c.complete(fit.job_id, completion(&fit, &scores)).await.unwrap();
        let (batches, requests) = (h.c.metrics.write_batches.load(Relaxed),
            h.c.metrics.write_batch_requests.load(Relaxed));
        let first = at_once(&h, (0..16).map(|w| format!("w{w}"))).await;
        let batches = h.c.metrics.write_batches.load(Relaxed) - batches;
        let requests = h.c.metrics.write_batch_requests.load(Relaxed) - requests;
        assert!(requests > batches, "{requests} claims in {batches} batched transactions");
        let ids: BTreeSet<i64> = first.iter().map(|(_, j)| j.job_id.0).collect();
        assert_eq!(ids.len(), 16, "a job was handed out twice");
        let (_, failed) = first.iter().find(|(w, _)| w == "w0").expect("w0's job");
        let resp = h.c.fail(failed.job_id, FailRequest {
            attempt: failed.attempt,
            lease_token: failed.lease_token,
            message: "boom".into(),
            retryable: true,
            cpu_seconds: None,
            wall_seconds: None,
        }).await.unwrap();
        h.clock.set(resp.retry_at.expect("a retry"));
        let workers = (0..4).map(|_| "w0".to_owned()).chain((1..12).map(|w| format!("v{w}")));
        let second = at_once(&h, workers).await;
        let (retried, taker) = second.iter().find(|(_, j)| j.job_id == failed.job_id)
            .map(|(w, j)| (j, w)).expect("the retry was claimed");
        assert_eq!(retried.attempt, 2);
        assert_ne!(taker, "w0", "the retry went to its last worker inside its window");
        let next: BTreeSet<i64> = second.iter().map(|(_, j)| j.job_id.0)
            .filter(|id| *id != failed.job_id.0).collect();
        assert_eq!(next.len(), 14, "a job was handed out twice");
        let mut rest = BTreeSet::new();
        while let Some(job) = claim(&h.c, "later").await {
            rest.insert(job.job_id.0);
        }
        assert_eq!(ids.len() + next.len() + rest.len(), n);
        // In order: every job of a wave comes before every job claimed after it.
        let (a, b) = (ids.last().unwrap(), next.first().unwrap());
        assert!(a < b, "first wave up to {a}, second from {b}");
        let (a, b) = (next.last().unwrap(), rest.first().unwrap());
        assert!(a < b, "second wave up to {a}, the rest from {b}");
    }
}

/// Claims by each of `workers` at once; every one gets a job.
async fn at_once(h: &Harness, workers: impl Iterator<Item = String>) -> Vec<(String, ClaimedJob)> {
    let tasks: Vec<_> = workers
        .map(|w| {
            let c = h.c.clone();
            tokio::spawn(async move {
                let job = claim(&c, &w).await;
                (w, job)
            })
        })
        .collect();
    let mut got = Vec::new();
    for t in tasks {
        let (w, job) = t.await.unwrap();
        got.push((w.clone(), job.unwrap_or_else(|| panic!("{w} got no job"))));
    }
    got
}
