//! Read-only views for people watching the service (the coordinator's dashboard draws them):
//! a dataset's statistics, the workers seen recently and what they run, and a study's figures
//! as SVG. Nothing here is needed to run a study.

use serde::{Deserialize, Serialize};

use crate::ids::{JobId, StudyId};
use crate::jobs::JobKind;

/// `GET /v1/datasets/{id}/stats`: what a dataset holds, computed from its stored bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DatasetStats {
    /// Episodes.
    pub episodes: u64,
    /// Steps over all episodes (exit steps included).
    pub steps: u64,
    /// Episodes that reached a terminal state (the rest were truncated).
    pub terminated: u64,
    /// Shortest episode, in steps.
    pub min_length: u64,
    /// Longest episode, in steps.
    pub max_length: u64,
    /// Mean episode length, in steps.
    pub mean_length: f64,
    /// Episode lengths: one bin per length when they span at most 40 values, else 20 equal
    /// bins; ascending, every bin present (empty ones with count 0).
    pub length_histogram: Vec<HistogramBin>,
    /// How often each action was taken, indexed by action (`n_actions` entries; exit steps
    /// carry no action and are not counted).
    pub action_counts: Vec<u64>,
    /// Per-step rewards.
    pub step_reward: RewardSummary,
    /// Undiscounted return of each episode (sum of its rewards).
    pub episode_return: RewardSummary,
}

/// One histogram bin: the values in `[lo, hi]` (inclusive integers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HistogramBin {
    /// Smallest value of the bin.
    pub lo: u64,
    /// Largest value of the bin.
    pub hi: u64,
    /// How many fell in it.
    pub count: u64,
}

/// Summary statistics of a set of rewards or returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RewardSummary {
    /// How many values.
    pub count: u64,
    /// Their mean (0 when there are none).
    pub mean: f64,
    /// Their smallest (0 when there are none).
    pub min: f64,
    /// Their largest (0 when there are none).
    pub max: f64,
    /// How many were positive.
    pub positive: u64,
    /// How many were negative.
    pub negative: u64,
}

/// `GET /v1/workers`: the workers seen recently, most recently seen first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WorkerList {
    /// The window looked at: workers seen since this time (Unix ms).
    pub since: i64,
    /// The workers.
    pub workers: Vec<WorkerView>,
}

/// One worker, as the coordinator knows it from its leases and finished attempts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WorkerView {
    /// The id the worker claims with.
    pub worker_id: String,
    /// Last time it was heard from (a claim, a heartbeat or a finished attempt; Unix ms).
    pub last_seen_at: i64,
    /// Last heartbeat (or claim) of a lease it holds now, if it holds one.
    pub last_heartbeat_at: Option<i64>,
    /// The jobs it holds leases on now.
    pub running: Vec<RunningJob>,
    /// Attempts it completed in the window.
    pub attempts_completed: u32,
    /// Attempts that failed or expired in the window.
    pub attempts_failed: u32,
    /// Thread CPU-seconds of the attempts it finished in the window.
    pub cpu_seconds: f64,
}

/// A job a worker holds a lease on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RunningJob {
    /// The job.
    pub job_id: JobId,
    /// Its kind.
    pub kind: JobKind,
    /// Its study (None for jobs shared by studies).
    pub study_id: Option<StudyId>,
    /// The candidate, for per-candidate jobs.
    pub candidate: Option<u32>,
    /// The attempt being run.
    pub attempt: u32,
    /// When this attempt was leased (Unix ms).
    pub claimed_at: Option<i64>,
    /// Last heartbeat, or the claim if none yet (Unix ms).
    pub last_heartbeat_at: i64,
    /// When the lease expires unless renewed (Unix ms).
    pub lease_expires_at: Option<i64>,
}

/// `GET /v1/studies/{id}/figures`: the report's figures, the same the CLI writes to files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StudyFigures {
    /// The figures there is data for (none before ground truth or stage 2).
    pub figures: Vec<Figure>,
}

/// One figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Figure {
    /// The CLI's file name for it, e.g. `scores_vs_truth.svg`.
    pub name: String,
    /// What it shows, in words.
    pub title: String,
    /// The SVG document.
    pub svg: String,
}
