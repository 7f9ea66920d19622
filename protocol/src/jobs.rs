//! The worker protocol: claiming a job, holding its lease, and reporting its outcome, plus the
//! typed spec and result of every job kind.
//!
//! # Leases and fencing
//!
//! A claim returns `(job_id, attempt, lease_token, lease_expires_at)`. The lease lasts
//! `lease_ttl_ms`; a worker keeps it by posting a [`HeartbeatRequest`] well before it expires
//! (every `heartbeat_interval_ms`). Heartbeat, complete, fail and release must carry the claim's
//! `attempt` and `lease_token`: if the job has since been leased again (because this lease
//! expired) or cancelled, the coordinator answers **409** with code `stale_lease` or
//! `job_cancelled` and changes nothing. A worker that gets 409 must drop the job.
//!
//! # Idempotent completion
//!
//! A [`CompleteRequest`] carries an `idempotency_key` chosen by the worker (e.g. a UUID made
//! when the result was computed). Re-posting the same request (same attempt, token and key),
//! for instance after a timeout or a coordinator restart, returns the original
//! [`CompleteResponse`] and stores one result. Workers should keep a computed result until
//! they get a 2xx or a 409.
//!
//! # Inputs and outputs
//!
//! Every input is named by content hash in the [`JobSpec`]; fetch it with
//! `GET /v1/artifacts/{sha256}` (verify the hash; cache by it). Upload every output with
//! `PUT /v1/artifacts/{sha256}` **before** completing, and list the hashes in
//! [`CompleteRequest::artifacts`]; the coordinator rejects a completion naming an artifact it
//! does not hold (422, field `artifacts[i]`).
//!
//! # Diagnostics
//!
//! Workers name themselves in the [`WORKER_ID_HEADER`] of every request, so the
//! coordinator's logs of heartbeats and reports carry the worker as well as the job and
//! attempt. It is informational only: fencing rests on `(attempt, lease_token)`.

use std::fmt;
use std::str::FromStr;

/// The request header in which a worker sends its `worker_id` (the one of its claims) on every
/// call, for the coordinator's logs.
pub const WORKER_ID_HEADER: &str = "x-worker-id";

use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::datasets::SimulateRequest;
use crate::ids::{ArtifactHash, JobId, StudyId};
use crate::networks::NetworkSettings;
use crate::studies::BehaviorSource;
use crate::uncertainty::{BootstrapSpec, ScoreUncertainty};
use crate::{Approximator, Convention};

/// What a job computes. Workers may restrict the kinds they claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// Simulate a sepsis dataset on a worker (see [`GenerateDatasetSpec`]).
    GenerateDataset,
    /// Run one FQI configuration on the training data and save a policy at each snapshot.
    TrainCandidates,
    /// Fit the behaviour policy π̂_b on the validation data (for WIS and WDR).
    FitBehavior,
    /// Weighted importance sampling for every candidate at once (cheap stage 1).
    Wis,
    /// Fit the approximate dynamics and reward models on the validation data (for AM).
    FitAmModels,
    /// Approximate-model rollouts for one candidate.
    Am,
    /// Fitted Q evaluation of one candidate (the expensive stage 2).
    Fqe,
    /// Weighted doubly robust estimate of one candidate, reusing its FQE Q̂ and π̂_b.
    WdrFqe,
    /// Exact value of every candidate in the simulator's MDP (simulated data only).
    GroundTruth,
    /// FQE of one kept candidate refitted on one bootstrap resample of the validation
    /// episodes (`uncertainty.fqe_refits`).
    FqeRefit,
}

impl JobKind {
    /// Every kind, in declaration order.
    pub const ALL: [JobKind; 10] = [
        JobKind::GenerateDataset,
        JobKind::TrainCandidates,
        JobKind::FitBehavior,
        JobKind::Wis,
        JobKind::FitAmModels,
        JobKind::Am,
        JobKind::Fqe,
        JobKind::WdrFqe,
        JobKind::GroundTruth,
        JobKind::FqeRefit,
    ];

