//! The guarantees, one body each (see [`crate::conformance`]).

use std::collections::BTreeSet;

use opesel_protocol::jobs::{
    FailRequest, HeartbeatRequest, JobKind, JobResult, JobState, ReleaseRequest,
};
use opesel_protocol::studies::StudyState;
use opesel_protocol::uncertainty::SelectionRule;
use opesel_server::store::StoreError;
use opesel_server::Clock;
use uuid::Uuid;

use crate::backends::{Harness, TTL};
use crate::conformance;
use crate::fixtures::{claim, completion, drain, spec, study, upload};

fn fail_req(job: &opesel_protocol::jobs::ClaimedJob, retryable: bool) -> FailRequest {
    FailRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        message: "boom".into(),
        retryable,
        cpu_seconds: Some(0.1),
        wall_seconds: Some(0.1),
    }
}

fn is_stale<T: std::fmt::Debug>(r: Result<T, StoreError>) -> bool {
    matches!(r, Err(StoreError::StaleLease(_)))
}

conformance! {
    // Concurrent claims never share a job: 40 available jobs, 16 claimers at once, every
    // (job, attempt) handed out once and every job handed out.
    async fn concurrent_claims_never_share_a_job(h: Harness) {
        let scores = vec![0.0; 40];
        study(&h.c, 40, 1).await;
        let fit = claim(&h.c, "setup").await.expect("the AM fit");
        h.c.complete(fit.job_id, completion(&fit, &scores)).await.unwrap();
        let mut tasks = Vec::new();
        for w in 0..16 {
            let c = h.c.clone();
            tasks.push(tokio::spawn(async move {
                let mut got = Vec::new();
                while let Some(job) = claim(&c, &format!("w{w}")).await {
                    got.push((job.job_id.0, job.attempt));
                }
                got
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        let unique: BTreeSet<_> = all.iter().copied().collect();
        assert_eq!(unique.len(), all.len(), "a job was handed out twice: {all:?}");
        assert_eq!(all.len(), 40, "every AM job is claimed once");
    }

    // Heartbeat, complete, fail and release change nothing unless they name the job's current
    // lease; a lease that expired and was reaped is dead for good.
    async fn writes_are_fenced_by_the_lease(h: Harness) {
        let scores = [0.1, 0.2];
        study(&h.c, 2, 1).await;
        let job = claim(&h.c, "a").await.unwrap();
        let wrong_token = Uuid::new_v4();
        let hb = |attempt, lease_token| HeartbeatRequest { attempt, lease_token };
        assert!(is_stale(h.c.heartbeat(job.job_id, hb(job.attempt, wrong_token)).await));
        assert!(is_stale(h.c.heartbeat(job.job_id, hb(job.attempt + 1, job.lease_token)).await));
        let mut bad = completion(&job, &scores);
        bad.lease_token = wrong_token;
        assert!(is_stale(h.c.complete(job.job_id, bad).await));
        let mut bad = fail_req(&job, true);
        bad.attempt += 1;
        assert!(is_stale(h.c.fail(job.job_id, bad).await));
        let rel = ReleaseRequest { attempt: job.attempt, lease_token: wrong_token };
        assert!(is_stale(h.c.release(job.job_id, rel).await));
        assert_eq!(h.c.metrics.fenced_writes.load(std::sync::atomic::Ordering::Relaxed), 5);
        // Nothing changed: the holder still holds it.
        let info = h.c.job_info(job.job_id).await.unwrap().unwrap();
        assert_eq!((info.state, info.attempt), (JobState::Running, job.attempt));
        // The lease expires and is reaped; the next claim gets attempt 2.
        h.clock.advance(TTL + 1);
        assert_eq!(h.c.reap().await.unwrap().retried, 1);
        h.clock.advance(60_000);
        let again = claim(&h.c, "b").await.unwrap();
        assert_eq!((again.job_id, again.attempt), (job.job_id, job.attempt + 1));
        assert!(is_stale(h.c.complete(job.job_id, completion(&job, &scores)).await));
        assert!(is_stale(h.c.heartbeat(job.job_id, hb(job.attempt, job.lease_token)).await));
        h.c.complete(again.job_id, completion(&again, &scores)).await.unwrap();
    }

    // A completion posted again returns the first response and records nothing more; the
    // same key with another body, or another key by the same lease, is a conflict.
    async fn completion_is_idempotent(h: Harness) {
        let scores = [0.1, 0.2];
        study(&h.c, 2, 1).await;
        let job = claim(&h.c, "a").await.unwrap();
        let req = completion(&job, &scores);
        let first = h.c.complete(job.job_id, req.clone()).await.unwrap();
        let again = h.c.complete(job.job_id, req.clone()).await.unwrap();
        assert_eq!(first, again);
        assert_eq!(h.c.metrics.completions.load(std::sync::atomic::Ordering::Relaxed), 1);
        let mut other_body = req.clone();
        other_body.result = JobResult::FitAmModels {
            model: crate::fixtures::artifact("q-model"),
        };
        assert!(matches!(h.c.complete(job.job_id, other_body).await, Err(StoreError::Conflict(_))));
        let mut other_key = req.clone();
        other_key.idempotency_key = "another".into();
        assert!(matches!(h.c.complete(job.job_id, other_key).await, Err(StoreError::Conflict(_))));
        let info = h.c.job_info(job.job_id).await.unwrap().unwrap();
        assert_eq!(info.attempts.len(), 1);
        assert_eq!(info.state, JobState::Completed);
        // Two AM jobs were promoted by the one completion, once.
        assert_eq!(first.promoted, 2);
        assert_eq!(h.c.metrics.promotions.load(std::sync::atomic::Ordering::Relaxed), 2);
    }

    // A retry prefers another worker: from its retry time the job goes to any worker but the
    // one whose attempt failed, which gets it only `retry_elsewhere_ms` later (so a worker
    // that fails everything does not take every retry, and a one-worker fleet is not
    // starved). An expired lease's retry is offered the same way.
    async fn a_retry_prefers_another_worker(h: Harness) {
        let window = h.config.retry_elsewhere_ms;
        assert!(window > 0, "the suite runs with the default preference");
        study(&h.c, 2, 1).await;
        let first = claim(&h.c, "broken").await.expect("the fit job");
        let resp = h.c.fail(first.job_id, fail_req(&first, true)).await.unwrap();
        h.clock.set(resp.retry_at.unwrap());
        assert!(claim(&h.c, "broken").await.is_none(), "its own retry, at once");
        let second = claim(&h.c, "healthy").await.expect("another worker takes the retry");
        assert_eq!((second.job_id, second.attempt), (first.job_id, 2));
        // The healthy worker fails too, and is now the one to avoid; the first may take it.
        let resp = h.c.fail(second.job_id, fail_req(&second, true)).await.unwrap();
        h.clock.set(resp.retry_at.unwrap());
        assert!(claim(&h.c, "healthy").await.is_none());
        let third = claim(&h.c, "broken").await.expect("the other worker, at once");
        assert_eq!(third.attempt, 3);
        // Alone, a worker gets its own retry back once the window has passed.
        h.c.complete(third.job_id, completion(&third, &[0.1, 0.2])).await.unwrap();
        let mine = claim(&h.c, "alone").await.expect("an AM job");
        let other = claim(&h.c, "alone").await.expect("the other AM job");
        let resp = h.c.fail(mine.job_id, fail_req(&mine, true)).await.unwrap();
        let due = resp.retry_at.unwrap();
        h.clock.set(due + window - 1);
        assert!(claim(&h.c, "alone").await.is_none(), "inside the window");
        h.clock.set(due + window);
        let back = claim(&h.c, "alone").await.expect("never starved");
        assert_eq!((back.job_id, back.attempt), (mine.job_id, 2));
        // Leases their worker lost are retried elsewhere first as well.
        h.clock.advance(TTL + 1);
        assert_eq!(h.c.reap().await.unwrap().retried, 2);
        let mut due = 0;
        for j in [&back, &other] {
            due = due.max(h.c.job_info(j.job_id).await.unwrap().unwrap().retry_at.unwrap());
        }
        h.clock.set(due);
        assert!(claim(&h.c, "alone").await.is_none(), "both retries are another's first");
        let taken = claim(&h.c, "rescuer").await.expect("another worker");
        assert!([back.job_id, other.job_id].contains(&taken.job_id));
    }

    // A retryable failure comes back after its backoff (not before); the last attempt's
    // failure kills the job, its dependents are cancelled and its study fails.
    async fn failures_back_off_then_exhaust(h: Harness) {
        let id = study(&h.c, 2, 1).await;
        for attempt in 1..=3u32 {
            // Each retry by another worker, which may take it as soon as it is due.
            let job = claim(&h.c, &format!("w{attempt}")).await.expect("the fit job, again");
            assert_eq!((job.kind, job.attempt), (JobKind::FitAmModels, attempt));
            let resp = h.c.fail(job.job_id, fail_req(&job, true)).await.unwrap();
            if attempt < 3 {
                assert_eq!(resp.state, JobState::Retryable);
                let delay = resp.retry_at.unwrap() - h.clock.now_ms();
                let nominal = 1_000.0 * 2f64.powi(attempt as i32 - 1);
                assert!((delay as f64) >= nominal * 0.75 && (delay as f64) <= nominal * 1.25,
                    "attempt {attempt}: delay {delay}");
                h.clock.advance(delay - 1);
                assert!(claim(&h.c, "early").await.is_none(), "claimed before its retry time");
                h.clock.advance(1);
            } else {
                assert_eq!(resp.state, JobState::Dead);
                assert_eq!(resp.retry_at, None);
            }
        }
        let status = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(status.state, StudyState::Failed);
        assert_eq!(status.jobs_by_state.get(&JobState::Cancelled).copied(), Some(2));
        assert!(claim(&h.c, "late").await.is_none());
        use std::sync::atomic::Ordering::Relaxed;
        assert_eq!(h.c.metrics.retries.load(Relaxed), 2);
        assert_eq!(h.c.metrics.dead_jobs.load(Relaxed), 1);
    }

    // The reaper returns expired leases only, and not during the startup grace period; a
    // heartbeat keeps a lease alive.
    async fn the_reaper_waits_for_expiry_and_its_grace(h: Harness) {
        let mut config = crate::backends::config();
        config.startup_grace_ms = 30_000;
        let h = Harness::open_with(h.backend, config).await;
        study(&h.c, 2, 1).await;
        let job = claim(&h.c, "a").await.unwrap();
        h.clock.advance(TTL + 1);
        assert_eq!(h.c.reap().await.unwrap().retried, 0, "inside the startup grace");
        h.clock.advance(30_000);
        // A heartbeat of the expired (not yet reaped) lease extends it.
        let hb = HeartbeatRequest { attempt: job.attempt, lease_token: job.lease_token };
        h.c.heartbeat(job.job_id, hb).await.unwrap();
        assert_eq!(h.c.reap().await.unwrap().retried, 0, "the lease was extended");
        h.clock.advance(TTL + 1);
        let reaped = h.c.reap().await.unwrap();
        assert_eq!((reaped.retried, reaped.dead), (1, 0));
        assert_eq!(h.c.metrics.lease_expiries.load(std::sync::atomic::Ordering::Relaxed), 1);
        let info = h.c.job_info(job.job_id).await.unwrap().unwrap();
        assert_eq!(info.state, JobState::Retryable);
        assert_eq!(info.attempts[0].outcome, "expired");
    }

    // An expired lease (its worker died) does not use up one of the job's attempts, which are
    // for failures: expiries draw on their own budget, and the expiry beyond it kills the job.
    async fn lease_expiries_have_their_own_budget(h: Harness) {
        let mut config = crate::backends::config();
        config.max_lease_expiries = 2;
        let h = Harness::open_with(h.backend, config).await;
        let expire = |h: &Harness| {
            h.clock.advance(TTL + 1);
        };
        // Two expiries, then the three failures the job's attempts allow.
        let first = study(&h.c, 2, 1).await;
        for attempt in 1..=2u32 {
            let job = claim(&h.c, "dies").await.expect("the fit job");
            assert_eq!(job.attempt, attempt);
            expire(&h);
            let reaped = h.c.reap().await.unwrap();
            assert_eq!((reaped.retried, reaped.dead), (1, 0), "expiry {attempt} is within budget");
            h.clock.advance(120_000);
        }
        for attempt in 3..=5u32 {
            let job = claim(&h.c, "fails").await.expect("the fit job, again");
            assert_eq!(job.attempt, attempt);
            let resp = h.c.fail(job.job_id, fail_req(&job, true)).await.unwrap();
            let expected = if attempt < 5 { JobState::Retryable } else { JobState::Dead };
            assert_eq!(resp.state, expected, "attempt {attempt}: two expiries used no attempt");
            h.clock.advance(120_000);
        }
        let s = h.c.study_status(first).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Failed);

        // Three expiries in a row exceed the budget of two: the third kills the job.
        let second = {
            let (ds, policies) = crate::fixtures::upload(&h.c, 2).await;
            h.c.create_study(crate::fixtures::spec(&ds, &policies, 1)).await.unwrap()
        };
        let mut last = None;
        for expiry in 1..=3u32 {
            let job = claim(&h.c, "dies").await.expect("the second study's fit job");
            expire(&h);
            let reaped = h.c.reap().await.unwrap();
            let expected = if expiry < 3 { (1, 0) } else { (0, 1) };
            assert_eq!((reaped.retried, reaped.dead), expected, "expiry {expiry}");
            h.clock.advance(120_000);
            last = Some(job.job_id);
        }
        let info = h.c.job_info(last.unwrap()).await.unwrap().unwrap();
        assert_eq!(info.state, JobState::Dead);
        let end = info.attempts.last().unwrap();
        assert_eq!(end.outcome, "expired");
        assert!(end.error.as_deref().unwrap().contains("more than the 2 allowed"), "{end:?}");
        let s = h.c.study_status(second).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Failed);
        assert!(claim(&h.c, "late").await.is_none());
    }

    // A failed study can be retried: its dead and cancelled jobs run again with a fresh
    // attempt budget (attempt numbers go on), it completes; only a failed study is retried.
    async fn a_failed_study_is_retried_and_completes(h: Harness) {
        let scores = [0.2, 0.7, 0.4];
        let id = study(&h.c, 3, 2).await;
        let fit = claim(&h.c, "broken-build").await.unwrap();
        assert_eq!(fit.kind, JobKind::FitAmModels);
        let resp = h.c.fail(fit.job_id, fail_req(&fit, false)).await.unwrap();
        assert_eq!(resp.state, JobState::Dead);
        let failed = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(failed.state, StudyState::Failed);
        assert_eq!(failed.jobs_by_state.get(&JobState::Cancelled).copied(), Some(3));

        assert_eq!(h.c.retry_study(id).await.unwrap(), Some(4), "the fit and its 3 AM jobs");
        let running = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(running.state, StudyState::Running);
        assert_eq!(running.error, None);
        let again = claim(&h.c, "fixed-build").await.expect("the fit runs again");
        assert_eq!((again.job_id, again.attempt), (fit.job_id, 2));
        // The lease of the dead attempt stays dead.
        assert!(is_stale(h.c.complete(fit.job_id, completion(&fit, &scores)).await));
        h.c.complete(again.job_id, completion(&again, &scores)).await.unwrap();
        assert!(drain(&h.c, &scores).await > 0);
        let done = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(done.state, StudyState::Completed, "{:?}", done.error);
        // The gate kept 1 and 2 (AM 0.7, 0.4); the fixture's FQE score is the index.
        assert_eq!(done.chosen.unwrap().candidate, 2);
        let info = h.c.job_info(fit.job_id).await.unwrap().unwrap();
        let outcomes: Vec<_> = info.attempts.iter().map(|a| a.outcome.as_str()).collect();
        assert_eq!(outcomes, ["failed", "completed"]);

        assert!(matches!(h.c.retry_study(id).await, Err(StoreError::Conflict(_))),
            "a completed study is not retried");
        let unknown = opesel_protocol::StudyId(Uuid::new_v4());
        assert_eq!(h.c.retry_study(unknown).await.unwrap(), None);
    }

    // A job that cannot succeed dies alone: its study fails, another study runs to the end.
    async fn a_poison_job_is_isolated(h: Harness) {
        let scores = [0.3, 0.1, 0.2];
        let doomed = study(&h.c, 2, 1).await;
        let fit = claim(&h.c, "a").await.unwrap();
        let resp = h.c.fail(fit.job_id, fail_req(&fit, false)).await.unwrap();
        assert_eq!(resp.state, JobState::Dead, "a non-retryable failure kills at once");
        let other = {
            // A different dataset seed is not needed: the AM fit is shared only while live,
            // and the dead one is not.
            let (ds, policies) = crate::fixtures::upload(&h.c, 3).await;
            h.c.create_study(crate::fixtures::spec(&ds, &policies, 2)).await.unwrap()
        };
        assert!(drain(&h.c, &scores).await > 0);
        let s = h.c.study_status(doomed).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Failed);
        assert!(s.error.unwrap().contains("is dead"));
        let s = h.c.study_status(other).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Completed);
    }

    // The gate keeps exactly α candidates by stage-1 score, ties broken by candidate order,
    // plans stage 2 for them only, and the study picks the best stage-2 score among them.
    async fn the_gate_keeps_alpha_with_ties_by_candidate_order(h: Harness) {
        let scores = [0.5, 0.9, 0.5, 0.9, 0.1];
        let id = study(&h.c, 5, 3).await;
        let mut fqe = BTreeSet::new();
        while let Some(job) = claim(&h.c, "a").await {
            if job.kind == JobKind::Fqe {
                fqe.insert(job.spec_candidate());
            }
            h.c.complete(job.job_id, completion(&job, &scores)).await.unwrap();
        }
        let s = h.c.study_status(id).await.unwrap().unwrap();
        let gate = s.gate.expect("the gate ran");
        assert_eq!(gate.kept, vec![1, 3, 0]);
        assert_eq!(gate.pruned, vec![2, 4]);
        assert_eq!(fqe, BTreeSet::from([0, 1, 3]), "FQE for the kept candidates only");
        assert_eq!(
            h.c.metrics.stage2_jobs_avoided.load(std::sync::atomic::Ordering::Relaxed),
            2
        );
        assert_eq!(s.state, StudyState::Completed);
        // FQE scores equal the candidate index: the best kept one is 3.
        assert_eq!(s.chosen.unwrap().candidate, 3);
    }

    // Cancelling a study ends its unfinished jobs: the holder of a running one learns it from
    // its heartbeat and cannot complete it; nothing more is claimable.
    async fn cancellation_reaches_running_jobs(h: Harness) {
        let scores = [0.1, 0.2, 0.3];
        let id = study(&h.c, 3, 1).await;
        let fit = claim(&h.c, "a").await.unwrap();
        h.c.complete(fit.job_id, completion(&fit, &scores)).await.unwrap();
        let running = claim(&h.c, "a").await.unwrap();
        assert!(h.c.cancel_study(id).await.unwrap());
        let hb = HeartbeatRequest { attempt: running.attempt, lease_token: running.lease_token };
        assert!(h.c.heartbeat(running.job_id, hb).await.unwrap().cancelled);
        assert!(matches!(
            h.c.complete(running.job_id, completion(&running, &scores)).await,
            Err(StoreError::JobCancelled(_))
        ));
        assert!(claim(&h.c, "b").await.is_none());
        let s = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Cancelled);
        assert!(!h.c.cancel_study(opesel_protocol::StudyId(Uuid::new_v4())).await.unwrap());
        // Cancelling again changes nothing.
        assert!(h.c.cancel_study(id).await.unwrap());
        assert_eq!(h.c.study_status(id).await.unwrap().unwrap().state, StudyState::Cancelled);
    }

    // A restart loses nothing acknowledged: leases, results and the study's progress survive,
    // and the study runs to the same end.
    async fn a_restart_loses_nothing(h: Harness) {
        let scores = [0.4, 0.8, 0.2];
        let id = study(&h.c, 3, 2).await;
        let fit = claim(&h.c, "a").await.unwrap();
        h.c.complete(fit.job_id, completion(&fit, &scores)).await.unwrap();
        let held = claim(&h.c, "a").await.unwrap();
        let done = claim(&h.c, "a").await.unwrap();
        let resp = h.c.complete(done.job_id, completion(&done, &scores)).await.unwrap();
        let before = h.c.study_status(id).await.unwrap().unwrap();
        h.restart().await;
        let after = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(before, after);
        // The acknowledged completion replays; the held lease is still the holder's.
        assert_eq!(h.c.complete(done.job_id, completion(&done, &scores)).await.unwrap(), resp);
        h.c.complete(held.job_id, completion(&held, &scores)).await.unwrap();
        drain(&h.c, &scores).await;
        let s = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(s.state, StudyState::Completed);
        assert_eq!(s.gate.unwrap().kept, vec![1, 0]);
        assert_eq!(s.chosen.unwrap().candidate, 1);
    }

    // A score completion recorded in one step leaves exactly what the general path leaves:
    // the same study run both ways ends with the same jobs, histories, results and choice.
    async fn both_completion_paths_record_the_same(h: Harness) {
        let scores = [0.5, 0.9, 0.5, 0.9, 0.1];
        let mut config = crate::backends::config();
        config.one_step_scores = false;
        let general = Harness::open_with(h.backend, config).await;
        let mut ends = Vec::new();
        for run in [&h, &general] {
            let id = study(&run.c, 5, 3).await;
            let mut jobs = Vec::new();
            while let Some(job) = claim(&run.c, "a").await {
                run.clock.advance(7);
                run.c.complete(job.job_id, completion(&job, &scores)).await.unwrap();
                jobs.push(job.job_id);
            }
            let mut status = run.c.study_status(id).await.unwrap().unwrap();
            status.id = opesel_protocol::StudyId(Uuid::nil());
            let mut infos = Vec::new();
            for j in jobs {
                let mut info = run.c.job_info(j).await.unwrap().unwrap();
                info.study_id = None;
                infos.push(info);
            }
            ends.push((status, infos));
        }
        assert_eq!(ends[0].0.state, StudyState::Completed);
        assert_eq!(ends[0], ends[1]);
    }

    // FQE refits: the gate plans B per kept candidate and none for the others, and the study's
    // choice and its report read back every completed refit.
    async fn refits_are_planned_for_the_kept_and_read_back(h: Harness) {
        let scores = [0.1, 0.9, 0.5];
        let (ds, policies) = upload(&h.c, 3).await;
        let mut s = spec(&ds, &policies, 2);
        s.uncertainty.fqe_refits = 10;
        s.selection.rule = SelectionRule::LowerBound;
        let id = h.c.create_study(s).await.expect("study");
        assert_eq!(drain(&h.c, &scores).await, 1 + 3 + 2 + 2 * 10);
        let status = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(status.state, StudyState::Completed);
        let chosen = status.chosen.expect("a chosen policy");
        assert_eq!((chosen.candidate, chosen.rule), (2, SelectionRule::LowerBound));
        assert!(chosen.reason.unwrap().contains("of 2 of them from 10 refits"));
        let inputs = h.c.report_inputs(id).await.unwrap().expect("the report's inputs");
        let mut got: Vec<(u32, u32)> = inputs.refits.iter().map(|r| (r.0, r.1)).collect();
        got.sort_unstable();
        let want: Vec<(u32, u32)> =
            [1, 2].into_iter().flat_map(|c| (0..10).map(move |b| (c, b))).collect();
        assert_eq!(got, want);
        for &(c, b, score) in &inputs.refits {
            assert_eq!(score, c as f64 + 0.01 * f64::from(b));
        }
    }

    // Storage is bounded: the bulky data of old terminal jobs of finished studies is pruned,
    // while the report and replays still read what they need.
    async fn storage_is_bounded(h: Harness) {
        let scores = [0.4, 0.8];
        let id = study(&h.c, 2, 1).await;
        drain(&h.c, &scores).await;
        assert_eq!(h.c.study_status(id).await.unwrap().unwrap().state, StudyState::Completed);
        assert_eq!(h.c.maintain().await.unwrap().pruned_jobs, 0, "nothing is old yet");
        h.clock.advance(h.config.retention_ms + 1);
        let pruned = h.c.maintain().await.unwrap().pruned_jobs;
        assert_eq!(pruned, 4, "the fit, two AM jobs and one FQE job");
        assert_eq!(h.c.maintain().await.unwrap().pruned_jobs, 0, "pruned once");
        let inputs = h.c.report_inputs(id).await.unwrap().expect("the report's inputs");
        assert_eq!(inputs.candidates.len(), 2);
    }
}

/// The candidate a per-candidate job scores.
trait SpecCandidate {
    fn spec_candidate(&self) -> u32;
}

impl SpecCandidate for opesel_protocol::jobs::ClaimedJob {
    fn spec_candidate(&self) -> u32 {
        match &self.spec {
            opesel_protocol::jobs::JobSpec::Fqe(f) => f.candidate.candidate,
            opesel_protocol::jobs::JobSpec::Am(a) => a.candidate.candidate,
            other => panic!("{:?} has no candidate", other.kind()),
        }
    }
}
