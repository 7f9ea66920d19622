//! Tabular (discrete-state) off-policy evaluation: the reference study's appendix pipeline.
//!
//! Everything here works on the tabular row view [`TabularRow`] of a dataset:
//! - [`fitted`]: tabular FQI (the candidate generator) and FQE, by sample-mean updates;
//! - [`behavior`]: the behaviour policy by counts;
//! - [`importance`]: WIS (with its effective sample size) and WDR;
//! - [`am`]: the approximate model (maximum-likelihood MDP), evaluated exactly;
//! - [`model`]: a sparse finite MDP and exact evaluation of deterministic policies;
//! - [`baselines`]: the FQI value and RMS-TDE;
//! - [`experiment`]: FQI iterates scored by every estimator, with metrics against true values.
//! - [`sepsis_study`]: that experiment on the sepsis simulator, for a replication run;
//! - [`random_mdp`]: a small random MDP with exact values, the tabular path's test bed off
//!   the sepsis simulator;
//! - [`space`]: the options and rows of any dataset with discrete states (the sepsis layout or
//!   the dataset's states plus a sink).
//!
//! # Conventions
//!
//! The two conventions ([`Convention`]) differ here in three places only, all decided by
//! [`TabularOptions`]:
//! 1. a row without successor (`next_state = None`, the last row of a truncated episode):
//!    `tang-wiens-2021` reads its successor value as 0 (the reference indexes row 1441 with
//!    `−1`) and AM counts it as a transition into the truncation sink; `native` has no target
//!    for it, so FQI/FQE/AM leave it out of their regressions (WIS and the behaviour counts
//!    still use it);
//! 2. `Q̂(s, a)` on an action-less (terminal) row in WDR and RMS-TDE: the reference's `−1`
//!    index reads the last action's column; `native` uses `V̂(s)`;
//! 3. the initial distribution of the FQI value: the reference uses the true μ0, which an
//!    estimator should not know; `native` uses the validation data's empirical one.
//!
//! Everything else (initialisation, unseen-pair rules, ratios, padding) is the method itself
//! and identical in both.

pub mod am;
pub mod baselines;
pub mod behavior;
pub mod calibration;
pub mod data;
pub mod experiment;
pub mod fitted;
pub mod importance;
pub mod model;
pub mod numeric;
pub mod random_mdp;
pub mod sepsis_study;
pub mod space;

pub use data::TabularData;
pub use model::TabularModel;

use thiserror::Error;

pub use crate::dataset::{Convention, TabularRow};
use crate::metrics::MetricError;

