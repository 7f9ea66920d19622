//! The rows the workflow reads and writes, as plain values: what a backend's row mapping
//! produces and consumes. Nothing here knows SQL.

use std::sync::Arc;

use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::{Stage, StudyState};

use crate::config::Backoff;
use crate::metrics::Metrics;

/// The scheduling settings the rules apply.
#[derive(Debug, Clone)]
pub struct Rules {
    /// Lease duration granted by claims and heartbeats.
    pub lease_ttl_ms: i64,
    /// Heartbeat period suggested to workers.
    pub heartbeat_interval_ms: i64,
    /// Attempts per job unless the study says otherwise.
    pub default_max_attempts: u32,
    /// Lease expiries per job that do not use up an attempt (see
    /// [`crate::config::Config::max_lease_expiries`]).
    pub max_lease_expiries: u32,
    /// Retry schedule.
    pub backoff: Backoff,
    /// How long after its retry time a job is offered to the worker whose attempt failed last
    /// (see [`crate::workflow::claims::own_retry_due`]).
    pub retry_elsewhere_ms: i64,
    /// Record plain score completions in one step when the backend can (tests turn it off to
    /// compare the two paths).
    pub one_step_scores: bool,
}

/// What a transaction did that the counters must show, recorded by the caller after commit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Effects {
    /// Failed attempts returned to `retryable`.
    pub retries: u64,
    /// Jobs that died (attempts exhausted or not retryable).
    pub dead_jobs: u64,
    /// Leases the reaper found expired.
    pub lease_expiries: u64,
    /// Stage-2 jobs the gate did not have to plan.
    pub stage2_jobs_avoided: u64,
}

impl Effects {
    /// Adds another tally to this one.
    pub fn absorb(&mut self, other: Effects) {
        self.retries += other.retries;
        self.dead_jobs += other.dead_jobs;
        self.lease_expiries += other.lease_expiries;
        self.stage2_jobs_avoided += other.stage2_jobs_avoided;
    }

    /// Adds the tally to the counters (after the transaction that produced it committed).
    pub fn record(&self, metrics: &Metrics) {
        Metrics::add(&metrics.retries, self.retries);
        Metrics::add(&metrics.dead_jobs, self.dead_jobs);
        Metrics::add(&metrics.lease_expiries, self.lease_expiries);
        Metrics::add(&metrics.stage2_jobs_avoided, self.stage2_jobs_avoided);
    }
}

/// A write's value together with what it did, for the counters.
#[derive(Debug, Clone)]
pub struct Applied<T> {
    /// What the write returns to its caller.
    pub value: T,
    /// What it did.
    pub effects: Effects,
}

impl<T> Applied<T> {
    /// A value whose write has nothing to count.
    pub fn quiet(value: T) -> Self {
        Applied {
            value,
            effects: Effects::default(),
        }
    }
}

/// The columns of a job the state machine needs.
#[derive(Debug, Clone)]
pub struct JobRow {
    /// Its id.
    pub id: i64,
    /// Its study, for study jobs (shared auxiliary fits keep the study that planned them).
    pub study_id: Option<String>,
    /// Its key, unique within the study (`fqe:3`).
    pub key: String,
    /// What it computes.
    pub kind: JobKind,
    /// Where it sits in the study.
    pub stage: Stage,
    /// The candidate it scores, for per-candidate jobs.
    pub candidate: Option<u32>,
    /// The key that makes an auxiliary fit shared across studies.
    pub dedup_key: Option<String>,
    /// Its state.
    pub state: JobState,
    /// Its spec (JSON `JobSpec`) once available.
    pub spec: Option<String>,
    /// The current (or last) attempt's number.
    pub attempt: u32,
    /// Attempts it may use.
    pub max_attempts: u32,
    /// The current lease's token.
    pub lease_token: Option<String>,
    /// When the current lease expires.
    pub lease_expires_at: Option<i64>,
    /// Who holds (or last held) it.
    pub worker_id: Option<String>,
    /// When the current attempt was claimed.
    pub claimed_at: Option<i64>,
    /// When a retryable job may run again.
    pub retry_at: Option<i64>,
    /// The last failure.
    pub last_error: Option<String>,
}

/// A job's stored result, as a replayed completion compares it.
#[derive(Debug, Clone)]
pub struct StoredResult {
    /// The attempt that completed it.
    pub attempt: u32,
    /// That attempt's lease token.
    pub lease_token: String,
    /// The completion's idempotency key.
    pub idempotency_key: String,
    /// JSON `CompleteResponse` first returned.
    pub response: String,
    /// JSON `JobResult`.
    pub result: String,
    /// JSON list of the artifacts it named.
    pub artifacts: String,
}

/// A lease just granted by a claim, as stored (decoded by [`crate::workflow::claims`]).
#[derive(Debug, Clone)]
pub struct GrantedLease {
    /// The job.
    pub id: i64,
    /// Its kind, as stored.
    pub kind: String,
    /// Its study.
    pub study_id: Option<String>,
    /// The attempt granted.
    pub attempt: u32,
    /// Its spec, as stored.
    pub spec: Option<String>,
}

