//! The narrow transactional interface a backend implements for the workflow.
//!
//! Every method runs inside the one transaction the caller opened, sees that transaction's own
//! earlier writes, and decides nothing: conditions that make a write safe on its own (the lease
//! fence, "only a pending job is promoted", "the gate is recorded once") are part of the
//! primitive's contract and written into its statement, so a backend where reads do not lock
//! stays correct. Primitives that change a leased job return whether they matched.

use std::future::Future;

use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::{Estimator, StudyState};
use opesel_protocol::ArtifactHash;
use uuid::Uuid;

use super::model::{
    AttemptEnd, GrantedLease, JobRow, NewCandidate, NewJob, NewResult, PlainScore, ReadyJob,
    Recorded, StoredResult, StudyHead, StudyProgress,
};
use crate::planner::AuxKey;
use crate::store::StoreResult;

/// One transaction of a backend, as the workflow uses it.
pub trait Tx: Send {
    // ----- jobs: reads -------------------------------------------------------------------

    /// A job by id.
    fn job(&mut self, id: i64) -> impl Future<Output = StoreResult<Option<JobRow>>> + Send;
    /// A job and its result, if it has one.
    fn job_with_result(
        &mut self,
        id: i64,
    ) -> impl Future<Output = StoreResult<Option<(JobRow, Option<StoredResult>)>>> + Send;
    /// The id of a study's job by key.
    fn job_id_by_key(
        &mut self,
        study: &str,
        key: &str,
    ) -> impl Future<Output = StoreResult<Option<i64>>> + Send;
    /// A study's highest `max_attempts`.
    fn study_max_attempts(
        &mut self,
        study: &str,
    ) -> impl Future<Output = StoreResult<Option<u32>>> + Send;
    /// The live (not completed, dead or cancelled) job carrying this sharing key.
    fn live_job_by_dedup_key(
        &mut self,
        dedup_key: &str,
    ) -> impl Future<Output = StoreResult<Option<i64>>> + Send;
    /// Running jobs whose lease expired before `now`, oldest first, at most `limit`.
    fn expired_leases(
        &mut self,
        now: i64,
        limit: i64,
    ) -> impl Future<Output = StoreResult<Vec<JobRow>>> + Send;
    // ----- jobs: lease writes (fenced) -----------------------------------------------------

