//! Simulations run as jobs: what `POST /v1/datasets/simulate` answers (202) for a request too
//! large to simulate inside the coordinator, and what `GET /v1/simulations/{id}` reads.
//!
//! A small request is simulated at once and answered with its dataset (201); a larger one is
//! planned as a `generate_dataset` job that a worker runs, so the worker, not the
//! coordinator, holds the episodes in memory. The simulation is named by the SHA-256 of its
//! canonical request, so the same request always names the same simulation and, once done,
//! the same dataset.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::datasets::{DatasetInfo, SimulateRequest};
use crate::ids::{ArtifactHash, InvalidHash, JobId};

/// A simulation: lowercase hex SHA-256 of its canonical request JSON (64 characters).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(transparent)]
pub struct SimulationId(pub ArtifactHash);

impl fmt::Display for SimulationId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl FromStr for SimulationId {
    type Err = InvalidHash;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ArtifactHash::parse(s).map(SimulationId)
    }
}

/// Where a simulation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SimulationState {
    /// Waiting for a worker (also between retries of a failed attempt).
    Pending,
    /// A worker is simulating it.
    Running,
    /// The dataset is stored (`dataset` holds its summary).
    Done,
    /// It will not finish (`error` says why); posting the same request again runs it anew.
    Failed,
}

impl SimulationState {
    /// Whether the state is final (done or failed).
    pub fn is_terminal(self) -> bool {
        matches!(self, SimulationState::Done | SimulationState::Failed)
    }
}

/// `POST /v1/datasets/simulate` (202) and `GET /v1/simulations/{id}`: a simulation run as a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Simulation {
    /// Its id (SHA-256 of the canonical request).
    pub id: SimulationId,
    /// Where it is.
    pub state: SimulationState,
    /// What was asked for, in canonical form (defaults filled in).
    pub request: SimulateRequest,
    /// The `generate_dataset` job running it (its latest, when a failed one was posted again).
    pub job_id: JobId,
    /// The stored dataset, once done.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<DatasetInfo>,
    /// Why it failed (when failed), or why its last attempt failed (when pending a retry).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// When it was first asked for (Unix ms).
    pub created_at: i64,
    /// False when the same request had already been asked for (posting is idempotent).
    pub created: bool,
}

/// What a `generate_dataset` worker reports of the dataset it uploaded, so the coordinator
/// registers it without reading the file back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct DatasetSummary {
    /// Number of episodes.
    pub episodes: u64,
    /// Total number of steps over all episodes.
    pub steps: u64,
    /// Length of each feature vector.
    pub feature_dim: u32,
    /// Number of actions.
    pub n_actions: u32,
    /// Number of discrete states, when steps carry a state index.
    #[serde(default)]
    pub n_states: Option<u32>,
    /// Discount factor.
    pub gamma: f64,
    /// Size of the canonical JSON in bytes (the uploaded artifact's size).
    pub bytes: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_canonical_hashes_and_states_snake_case() {
        let id: SimulationId = "ab".repeat(32).parse().unwrap();
        assert_eq!(
            serde_json::to_string(&id).unwrap(),
            format!("\"{}\"", "ab".repeat(32))
        );
        assert!("AB".repeat(32).parse::<SimulationId>().is_err());
        assert_eq!(
            serde_json::to_string(&SimulationState::Done).unwrap(),
            "\"done\""
        );
        assert!(SimulationState::Failed.is_terminal() && !SimulationState::Running.is_terminal());
    }
}