    /// The wire name (`"train_candidates"`), also used in the database and metrics labels.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::GenerateDataset => "generate_dataset",
            JobKind::TrainCandidates => "train_candidates",
            JobKind::FitBehavior => "fit_behavior",
            JobKind::Wis => "wis",
            JobKind::FitAmModels => "fit_am_models",
            JobKind::Am => "am",
            JobKind::Fqe => "fqe",
            JobKind::WdrFqe => "wdr_fqe",
            JobKind::GroundTruth => "ground_truth",
            JobKind::FqeRefit => "fqe_refit",
        }
    }
}

impl fmt::Display for JobKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        JobKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown job kind {s:?}"))
    }
}

/// Where a job is in its life. See the coordinator's state machine:
/// `pending → available → running → completed`, or `running → retryable → available → …`
/// until `dead`; any non-terminal state → `cancelled`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for the jobs it depends on.
    Pending,
    /// Ready to be claimed.
    Available,
    /// Leased to a worker.
    Running,
    /// Finished; its result is stored. Terminal.
    Completed,
    /// Failed or lost its lease; claimable again after `retry_at`.
    Retryable,
    /// Failed for good (non-retryable error or attempts exhausted). Terminal.
    Dead,
    /// Cancelled with its study, or made moot by a dead dependency. Terminal.
    Cancelled,
}

impl JobState {
    /// Every state, in declaration order.
    pub const ALL: [JobState; 7] = [
        JobState::Pending,
        JobState::Available,
        JobState::Running,
        JobState::Completed,
        JobState::Retryable,
        JobState::Dead,
        JobState::Cancelled,
    ];

    /// The wire and database name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Pending => "pending",
            JobState::Available => "available",
            JobState::Running => "running",
            JobState::Completed => "completed",
            JobState::Retryable => "retryable",
            JobState::Dead => "dead",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Whether the job will never change again.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Completed | JobState::Dead | JobState::Cancelled
        )
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        JobState::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown job state {s:?}"))
    }
}

// ---------------------------------------------------------------------------------------------
// Claim, heartbeat, complete, fail, release

/// `POST /v1/jobs/claim`: ask for one job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ClaimRequest {
    /// Free-form name of the worker (host/pid), recorded with the attempt for diagnosis.
    pub worker_id: String,
    /// Kinds this worker can run; empty means all.
    #[serde(default)]
    pub kinds: Vec<JobKind>,
    /// Long-poll: wait up to this long for a job to become available before answering with
    /// no job. 0 answers at once. The coordinator caps it (30 s).
    #[serde(default)]
    pub wait_ms: u64,
}

/// The answer to a claim: a job, or none (after `wait_ms` passed with nothing to do).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ClaimResponse {
    /// The leased job, if any.
    pub job: Option<ClaimedJob>,
}

/// A job leased to the caller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ClaimedJob {
    /// The job.
    pub job_id: JobId,
    /// Its kind (repeated from `spec` for convenience).
    pub kind: JobKind,
    /// The study that planned the job (an auxiliary model shared by later studies stays
    /// attributed to the first); `None` only for standalone jobs.
    pub study_id: Option<StudyId>,
    /// 1 for the first lease, 2 for the second, …; part of the fencing pair.
    pub attempt: u32,
    /// Random token of this lease; part of the fencing pair.
    pub lease_token: Uuid,
    /// When the lease lapses unless extended (Unix ms, coordinator clock).
    pub lease_expires_at: i64,
    /// Lease duration; use this rather than `lease_expires_at` to schedule heartbeats, so that
    /// clock skew between machines does not matter.
    pub lease_ttl_ms: u64,
    /// Suggested heartbeat period (a fraction of the lease).
    pub heartbeat_interval_ms: u64,
    /// What to compute, with every input named by hash.
    pub spec: JobSpec,
}

/// `POST /v1/jobs/{id}/heartbeat`: keep the lease alive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatRequest {
    /// The claim's attempt.
    pub attempt: u32,
    /// The claim's lease token.
    pub lease_token: Uuid,
}

/// The answer to a heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatResponse {
    /// The extended expiry (Unix ms).
    pub lease_expires_at: i64,
    /// True when the job was cancelled (its study was cancelled): stop work and drop it;
    /// a later complete would get 409 `job_cancelled`.
    pub cancelled: bool,
}

