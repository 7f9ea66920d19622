//! AM, the approximate model (§4.2): the maximum-likelihood MDP of the data, in which each
//! candidate is evaluated exactly (infinite horizon).
//!
//! - `P̂(s'|s, a)` = transition counts over the regression rows; a terminal row counts for every
//!   action of its state; a row without successor (reference convention) counts as a move into
//!   the truncation sink (value 0).
//! - `R̂(s, a)` = the mean reward of the rows of `(s, a)` (in the sepsis data this is the true
//!   reward, ±1 on terminal states and 0 elsewhere).
//! - An unobserved `(s, a)` of a state with rows, and every action of a non-absorbing state
//!   without rows, lead to the unseen-pair state (death) with reward `G_min`.
//! - Absorbing states loop on themselves with reward 0.
//! - μ̂0 = the empirical initial-state frequencies.
//!
//! The reference keeps the true rows of terminal-type states it never saw; those states are
//! unreachable in `P̂` (every successor in the data is itself a row's state), so no estimate
//! depends on the difference.

use std::collections::BTreeMap;

use super::data::NO_SUCCESSOR;
use super::{TabularData, TabularError, TabularModel, TabularOptions};

/// The fitted model and the empirical initial distribution.
#[derive(Debug, Clone)]
pub struct ApproximateModel {
    /// `P̂` and `R̂`.
    pub model: TabularModel,
    /// μ̂0.
    pub initial: Vec<f64>,
}

impl ApproximateModel {
    /// Fits the model to `data`.
    pub fn fit(data: &TabularData, opts: &TabularOptions) -> Result<Self, TabularError> {
        let (ns, na) = (opts.n_states, opts.n_actions);
        // (s, a) → successor counts; reward sums and row counts per (s, a).
        let mut counts: Vec<BTreeMap<u32, u64>> = vec![BTreeMap::new(); ns * na];
        let mut reward_sum = vec![0.0; ns * na];
        let mut n_rows = vec![0u64; ns * na];
        for g in &data.groups {
            let s = g.state as usize;
            let actions: Vec<usize> = match g.action {
                Some(a) => vec![a as usize],
                None => (0..na).collect(),
            };
            for i in g.range.0..g.range.1 {
                let next = match data.group_next[i] {
                    NO_SUCCESSOR => opts.truncation_state,
                    n => n,
                };
                for &a in &actions {
                    *counts[s * na + a].entry(next).or_insert(0) += 1;
                    reward_sum[s * na + a] += data.group_rewards[i];
                    n_rows[s * na + a] += 1;
                }
            }
        }
        let mut rows = Vec::with_capacity(ns * na);
        let mut rewards = Vec::with_capacity(ns * na);
        for s in 0..ns {
            for a in 0..na {
                let k = s * na + a;
                if opts.is_absorbing(s) {
                    rows.push(vec![(s as u32, 1.0)]);
                    rewards.push(0.0);
                } else if n_rows[k] == 0 {
                    rows.push(vec![(opts.unseen_pair_state, 1.0)]);
                    rewards.push(opts.g_min);
                } else {
                    let total = n_rows[k] as f64;
                    rows.push(
                        counts[k]
                            .iter()
                            .map(|(&t, &c)| (t, c as f64 / total))
                            .collect(),
                    );
                    rewards.push(reward_sum[k] / total);
                }
            }
        }
        Ok(ApproximateModel {
            model: TabularModel::new(ns, na, rows, rewards)?,
            initial: data.initial_distribution(ns),
        })
    }

    /// `V̂^π` over all states in the fitted model.
    pub fn values(&self, actions: &[u32], gamma: f64) -> Result<Vec<f64>, TabularError> {
        self.model.values(actions, gamma)
    }

    /// AM's estimate `μ̂0 · V̂^π`.
    pub fn value(&self, actions: &[u32], gamma: f64) -> Result<f64, TabularError> {
        self.model.evaluate(actions, gamma, &self.initial)
    }
}