/// A pending job whose dependencies are now all completed.
#[derive(Debug, Clone)]
pub struct ReadyJob {
    /// The job.
    pub id: i64,
    /// Its study.
    pub study_id: Option<String>,
    /// Its key.
    pub key: String,
    /// Its kind.
    pub kind: JobKind,
    /// Its candidate.
    pub candidate: Option<u32>,
}

/// A job to insert, pending.
#[derive(Debug, Clone)]
pub struct NewJob<'a> {
    /// Its study.
    pub study_id: &'a str,
    /// Its key within the study.
    pub key: &'a str,
    /// Its kind.
    pub kind: JobKind,
    /// Its stage.
    pub stage: Stage,
    /// Its candidate.
    pub candidate: Option<u32>,
    /// The sharing key of an auxiliary fit.
    pub dedup_key: Option<String>,
    /// Attempts it may use.
    pub max_attempts: u32,
}

/// A candidate to insert with its study.
#[derive(Debug, Clone)]
pub struct NewCandidate<'a> {
    /// Index in candidate order.
    pub idx: u32,
    /// Label.
    pub name: &'a str,
    /// FQI hyperparameters (JSON), for trained candidates.
    pub hyper: Option<String>,
    /// Key of the training job that produces it.
    pub train_key: Option<&'a str>,
    /// The policy, for uploaded candidates.
    pub policy: Option<&'a opesel_protocol::ArtifactHash>,
}

/// How an attempt ended, for its history row.
#[derive(Debug, Clone, Copy)]
pub struct AttemptEnd<'a> {
    /// `completed`, `failed`, `expired`, `released` or `cancelled`.
    pub outcome: &'a str,
    /// The failure, if any.
    pub error: Option<&'a str>,
    /// Whether the failure was retryable.
    pub retryable: Option<bool>,
    /// CPU seconds, when known.
    pub cpu_seconds: Option<f64>,
    /// Wall seconds, when known.
    pub wall_seconds: Option<f64>,
}

/// A result row to insert.
#[derive(Debug, Clone)]
pub struct NewResult<'a> {
    /// The job.
    pub job_id: i64,
    /// The completing attempt.
    pub attempt: u32,
    /// Its lease token.
    pub lease_token: &'a str,
    /// The completion's idempotency key.
    pub idempotency_key: &'a str,
    /// JSON `JobResult`.
    pub result: &'a str,
    /// JSON list of artifacts.
    pub artifacts: &'a str,
    /// CPU seconds.
    pub cpu_seconds: f64,
    /// Wall seconds.
    pub wall_seconds: f64,
}

/// The score a plain completion records (see `Tx::record_score_completion`).
#[derive(Debug, Clone)]
pub struct PlainScore<'a> {
    /// The job's kind, as its result names it.
    pub kind: JobKind,
    /// The estimator.
    pub estimator: opesel_protocol::studies::Estimator,
    /// The score.
    pub score: f64,
    /// Its uncertainty (JSON `ScoreUncertainty`), when computed.
    pub uncertainty: Option<String>,
    /// Every artifact the completion names (its list and the result's models).
    pub artifacts: Vec<&'a str>,
}

/// Where a job recorded by the one-step path sits.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// Its stage.
    pub stage: Stage,
    /// Its study.
    pub study_id: Option<String>,
}

/// A study's head row.
#[derive(Debug, Clone)]
pub struct StudyHead {
    /// Its state.
    pub state: StudyState,
    /// JSON `GateDecision`, once the gate ran.
    pub gate: Option<String>,
}

/// What a completion needs to know about its study afterwards.
#[derive(Debug, Clone, Copy)]
pub struct StudyProgress {
    /// The study's state.
    pub state: StudyState,
    /// Whether the gate has run.
    pub gate_decided: bool,
    /// Some stage-1 job is not completed.
    pub stage1_unfinished: bool,
    /// Some job is not in a terminal state.
    pub unfinished: bool,
}

/// The study-level work a completion triggers.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FollowUp {
    /// The two-stage gate: the last stage-1 job just completed.
    pub gate: bool,
    /// The study may be finished: nothing is left to run.
    pub finish: bool,
}

impl StudyProgress {
    /// What is due after a job of `stage` completed, given the study as it is with that
    /// completion.
    pub fn follow_up(&self, stage: Stage) -> FollowUp {
        if self.state != StudyState::Running {
            return FollowUp::default();
        }
        let gate = stage == Stage::Stage1 && !self.gate_decided && !self.stage1_unfinished;
        FollowUp {
            gate,
            finish: gate || (self.gate_decided && !self.unfinished),
        }
    }
}

/// Study specs parsed once per transaction.
#[derive(Default)]
pub struct SpecCache(
    pub(crate) std::collections::HashMap<String, Arc<opesel_protocol::studies::StudySpec>>,
);
