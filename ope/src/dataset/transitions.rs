//! Row views of a dataset that fitters consume: feature transitions for function
//! approximation and discrete rows for tabular methods.
//!
//! Two conventions exist (see the sepsis spec's last section). [`Convention::Native`] keeps every
//! step and masks terminal bootstraps; [`Convention::TangWiens2021`] reproduces the reference
//! study's quirks so its published numbers come out. The choice is made once, when a view is
//! built, and estimators consult it in as few places as possible.

use serde::{Deserialize, Serialize};

/// Which data and estimator conventions to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Convention {
    /// Nothing dropped, terminal steps masked, values as Σ_a π(a|s) Q(s, a). The default.
    #[default]
    Native,
    /// The reference study's conventions, quirks included (`tang-wiens-2021`).
    #[serde(rename = "tang-wiens-2021")]
    TangWiens2021,
}

/// Feature transitions `(x, a, r, x', done)` stored row-major in flat buffers, the layout the
/// neural fitters train on without further copies.
///
/// Target of row `i`: `rewards[i] + γ · (1 − done[i]) · V(x_next[i])`. Under the native
/// convention a transition into a terminal exit step has its exit reward folded in
/// (`r_t + γ r_exit`) and `done = true`; under the reference convention terminal rows are
/// replicated once per action with `x' = 0` and `done = false` (no masking), as it did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    /// Columns of every feature row.
    pub feature_dim: usize,
    /// `len() × feature_dim` state features.
    pub x: Vec<f32>,
    /// Action of each row.
    pub actions: Vec<u32>,
    /// Reward of each row (f64: targets and returns are accumulated in f64).
    pub rewards: Vec<f64>,
    /// `len() × feature_dim` successor features.
    pub x_next: Vec<f32>,
    /// True when the successor's value is known to be zero (no bootstrap).
    pub done: Vec<bool>,
    /// Optional per-row weights (merged duplicate rows); empty means every weight is 1.
    pub weights: Vec<f64>,
    /// `n_episodes × feature_dim` features of each episode's first state.
    pub x_init: Vec<f32>,
    /// Offset of each episode's first row in the row buffers.
    pub episode_starts: Vec<usize>,
}

impl Transitions {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// One row of the tabular view (the reference's `*-features.csv` with its `NextState`).
///
/// `action = None` marks a terminal row (the reference's `Action = −1`), which counts for every
/// action; `next_state = None` marks the last row of a truncated episode (the reference's `−1`,
/// read as "value 0 afterwards").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TabularRow {
    /// Index of the episode in the dataset.
    pub episode: u32,
    /// Time index within the episode.
    pub time: u32,
    /// Discrete state.
    pub state: u32,
    /// Action, or `None` on a terminal row.
    pub action: Option<u32>,
    /// Reward of the row.
    pub reward: f64,
    /// Successor state, or `None` after truncation.
    pub next_state: Option<u32>,
}
