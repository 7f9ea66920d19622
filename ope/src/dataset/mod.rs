//! Episodes of (state, action, reward): the data model every estimator, the simulator and the
//! API share.
//!
//! # Semantics
//!
//! An [`Episode`] is a sequence of [`Step`]s. Step `t` observes a state (a feature vector of
//! the dataset's declared dimension and, optionally, a discrete state index), takes an action
//! and receives `reward` at time `t`, so the discounted return is `Σ_t γ^t r_t`.
//!
//! Only the **last** step of an episode may have no action. Such an *exit step* is the final
//! observation:
//! - in a [`EpisodeEnd::Terminated`] episode it is the terminal state and may carry the exit
//!   reward (the sepsis benchmark records its ±1 that way: the patient enters a death- or
//!   discharge-type state and collects the reward there, discounted by γ^L);
//! - in a [`EpisodeEnd::Truncated`] episode it is the state the data stopped at, kept so that
//!   the last transition still has a successor to bootstrap from; its reward must be 0.
//!
//! An episode whose last step has an action simply has no recorded successor for it.
//!
//! # Where to look
//!
//! - [`Dataset::validate`] and [`DatasetError`]: the invariants above, each violation located
//!   (`episodes[3].steps[7].action`) and classified ([`DatasetError::code`]);
//! - [`Dataset::from_json_slice`] / [`Dataset::to_json_vec`]: the canonical JSON format;
//! - [`Dataset::from_csv_reader`] / [`Dataset::write_csv`]: one CSV row per step, with
//!   line-numbered errors;
//! - [`Dataset::transitions`]: the flat `(x, a, r, x', done)` rows fitters train on, and
//!   [`Transitions::group_state_actions`] / [`Transitions::distinct_successors`] to work on
//!   distinct rows only.

use serde::{Deserialize, Serialize};

/// The version of the canonical JSON format written by this crate. Readers reject others so
/// that a future change of meaning can never be silently misread.
pub const SCHEMA_VERSION: u32 = 1;

/// A set of episodes with the facts every estimator needs to interpret them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dataset {
    /// Format version; must equal [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Length of every step's `features` vector.
    pub feature_dim: usize,
    /// Actions are integers in `0..n_actions`.
    pub n_actions: usize,
    /// Discount factor γ in `[0, 1]` used to define returns.
    pub gamma: f64,
    /// Number of discrete states when steps carry a `state` index (tabular methods need it);
    /// `None` when the state is only known through its features.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_states: Option<usize>,
    /// Names of the `feature_dim` features, in order, as the source file called them (empty
    /// when unnamed). Reports show them; estimators ignore them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub feature_names: Vec<String>,
    /// The episodes, in their recorded order (order matters to reference-compatible fitting,
    /// which holds out the last rows).
    pub episodes: Vec<Episode>,
}

/// One trajectory from an initial state to termination or truncation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Episode {
    /// Caller-chosen identifier (e.g. the simulator's patient id), kept for error messages and
    /// provenance.
    pub id: u64,
    /// Why the episode ended.
    pub end: EpisodeEnd,
    /// The steps in time order; never empty in a valid dataset.
    pub steps: Vec<Step>,
}

/// How an episode ended: the distinction decides whether its last state may be bootstrapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    /// Reached a terminal state: nothing follows, its value is 0 after the exit reward.
    Terminated,
    /// Stopped by a time limit or the end of the record: the process would have continued.
    Truncated,
}

/// One time step of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// State features, `feature_dim` finite values.
    pub features: Vec<f32>,
    /// Discrete state index, when the environment has one (`< n_states`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<u32>,
    /// Action taken, `< n_actions`; `None` only on the exit step (see the module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<u32>,
    /// Reward received at this step, finite.
    pub reward: f64,
    /// The logged behaviour policy's probability of `action` at this step, in `(0, 1]`, when
    /// the data recorded it (only on steps with an action). Studies with `behavior: logged`
    /// use it in the importance ratios instead of a fitted behaviour model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub propensity: Option<f64>,
}

mod csv;
mod csv_columns;
mod error;
mod grouping;
mod json;
mod npz;
mod split;
#[cfg(test)]
mod testutil;
mod transitions;
mod validate;

pub use csv::CsvOptions;
pub use csv_columns::{CsvColumns, FeatureColumns};
pub use error::DatasetError;
pub use grouping::{DistinctRows, RowGroups};
pub use npz::NpzOptions;
pub use split::SplitError;
pub use transitions::{Convention, StepRows, TabularRow, Transitions};
pub use validate::{MAX_ACTIONS, MAX_FEATURE_DIM, MAX_STATES, MAX_STATE_ACTIONS};

impl Dataset {
    /// Total number of steps over all episodes.
    pub fn n_steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// The mean over episodes of the discounted return `Σ_t γ^t r_t`: the on-policy estimate
    /// of the value of the policy that collected the data (0 without episodes).
    pub fn mean_discounted_return(&self) -> f64 {
        if self.episodes.is_empty() {
            return 0.0;
        }
        let total: f64 = self
            .episodes
            .iter()
            .map(|e| {
                let mut discount = 1.0;
                let mut g = 0.0;
                for step in &e.steps {
                    g += discount * step.reward;
                    discount *= self.gamma;
                }
                g
            })
            .sum();
        total / self.episodes.len() as f64
    }
}
