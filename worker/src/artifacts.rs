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
//! In any study, a candidate may also be an action table (`ope::policy::ActionTable`) or an
//! ONNX model (`ope::onnx`), which the neural estimators score.
//!
//! Auxiliary models (fitted once per dataset and shared by every candidate):
//!
//! - tabular: JSON [`TabularBehaviorArtifact`] (π̂_b), [`TabularAmArtifact`] (P̂, R̂, μ̂0) and
//!   [`TabularQArtifact`] (FQE's Q̂);
//! - neural: `ope::nn` bytes of π̂_b's logits network and of FQE's Q̂, and the two AM networks
//!   in a small container ([`encode_neural_am`]).
//!
//! Decoding failures are invalid input: the bytes have the right hash, so they are exactly
//! what the spec named, and no retry can change them.

use std::sync::Arc;

use ope::nn::Mlp;
use ope::onnx::OnnxPolicy;
use ope::policy::{ActionTable, CandidateArtifact, ProblemShape, TabularPolicy};
use ope::tabular::am::ApproximateModel;
use ope::tabular::TabularModel;
use opesel_protocol::Approximator;
use serde::{Deserialize, Serialize};

use crate::JobError;

pub use ope::policy::{TabularGreedyPolicy, TABULAR_GREEDY_POLICY_FORMAT};

/// A decoded candidate policy.
#[derive(Debug, Clone)]
pub enum Policy {
    /// Greedy actions indexed by discrete state.
    Tabular(TabularPolicy),
    /// A Q network over state features.
    Neural(Mlp),
    /// Action probabilities on every step of the evaluation dataset.
    Table(ActionTable),
    /// An ONNX model over state features (greedy or stochastic).
    Onnx(Arc<OnnxPolicy>),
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
        let problem = ProblemShape {
            n_actions,
            feature_dim,
            n_states,
            n_steps: None,
        };
        Self::decode_as(approximator, bytes, problem)
    }

    /// Reads a policy artifact that is to be scored on `data`: as [`Policy::decode`], and an
    /// action table must have one row per step of `data`.
    pub fn decode_for(
        approximator: Approximator,
        bytes: &[u8],
        data: &ope::dataset::Dataset,
    ) -> Result<Policy, JobError> {
        let problem = ProblemShape {
            n_actions: data.n_actions,
            feature_dim: data.feature_dim,
            n_states: data.n_states,
            n_steps: Some(data.n_steps()),
        };
        Self::decode_as(approximator, bytes, problem)
    }

    fn decode_as(
        approximator: Approximator,
        bytes: &[u8],
        problem: ProblemShape,
    ) -> Result<Policy, JobError> {
        match CandidateArtifact::decode(approximator == Approximator::Tabular, bytes, problem) {
            Ok(CandidateArtifact::Tabular(table)) => Ok(Policy::Tabular(table)),
            Ok(CandidateArtifact::Neural(net)) => Ok(Policy::Neural(net)),
            Ok(CandidateArtifact::Table(table)) => Ok(Policy::Table(table)),
            Ok(CandidateArtifact::Onnx(model)) => Ok(Policy::Onnx(model)),
            Err(message) => Err(JobError::InvalidInput(message)),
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
                Ok(ope::neural::greedy_actions(&net.predict(features), outputs))
            }
            Policy::Onnx(model) => model
                .greedy_actions(features, u32::MAX as usize)
                .map_err(|e| JobError::InvalidInput(format!("ONNX policy: {e}"))),
            Policy::Table(_) => Err(JobError::InvalidInput(
                "an action table gives probabilities on its dataset's steps only, not on \
                 other states"
                    .into(),
            )),
        }
    }
}

/// The `format` tag of [`LoggedBehaviorArtifact`].
pub const LOGGED_BEHAVIOR_FORMAT: &str = "opesel.logged_behavior.v1";

/// The behaviour "model" of a `behavior: logged` study: no fit, a pointer to the dataset whose
/// logged propensities WIS and WDR use (checked to be complete when it was written).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggedBehaviorArtifact {
    /// Always [`LOGGED_BEHAVIOR_FORMAT`].
    pub format: String,
    /// The dataset whose propensities these are.
    pub dataset: opesel_protocol::ArtifactHash,
}

impl LoggedBehaviorArtifact {
    /// The artifact for `dataset`.
    pub fn new(dataset: opesel_protocol::ArtifactHash) -> Self {
        Self {
            format: LOGGED_BEHAVIOR_FORMAT.to_owned(),
            dataset,
        }
    }

    /// Reads the artifact when `bytes` are one (`None` for any other behaviour model).
    pub fn decode(bytes: &[u8]) -> Option<Self> {
        serde_json::from_slice::<Self>(bytes)
            .ok()
            .filter(|a| a.format == LOGGED_BEHAVIOR_FORMAT)
    }
}

