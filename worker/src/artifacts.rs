//! The byte formats of the artifacts workers write and read: candidate policies (and, as the
//! estimator kernels land, the auxiliary models).
//!
//! The coordinator stores artifacts as opaque content-hashed bytes; only workers interpret
//! them, so the formats live here. A job spec's `approximator` says which format a policy
//! artifact is in:
//!
//! - **tabular**: JSON [`TabularGreedyPolicy`], the greedy action of every discrete state;
//! - **neural**: the Q network in `ope::nn`'s versioned bytes (`Mlp::to_bytes`), features in
//!   and one output per action; the policy is the greedy action `argmax_a Q(x, a)` (first
//!   maximum on ties, as everywhere in `ope`).
//!
//! Decoding failures are invalid input: the bytes have the right hash, so they are exactly
//! what the spec named, and no retry can change them.

use ope::nn::Mlp;
use ope::policy::{first_argmax, TabularPolicy};
use opesel_protocol::Approximator;
use serde::{Deserialize, Serialize};

use crate::JobError;

/// The `format` tag of [`TabularGreedyPolicy`]; readers reject any other.
pub const TABULAR_GREEDY_POLICY_FORMAT: &str = "opesel.tabular_greedy_policy.v1";

/// A deterministic policy over discrete states, as a JSON artifact (also the format clients
/// upload tabular candidates in).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TabularGreedyPolicy {
    /// Always [`TABULAR_GREEDY_POLICY_FORMAT`].
    pub format: String,
    /// Number of discrete states (`actions.len()`).
    pub n_states: usize,
    /// Number of actions; every entry of `actions` is below it.
    pub n_actions: usize,
    /// The action taken in each state.
    pub actions: Vec<u32>,
}

impl TabularGreedyPolicy {
    /// The artifact of the policy taking `actions[s]` in state `s`.
    pub fn new(actions: Vec<u32>, n_actions: usize) -> Self {
        Self {
            format: TABULAR_GREEDY_POLICY_FORMAT.to_owned(),
            n_states: actions.len(),
            n_actions,
            actions,
        }
    }

    /// The artifact bytes (compact JSON; equal policies give equal bytes and so one hash).
    pub fn to_bytes(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_else(|_| unreachable!("plain data always encodes"))
    }
}

/// A decoded candidate policy.
#[derive(Debug, Clone)]
pub enum Policy {
    /// Greedy actions indexed by discrete state.
    Tabular(TabularPolicy),
    /// A Q network over state features.
    Neural(Mlp),
}

impl Policy {
    /// Reads a policy artifact in the format `approximator` implies, checking it fits a
    /// problem with `n_actions` actions, `feature_dim` features and (tabular) `n_states`
    /// states.
    pub fn decode(
        approximator: Approximator,
        bytes: &[u8],
        n_actions: usize,
        feature_dim: usize,
        n_states: Option<usize>,
    ) -> Result<Policy, JobError> {
        match approximator {
            Approximator::Tabular => {
                let table: TabularGreedyPolicy = serde_json::from_slice(bytes).map_err(|e| {
                    JobError::InvalidInput(format!("not a tabular policy artifact: {e}"))
                })?;
                if table.format != TABULAR_GREEDY_POLICY_FORMAT {
                    return Err(JobError::InvalidInput(format!(
                        "tabular policy format {:?}, expected {TABULAR_GREEDY_POLICY_FORMAT:?}",
                        table.format
                    )));
                }
                if table.n_states != table.actions.len() {
                    return Err(JobError::InvalidInput(format!(
                        "tabular policy declares {} states but lists {} actions",
                        table.n_states,
                        table.actions.len()
                    )));
                }
                if table.n_actions != n_actions {
                    return Err(JobError::InvalidInput(format!(
                        "tabular policy has {} actions, the data {n_actions}",
                        table.n_actions
                    )));
                }
                if let Some(n) = n_states {
                    if table.n_states != n {
                        return Err(JobError::InvalidInput(format!(
                            "tabular policy covers {} states, the data {n}",
                            table.n_states
                        )));
                    }
                }
                TabularPolicy::from_greedy_actions(&table.actions, n_actions)
                    .map(Policy::Tabular)
                    .map_err(|e| JobError::InvalidInput(format!("invalid tabular policy: {e}")))
            }
            Approximator::Neural => {
                let net = Mlp::from_bytes(bytes).map_err(|e| {
                    JobError::InvalidInput(format!("not a neural policy artifact: {e}"))
                })?;
                let shape = net.shape();
                if shape.inputs != feature_dim || shape.outputs != n_actions {
                    return Err(JobError::InvalidInput(format!(
                        "neural policy maps {} features to {} actions, the data has {feature_dim} and {n_actions}",
                        shape.inputs, shape.outputs
                    )));
                }
                Ok(Policy::Neural(net))
            }
        }
    }