    /// Leases the first claimable job (available, or retryable with `retry_at <= now`, of one
    /// of `kinds` or any when empty, in (priority, id) order): `running`, attempt + 1, this
    /// token, worker and expiry. A retryable job whose last attempt was `worker_id`'s
    /// qualifies only once `retry_at <= own_retry_due` (the rule is
    /// [`crate::workflow::claims::own_retry_due`]'s). Concurrent claims never get the same job.
    fn grant_lease(
        &mut self,
        worker_id: &str,
        kinds: &[JobKind],
        token: Uuid,
        expires_at: i64,
        now: i64,
        own_retry_due: i64,
    ) -> impl Future<Output = StoreResult<Option<GrantedLease>>> + Send;
    /// [`Tx::grant_lease`] for several claimers of the same `kinds` in one step: the result
    /// has one entry per claimer, the lease that `grant_lease(worker, kinds, token, …)` called
    /// for each `(worker, token)` in order would have granted. A backend may decline, writing
    /// nothing and returning `None`, whenever it cannot tell that answer in one step (e.g. a
    /// retry is due for some of the claimers and not for others); the caller then claims one
    /// by one. The default claims one by one.
    #[allow(clippy::type_complexity)]
    fn grant_leases(
        &mut self,
        claimers: &[(&str, Uuid)],
        kinds: &[JobKind],
        expires_at: i64,
        now: i64,
        own_retry_due: i64,
    ) -> impl Future<Output = StoreResult<Option<Vec<Option<GrantedLease>>>>> + Send {
        async move {
            let mut leases = Vec::with_capacity(claimers.len());
            for (worker, token) in claimers {
                let lease = self
                    .grant_lease(worker, kinds, *token, expires_at, now, own_retry_due)
                    .await?;
                leases.push(lease);
            }
            Ok(Some(leases))
        }
    }
    /// Extends the lease if `(attempt, token)` still holds it (running).
    fn extend_lease(
        &mut self,
        id: i64,
        attempt: u32,
        token: &str,
        expires_at: i64,
        now: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Records a completion by the current lease in one step: `running → completed` if
    /// `(result.attempt, result.lease_token)` still holds the lease, then the attempt's history
    /// row (outcome `completed`, with its costs) and the result row (its response still
    /// empty, see [`Tx::set_result_response`]). Writes nothing and returns false when the
    /// lease no longer holds.
    fn record_completion(
        &mut self,
        result: NewResult<'_>,
        now: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Records a plain score completion in one step, or writes nothing and returns `None`:
    /// [`Tx::record_completion`] plus the score, guarded by everything the general path would
    /// check in the database (the job is running under this lease, of `kind`, has a candidate
    /// and no result yet, and every artifact in `artifacts` is stored), with `response` stored
    /// as the result's response, followed by the read of [`Tx::after_completion`]. Returns the
    /// job's stage and study with that read.
    #[allow(clippy::type_complexity)]
    fn record_score_completion(
        &mut self,
        result: NewResult<'_>,
        score: PlainScore<'_>,
        response: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<Option<(Recorded, Vec<ReadyJob>, Option<StudyProgress>)>>> + Send;
    /// What a completion of `job` leaves to do, read after it was recorded: its pending
    /// dependents that are now ready, and its study's progress (when it has a study).
    fn after_completion(
        &mut self,
        job: i64,
    ) -> impl Future<Output = StoreResult<(Vec<ReadyJob>, Option<StudyProgress>)>> + Send;
    /// Ends a running attempt as `retryable` (with its `retry_at`) or `dead` (finished now).
    fn set_failed(
        &mut self,
        id: i64,
        attempt: u32,
        dead: bool,
        retry_at: Option<i64>,
        message: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// `running → available` if `(attempt, token)` holds the lease, refunding the attempt.
    fn set_released(
        &mut self,
        id: i64,
        attempt: u32,
        token: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Gives the job one more attempt (`max_attempts + 1`): an attempt that ended through no
    /// fault of the job (its lease expired with its worker) is not counted against it.
    fn refund_attempt(&mut self, id: i64) -> impl Future<Output = StoreResult<()>> + Send;
    /// How many of the job's attempts ended with their lease expired (history rows with
    /// outcome `expired`).
    fn lease_expiries(&mut self, id: i64) -> impl Future<Output = StoreResult<u32>> + Send;
    /// The history row of the job's current attempt (written once per attempt).
    fn record_attempt(
        &mut self,
        job: &JobRow,
        end: AttemptEnd<'_>,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;

    // ----- jobs: DAG writes ----------------------------------------------------------------

    /// Inserts a pending job; `None` when the study already has its key.
    fn insert_job(
        &mut self,
        job: NewJob<'_>,
        now: i64,
    ) -> impl Future<Output = StoreResult<Option<i64>>> + Send;
    /// Adds a dependency edge (idempotent) and returns whether the dependency is completed.
    fn add_dependency(
        &mut self,
        job: i64,
        depends_on: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// `pending → available` with its spec (a job that is not pending is left alone).
    fn set_available(
        &mut self,
        id: i64,
        spec: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Cancels the pending direct dependents of `job`, returning each with its study.
    fn cancel_pending_dependents(
        &mut self,
        job: i64,
        reason: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<Vec<(i64, Option<String>)>>> + Send;
    /// Cancels a study's unfinished jobs (closing the history of running ones), sparing shared
    /// auxiliary jobs that a live job of another study still waits for.
    fn cancel_study_jobs(
        &mut self,
        study: &str,
        reason: &str,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;

    // ----- results and artifacts -----------------------------------------------------------

    /// Whether an artifact with this hash is stored.
    fn artifact_exists(
        &mut self,
        hash: &ArtifactHash,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Which of `hashes` are not stored (a backend whose statements are costly round trips
    /// asks once for all of them).
    fn missing_artifacts<'a>(
        &'a mut self,
        hashes: &'a [&'a ArtifactHash],
    ) -> impl Future<Output = StoreResult<Vec<ArtifactHash>>> + Send + 'a {
        async move {
            let mut missing = Vec::new();
            for h in hashes {
                if !self.artifact_exists(h).await? {
                    missing.push((*h).clone());
                }
            }
            Ok(missing)
        }
    }
    /// Stores the response replayed to identical re-posts of the completion.
    fn set_result_response(
        &mut self,
        job: i64,
        response: &str,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// The result (JSON) of a study's job by key.
    fn result_by_key(
        &mut self,
        study: &str,
        key: &str,
    ) -> impl Future<Output = StoreResult<Option<String>>> + Send;
    /// The results (JSON) of a study's completed jobs of one kind, each with its job's
    /// candidate, in job id order (e.g. every refit of FQE).
    #[allow(clippy::type_complexity)]
    fn results_of_kind(
        &mut self,
        study: &str,
        kind: JobKind,
    ) -> impl Future<Output = StoreResult<Vec<(Option<u32>, String)>>> + Send;
    /// Records the first fit of an auxiliary model (later ones are ignored).
    fn put_aux_model(
        &mut self,
        aux: (&str, &str, &str),
        artifact: &ArtifactHash,
        job: i64,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// The stored artifact of an auxiliary model.
    fn aux_model(
        &mut self,
        aux: &AuxKey,
    ) -> impl Future<Output = StoreResult<Option<ArtifactHash>>> + Send;

    // ----- studies -------------------------------------------------------------------------

    /// A dataset's summary.
    fn dataset(
        &mut self,
        id: &ArtifactHash,
    ) -> impl Future<Output = StoreResult<Option<DatasetInfo>>> + Send;
    /// Inserts a running study.
    fn insert_study(
        &mut self,
        id: &str,
        name: Option<&str>,
        spec: &str,
        n_candidates: u32,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Inserts a candidate of a study.
    fn insert_candidate(
        &mut self,
        study: &str,
        idx: u32,
        name: &str,
        hyper: Option<&str>,
        train_key: Option<&str>,
        policy: Option<&ArtifactHash>,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Inserts a study's candidates (a backend whose statements are costly round trips
    /// inserts them in one).
    fn insert_candidates<'a>(
        &'a mut self,
        study: &'a str,
        candidates: &'a [NewCandidate<'a>],
    ) -> impl Future<Output = StoreResult<()>> + Send + 'a {
        async move {
            for c in candidates {
                self.insert_candidate(
                    study,
                    c.idx,
                    c.name,
                    c.hyper.as_deref(),
                    c.train_key,
                    c.policy,
                )
                .await?;
            }
            Ok(())
        }
    }
    /// A study's spec (JSON).
    fn study_spec(&mut self, study: &str) -> impl Future<Output = StoreResult<String>> + Send;
    /// A study's state and gate.
    fn study_head(
        &mut self,
        study: &str,
    ) -> impl Future<Output = StoreResult<Option<StudyHead>>> + Send;
    /// Whether some job of the study is not terminal.
    fn study_unfinished(&mut self, study: &str) -> impl Future<Output = StoreResult<bool>> + Send;
    /// A study's number of candidates.
    fn n_candidates(&mut self, study: &str) -> impl Future<Output = StoreResult<u32>> + Send;
    /// The policies of a study's candidates (one candidate, or all), by index.
    fn candidate_policies(
        &mut self,
        study: &str,
        only: Option<u32>,
    ) -> impl Future<Output = StoreResult<Vec<(u32, Option<ArtifactHash>)>>> + Send;
    /// A candidate's name and policy.
    fn candidate(
        &mut self,
        study: &str,
        idx: u32,
    ) -> impl Future<Output = StoreResult<(String, Option<ArtifactHash>)>> + Send;
    /// Sets a candidate's policy.
    fn set_candidate_policy(
        &mut self,
        study: &str,
        idx: u32,
        policy: &ArtifactHash,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Sets a candidate's true value.
    fn set_true_value(
        &mut self,
        study: &str,
        idx: u32,
        value: f64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Records (or replaces) a candidate's score by one estimator, with its uncertainty (JSON
    /// `ScoreUncertainty`) when the job computed one.
    fn upsert_score(
        &mut self,
        study: &str,
        candidate: u32,
        estimator: Estimator,
        score: f64,
        uncertainty: Option<&str>,
        job: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Records (or replaces) a candidate's estimate by one estimator as undefined, with the
    /// reason (no score, no uncertainty).
    fn upsert_undefined(
        &mut self,
        study: &str,
        candidate: u32,
        estimator: Estimator,
        reason: &str,
        job: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Every `(candidate, reason)` of one estimator in the study whose estimate is undefined,
    /// by candidate.
    fn undefined_scores(
        &mut self,
        study: &str,
        estimator: Estimator,
    ) -> impl Future<Output = StoreResult<Vec<(u32, String)>>> + Send;
    /// Every defined `(candidate, score, uncertainty)` of one estimator in the study (the
    /// uncertainty as JSON `ScoreUncertainty`), by candidate; undefined estimates are left
    /// out ([`Tx::undefined_scores`]).
    #[allow(clippy::type_complexity)]
    fn scores(
        &mut self,
        study: &str,
        estimator: Estimator,
    ) -> impl Future<Output = StoreResult<Vec<(u32, f64, Option<String>)>>> + Send;
    /// Marks the kept candidates (the others unkept).
    fn set_kept(
        &mut self,
        study: &str,
        kept: &[u32],
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Records the gate decision (JSON) unless one is recorded.
    fn record_gate(
        &mut self,
        study: &str,
        decision: &str,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Ends a running study: its state, the chosen policy (JSON) or the error (a study that is
    /// not running is left alone).
    fn end_study(
        &mut self,
        study: &str,
        state: StudyState,
        chosen: Option<&str>,
        error: Option<&str>,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// Whether the study exists.
    fn study_exists(&mut self, study: &str) -> impl Future<Output = StoreResult<bool>> + Send;

    // ----- retrying a failed study ---------------------------------------------------------

    /// Dead or cancelled jobs of other studies (or of none) that a dead or cancelled job of
    /// `study` depends on, with their study.
    fn dead_foreign_dependencies(
        &mut self,
        study: &str,
    ) -> impl Future<Output = StoreResult<Vec<(i64, Option<String>)>>> + Send;
    /// Dead or cancelled shared auxiliary jobs of `study` whose sharing key another live job
    /// now carries (a second live job with that key cannot exist).
    fn aux_refitted_elsewhere(
        &mut self,
        study: &str,
    ) -> impl Future<Output = StoreResult<Vec<i64>>> + Send;
    /// `dead | cancelled → pending` for every such job of `study`, each with `extra_attempts`
    /// more attempts than it has used, its lease cleared; the number revived.
    fn revive_study_jobs(
        &mut self,
        study: &str,
        extra_attempts: u32,
        now: i64,
    ) -> impl Future<Output = StoreResult<u64>> + Send;
    /// Pending jobs of `study` whose dependencies have all completed, in id order.
    fn ready_pending_jobs(
        &mut self,
        study: &str,
    ) -> impl Future<Output = StoreResult<Vec<ReadyJob>>> + Send;
    /// `failed → running`, its error and end cleared.
    fn reopen_study(&mut self, study: &str) -> impl Future<Output = StoreResult<()>> + Send;

    // ----- simulations (jobs of no study; see crate::workflow::simulation) -----------------

    /// A simulation's latest job and that job's state.
    fn simulation_job(
        &mut self,
        id: &str,
    ) -> impl Future<Output = StoreResult<Option<(i64, JobState)>>> + Send;
    /// Inserts an available job of no study (stage `aux`) with its spec; returns its id.
    fn insert_free_job(
        &mut self,
        kind: JobKind,
        key: &str,
        spec: &str,
        max_attempts: u32,
        now: i64,
    ) -> impl Future<Output = StoreResult<i64>> + Send;
    /// Inserts a simulation with its job, or points an existing one at a new job.
    fn put_simulation(
        &mut self,
        id: &str,
        request: &str,
        job: i64,
        now: i64,
    ) -> impl Future<Output = StoreResult<()>> + Send;
    /// An artifact's stored size in bytes, `None` when it is not stored.
    fn artifact_size(
        &mut self,
        hash: &ArtifactHash,
    ) -> impl Future<Output = StoreResult<Option<u64>>> + Send;
    /// Inserts a dataset row for a stored artifact (`info.id`) unless one exists (a dataset
    /// keeps its first provenance); true when inserted.
    fn insert_dataset(
        &mut self,
        info: &DatasetInfo,
        now: i64,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
}
