//! How values are stored, for every backend: JSON columns (serde_json of the protocol types)
//! and the names of states, stages and estimators. Decoding failures are
//! [`StoreError::Corrupt`]: stored data, never input.

use std::str::FromStr;

use opesel_protocol::jobs::JobState;
use opesel_protocol::studies::{Estimator, Stage, StudyState};
use opesel_protocol::{ArtifactHash, StudyId};

use super::{StoreError, StoreResult};

/// Parses stored JSON.
pub fn from_json<T: serde::de::DeserializeOwned>(what: &str, s: &str) -> StoreResult<T> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}

/// Serializes for storage (cannot fail for our types; mapped to Corrupt just in case).
pub fn to_json<T: serde::Serialize>(v: &T) -> StoreResult<String> {
    serde_json::to_string(v).map_err(|e| StoreError::Corrupt(format!("serialize: {e}")))
}

/// A stored job state.
pub fn parse_state(s: &str) -> StoreResult<JobState> {
    JobState::from_str(s).map_err(StoreError::Corrupt)
}

/// A stored artifact hash.
pub fn parse_hash(s: &str) -> StoreResult<ArtifactHash> {
    ArtifactHash::parse(s).map_err(|e| StoreError::Corrupt(e.to_string()))
}

/// A stored study id.
pub fn parse_study_id(s: &Option<String>) -> StoreResult<Option<StudyId>> {
    s.as_deref()
        .map(|s| {
            s.parse()
                .map_err(|e| StoreError::Corrupt(format!("study id: {e}")))
        })
        .transpose()
}

/// The stored name of a stage.
pub fn stage_str(s: Stage) -> &'static str {
    match s {
        Stage::Train => "train",
        Stage::Aux => "aux",
        Stage::Stage1 => "stage1",
        Stage::Stage2 => "stage2",
        Stage::Extra => "extra",
        Stage::Truth => "truth",
    }
}

/// A stored stage.
pub fn parse_stage(s: &str) -> StoreResult<Stage> {
    Ok(match s {
        "train" => Stage::Train,
        "aux" => Stage::Aux,
        "stage1" => Stage::Stage1,
        "stage2" => Stage::Stage2,
        "extra" => Stage::Extra,
        "truth" => Stage::Truth,
        other => return Err(StoreError::Corrupt(format!("unknown stage {other:?}"))),
    })
}

/// A stored estimator.
pub fn parse_estimator(s: &str) -> StoreResult<Estimator> {
    Ok(match s {
        "wis" => Estimator::Wis,
        "am" => Estimator::Am,
        "fqe" => Estimator::Fqe,
        "wdr_fqe" => Estimator::WdrFqe,
        other => return Err(StoreError::Corrupt(format!("unknown estimator {other:?}"))),
    })
}

/// The stored name of a study state.
pub fn study_state_str(s: StudyState) -> &'static str {
    match s {
        StudyState::Running => "running",
        StudyState::Completed => "completed",
        StudyState::Failed => "failed",
        StudyState::Cancelled => "cancelled",
    }
}

/// A stored study state.
pub fn parse_study_state(s: &str) -> StoreResult<StudyState> {
    Ok(match s {
        "running" => StudyState::Running,
        "completed" => StudyState::Completed,
        "failed" => StudyState::Failed,
        "cancelled" => StudyState::Cancelled,
        other => {
            return Err(StoreError::Corrupt(format!(
                "unknown study state {other:?}"
            )))
        }
    })
}

/// A stored refit result as `(candidate, replicate, score)`: the row of a completed
/// `fqe_refit` job (its candidate and its result JSON), as the gate's choice and the report
/// both read it.
pub fn refit_score(candidate: Option<u32>, result: &str) -> StoreResult<(u32, u32, f64)> {
    use opesel_protocol::jobs::JobResult;
    let c = candidate.ok_or_else(|| StoreError::Corrupt("a refit job without candidate".into()))?;
    match from_json("refit result", result)? {
        JobResult::FqeRefit { replicate, score } => Ok((c, replicate, score)),
        other => Err(StoreError::Corrupt(format!(
            "a refit job holds a {} result",
            other.kind()
        ))),
    }
}
