//! The job kinds, each dispatched to its `ope` kernel.
//!
//! [`OpeRunner`] is the production [`JobRunner`]. A kind whose kernel this build does not
//! have fails with the non-retryable [`JobError::Unsupported`]: never a made-up result.

use opesel_protocol::jobs::JobSpec;

use crate::runner::{JobInputs, JobOutput, JobRunner};
use crate::{CancelFlag, JobError};

mod common;
mod ground_truth;

/// Runs every job kind on the `ope` kernels.
#[derive(Debug, Default, Clone)]
pub struct OpeRunner {
    _private: (),
}

impl OpeRunner {
    /// The runner (stateless: every input comes with the job).
    pub fn new() -> Self {
        Self::default()
    }
}

impl JobRunner for OpeRunner {
    fn run(
        &self,
        spec: &JobSpec,
        inputs: &JobInputs,
        cancel: &CancelFlag,
    ) -> Result<JobOutput, JobError> {
        cancel.check()?;
        match spec {
            JobSpec::GroundTruth(s) => ground_truth::run(s, inputs, cancel),
            JobSpec::GenerateDataset(_)
            | JobSpec::TrainCandidates(_)
            | JobSpec::FitBehavior(_)
            | JobSpec::Wis(_)
            | JobSpec::FitAmModels(_)
            | JobSpec::Am(_)
            | JobSpec::Fqe(_)
            | JobSpec::WdrFqe(_) => Err(JobError::Unsupported(spec.kind().to_string())),
        }
    }
}
