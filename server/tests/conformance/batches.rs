//! Group commit: many workers claiming and completing at once share transactions (on SQLite
//! the writer's batches, on PostgreSQL the claim and completion batches), and every guarantee
//! of a request run alone still holds: no job handed out twice, every result recorded once,
//! a fenced completion refused without undoing the others of its batch, the study's gate and
//! end decided as when the requests come one by one.

use std::collections::BTreeSet;
use std::sync::atomic::Ordering::Relaxed;

use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::StudyState;
use opesel_server::store::StoreError;
use uuid::Uuid;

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
}
