//! The function-approximation path of the sepsis benchmark (spec §3.1 and the "Neural"
//! paragraphs of §4): neural FQI and its candidate grid, the behaviour model and WIS, AM, FQE,
//! WDR-FQE and the FQI-value and RMS-TDE baselines, all over [`Transitions`] and under either
//! [`Convention`].
//!
//! Every network is an [`crate::nn::Mlp`] fitted with the common settings
//! ([`crate::nn::FitConfig`]): batch 64, up to 100 epochs, the last 10 % of rows held out for
//! early stopping with patience 10, TF 2.4 restore-on-stop. Each fit starts from the same
//! Glorot initialisation (the reference reset its TF seed to 0 before building every network)
//! and its own shuffle stream.
//!
//! Candidate-independent work is done once per dataset and shared: the behaviour model, AM's
//! models and FQE's iteration-0 network (a fit to zeros, identical for every candidate).
//!
//! Speed-ups that keep the objective are options ([`Speedups`]):
//! - `distinct_rows`: predictions on successor features are computed once per distinct
//!   feature vector ([`Transitions::distinct_successors`]) and gathered (identical numbers,
//!   fewer forward passes);
//! - `merge_rows`: identical `(x, a)` rows ([`Transitions::group_state_actions`]) are merged
//!   into one row weighted by its count with
//!   the mean target (the MSE is unchanged up to a constant; the minibatch dynamics change,
//!   so its effect on rankings is measured, not assumed);
//! - `warm_start`: each iteration starts from the previous iteration's network.

mod am;
pub mod calibration;
pub mod experiment;
mod fqe;
mod fqi;
mod rows;
mod truth;
mod wis;

pub use am::{
    am_score, am_values, am_values_sampled, am_values_with, fit_am, AmModels, AM_SAMPLED_ROLLOUTS,
};
pub use fqe::{
    fqe, fqe_of, initial_state_values, rms_tde, state_value_score, wdr, wdr_stochastic, wdr_terms,
    FqeConfig, FqeResult, FqeShared, PolicyRows,
};
pub use fqi::{fqi, CandidateSpec, FqiConfig, FqiRun, PAPER_GRID_ITERATIONS, PAPER_SNAPSHOTS};
pub use rows::{greedy_actions, EpisodeSlots, Slot};
pub use truth::{sepsis_feature_rows, sepsis_greedy_policy, sepsis_true_value};
pub use wis::{
    candidate_behaviour_probs, fit_behaviour, logged_behaviour_probs, softened_prob, wis,
    wis_episode_terms, wis_stochastic, BehaviourModel, WisEstimate,
};

use crate::dataset::Transitions;
use crate::nn::{FitConfig, FitError};

/// Structure-exploiting speed-ups (see the module docs). All off means plain per-row work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Speedups {
    /// Predict once per distinct feature vector.
    pub distinct_rows: bool,
    /// Fit on merged, count-weighted `(x, a)` rows.
    pub merge_rows: bool,
    /// Start each FQI/FQE iteration's network from the previous iteration's weights instead
    /// of a fresh initialisation (changes the optimisation path, so it is measured).
    pub warm_start: bool,
}

impl Speedups {
    /// Every exact speed-up on, the approximate ones off.
    pub fn exact() -> Self {
        Speedups {
            distinct_rows: true,
            merge_rows: false,
            warm_start: false,
        }
    }
}

/// Settings shared by every network fit of an estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct NetSettings {
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Fit settings (learning rate, epochs, early stopping…).
    pub fit: FitConfig,
    /// Seed of the Glorot initialisation (the same for every fit, like the reference's TF seed 0).
    pub init_seed: u64,
}

impl NetSettings {
    /// One hidden layer of `units`, Adam with `learning_rate`, the common fit settings.
    pub fn one_layer(units: usize, learning_rate: f64) -> Self {
        NetSettings {
            hidden: vec![units],
            fit: FitConfig {
                learning_rate,
                ..FitConfig::default()
            },
            init_seed: 0,
        }
    }
}

/// Errors of the neural estimators: bad inputs, or a fit cancelled by its caller.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NeuralError {
    /// The transitions are empty or inconsistent.
    #[error("invalid transitions: {0}")]
    Transitions(String),
    /// A per-row or per-episode input has the wrong length.
    #[error("{what} has {got} entries, expected {expected}")]
    Length {
        /// Which input.
        what: &'static str,
        /// Entries supplied.
        got: usize,
        /// Entries expected.
        expected: usize,
    },
    /// A network fit rejected its inputs.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// An estimator setting is unusable.
    #[error("invalid setting: {0}")]
    Config(&'static str),
}

impl NeuralError {
    /// True when a fit stopped because its [`crate::nn::CancelToken`] was set (the caller
    /// asked for it; not a fault of the inputs).
    pub fn is_cancelled(&self) -> bool {
        matches!(self, NeuralError::Fit(FitError::Cancelled))
    }
}

/// Checks that every buffer of `tr` agrees with its row and episode counts and with
/// `n_actions`.
pub fn check_transitions(tr: &Transitions, n_actions: usize) -> Result<(), NeuralError> {
    let n = tr.len();
    let d = tr.feature_dim;
    let bad = |m: String| Err(NeuralError::Transitions(m));
    if d == 0 {
        return bad("feature_dim is 0".into());
    }
    if n == 0 {
        return bad("no rows".into());
    }
    if tr.x.len() != n * d || tr.x_next.len() != n * d {
        return bad("feature buffers are not rows × feature_dim".into());
    }
    if tr.rewards.len() != n || tr.done.len() != n {
        return bad("rewards/done do not have one entry per row".into());
    }
    if !tr.weights.is_empty() && tr.weights.len() != n {
        return bad("weights do not have one entry per row".into());
    }
    if tr.x_init.len() != tr.episode_starts.len() * d {
        return bad("x_init is not episodes × feature_dim".into());
    }
    if tr.episode_starts.windows(2).any(|w| w[0] > w[1]) || tr.episode_starts.iter().any(|s| *s > n)
    {
        return bad("episode_starts are not non-decreasing offsets".into());
    }
    if let Some(i) = tr.actions.iter().position(|a| *a as usize >= n_actions) {
        return bad(format!("row {i}: action {} ≥ {n_actions}", tr.actions[i]));
    }
    if let Some(i) = tr.rewards.iter().position(|r| !r.is_finite()) {
        return bad(format!("row {i}: reward is not finite"));
    }
    if tr
        .x
        .iter()
        .chain(&tr.x_next)
        .chain(&tr.x_init)
        .any(|v| !v.is_finite())
    {
        return bad("a feature is not finite".into());
    }
    Ok(())
}

/// Clips a Bellman target to `[−c, c]` when clipping is on.
pub(crate) fn clip(y: f64, c: Option<f64>) -> f64 {
    match c {
        Some(c) => y.clamp(-c, c),
        None => y,
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod pinned;
