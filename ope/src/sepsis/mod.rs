//! The sepsis ICU simulator ("sim-v2", diabetes variant), its exact 1442-state MDP and
//! ground-truth policy values.
//!
//! This is the ground truth of every simulated study, so everything here is exact: the
//! transition tensor is enumerated branch by branch, policy values are solved in f64, and the
//! sampler reproduces the reference study's random stream bit for bit.
//!
//! - [`state`]: encoding, classes, features, actions;
//! - [`dynamics`]: the §1.5 transition rules, shared by the sampler and the exact tensor;
//! - [`mdp`]: the exact MDP, policy evaluation and policy iteration;
//! - [`rng`] and [`sampler`]: the reference's MT19937 stream and episode sampler;
//! - [`convert`]: datasets in both conventions and the reference's row views.

pub mod convert;
pub mod dynamics;
pub mod mdp;
pub mod rng;
pub mod sampler;
pub mod state;

pub use convert::{
    generate, nn_transitions, simulate, summarize, tabular_rows, to_dataset, GenerateOptions,
    GenerationSummary,
};
pub use mdp::SepsisMdp;
pub use sampler::{Behavior, RawEpisode, Sampler};
pub use state::{
    features, state_class, Action, State, StateClass, DEATH, DISCHARGE, FEATURE_DIM, GAMMA,
    MAX_STEPS, N_ACTIONS, N_REAL_STATES, N_STATES,
};

use thiserror::Error;

/// Errors of the simulator API (bad arguments from callers).
#[derive(Debug, Error, PartialEq)]
pub enum SepsisError {
    /// A state index ≥ 1442.
    #[error("state {0} is out of range (0..1442)")]
    StateOutOfRange(u64),
    /// An action index ≥ 8.
    #[error("action {0} is out of range (0..8)")]
    ActionOutOfRange(u64),
    /// γ outside `[0, 1)`.
    #[error("gamma {0} must be in [0, 1)")]
    BadGamma(f64),
    /// A policy table not of shape 1442 × 8.
    #[error("policy has shape {n_states} × {n_actions}, expected 1442 × 8")]
    PolicyShape {
        /// Rows supplied.
        n_states: usize,
        /// Columns supplied.
        n_actions: usize,
    },
    /// A policy table could not be built.
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// A policy name that is not `random`, `optimal`, `epsilon-greedy:EPS` or `constant:A`.
    #[error("unknown policy {0:?} (expected random, optimal, epsilon-greedy:EPS or constant:A)")]
    UnknownPolicy(String),
    /// ε outside `[0, 1]`.
    #[error("epsilon {0} must be in [0, 1]")]
    BadEpsilon(f64),
    /// Datasets with different headers cannot be concatenated.
    #[error("datasets to concatenate have different headers")]
    IncompatibleDatasets,
    /// Policy iteration did not settle (cannot happen on this MDP; guards the loop).
    #[error("policy iteration did not converge")]
    NoConvergence,
    /// The caller stopped the simulation ([`convert::generate_cancellable`]).
    #[error("the simulation was cancelled")]
    Cancelled,
}
