//! Helpers shared by the job kinds: decoding datasets and policies from the fetched inputs.

use ope::dataset::Dataset;
use opesel_protocol::jobs::CandidatePolicy;
use opesel_protocol::{Approximator, ArtifactHash};

use crate::artifacts::Policy;
use crate::runner::JobInputs;
use crate::JobError;

/// Parses and validates the dataset artifact `hash`.
pub(crate) fn dataset(inputs: &JobInputs, hash: &ArtifactHash) -> Result<Dataset, JobError> {
    Dataset::from_json_slice(inputs.bytes(hash)?)
        .map_err(|e| JobError::InvalidInput(format!("dataset {hash}: {e}")))
}

/// Decodes a candidate's policy so that it fits `data`.
pub(crate) fn policy(
    inputs: &JobInputs,
    candidate: &CandidatePolicy,
    approximator: Approximator,
    data: &Dataset,
) -> Result<Policy, JobError> {
    Policy::decode(
        approximator,
        inputs.bytes(&candidate.policy)?,
        data.n_actions,
        data.feature_dim,
        data.n_states,
    )
    .map_err(|e| match e {
        JobError::InvalidInput(m) => {
            JobError::InvalidInput(format!("candidate {}: {m}", candidate.candidate))
        }
        other => other,
    })
}
