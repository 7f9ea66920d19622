//! The uncertainty every estimator job attaches to its scores when its spec asks for a
//! bootstrap: the paired resamples of the validation episodes, the interval and standard error
//! of the replicates, and the weight diagnostics of importance-weighted estimates.

use ope::uncertainty::{self as unc, Resamples};
use opesel_protocol::uncertainty::{
    BootstrapSpec, ScoreUncertainty, UncertaintyMethod, WeightDiagnostics,
};

use crate::JobError;

/// A checked bootstrap request with its resamples of `n` episodes drawn once per job and
/// shared by every candidate of the job.
pub(crate) struct Bootstrap {
    spec: BootstrapSpec,
    resamples: Resamples,
}

impl Bootstrap {
    /// The job's bootstrap over `n` episodes, or `None` when the spec asks for none.
    pub(crate) fn new(spec: Option<&BootstrapSpec>, n: usize) -> Result<Option<Self>, JobError> {
        let Some(spec) = spec else { return Ok(None) };
        spec.validate()
            .map_err(|e| JobError::InvalidInput(format!("uncertainty.{e}")))?;
        Ok(Some(Bootstrap {
            resamples: Resamples::new(n, spec.replicates as usize, spec.seed),
            spec: spec.clone(),
        }))
    }

    /// The uncertainty of a score from its replicates.
    pub(crate) fn summarize(
        &self,
        method: UncertaintyMethod,
        replicates: Vec<f64>,
        diagnostics: Option<WeightDiagnostics>,
    ) -> Result<ScoreUncertainty, JobError> {
        let i = unc::summarize(&replicates, self.spec.level).ok_or_else(|| {
            JobError::InvalidInput("the bootstrap gave a non-finite replicate".into())
        })?;
        Ok(ScoreUncertainty {
            method,
            level: self.spec.level,
            lower: i.lower,
            upper: i.upper,
            se: i.se,
            replicates,
            diagnostics,
        })
    }

    /// WIS's uncertainty from its per-episode weights and returns and the behaviour
    /// probabilities of the candidate's actions; an undefined replicate (all weights zero) is
    /// scored `undefined`, as the point estimate would be.
    pub(crate) fn wis(
        &self,
        weights: &[f64],
        returns: &[f64],
        candidate_probs: impl IntoIterator<Item = f64>,
        undefined: f64,
    ) -> Result<ScoreUncertainty, JobError> {
        let reps = unc::wis_replicates(weights, returns, &self.resamples, undefined);
        let diagnostics = self.diagnostics(weights, candidate_probs);
        self.summarize(UncertaintyMethod::EpisodeBootstrap, reps, Some(diagnostics))
    }

    /// The weight diagnostics of per-episode `weights` and the support of the candidate.
    fn diagnostics(
        &self,
        weights: &[f64],
        candidate_probs: impl IntoIterator<Item = f64>,
    ) -> WeightDiagnostics {
        let d = unc::weight_diagnostics(weights);
        WeightDiagnostics {
            episodes: d.episodes as u32,
            ess: d.ess,
            ess_fraction: d.ess_fraction,
            nonzero_episodes: d.nonzero_episodes as u32,
            max_weight_share: d.max_weight_share,
            support: unc::support(candidate_probs, self.spec.tau),
            tau: self.spec.tau,
        }
    }

    /// The initial-state bootstrap of a mean over per-episode initial-state values (FQE, AM).
    pub(crate) fn initial_states(&self, values: &[f64]) -> Result<ScoreUncertainty, JobError> {
        if values.len() != self.resamples.n() {
            return Err(JobError::Internal(format!(
                "{} initial-state values for {} episodes",
                values.len(),
                self.resamples.n()
            )));
        }
        let reps = unc::mean_replicates(values, &self.resamples);
        self.summarize(UncertaintyMethod::InitialStateBootstrap, reps, None)
    }

    /// WDR's episode bootstrap from its per-slot terms, with the diagnostics of the episodes'
    /// full importance weights.
    pub(crate) fn wdr(
        &self,
        terms: &unc::WdrTerms,
        candidate_probs: impl IntoIterator<Item = f64>,
    ) -> Result<ScoreUncertainty, JobError> {
        if terms.n != self.resamples.n() {
            return Err(JobError::Internal(format!(
                "WDR terms of {} episodes for {} resampled",
                terms.n,
                self.resamples.n()
            )));
        }
        let reps = terms.replicates(&self.resamples);
        let h = terms.horizon;
        let weights: Vec<f64> = (0..terms.n)
            .map(|j| {
                if h == 0 {
                    1.0
                } else {
                    terms.cum[j * h + h - 1]
                }
            })
            .collect();
        let diagnostics = self.diagnostics(&weights, candidate_probs);
        self.summarize(UncertaintyMethod::EpisodeBootstrap, reps, Some(diagnostics))
    }
}