/// The `format` tag of [`TabularBehaviorArtifact`].
pub const TABULAR_BEHAVIOR_FORMAT: &str = "opesel.tabular_behavior.v1";
/// The `format` tag of [`TabularAmArtifact`].
pub const TABULAR_AM_FORMAT: &str = "opesel.tabular_am.v1";
/// The `format` tag of [`TabularQArtifact`].
pub const TABULAR_Q_FORMAT: &str = "opesel.tabular_q.v1";

/// π̂_b by counts: `probs[s · n_actions + a]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TabularBehaviorArtifact {
    /// Always [`TABULAR_BEHAVIOR_FORMAT`].
    pub format: String,
    /// States.
    pub n_states: usize,
    /// Actions.
    pub n_actions: usize,
    /// Row-major probabilities.
    pub probs: Vec<f64>,
}

impl TabularBehaviorArtifact {
    /// The artifact of `policy`.
    pub fn new(policy: &TabularPolicy) -> Self {
        Self {
            format: TABULAR_BEHAVIOR_FORMAT.to_owned(),
            n_states: policy.n_states(),
            n_actions: policy.n_actions(),
            probs: policy.as_slice().to_vec(),
        }
    }

    /// The policy back, validated.
    pub fn decode(bytes: &[u8]) -> Result<TabularPolicy, JobError> {
        let a: Self = decode_json(bytes, TABULAR_BEHAVIOR_FORMAT, |a: &Self| &a.format)?;
        TabularPolicy::from_table(a.n_states, a.n_actions, a.probs)
            .map_err(|e| JobError::InvalidInput(format!("invalid behaviour model: {e}")))
    }
}

/// AM's maximum-likelihood MDP: for each `(s, a)` (row-major) its successors with
/// probabilities and its reward, and the empirical initial distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TabularAmArtifact {
    /// Always [`TABULAR_AM_FORMAT`].
    pub format: String,
    /// States.
    pub n_states: usize,
    /// Actions.
    pub n_actions: usize,
    /// `(s', p)` lists, one per `(s, a)`.
    pub transitions: Vec<Vec<(u32, f64)>>,
    /// `R̂(s, a)`, row-major.
    pub rewards: Vec<f64>,
    /// μ̂0.
    pub initial: Vec<f64>,
}

impl TabularAmArtifact {
    /// The artifact of a fitted model.
    pub fn new(am: &ApproximateModel) -> Self {
        let (ns, na) = (am.model.n_states(), am.model.n_actions());
        let mut transitions = Vec::with_capacity(ns * na);
        let mut rewards = Vec::with_capacity(ns * na);
        for s in 0..ns {
            for a in 0..na {
                transitions.push(am.model.row(s, a).to_vec());
                rewards.push(am.model.reward(s, a));
            }
        }
        Self {
            format: TABULAR_AM_FORMAT.to_owned(),
            n_states: ns,
            n_actions: na,
            transitions,
            rewards,
            initial: am.initial.clone(),
        }
    }

    /// The model back, validated.
    pub fn decode(bytes: &[u8]) -> Result<ApproximateModel, JobError> {
        let a: Self = decode_json(bytes, TABULAR_AM_FORMAT, |a: &Self| &a.format)?;
        if a.initial.len() != a.n_states {
            return Err(JobError::InvalidInput(format!(
                "AM model has {} initial probabilities for {} states",
                a.initial.len(),
                a.n_states
            )));
        }
        let model = TabularModel::new(a.n_states, a.n_actions, a.transitions, a.rewards)
            .map_err(|e| JobError::InvalidInput(format!("invalid AM model: {e}")))?;
        Ok(ApproximateModel {
            model,
            initial: a.initial,
        })
    }
}

/// FQE's Q̂ table, row-major `n_states × n_actions`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TabularQArtifact {
    /// Always [`TABULAR_Q_FORMAT`].
    pub format: String,
    /// States.
    pub n_states: usize,
    /// Actions.
    pub n_actions: usize,
    /// `Q̂(s, a)`.
    pub q: Vec<f64>,
}

impl TabularQArtifact {
    /// The artifact of a Q table.
    pub fn new(q: Vec<f64>, n_states: usize, n_actions: usize) -> Self {
        Self {
            format: TABULAR_Q_FORMAT.to_owned(),
            n_states,
            n_actions,
            q,
        }
    }

    /// The table back, checked against the expected shape.
    pub fn decode(bytes: &[u8], n_states: usize, n_actions: usize) -> Result<Vec<f64>, JobError> {
        let a: Self = decode_json(bytes, TABULAR_Q_FORMAT, |a: &Self| &a.format)?;
        if a.n_states != n_states || a.n_actions != n_actions || a.q.len() != n_states * n_actions {
            return Err(JobError::InvalidInput(format!(
                "Q table of {} values ({} × {}), expected {n_states} × {n_actions}",
                a.q.len(),
                a.n_states,
                a.n_actions
            )));
        }
        if a.q.iter().any(|v| !v.is_finite()) {
            return Err(JobError::InvalidInput(
                "Q table has a non-finite value".into(),
            ));
        }
        Ok(a.q)
    }
}