/// `POST /v1/jobs/{id}/complete`: record the result. See the module docs on idempotency.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CompleteRequest {
    /// The claim's attempt.
    pub attempt: u32,
    /// The claim's lease token.
    pub lease_token: Uuid,
    /// Chosen by the worker once per computed result (1–128 characters); re-posting with the
    /// same key returns the original response.
    pub idempotency_key: String,
    /// The result, whose variant must match the job's kind.
    pub result: JobResult,
    /// Every artifact the result refers to, already uploaded.
    #[serde(default)]
    pub artifacts: Vec<ArtifactHash>,
    /// CPU time the job used (thread CPU time of the kernel), ≥ 0.
    pub cpu_seconds: f64,
    /// Wall time from claim to result, ≥ 0.
    pub wall_seconds: f64,
}

/// The answer to a completion (returned identically to every re-post of the same request).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CompleteResponse {
    /// The job.
    pub job_id: JobId,
    /// The attempt whose result was stored.
    pub attempt: u32,
    /// Always `completed`.
    pub state: JobState,
    /// How many dependent jobs this completion made available (including stage-2 jobs the
    /// two-stage gate enqueued).
    pub promoted: u32,
}

/// `POST /v1/jobs/{id}/fail`: report that the attempt failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FailRequest {
    /// The claim's attempt.
    pub attempt: u32,
    /// The claim's lease token.
    pub lease_token: Uuid,
    /// What went wrong; stored in the attempt history.
    pub message: String,
    /// False for failures that a retry cannot fix (invalid input, corrupt artifact, a
    /// policy that does not fit the data): the job goes to `dead` at once. True for faults of
    /// the environment (out of memory, a download that failed): retried with backoff.
    pub retryable: bool,
    /// CPU time spent before failing, if known.
    #[serde(default)]
    pub cpu_seconds: Option<f64>,
    /// Wall time spent before failing, if known.
    #[serde(default)]
    pub wall_seconds: Option<f64>,
}

/// The answer to a failure report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FailResponse {
    /// The job.
    pub job_id: JobId,
    /// The attempt that failed.
    pub attempt: u32,
    /// `retryable` (will be offered again at `retry_at`) or `dead`.
    pub state: JobState,
    /// When the job becomes claimable again (Unix ms), for `retryable`.
    pub retry_at: Option<i64>,
}

/// `POST /v1/jobs/{id}/release`: give a job back without using up an attempt (a worker
/// shutting down gracefully). The job becomes available at once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReleaseRequest {
    /// The claim's attempt.
    pub attempt: u32,
    /// The claim's lease token.
    pub lease_token: Uuid,
}

/// The answer to a release.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReleaseResponse {
    /// The job.
    pub job_id: JobId,
    /// `available` (or `cancelled` if its study was cancelled meanwhile).
    pub state: JobState,
}

/// The answer to `PUT /v1/artifacts/{sha256}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ArtifactInfo {
    /// The verified hash.
    pub sha256: ArtifactHash,
    /// Size in bytes.
    pub bytes: u64,
    /// False when the artifact was already stored (uploads are idempotent).
    pub created: bool,
}

/// `GET /v1/jobs/{id}`: a job's state and history, for operators and tests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobInfo {
    /// The job.
    pub job_id: JobId,
    /// Its study.
    pub study_id: Option<StudyId>,
    /// Its kind.
    pub kind: JobKind,
    /// Its key within the study (`train:3`, `wis`, `fqe:5`, …).
    pub key: String,
    /// Its candidate, for per-candidate jobs.
    pub candidate: Option<u32>,
    /// Current state.
    pub state: JobState,
    /// Leases granted so far.
    pub attempt: u32,
    /// Attempts allowed before it is dead.
    pub max_attempts: u32,
    /// Expiry of the current lease, while running (Unix ms).
    pub lease_expires_at: Option<i64>,
    /// When a retryable job may run again (Unix ms).
    pub retry_at: Option<i64>,
    /// The last error message.
    pub last_error: Option<String>,
    /// Every finished attempt, oldest first.
    pub attempts: Vec<AttemptInfo>,
    /// The stored result, once completed.
    pub result: Option<JobResult>,
}

