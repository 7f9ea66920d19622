//! Long-polling claimers: a waiting claimer is woken by a retry whose time has come (which no
//! event announces), its own failed job's retry included once the retry-elsewhere window has
//! passed, and waiting claimers do not claim again while nothing happens (one look
//! for due retries per period serves them all).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use opesel_protocol::jobs::{ClaimRequest, FailRequest};
use opesel_server::config::Config;
use opesel_server::coordinator::RETRY_LOOK_PERIOD;
use opesel_server::{Clock, Coordinator};

use crate::backends::{config, Backend, Harness};
use crate::conformance;
use crate::fixtures::{claim, study};

/// The suite's settings with long polls allowed.
fn waiting() -> Config {
    Config {
        max_claim_wait_ms: 10_000,
        ..config()
    }
}

/// A claim long-polling for up to `wait_ms`, as a task.
fn wait_for_job(
    c: &Arc<Coordinator>,
    worker: &str,
    wait_ms: u64,
) -> tokio::task::JoinHandle<Option<opesel_protocol::jobs::ClaimedJob>> {
    let (c, worker) = (c.clone(), worker.to_owned());
    tokio::spawn(async move {
        c.claim(ClaimRequest {
            worker_id: worker,
            kinds: vec![],
            wait_ms,
        })
        .await
        .expect("claim")
    })
}

/// A retryable failure of `job`'s attempt.
fn failure(job: &opesel_protocol::jobs::ClaimedJob) -> FailRequest {
    FailRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        message: "boom".into(),
        retryable: true,
        cpu_seconds: None,
        wall_seconds: None,
    }
}

conformance! {
    async fn a_retry_that_comes_due_wakes_a_waiting_claimer(h: Harness) {
        let h = Harness::open_with(h.backend, waiting()).await;
        study(&h.c, 1, 1).await;
        let fit = claim(&h.c, "w").await.expect("the fit");
        let failed = h.c.fail(fit.job_id, failure(&fit)).await.expect("fail");
        let retry_at = failed.retry_at.expect("a retry time");
        let waiter = wait_for_job(&h.c, "waiter", 10_000);
        // Backing off: nothing to claim, however long it waits in real time.
        tokio::time::sleep(RETRY_LOOK_PERIOD * 3).await;
        assert!(!waiter.is_finished(), "claimed before the retry was due");
        h.clock.advance(retry_at - h.clock.now_ms() + 1);
        let due = Instant::now();
        let job = waiter.await.expect("the waiter").expect("the retried job");
        assert_eq!(job.job_id, fit.job_id);
        assert_eq!(job.attempt, 2);
        let woke = due.elapsed();
        assert!(woke < RETRY_LOOK_PERIOD * 4, "woke {woke:?} after the retry came due");
    }

    // A retry comes due for its last worker only `retry_elsewhere_ms` after its retry time: a
    // lone worker long-polling for it is woken at the retry time, finds nothing it may take,
    // waits without claiming again, and is woken once more when the window has passed (not
    // at the end of its long poll).
    async fn a_waiting_claimer_gets_its_own_retry_when_the_window_passes(h: Harness) {
        let h = Harness::open_with(h.backend, waiting()).await;
        let window = h.config.retry_elsewhere_ms;
        assert!(window > 0, "the suite runs with the default preference");
        study(&h.c, 1, 1).await;
        let fit = claim(&h.c, "alone").await.expect("the fit");
        let failed = h.c.fail(fit.job_id, failure(&fit)).await.expect("fail");
        let retry_at = failed.retry_at.expect("a retry time");
        let writes = || h.c.metrics.write_batch_requests.load(Ordering::Relaxed);
        let waiter = wait_for_job(&h.c, "alone", 10_000);
        tokio::time::sleep(RETRY_LOOK_PERIOD * 2).await;
        // Due for the others, not yet for it: woken, it claims once and waits again.
        h.clock.set(retry_at);
        tokio::time::sleep(RETRY_LOOK_PERIOD * 3).await;
        let before = writes();
        tokio::time::sleep(RETRY_LOOK_PERIOD * 6).await;
        assert!(!waiter.is_finished(), "claimed its own retry inside the window");
        if h.backend == Backend::Sqlite {
            assert_eq!(writes() - before, 0, "claims while its own retry was not yet due");
        }
        h.clock.set(retry_at + window);
        let due = Instant::now();
        let job = waiter.await.expect("the waiter").expect("its own retry, never starved");
        assert_eq!((job.job_id, job.attempt), (fit.job_id, 2));
        let woke = due.elapsed();
        assert!(woke < RETRY_LOOK_PERIOD * 4, "woke {woke:?} after the window passed");
    }

    async fn waiting_claimers_do_not_claim_again_while_nothing_happens(h: Harness) {
        let h = Harness::open_with(h.backend, waiting()).await;
        study(&h.c, 1, 1).await;
        let fit = claim(&h.c, "w").await.expect("the fit");
        let writes = || h.c.metrics.write_batch_requests.load(Ordering::Relaxed);
        let before = writes();
        let waiters: Vec<_> = (0..20).map(|i| wait_for_job(&h.c, &format!("idle-{i}"), 4_000)).collect();
        // Ten looks' worth of waiting: before, each waiter claimed again every look.
        tokio::time::sleep(RETRY_LOOK_PERIOD * 10).await;
        assert!(waiters.iter().all(|w| !w.is_finished()), "nothing to claim");
        if h.backend == Backend::Sqlite {
            // Every claim is one request to the SQLite writer: one each, when they started.
            let claims = writes() - before;
            assert_eq!(claims, 20, "claims by 20 waiting claimers");
        }
        // An event still wakes them: the fit's completion makes its AM job available.
        h.c.complete(fit.job_id, crate::fixtures::completion(&fit, &[0.5]))
            .await
            .expect("complete");
        let mut got = 0;
        for w in waiters {
            if w.await.expect("a waiter").is_some() {
                got += 1;
            }
        }
        assert_eq!(got, 1, "the one AM job, to one waiter");
    }
}