fn decode_json<T: serde::de::DeserializeOwned>(
    bytes: &[u8],
    format: &str,
    tag: impl Fn(&T) -> &String,
) -> Result<T, JobError> {
    let value: T = serde_json::from_slice(bytes)
        .map_err(|e| JobError::InvalidInput(format!("not a {format} artifact: {e}")))?;
    if tag(&value) != format {
        return Err(JobError::InvalidInput(format!(
            "artifact format {:?}, expected {format:?}",
            tag(&value)
        )));
    }
    Ok(value)
}

/// Magic of the neural AM container.
const NEURAL_AM_MAGIC: &[u8; 4] = b"OPAM";

/// The neural AM models as bytes: magic `OPAM`, a convention byte (0 native, 1
/// tang-wiens-2021), then the dynamics and reward networks, each as a little-endian `u64`
/// length followed by its `ope::nn` bytes.
pub fn encode_neural_am(models: &ope::neural::AmModels) -> Vec<u8> {
    let mut out = NEURAL_AM_MAGIC.to_vec();
    out.push(match models.convention {
        ope::dataset::Convention::Native => 0,
        ope::dataset::Convention::TangWiens2021 => 1,
    });
    for net in [&models.dynamics, &models.reward] {
        let bytes = net.to_bytes();
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&bytes);
    }
    out
}

/// Reads [`encode_neural_am`]'s bytes.
pub fn decode_neural_am(bytes: &[u8]) -> Result<ope::neural::AmModels, JobError> {
    let bad = |m: &str| JobError::InvalidInput(format!("not a neural AM artifact: {m}"));
    let rest = bytes
        .strip_prefix(NEURAL_AM_MAGIC.as_slice())
        .ok_or_else(|| bad("missing magic"))?;
    let (&conv, mut rest) = rest.split_first().ok_or_else(|| bad("truncated"))?;
    let convention = match conv {
        0 => ope::dataset::Convention::Native,
        1 => ope::dataset::Convention::TangWiens2021,
        _ => return Err(bad("unknown convention")),
    };
    let mut nets = Vec::with_capacity(2);
    for _ in 0..2 {
        if rest.len() < 8 {
            return Err(bad("truncated"));
        }
        let (len, tail) = rest.split_at(8);
        let len = u64::from_le_bytes(len.try_into().map_err(|_| bad("truncated"))?);
        let len = usize::try_from(len).map_err(|_| bad("length overflows"))?;
        if tail.len() < len {
            return Err(bad("truncated"));
        }
        let (net, tail) = tail.split_at(len);
        nets.push(Mlp::from_bytes(net).map_err(|e| bad(&e.to_string()))?);
        rest = tail;
    }
    if !rest.is_empty() {
        return Err(bad("trailing bytes"));
    }
    let reward = nets.pop().ok_or_else(|| bad("truncated"))?;
    let dynamics = nets.pop().ok_or_else(|| bad("truncated"))?;
    Ok(ope::neural::AmModels {
        dynamics,
        reward,
        convention,
    })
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

    #[test]
    fn model_artifacts_round_trip_and_reject_other_formats() {
        let pi = TabularPolicy::uniform(3, 2).unwrap();
        let bytes = serde_json::to_vec(&TabularBehaviorArtifact::new(&pi)).unwrap();
        assert_eq!(TabularBehaviorArtifact::decode(&bytes).unwrap(), pi);
        assert!(TabularQArtifact::decode(&bytes, 3, 2).is_err());

        let q = TabularQArtifact::new(vec![0.5; 6], 3, 2);
        let bytes = serde_json::to_vec(&q).unwrap();
        assert_eq!(
            TabularQArtifact::decode(&bytes, 3, 2).unwrap(),
            vec![0.5; 6]
        );
        assert!(TabularQArtifact::decode(&bytes, 2, 3).is_err());

        let models = ope::neural::AmModels {
            dynamics: Mlp::glorot(MlpShape::new(3, &[4], 6), 1),
            reward: Mlp::glorot(MlpShape::new(3, &[4], 1), 2),
            convention: ope::dataset::Convention::TangWiens2021,
        };
        let bytes = encode_neural_am(&models);
        let back = decode_neural_am(&bytes).unwrap();
        assert_eq!(back.dynamics, models.dynamics);
        assert_eq!(back.reward, models.reward);
        assert_eq!(back.convention, models.convention);
        for cut in [0, 4, 5, 12, bytes.len() - 1] {
            assert!(decode_neural_am(&bytes[..cut]).is_err(), "cut {cut}");
        }
    }
}