/// How one lease of a job ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AttemptInfo {
    /// The attempt number.
    pub attempt: u32,
    /// The worker that held it.
    pub worker_id: Option<String>,
    /// `completed`, `failed`, `expired`, `cancelled` or `released`.
    pub outcome: String,
    /// The failure message.
    pub error: Option<String>,
    /// When it was claimed (Unix ms).
    pub claimed_at: Option<i64>,
    /// When it ended (Unix ms).
    pub finished_at: i64,
    /// Reported CPU-seconds.
    pub cpu_seconds: Option<f64>,
    /// Reported wall-seconds.
    pub wall_seconds: Option<f64>,
}

// ---------------------------------------------------------------------------------------------
// Job specs

/// A candidate policy as an estimator job sees it: its index in the study (the canonical
/// candidate order, which also breaks ties) and the hash of its policy artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CandidatePolicy {
    /// Index in the study's candidate order (0-based).
    pub candidate: u32,
    /// The policy artifact (written by a `train_candidates` job or uploaded).
    pub policy: ArtifactHash,
}

/// What a job must compute, one variant per [`JobKind`] (tagged by `"kind"`).
///
/// Datasets are named by their id (the hash of their canonical JSON, fetched as an artifact).
/// "The validation dataset" below is the study's validation dataset; every estimator and
/// auxiliary model works on it, candidates are trained on the training dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpec {
    /// See [`GenerateDatasetSpec`].
    GenerateDataset(GenerateDatasetSpec),
    /// See [`TrainCandidatesSpec`].
    TrainCandidates(TrainCandidatesSpec),
    /// See [`FitModelSpec`].
    FitBehavior(FitModelSpec),
    /// See [`WisSpec`].
    Wis(WisSpec),
    /// See [`FitModelSpec`].
    FitAmModels(FitModelSpec),
    /// See [`AmSpec`].
    Am(AmSpec),
    /// See [`FqeSpec`].
    Fqe(FqeSpec),
    /// See [`WdrFqeSpec`].
    WdrFqe(WdrFqeSpec),
    /// See [`GroundTruthSpec`].
    GroundTruth(GroundTruthSpec),
    /// See [`FqeRefitSpec`].
    FqeRefit(FqeRefitSpec),
}

impl JobSpec {
    /// The kind of job this spec describes.
    pub fn kind(&self) -> JobKind {
        match self {
            JobSpec::GenerateDataset(_) => JobKind::GenerateDataset,
            JobSpec::TrainCandidates(_) => JobKind::TrainCandidates,
            JobSpec::FitBehavior(_) => JobKind::FitBehavior,
            JobSpec::Wis(_) => JobKind::Wis,
            JobSpec::FitAmModels(_) => JobKind::FitAmModels,
            JobSpec::Am(_) => JobKind::Am,
            JobSpec::Fqe(_) => JobKind::Fqe,
            JobSpec::WdrFqe(_) => JobKind::WdrFqe,
            JobSpec::GroundTruth(_) => JobKind::GroundTruth,
            JobSpec::FqeRefit(_) => JobKind::FqeRefit,
        }
    }
}

/// Simulate a sepsis dataset and upload it as an artifact (canonical dataset JSON). The
/// coordinator simulates small `POST /v1/datasets/simulate` requests itself and plans this
/// kind, outside any study, for larger ones (see [`crate::simulations`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GenerateDatasetSpec {
    /// The simulation to run.
    pub simulate: SimulateRequest,
}

/// Train one FQI configuration on the training dataset and save the greedy policy of the Q
/// function after each iteration listed in `snapshots`. Candidate `candidates[i]` is the
/// snapshot after `snapshots[i]` iterations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TrainCandidatesSpec {
    /// Training dataset id.
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural FQI.
    pub approximator: Approximator,
    /// Hidden layers (neural only; 0 for tabular).
    pub layers: u32,
    /// Units per hidden layer (neural only; 0 for tabular).
    pub units: u32,
    /// Adam learning rate (neural only; 0 for tabular).
    pub learning_rate: f64,
    /// FQI iterations to run (at least the largest snapshot).
    pub iterations: u32,
    /// Iteration counts at which to save a policy, ascending.
    pub snapshots: Vec<u32>,
    /// Candidate index of each snapshot (same length as `snapshots`).
    pub candidates: Vec<u32>,
    /// Seed of every random choice in training.
    pub seed: u64,
    /// Fit settings of the Q-networks (neural only; the architecture is `layers × units`
    /// above, the auxiliary widths do not apply).
    #[serde(default)]
    pub networks: NetworkSettings,
}