    /// The greedy action of each row: `states[i]` for a tabular policy, row `i` of the
    /// row-major `features` (`rows × feature_dim`) for a neural one.
    pub fn greedy_actions(
        &self,
        states: &[u32],
        features: &[f32],
        rows: usize,
    ) -> Result<Vec<u32>, JobError> {
        match self {
            Policy::Tabular(table) => {
                if states.len() != rows {
                    return Err(JobError::InvalidInput(
                        "a tabular policy needs the discrete state of every step".into(),
                    ));
                }
                states
                    .iter()
                    .map(|&s| {
                        if (s as usize) < table.n_states() {
                            Ok(table.greedy_action(s as usize))
                        } else {
                            Err(JobError::InvalidInput(format!(
                                "state {s} is outside the policy's {} states",
                                table.n_states()
                            )))
                        }
                    })
                    .collect()
            }
            Policy::Neural(net) => {
                let outputs = net.shape().outputs;
                if features.len() != rows * net.shape().inputs {
                    return Err(JobError::InvalidInput(format!(
                        "{} feature values for {rows} rows of {} features",
                        features.len(),
                        net.shape().inputs
                    )));
                }
                let q = net.predict(features);
                Ok(q.chunks(outputs.max(1))
                    .map(|row| {
                        let row64: Vec<f64> = row.iter().map(|&v| v as f64).collect();
                        first_argmax(&row64) as u32
                    })
                    .collect())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope::nn::MlpShape;

    #[test]
    fn tabular_policy_round_trips_and_is_checked_against_the_data() {
        let bytes = TabularGreedyPolicy::new(vec![0, 3, 1], 4).to_bytes();
        let policy = Policy::decode(Approximator::Tabular, &bytes, 4, 2, Some(3)).unwrap();
        assert_eq!(
            policy.greedy_actions(&[2, 1, 0], &[], 3).unwrap(),
            vec![1, 3, 0]
        );
        assert!(policy.greedy_actions(&[7], &[], 1).is_err());

        for (n_actions, n_states) in [(5, Some(3)), (4, Some(4))] {
            let err =
                Policy::decode(Approximator::Tabular, &bytes, n_actions, 2, n_states).unwrap_err();
            assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
        }
        let out_of_range = TabularGreedyPolicy::new(vec![9], 4).to_bytes();
        assert!(Policy::decode(Approximator::Tabular, &out_of_range, 4, 2, None).is_err());
        assert!(Policy::decode(Approximator::Tabular, b"[1,2]", 4, 2, None).is_err());
    }

    #[test]
    fn neural_policy_is_greedy_in_its_q_values_and_shape_checked() {
        let net = Mlp::glorot(MlpShape::new(3, &[5], 4), 11);
        let bytes = net.to_bytes();
        let policy = Policy::decode(Approximator::Neural, &bytes, 4, 3, None).unwrap();
        let x = [1.0, 0.0, -1.0, 0.5, 2.0, 0.0];
        let actions = policy.greedy_actions(&[], &x, 2).unwrap();
        let q = net.predict(&x);
        for (row, &a) in actions.iter().enumerate() {
            let qs = &q[row * 4..row * 4 + 4];
            assert!(qs.iter().all(|&v| v <= qs[a as usize]));
        }
        assert!(Policy::decode(Approximator::Neural, &bytes, 8, 3, None).is_err());
        assert!(Policy::decode(Approximator::Neural, b"OPNNjunk", 4, 3, None).is_err());
    }
}
