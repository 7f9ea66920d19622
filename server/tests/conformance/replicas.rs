//! What only a database server shared by several coordinators can show, on PostgreSQL: two
//! coordinators (replicas) on one database, in this process, with one clock; and the server
//! going away under a coordinator.
//!
//! - a job made available through one replica (here: given back) wakes a claimer
//!   long-polling the other within 100 ms (claimers look again every 250 ms on their own, so five wake-ups in a row within
//!   100 ms do not happen by chance);
//! - two replicas reaping at once end each expired lease once;
//! - while the server is down requests fail as unavailable (503 with `Retry-After` over
//!   HTTP), and once it is back the coordinator reconnects with every acknowledged write.

use std::sync::Arc;
use std::time::{Duration, Instant};

use opesel_protocol::jobs::{ClaimRequest, JobState, ReleaseRequest};
use opesel_server::store::StoreError;
use opesel_server::{Config, Coordinator, FakeClock};

use crate::backends::{config, T0, TTL};
use crate::fixtures::{claim, completion, study};

/// Two coordinators on one fresh database, or `None` (one skip line) without PostgreSQL.
async fn replicas(
    config: Config,
) -> Option<(
    opesel_testkit::postgres::Database,
    FakeClock,
    Arc<Coordinator>,
    Arc<Coordinator>,
)> {
    let db = opesel_testkit::postgres::postgres_or_skip()?;
    let clock = FakeClock::new(T0);
    let open = || Coordinator::open_postgres(db.url(), config.clone(), Arc::new(clock.clone()));
    let a = open().await.expect("replica A");
    let b = open().await.expect("replica B");
    Some((db, clock, a, b))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_made_available_through_one_replica_wakes_a_claimer_on_the_other() {
    let Some((_db, _clock, a, b)) = replicas(Config {
        max_claim_wait_ms: 10_000,
        ..config()
    })
    .await
    else {
        return;
    };
    // A study of one candidate: once its fit is done, one job (its AM score) is claimable,
    // which A and B take turns at. Each round A gives it back (a release
    // makes it available at once) while B is waiting for a job.
    study(&a, 1, 1).await;
    let fit = claim(&a, "a").await.expect("the fit");
    a.complete(fit.job_id, completion(&fit, &[0.5]))
        .await
        .expect("complete on A");
    let mut waits = Vec::new();
    for round in 0..5 {
        let held = claim(&a, "a")
            .await
            .expect("the study's one claimable job, on A");
        let waiting = tokio::spawn({
            let b = b.clone();
            async move {
                let job = b
                    .claim(ClaimRequest {
                        worker_id: format!("b{round}"),
                        kinds: vec![],
                        wait_ms: 10_000,
                    })
                    .await
                    .expect("claim on B");
                (job, Instant::now())
            }
        });
        // B is waiting (it found nothing), at a different point between its periodic looks
        // each round.
        tokio::time::sleep(Duration::from_millis(120 + 37 * round)).await;
        assert!(!waiting.is_finished(), "B found a job before there was one");
        let release = |job: &opesel_protocol::jobs::ClaimedJob| ReleaseRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
        };
        a.release(held.job_id, release(&held))
            .await
            .expect("release on A");
        // The release announced the job before it returned.
        let done = Instant::now();
        let (job, woke) = waiting.await.expect("B's claim");
        let job = job.expect("B claimed the job A gave back");
        assert_eq!(job.job_id, held.job_id);
        waits.push(woke.saturating_duration_since(done));
        b.release(job.job_id, release(&job))
            .await
            .expect("release on B");
    }
    assert!(
        waits.iter().all(|w| *w <= Duration::from_millis(100)),
        "B woke after {waits:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_replicas_reaping_at_once_end_each_expired_lease_once() {
    let Some((_db, clock, a, b)) = replicas(config()).await else {
        return;
    };
    let scores = vec![0.5; 6];
    study(&a, 6, 1).await;
    let fit = claim(&a, "a").await.expect("the fit");
    a.complete(fit.job_id, completion(&fit, &scores))
        .await
        .unwrap();
    let mut leased = Vec::new();
    while let Some(job) = claim(&b, "gone").await {
        leased.push(job.job_id);
    }
    assert_eq!(leased.len(), 6);
    clock.advance(TTL + 1);
    let (ra, rb) = tokio::join!(a.reap(), b.reap());
    let (ra, rb) = (ra.unwrap(), rb.unwrap());
    assert_eq!(ra.retried + rb.retried, 6, "A {ra:?}, B {rb:?}");
    assert_eq!(ra.dead + rb.dead, 0);
    for id in leased {
        let info = a.job_info(id).await.unwrap().unwrap();
        assert_eq!(info.state, JobState::Retryable);
        assert_eq!(info.attempts.len(), 1, "{:?}", info.attempts);
        assert_eq!(info.attempts[0].outcome, "expired");
    }
    // Nothing is left to reap, on either.
    assert_eq!(
        a.reap().await.unwrap().retried + b.reap().await.unwrap().retried,
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_server_is_unavailable_then_reconnected_with_every_acknowledged_write() {
    if opesel_testkit::postgres::postgres_or_skip().is_none() {
        return;
    }
    // A cluster of its own: this test stops it.
    let cluster = opesel_testkit::postgres::Cluster::start().expect("a PostgreSQL cluster");
    let db = cluster.create_database().expect("a database");
    let c = Coordinator::open_postgres(db.url(), config(), Arc::new(FakeClock::new(T0)))
        .await
        .expect("open");
    let scores = [0.4, 0.8];
    let id = study(&c, 2, 1).await;
    let fit = claim(&c, "a").await.expect("the fit");
    c.complete(fit.job_id, completion(&fit, &scores))
        .await
        .expect("acknowledged");
    cluster.crash().expect("stop the server");
    let claimed = c
        .claim(ClaimRequest {
            worker_id: "a".into(),
            kinds: vec![],
            wait_ms: 0,
        })
        .await;
    assert!(
        matches!(claimed, Err(StoreError::Unavailable(_))),
        "{claimed:?}"
    );
    let status = c.study_status(id).await;
    assert!(
        matches!(status, Err(StoreError::Unavailable(_))),
        "{status:?}"
    );
    cluster.start_again().expect("start the server again");
    let status = c.study_status(id).await.expect("reconnected").unwrap();
    assert_eq!(status.jobs_by_state.get(&JobState::Completed), Some(&1));
    // The fit's completion promoted both AM jobs before the server went away.
    let mut am = 0;
    while let Some(job) = claim(&c, "a").await {
        assert_eq!(job.kind, opesel_protocol::jobs::JobKind::Am);
        am += 1;
    }
    assert_eq!(am, 2);
}