/// Fit an auxiliary model on the validation dataset: π̂_b for `fit_behavior`, the dynamics
/// and reward models (p̂, r̂) for `fit_am_models`. One fit is shared by every candidate, and by
/// later studies on the same dataset and settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FitModelSpec {
    /// Validation dataset id.
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular counts or a neural network.
    pub approximator: Approximator,
    /// Seed of every random choice in fitting.
    pub seed: u64,
    /// Size and fit settings of the networks (neural only).
    #[serde(default)]
    pub networks: NetworkSettings,
    /// `fit_behavior` only: fit π̂_b (`fitted`), or check the dataset's logged propensities
    /// and write a `opesel.logged_behavior.v1` artifact that tells WIS and WDR to use them.
    #[serde(default)]
    pub behavior: BehaviorSource,
    /// `fit_behavior` with `behavior: logged` only: the behaviour policy's action table, used
    /// instead of the dataset's propensities (it becomes the behaviour model artifact).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub behavior_table: Option<ArtifactHash>,
}

/// Weighted importance sampling of every listed candidate (stage 1 when `stage1 = wis`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WisSpec {
    /// Validation dataset id.
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural behaviour model and candidates. Absent in specs planned before the
    /// field existed: the worker then reads it off the behaviour model's format.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub approximator: Option<Approximator>,
    /// The π̂_b artifact from `fit_behavior`.
    pub behavior_model: ArtifactHash,
    /// Softening of each greedy candidate: π̃(a|s) = 1 − ε on its action, ε/(n−1) elsewhere.
    pub epsilon: f64,
    /// The candidates to score.
    pub candidates: Vec<CandidatePolicy>,
    /// The paired bootstrap to run for the score's uncertainty (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<BootstrapSpec>,
}

/// Approximate-model rollouts of one candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AmSpec {
    /// Validation dataset id (its initial states start the rollouts).
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural models.
    pub approximator: Approximator,
    /// The (p̂, r̂) artifact from `fit_am_models`.
    pub am_model: ArtifactHash,
    /// Rollout length H.
    pub horizon: u32,
    /// The candidate.
    pub candidate: CandidatePolicy,
    /// The paired bootstrap to run for the score's uncertainty (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<BootstrapSpec>,
}

/// Fitted Q evaluation of one candidate on the validation data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FqeSpec {
    /// Validation dataset id.
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural Q.
    pub approximator: Approximator,
    /// FQE iterations H.
    pub horizon: u32,
    /// Seed of every random choice in fitting.
    pub seed: u64,
    /// The candidate.
    pub candidate: CandidatePolicy,
    /// Size and fit settings of the Q-network (neural only).
    #[serde(default)]
    pub networks: NetworkSettings,
    /// The paired bootstrap to run for the score's uncertainty (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<BootstrapSpec>,
}

/// FQE of one candidate fitted on one bootstrap resample of the validation episodes: the
/// episodes of replicate `replicate` of the study's paired bootstrap (drawn from `(seed,
/// replicate)` and the dataset's number of episodes, the resample every estimator's replicate
/// `replicate` uses), each copy a new episode. Its score is one replicate of FQE's refit
/// interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FqeRefitSpec {
    /// Validation dataset id (the resample is drawn from its episodes).
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural Q.
    pub approximator: Approximator,
    /// FQE iterations H.
    pub horizon: u32,
    /// The study's seed: of the resample and of every random choice in fitting.
    pub seed: u64,
    /// The bootstrap replicate whose resample this refit fits on (`0..fqe_refits`).
    pub replicate: u32,
    /// The candidate.
    pub candidate: CandidatePolicy,
    /// Size and fit settings of the Q-network (neural only).
    #[serde(default)]
    pub networks: NetworkSettings,
}

