//! The sepsis ICU simulator ("sim-v2", diabetes variant), its exact 1442-state MDP and
//! ground-truth policy values.
//!
//! This is the ground truth of every simulated study, so everything here is exact: the
//! transition tensor is enumerated branch by branch, policy values are solved in f64, and the
//! sampler reproduces the reference study's random stream bit for bit.
//!
//! - [`state`]: encoding, classes, features, actions;
//! - [`dynamics`]: the §1.5 transition rules, shared by the sampler and the exact tensor;
//! - [`mdp`]: the exact MDP, policy evaluation and policy iteration.

pub mod dynamics;
mod linalg;
pub mod mdp;
pub mod state;

pub use mdp::SepsisMdp;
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
    /// Policy iteration did not settle (cannot happen on this MDP; guards the loop).
    #[error("policy iteration did not converge")]
    NoConvergence,
}
