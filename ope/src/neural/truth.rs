//! Ground truth of a neural candidate on the sepsis simulator (spec §1.9): its greedy action
//! on each of the 1440 feature rows (row `i` is state `i`), action 0 in the two absorbing
//! states, evaluated exactly.

use super::rows::greedy_actions;
use crate::nn::Mlp;
use crate::sepsis::{
    features, SepsisError, SepsisMdp, FEATURE_DIM, N_ACTIONS, N_REAL_STATES, N_STATES,
};

/// The 1440 × 21 feature matrix of every real sepsis state, in state order.
pub fn sepsis_feature_rows() -> Vec<f32> {
    (0..N_REAL_STATES as u32).flat_map(features).collect()
}

/// The candidate's deterministic policy over all 1442 states (first-maximum argmax of its Q on
/// each real state, action 0 on death and discharge).
pub fn sepsis_greedy_policy(q: &Mlp, feature_rows: &[f32]) -> Vec<u32> {
    let mut actions = greedy_actions(&q.predict(feature_rows), N_ACTIONS);
    actions.resize(N_STATES, 0);
    actions
}

/// `J(π)` of the candidate's greedy policy, exact, γ = 0.99.
pub fn sepsis_true_value(
    mdp: &SepsisMdp,
    q: &Mlp,
    feature_rows: &[f32],
) -> Result<f64, SepsisError> {
    debug_assert_eq!(feature_rows.len(), N_REAL_STATES * FEATURE_DIM);
    mdp.evaluate_greedy(&sepsis_greedy_policy(q, feature_rows))
}