/// Weighted doubly robust estimate of one candidate with FQE's Q̂ as the control variate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WdrFqeSpec {
    /// Validation dataset id.
    pub dataset: ArtifactHash,
    /// Data convention.
    pub convention: Convention,
    /// Tabular or neural models.
    pub approximator: Approximator,
    /// The π̂_b artifact from `fit_behavior`.
    pub behavior_model: ArtifactHash,
    /// The Q̂ artifact of this candidate's `fqe` job.
    pub q_model: ArtifactHash,
    /// Softening of the greedy candidate (as in WIS).
    pub epsilon: f64,
    /// The candidate.
    pub candidate: CandidatePolicy,
    /// The paired bootstrap to run for the score's uncertainty (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<BootstrapSpec>,
}

/// Exact value of every listed candidate's (greedy) policy in the sepsis MDP, with the
/// dataset's γ. Planned only when both datasets come from the simulator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GroundTruthSpec {
    /// The validation dataset id (its γ and provenance define the MDP).
    pub dataset: ArtifactHash,
    /// Tabular or neural policies (how to read the policy artifacts).
    pub approximator: Approximator,
    /// The candidates to evaluate.
    pub candidates: Vec<CandidatePolicy>,
}

// ---------------------------------------------------------------------------------------------
// Job results

/// A policy written by a `train_candidates` job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TrainedPolicy {
    /// Candidate index (one of the spec's `candidates`).
    pub candidate: u32,
    /// The uploaded policy artifact.
    pub policy: ArtifactHash,
}

/// One candidate's estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CandidateScore {
    /// Candidate index.
    pub candidate: u32,
    /// The estimated value (higher is better); must be finite.
    pub score: f64,
    /// Its interval, standard error, paired replicates and diagnostics, when the job's spec
    /// asked for a bootstrap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<ScoreUncertainty>,
}

impl CandidateScore {
    /// A score without uncertainty.
    pub fn new(candidate: u32, score: f64) -> Self {
        CandidateScore {
            candidate,
            score,
            uncertainty: None,
        }
    }
}

/// Why a candidate's estimate could not be computed (no validation episode supports it, the
/// estimator diverged to a non-finite value, …). Such a candidate is completed, not failed:
/// it is left out of the gate and of the selection, and the report lists it with the reason.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UndefinedEstimate {
    /// The reason in one sentence (1–1000 characters).
    pub reason: String,
}

impl UndefinedEstimate {
    /// The longest reason a coordinator stores.
    pub const MAX_REASON_CHARS: usize = 1000;

    /// An undefined estimate for `reason`.
    pub fn new(reason: impl Into<String>) -> Self {
        UndefinedEstimate {
            reason: reason.into(),
        }
    }
}

/// A candidate of a `wis` job whose estimate is undefined.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UndefinedScore {
    /// Candidate index.
    pub candidate: u32,
    /// Why it has no estimate.
    pub undefined: UndefinedEstimate,
}

