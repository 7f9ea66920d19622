//! The job kinds, each dispatched to its `ope` kernel.
//!
//! [`OpeRunner`] is the production [`JobRunner`]. A kind whose kernel this build does not
//! have fails with the non-retryable [`JobError::Unsupported`]: never a made-up result.

use opesel_protocol::jobs::JobSpec;
use opesel_protocol::studies::BehaviorSource;
use opesel_protocol::Approximator;

use crate::runner::{JobInputs, JobOutput, JobRunner};
use crate::{CancelFlag, JobError};

mod common;
mod generate;
mod ground_truth;
mod neural;
mod tabular;
mod uncertainty;

pub use neural::fqi_run;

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
        use Approximator::{Neural, Tabular};
        // A WIS spec planned before it named its approximator: the behaviour model's format
        // says which one the study uses (one approximator per study).
        match spec {
            JobSpec::GenerateDataset(s) => generate::run(s),
            JobSpec::GroundTruth(s) => ground_truth::run(s, inputs, cancel),
            JobSpec::TrainCandidates(s) => match s.approximator {
                Tabular => tabular::train_candidates(s, inputs, cancel),
                Neural => neural::train_candidates(s, inputs, cancel),
            },
            JobSpec::FitBehavior(s) if s.behavior == BehaviorSource::Logged => {
                common::logged_behavior(s, inputs)
            }
            JobSpec::FitBehavior(s) => match s.approximator {
                Tabular => tabular::fit_behavior(s, inputs),
                Neural => neural::fit_behavior(s, inputs, cancel),
            },
            JobSpec::FitAmModels(s) => match s.approximator {
                Tabular => tabular::fit_am_models(s, inputs),
                Neural => neural::fit_am_models(s, inputs, cancel),
            },
            JobSpec::Am(s) => match s.approximator {
                Tabular => tabular::am(s, inputs),
                Neural => neural::am(s, inputs),
            },
            JobSpec::Fqe(s) => match s.approximator {
                Tabular => tabular::fqe_one(s, inputs),
                Neural => neural::fqe_one(s, inputs, cancel),
            },
            JobSpec::FqeRefit(s) => match s.approximator {
                Tabular => tabular::fqe_refit(s, inputs),
                Neural => neural::fqe_refit(s, inputs, cancel),
            },
            JobSpec::WdrFqe(s) => match s.approximator {
                Tabular => tabular::wdr_fqe(s, inputs),
                Neural => neural::wdr_fqe(s, inputs),
            },
            JobSpec::Wis(s) => match s.approximator.map_or_else(
                || common::behavior_approximator(inputs, &s.behavior_model),
                Ok,
            )? {
                Tabular => tabular::wis_all(s, inputs, cancel),
                Neural => neural::wis_all(s, inputs, cancel),
            },
        }
    }
}

#[cfg(test)]
mod tests;
