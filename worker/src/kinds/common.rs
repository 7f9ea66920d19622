//! Helpers shared by the job kinds: decoding datasets and policies from the fetched inputs.

use std::sync::Arc;

use ope::dataset::Dataset;
use opesel_protocol::jobs::{CandidatePolicy, FitModelSpec, JobResult, UndefinedEstimate};
use opesel_protocol::{Approximator, ArtifactHash};

use crate::artifacts::{LoggedBehaviorArtifact, Policy};
use crate::runner::{JobInputs, JobOutput, OutputArtifacts};
use crate::JobError;

/// The parsed, validated dataset artifact `hash` (parsed once per worker: see
/// [`crate::datasets`]).
pub(crate) fn dataset(inputs: &JobInputs, hash: &ArtifactHash) -> Result<Arc<Dataset>, JobError> {
    inputs.dataset(hash)
}

/// The validation dataset of a refit job resampled as its spec says: the episodes of the study
/// bootstrap's replicate `replicate` (drawn from the study's seed and the dataset's number of
/// episodes, as every estimator's replicate is), each copy a new episode.
pub(crate) fn refit_dataset(
    inputs: &JobInputs,
    spec: &opesel_protocol::jobs::FqeRefitSpec,
) -> Result<Dataset, JobError> {
    let dataset = dataset(inputs, &spec.dataset)?;
    let counts = ope::uncertainty::Resamples::replicate(
        dataset.episodes.len(),
        spec.seed,
        u64::from(spec.replicate),
    );
    Ok(ope::uncertainty::resample_dataset(&dataset, &counts))
}

/// Decodes a candidate's policy so that it fits `data`.
pub(crate) fn policy(
    inputs: &JobInputs,
    candidate: &CandidatePolicy,
    approximator: Approximator,
    data: &Dataset,
) -> Result<Policy, JobError> {
    Policy::decode_for(approximator, inputs.bytes(&candidate.policy)?, data).map_err(|e| match e {
        JobError::InvalidInput(m) => {
            JobError::InvalidInput(format!("candidate {}: {m}", candidate.candidate))
        }
        other => other,
    })
}

/// Checks a `train_candidates` snapshot list: one candidate per snapshot, ascending, within
/// the iterations run.
pub(crate) fn check_snapshots(
    snapshots: &[u32],
    candidates: &[u32],
    iterations: u32,
) -> Result<(), JobError> {
    if snapshots.len() != candidates.len() {
        return Err(JobError::InvalidInput(format!(
            "{} snapshots but {} candidate indices",
            snapshots.len(),
            candidates.len()
        )));
    }
    if snapshots.windows(2).any(|w| w[0] >= w[1]) {
        return Err(JobError::InvalidInput(
            "snapshots must be strictly ascending".into(),
        ));
    }
    if let Some(&last) = snapshots.last() {
        if last > iterations {
            return Err(JobError::InvalidInput(format!(
                "snapshot {last} lies beyond the {iterations} iterations"
            )));
        }
    }
    Ok(())
}

/// Checks a softening ε.
pub(crate) fn check_epsilon(epsilon: f64) -> Result<(), JobError> {
    if (0.0..=1.0).contains(&epsilon) {
        Ok(())
    } else {
        Err(JobError::InvalidInput(format!(
            "epsilon {epsilon} must be in [0, 1]"
        )))
    }
}

/// Which approximator fitted the behaviour model `hash`: `ope::nn` bytes are neural, the
/// tabular JSON artifact is tabular.
pub(crate) fn behavior_approximator(
    inputs: &JobInputs,
    hash: &ArtifactHash,
) -> Result<Approximator, JobError> {
    let bytes = inputs.bytes(hash)?;
    if bytes.starts_with(b"OPNN") {
        Ok(Approximator::Neural)
    } else if bytes.starts_with(b"{") {
        Ok(Approximator::Tabular)
    } else {
        Err(JobError::InvalidInput(format!(
            "behaviour model {hash} is neither a neural network nor a tabular model"
        )))
    }
}

/// `fit_behavior` of a `behavior: logged` study: checks that every step with an action of
/// the dataset carries a logged propensity and writes the [`LoggedBehaviorArtifact`].
pub(crate) fn logged_behavior(
    spec: &FitModelSpec,
    inputs: &JobInputs,
) -> Result<JobOutput, JobError> {
    let data = dataset(inputs, &spec.dataset)?;
    if let Some(t) = &spec.behavior_table {
        // The table itself is the behaviour model WIS and WDR read.
        let table =
            ope::policy::ActionTable::behaviour_of(inputs.bytes(t)?, &data).map_err(|m| {
                JobError::InvalidInput(format!(
                    "behaviour table {t} for dataset {}{m}",
                    spec.dataset
                ))
            })?;
        let mut artifacts = OutputArtifacts::new();
        let model = artifacts.add(table.to_bytes());
        return Ok(JobOutput {
            result: JobResult::FitBehavior { model },
            artifacts,
        });
    }
    data.transition_propensities().map_err(|e| {
        JobError::InvalidInput(format!(
            "dataset {}: {}: {e}",
            spec.dataset,
            e.field().unwrap_or_default()
        ))
    })?;
    let mut artifacts = OutputArtifacts::new();
    let model = artifacts.add_json(&LoggedBehaviorArtifact::new(spec.dataset.clone()))?;
    Ok(JobOutput {
        result: JobResult::FitBehavior { model },
        artifacts,
    })
}

/// An estimate that cannot be computed, as the worker reports it (the reason in one sentence,
/// cut to what the coordinator stores).
pub(crate) fn undefined(u: &ope::undefined::Undefined) -> UndefinedEstimate {
    let reason: String = u
        .to_string()
        .chars()
        .take(UndefinedEstimate::MAX_REASON_CHARS)
        .collect();
    UndefinedEstimate::new(reason)
}