/// What a job produced, one variant per [`JobKind`] (tagged by `"kind"`, which must match
/// the job's kind).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobResult {
    /// The dataset was uploaded as an artifact.
    GenerateDataset {
        /// Its id (hash of the canonical JSON).
        dataset: ArtifactHash,
        /// Its summary, computed by the worker: the coordinator registers the dataset from
        /// it (checking the artifact's size) without reading the file. Required for a
        /// simulation's job; absent from results of workers that predate it.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        summary: Option<crate::simulations::DatasetSummary>,
    },
    /// One policy per snapshot, in the spec's order.
    TrainCandidates {
        /// The policies.
        policies: Vec<TrainedPolicy>,
    },
    /// The fitted π̂_b.
    FitBehavior {
        /// The model artifact.
        model: ArtifactHash,
    },
    /// Scores of every candidate of the spec.
    Wis {
        /// One per spec candidate whose estimate is defined.
        scores: Vec<CandidateScore>,
        /// The spec candidates whose estimate is undefined (each spec candidate is in exactly
        /// one of `scores` and `undefined`).
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        undefined: Vec<UndefinedScore>,
    },
    /// The fitted (p̂, r̂).
    FitAmModels {
        /// The model artifact.
        model: ArtifactHash,
    },
    /// The AM estimate of the spec's candidate.
    Am {
        /// Estimated value; absent when `undefined` says why there is none.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        score: Option<f64>,
        /// Its interval, standard error, paired replicates and diagnostics, when the job's spec
        /// asked for a bootstrap.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        uncertainty: Option<ScoreUncertainty>,
        /// Why the estimate could not be computed (then `score` is absent).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        undefined: Option<UndefinedEstimate>,
    },
    /// The FQE estimate and its Q̂ (reused by `wdr_fqe`).
    Fqe {
        /// Estimated value; absent when `undefined` says why there is none.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        score: Option<f64>,
        /// The fitted Q̂ artifact.
        q_model: ArtifactHash,
        /// Its interval, standard error, paired replicates and diagnostics, when the job's spec
        /// asked for a bootstrap.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        uncertainty: Option<ScoreUncertainty>,
        /// Why the estimate could not be computed (then `score` is absent).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        undefined: Option<UndefinedEstimate>,
    },
    /// The WDR-FQE estimate of the spec's candidate.
    WdrFqe {
        /// Estimated value; absent when `undefined` says why there is none.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        score: Option<f64>,
        /// Its interval, standard error, paired replicates and diagnostics, when the job's spec
        /// asked for a bootstrap.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        uncertainty: Option<ScoreUncertainty>,
        /// Why the estimate could not be computed (then `score` is absent).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        undefined: Option<UndefinedEstimate>,
    },
    /// The exact value of every candidate of the spec.
    GroundTruth {
        /// One per spec candidate (`score` = the true value).
        values: Vec<CandidateScore>,
    },
    /// The FQE estimate on the spec's resample.
    FqeRefit {
        /// The spec's replicate.
        replicate: u32,
        /// Estimated value on the resample; must be finite.
        score: f64,
    },
}

impl JobResult {
    /// The kind of job that produces this result.
    pub fn kind(&self) -> JobKind {
        match self {
            JobResult::GenerateDataset { .. } => JobKind::GenerateDataset,
            JobResult::TrainCandidates { .. } => JobKind::TrainCandidates,
            JobResult::FitBehavior { .. } => JobKind::FitBehavior,
            JobResult::Wis { .. } => JobKind::Wis,
            JobResult::FitAmModels { .. } => JobKind::FitAmModels,
            JobResult::Am { .. } => JobKind::Am,
            JobResult::Fqe { .. } => JobKind::Fqe,
            JobResult::WdrFqe { .. } => JobKind::WdrFqe,
            JobResult::GroundTruth { .. } => JobKind::GroundTruth,
            JobResult::FqeRefit { .. } => JobKind::FqeRefit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_and_states_round_trip_by_name() {
        for k in JobKind::ALL {
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.as_str()));
            assert_eq!(k.as_str().parse::<JobKind>().unwrap(), k);
        }
        for s in JobState::ALL {
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{s}\""));
            assert_eq!(s.as_str().parse::<JobState>().unwrap(), s);
        }
    }

    #[test]
    fn spec_and_result_are_tagged_by_kind() {
        let h = ArtifactHash::parse(&"0".repeat(64)).unwrap();
        let spec = JobSpec::Fqe(FqeSpec {
            dataset: h.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            horizon: 20,
            seed: 0,
            candidate: CandidatePolicy {
                candidate: 3,
                policy: h.clone(),
            },
            networks: NetworkSettings::default(),
            uncertainty: None,
        });
        let v = serde_json::to_value(&spec).unwrap();
        assert_eq!(v["kind"], "fqe");
        assert_eq!(v["candidate"]["candidate"], 3);
        let back: JobSpec = serde_json::from_value(v).unwrap();
        assert_eq!(back, spec);
        assert_eq!(back.kind(), JobKind::Fqe);

        let r: JobResult =
            serde_json::from_str(&format!(r#"{{"kind":"fqe","score":0.5,"q_model":"{h}"}}"#))
                .unwrap();
        assert_eq!(r.kind(), JobKind::Fqe);
    }
}