/// Errors of the tabular estimators: bad rows, bad options, degenerate estimates.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TabularError {
    /// No rows (or no episodes) to estimate from.
    #[error("no rows")]
    Empty,
    /// A state index outside `0..n_states`.
    #[error("row {row}: state {state} out of range (n_states = {n_states})")]
    StateOutOfRange {
        /// Row index.
        row: usize,
        /// The offending state.
        state: u32,
        /// Number of states.
        n_states: usize,
    },
    /// An action index outside `0..n_actions`.
    #[error("row {row}: action {action} out of range (n_actions = {n_actions})")]
    ActionOutOfRange {
        /// Row (or state) index.
        row: usize,
        /// The offending action.
        action: u32,
        /// Number of actions.
        n_actions: usize,
    },
    /// A step without a discrete state index in a dataset read by the tabular estimators.
    #[error(
        "episodes[{episode}].steps[{step}].state: the tabular estimators need every step's state"
    )]
    MissingState {
        /// Episode index.
        episode: usize,
        /// Step index.
        step: usize,
    },
    /// A NaN or infinite reward.
    #[error("row {row}: reward is not finite")]
    NonFiniteReward {
        /// Row index.
        row: usize,
    },
    /// Rows of one episode are not contiguous in the input.
    #[error("row {row}: episode {episode} continues after another episode started")]
    SplitEpisode {
        /// Row index.
        row: usize,
        /// Episode id.
        episode: u32,
    },
    /// A policy, distribution or table of the wrong size.
    #[error("expected {expected} entries, got {got}")]
    PolicyShape {
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The behaviour policy gives probability 0 to an action that the data contain.
    #[error("row {row}: behaviour probability 0 for an observed action")]
    ZeroBehaviourProbability {
        /// Row index.
        row: usize,
    },
    /// Every importance weight is zero, so the self-normalised estimate is undefined.
    #[error("all importance weights are zero")]
    ZeroWeights,
    /// Inconsistent options.
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// A malformed model.
    #[error("invalid model: {0}")]
    InvalidModel(String),
    /// A metric could not be computed.
    #[error(transparent)]
    Metric(#[from] MetricError),
}

/// Everything the tabular estimators need to know besides the rows, including the one
/// [`Convention`] switch (see the module docs for the three places it is consulted).
#[derive(Debug, Clone, PartialEq)]
pub struct TabularOptions {
    /// Data and estimator conventions.
    pub convention: Convention,
    /// Number of states (sepsis: 1442, including the two absorbing ones).
    pub n_states: usize,
    /// Number of actions.
    pub n_actions: usize,
    /// Discount factor in `[0, 1)`.
    pub gamma: f64,
    /// States whose value is 0 by definition (sepsis: death 1440 and discharge 1441). Their Q
    /// rows stay 0 and candidate policies take action 0 there.
    pub absorbing: Vec<u32>,
    /// Where AM sends an unobserved `(s, a)` pair (sepsis: death, 1440); must be absorbing.
    pub unseen_pair_state: u32,
    /// Where AM sends a row without successor under `tang-wiens-2021` (the reference reads
    /// `NextState = −1` as row 1441); must be absorbing.
    pub truncation_state: u32,
    /// The minimum possible return (`G_min = −1`): the initial Q of unseen states and pairs and
    /// AM's reward for unseen pairs.
    pub g_min: f64,
    /// Softening ε of the evaluation policy in WIS and WDR.
    pub epsilon: f64,
    /// Number of FQE iterations.
    pub fqe_iterations: usize,
}

impl TabularOptions {
    /// The sepsis benchmark's settings (§3.2, §4): 1442 states, 8 actions, γ = 0.99, absorbing
    /// death/discharge, G_min = −1, ε = 0.01, 50 FQE iterations.
    pub fn sepsis(convention: Convention) -> Self {
        use crate::sepsis::{DEATH, DISCHARGE, GAMMA, N_ACTIONS, N_STATES};
        TabularOptions {
            convention,
            n_states: N_STATES,
            n_actions: N_ACTIONS,
            gamma: GAMMA,
            absorbing: vec![DEATH, DISCHARGE],
            unseen_pair_state: DEATH,
            truncation_state: DISCHARGE,
            g_min: -1.0,
            epsilon: 0.01,
            fqe_iterations: 50,
        }
    }

    /// Checks ranges and that the sink states are absorbing.
    pub fn validate(&self) -> Result<(), TabularError> {
        let bad = |m: String| Err(TabularError::InvalidOption(m));
        if self.n_states == 0 || self.n_actions == 0 {
            return bad("n_states and n_actions must be positive".into());
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return bad(format!("gamma {} must be in [0, 1)", self.gamma));
        }
        if !(0.0..=1.0).contains(&self.epsilon) || self.n_actions < 2 && self.epsilon > 0.0 {
            return bad(format!("epsilon {} must be in [0, 1]", self.epsilon));
        }
        if !self.g_min.is_finite() {
            return bad("g_min must be finite".into());
        }
        if let Some(&s) = self
            .absorbing
            .iter()
            .find(|&&s| s as usize >= self.n_states)
        {
            return bad(format!("absorbing state {s} out of range"));
        }
        for (name, s) in [
            ("unseen_pair_state", self.unseen_pair_state),
            ("truncation_state", self.truncation_state),
        ] {
            if !self.absorbing.contains(&s) {
                return bad(format!("{name} {s} must be one of the absorbing states"));
            }
        }
        Ok(())
    }

    /// Convention switch 1: whether a row without successor is a regression target (value 0
    /// afterwards) rather than left out.
    pub(crate) fn truncated_rows_bootstrap_zero(&self) -> bool {
        self.convention == Convention::TangWiens2021
    }

    /// Convention switch 2: `Q̂` of an action-less row.
    pub(crate) fn q_of_actionless_row(&self, q: &[f64], v: &[f64], s: usize) -> f64 {
        match self.convention {
            Convention::TangWiens2021 => q[s * self.n_actions + self.n_actions - 1],
            Convention::Native => v[s],
        }
    }

    /// Whether `s` is one of the absorbing states.
    pub(crate) fn is_absorbing(&self, s: usize) -> bool {
        self.absorbing.iter().any(|&a| a as usize == s)
    }
}

/// The greedy policy of a Q table (first maximum on ties) with action 0 on absorbing states:
/// the candidate policy of an FQI iterate.
pub fn greedy_policy(q: &[f64], opts: &TabularOptions) -> Vec<u32> {
    let na = opts.n_actions;
    (0..opts.n_states)
        .map(|s| {
            if opts.is_absorbing(s) {
                0
            } else {
                crate::policy::first_argmax(&q[s * na..(s + 1) * na]) as u32
            }
        })
        .collect()
}

#[cfg(test)]
mod tests;
