//! Tabular policies: a probability table over (discrete state, action).
//!
//! Candidate policies of the benchmark are greedy action tables; estimators need them as
//! stochastic tables (softened for importance weights, §4.1) and the ground truth evaluates any
//! stochastic table exactly. One type serves all of them.

use thiserror::Error;

/// Why a policy table could not be built.
#[derive(Debug, Error, PartialEq)]
pub enum PolicyError {
    /// A greedy action is not below `n_actions`.
    #[error("action {action} of state {state} is out of range (n_actions = {n_actions})")]
    ActionOutOfRange {
        /// State whose action is bad.
        state: usize,
        /// The offending action.
        action: u32,
        /// Number of actions.
        n_actions: usize,
    },
    /// The table has the wrong number of entries.
    #[error("policy table has {got} entries, expected {n_states} × {n_actions}")]
    Shape {
        /// Entries supplied.
        got: usize,
        /// Expected number of states.
        n_states: usize,
        /// Expected number of actions.
        n_actions: usize,
    },
    /// A row is not a probability distribution.
    #[error("row {state} is not a probability distribution (sum {sum})")]
    NotADistribution {
        /// The bad row.
        state: usize,
        /// Its sum (or NaN when an entry is negative or not finite).
        sum: f64,
    },
    /// ε outside `[0, 1]` or the policy has fewer than two actions.
    #[error("softening ε = {0} must be in [0, 1] and needs at least two actions")]
    BadEpsilon(f64),
    /// There must be at least one action.
    #[error("a policy needs at least one action")]
    NoActions,
}

/// A stochastic policy `π(a | s)` over `n_states × n_actions`, row-major f64.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularPolicy {
    n_states: usize,
    n_actions: usize,
    probs: Vec<f64>,
}

impl TabularPolicy {
    /// A deterministic policy taking `actions[s]` in state `s`.
    pub fn from_greedy_actions(actions: &[u32], n_actions: usize) -> Result<Self, PolicyError> {
        if n_actions == 0 {
            return Err(PolicyError::NoActions);
        }
        let mut probs = vec![0.0; actions.len() * n_actions];
        for (s, &a) in actions.iter().enumerate() {
            if a as usize >= n_actions {
                return Err(PolicyError::ActionOutOfRange {
                    state: s,
                    action: a,
                    n_actions,
                });
            }
            probs[s * n_actions + a as usize] = 1.0;
        }
        Ok(TabularPolicy {
            n_states: actions.len(),
            n_actions,
            probs,
        })
    }

    /// Every action with probability `1 / n_actions` in every state.
    pub fn uniform(n_states: usize, n_actions: usize) -> Result<Self, PolicyError> {
        if n_actions == 0 {
            return Err(PolicyError::NoActions);
        }
        Ok(TabularPolicy {
            n_states,
            n_actions,
            probs: vec![1.0 / n_actions as f64; n_states * n_actions],
        })
    }

    /// A table given row-major; every row must be a distribution (sum 1 within 1e-9).
    pub fn from_table(
        n_states: usize,
        n_actions: usize,
        probs: Vec<f64>,
    ) -> Result<Self, PolicyError> {
        if n_actions == 0 {
            return Err(PolicyError::NoActions);
        }
        if probs.len() != n_states * n_actions {
            return Err(PolicyError::Shape {
                got: probs.len(),
                n_states,
                n_actions,
            });
        }
        for (s, row) in probs.chunks_exact(n_actions).enumerate() {
            let ok = row.iter().all(|p| p.is_finite() && *p >= 0.0);
            let sum: f64 = row.iter().sum();
            if !ok || (sum - 1.0).abs() > 1e-9 {
                return Err(PolicyError::NotADistribution {
                    state: s,
                    sum: if ok { sum } else { f64::NAN },
                });
            }
        }
        Ok(TabularPolicy {
            n_states,
            n_actions,
            probs,
        })
    }

    /// The greedy policy of this table softened as in §4.1: `1 − ε` on the most probable
    /// action (first maximum) and `ε / (A − 1)` on each other one.
    pub fn softened(&self, eps: f64) -> Result<Self, PolicyError> {
        if !(0.0..=1.0).contains(&eps) || self.n_actions < 2 {
            return Err(PolicyError::BadEpsilon(eps));
        }
        let other = eps / (self.n_actions - 1) as f64;
        let mut probs = vec![other; self.probs.len()];
        for s in 0..self.n_states {
            probs[s * self.n_actions + self.greedy_action(s) as usize] = 1.0 - eps;
        }
        Ok(TabularPolicy {
            n_states: self.n_states,
            n_actions: self.n_actions,
            probs,
        })
    }

    /// Number of states (rows).
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Number of actions (columns).
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// The action distribution in state `s`. Panics if `s >= n_states` (a programming error).
    pub fn row(&self, s: usize) -> &[f64] {
        &self.probs[s * self.n_actions..(s + 1) * self.n_actions]
    }

    /// `π(a | s)`.
    pub fn prob(&self, s: usize, a: usize) -> f64 {
        self.probs[s * self.n_actions + a]
    }

    /// The most probable action in `s` (first maximum on ties).
    pub fn greedy_action(&self, s: usize) -> u32 {
        first_argmax(self.row(s)) as u32
    }

    /// The greedy action of every state.
    pub fn greedy_actions(&self) -> Vec<u32> {
        (0..self.n_states).map(|s| self.greedy_action(s)).collect()
    }

    /// The whole table, row-major.
    pub fn as_slice(&self) -> &[f64] {
        &self.probs
    }
}

/// The `format` tag of [`TabularGreedyPolicy`]; readers reject any other.
pub const TABULAR_GREEDY_POLICY_FORMAT: &str = "opesel.tabular_greedy_policy.v1";

/// A deterministic policy over discrete states as a JSON artifact: the format tabular FQI
/// writes its candidates in and clients upload tabular candidates in.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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

/// The `format` tag of [`ActionTable`].
pub const ACTION_TABLE_FORMAT: &str = "opesel.action_table.v1";

/// A stochastic (or deterministic: one-hot rows) candidate given by its action probabilities
/// on every state of one evaluation dataset, the SCOPE-RL/OBP convention: one row per step of
/// the dataset in dataset order (episode by episode, the action-less final observation of an
/// episode included; `opesel dataset states ID` lists them). Rows are non-negative and sum to
/// 1 within 1e-6.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ActionTable {
    /// Always [`ACTION_TABLE_FORMAT`].
    pub format: String,
    /// Rows: the number of steps of the dataset.
    pub n_rows: usize,
    /// Columns.
    pub n_actions: usize,
    /// `n_rows × n_actions` probabilities, row-major.
    pub probs: Vec<f64>,
}

impl ActionTable {
    /// Tolerance of a row's sum.
    pub const SUM_TOLERANCE: f64 = 1e-6;

    /// A checked table from row-major probabilities; the error names the first bad row.
    pub fn new(n_actions: usize, probs: Vec<f64>) -> Result<Self, String> {
        if n_actions == 0 {
            return Err("an action table needs at least one column".into());
        }
        if !probs.len().is_multiple_of(n_actions) {
            return Err(format!(
                "{} probabilities do not make rows of {n_actions}",
                probs.len()
            ));
        }
        let table = ActionTable {
            format: ACTION_TABLE_FORMAT.to_owned(),
            n_rows: probs.len() / n_actions,
            n_actions,
            probs,
        };
        table.check()?;
        Ok(table)
    }

    /// Checks the shape and that every row is a distribution.
    pub fn check(&self) -> Result<(), String> {
        if self.format != ACTION_TABLE_FORMAT {
            return Err(format!(
                "action table format {:?}, expected {ACTION_TABLE_FORMAT:?}",
                self.format
            ));
        }
        if self.n_actions == 0 || self.probs.len() != self.n_rows * self.n_actions {
            return Err(format!(
                "action table declares {} × {} but holds {} probabilities",
                self.n_rows,
                self.n_actions,
                self.probs.len()
            ));
        }
        for (r, row) in self.probs.chunks_exact(self.n_actions).enumerate() {
            if let Some((a, p)) = row
                .iter()
                .enumerate()
                .find(|(_, p)| !(p.is_finite() && **p >= 0.0))
            {
                return Err(format!("row {r}: p{a} = {p} is not a probability"));
            }
            let sum: f64 = row.iter().sum();
            if (sum - 1.0).abs() > Self::SUM_TOLERANCE {
                return Err(format!("row {r} sums to {sum}, not 1 (within 1e-6)"));
            }
        }
        Ok(())
    }

    /// Reads `bytes` as a behaviour policy's table for `data`: a valid action table with one
    /// row per step and `data`'s actions that gives every logged action a probability in
    /// (0, 1]; the error names the first step where it does not (message prefixed `: `).
    pub fn behaviour_of(bytes: &[u8], data: &crate::dataset::Dataset) -> Result<Self, String> {
        let table = match Self::decode(bytes) {
            Some(t) => t.map_err(|m| format!(": {m}"))?,
            None => return Err(": not an opesel.action_table.v1 artifact".into()),
        };
        if table.n_actions != data.n_actions || table.n_rows != data.n_steps() {
            return Err(format!(
                ": the behaviour table is {} × {}, the dataset has {} steps and {} actions",
                table.n_rows,
                table.n_actions,
                data.n_steps(),
                data.n_actions
            ));
        }
        let mut row = 0;
        for (e, episode) in data.episodes.iter().enumerate() {
            for (t, step) in episode.steps.iter().enumerate() {
                if let Some(a) = step.action {
                    let p = table.row(row)[a as usize];
                    if p <= 0.0 {
                        return Err(format!(
                            " at episodes[{e}].steps[{t}]: the behaviour table gives the logged \
                             action {a} probability {p}, which must be in (0, 1]"
                        ));
                    }
                }
                row += 1;
            }
        }
        Ok(table)
    }

    /// Row `r`.
    pub fn row(&self, r: usize) -> &[f64] {
        &self.probs[r * self.n_actions..(r + 1) * self.n_actions]
    }

    /// The rows at `steps`, concatenated (`steps.len() × n_actions`).
    pub fn gather(&self, steps: &[usize]) -> Vec<f64> {
        let mut out = Vec::with_capacity(steps.len() * self.n_actions);
        for &s in steps {
            out.extend_from_slice(self.row(s));
        }
        out
    }

    /// The artifact bytes (compact JSON).
    pub fn to_bytes(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_else(|_| unreachable!("plain data always encodes"))
    }

    /// Reads the artifact when `bytes` are one: `None` for any other format, `Some(Err)` for
    /// an action table that is not valid.
    pub fn decode(bytes: &[u8]) -> Option<Result<Self, String>> {
        #[derive(serde::Deserialize)]
        struct Probe {
            format: String,
        }
        let probe: Probe = serde_json::from_slice(bytes).ok()?;
        if probe.format != ACTION_TABLE_FORMAT {
            return None;
        }
        Some(
            serde_json::from_slice::<ActionTable>(bytes)
                .map_err(|e| format!("not an action table: {e}"))
                .and_then(|t| t.check().map(|()| t)),
        )
    }
}

/// A candidate policy artifact decoded and checked against the problem it is to be scored on.
#[derive(Debug, Clone)]
pub enum CandidateArtifact {
    /// Greedy actions indexed by discrete state.
    Tabular(TabularPolicy),
    /// A Q network over state features (greedy policy).
    Neural(crate::nn::Mlp),
    /// Action probabilities on every step of the evaluation dataset (used as given).
    Table(ActionTable),
    /// An ONNX model over state features: greedy (Q-values, an action) or stochastic
    /// (logits, probabilities), evaluated on any state.
    #[cfg(feature = "onnx")]
    Onnx(std::sync::Arc<crate::onnx::OnnxPolicy>),
}

/// The problem a candidate must fit: the evaluation dataset's facts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProblemShape {
    /// Actions of the dataset.
    pub n_actions: usize,
    /// Features of the dataset.
    pub feature_dim: usize,
    /// Discrete states, when the dataset has them.
    pub n_states: Option<usize>,
    /// Steps of the dataset (an action table has one row per step); `None` where the caller
    /// has no dataset, and then no action table is accepted.
    pub n_steps: Option<usize>,
}

impl CandidateArtifact {
    /// Reads a candidate — an [`ActionTable`] or an ONNX model (feature `onnx`) in any study,
    /// else the tabular
    /// (`tabular = true`, [`TabularGreedyPolicy`] JSON) or neural (`ope::nn` bytes) format —
    /// and checks it fits `problem`; the error says what is
    /// wrong in words a user can act on. The one rule the coordinator applies at study
    /// creation and a worker applies before scoring.
    pub fn decode(tabular: bool, bytes: &[u8], problem: ProblemShape) -> Result<Self, String> {
        let ProblemShape {
            n_actions,
            feature_dim,
            n_states,
            n_steps,
        } = problem;
        if crate::onnx::is_onnx(bytes) {
            return Self::decode_onnx(bytes, feature_dim, n_actions);
        }
        if let Some(table) = ActionTable::decode(bytes) {
            let table = table?;
            if table.n_actions != n_actions {
                return Err(format!(
                    "action table has {} actions, the data {n_actions}",
                    table.n_actions
                ));
            }
            let Some(n_steps) = n_steps else {
                return Err("an action table is only meaningful with its dataset".into());
            };
            if table.n_rows != n_steps {
                return Err(format!(
                    "action table has {} rows, the dataset {n_steps} steps (one row per step, \
                     in the order `opesel dataset states` lists)",
                    table.n_rows
                ));
            }
            return Ok(CandidateArtifact::Table(table));
        }
        if tabular {
            let table: TabularGreedyPolicy = serde_json::from_slice(bytes)
                .map_err(|e| format!("not a tabular policy artifact: {e}"))?;
            if table.format != TABULAR_GREEDY_POLICY_FORMAT {
                return Err(format!(
                    "tabular policy format {:?}, expected {TABULAR_GREEDY_POLICY_FORMAT:?}",
                    table.format
                ));
            }
            if table.n_states != table.actions.len() {
                return Err(format!(
                    "tabular policy declares {} states but lists {} actions",
                    table.n_states,
                    table.actions.len()
                ));
            }
            if table.n_actions != n_actions {
                return Err(format!(
                    "tabular policy has {} actions, the data {n_actions}",
                    table.n_actions
                ));
            }
            if let Some(n) = n_states {
                if table.n_states != n {
                    return Err(format!(
                        "tabular policy covers {} states, the data {n}",
                        table.n_states
                    ));
                }
            }
            TabularPolicy::from_greedy_actions(&table.actions, n_actions)
                .map(CandidateArtifact::Tabular)
                .map_err(|e| format!("invalid tabular policy: {e}"))
        } else {
            let net = crate::nn::Mlp::from_bytes(bytes)
                .map_err(|e| format!("not a neural policy artifact: {e}"))?;
            let shape = net.shape();
            if shape.inputs != feature_dim || shape.outputs != n_actions {
                return Err(format!(
                    "neural policy maps {} features to {} actions, the data has {feature_dim} and \
                     {n_actions}",
                    shape.inputs, shape.outputs
                ));
            }
            Ok(CandidateArtifact::Neural(net))
        }
    }
}

impl CandidateArtifact {
    #[cfg(feature = "onnx")]
    fn decode_onnx(bytes: &[u8], feature_dim: usize, n_actions: usize) -> Result<Self, String> {
        let policy = crate::onnx::OnnxPolicy::from_artifact(bytes)
            .map_err(|e| format!("not a usable ONNX policy: {e}"))?;
        policy
            .check_shape(feature_dim, n_actions)
            .map_err(|e| e.to_string())?;
        Ok(CandidateArtifact::Onnx(std::sync::Arc::new(policy)))
    }

    #[cfg(not(feature = "onnx"))]
    fn decode_onnx(_: &[u8], _: usize, _: usize) -> Result<Self, String> {
        Err("this build of opesel reads no ONNX models (the `ope` crate's `onnx` feature)".into())
    }
}

/// Whether a candidate artifact is scored as a stochastic policy, read from its format alone
/// (no model is loaded): an action table (its probabilities are used as given, one-hot rows
/// included) or an ONNX model declared `logits` or `probs`. Every other candidate is a
/// deterministic policy, which the ratio estimators ε-soften: the rule the worker's
/// estimators follow, and the one the report states.
pub fn is_stochastic_artifact(bytes: &[u8]) -> bool {
    if crate::onnx::is_onnx(bytes) {
        return crate::onnx::declared_output(bytes).is_some_and(|o| o.is_stochastic());
    }
    ActionTable::decode(bytes).is_some()
}

/// Index of the first maximum (the reference's `argmax` tie rule); 0 for an empty slice.
pub fn first_argmax(values: &[f64]) -> usize {
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if v > values[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stochastic_candidates_are_told_from_their_format() {
        use crate::onnx::{artifact, OnnxOutput};
        let model = b"\x08\x07 the model";
        let one_hot = ActionTable::new(2, vec![1.0, 0.0]).unwrap().to_bytes();
        assert!(is_stochastic_artifact(&one_hot));
        assert!(is_stochastic_artifact(&artifact(OnnxOutput::Logits, model)));
        assert!(is_stochastic_artifact(&artifact(OnnxOutput::Probs, model)));
        assert!(!is_stochastic_artifact(&artifact(OnnxOutput::Q, model)));
        assert!(!is_stochastic_artifact(&artifact(
            OnnxOutput::Action,
            model
        )));
        // Bare .onnx bytes are read as an `action` model.
        assert!(!is_stochastic_artifact(model));
        let greedy = TabularGreedyPolicy {
            format: TABULAR_GREEDY_POLICY_FORMAT.to_owned(),
            n_states: 2,
            n_actions: 2,
            actions: vec![0, 1],
        };
        assert!(!is_stochastic_artifact(
            &serde_json::to_vec(&greedy).unwrap()
        ));
        assert!(!is_stochastic_artifact(b"OPNN\x01\x00\x00\x00"));
    }

    #[test]
    fn action_tables_are_checked_row_by_row() {
        let t = ActionTable::new(2, vec![0.25, 0.75, 1.0, 0.0]).unwrap();
        assert_eq!((t.n_rows, t.row(1)), (2, &[1.0, 0.0][..]));
        assert_eq!(t.gather(&[1, 0, 1]), vec![1.0, 0.0, 0.25, 0.75, 1.0, 0.0]);
        let back = ActionTable::decode(&t.to_bytes()).unwrap().unwrap();
        assert_eq!(back, t);
        assert!(ActionTable::decode(b"OPNN....").is_none());
        let e = ActionTable::new(2, vec![0.5, 0.5, 0.5, 0.6]).unwrap_err();
        assert!(e.starts_with("row 1 sums to 1.1"), "{e}");
        let e = ActionTable::new(2, vec![-0.5, 1.5]).unwrap_err();
        assert!(e.contains("row 0: p0 = -0.5"), "{e}");
        assert!(ActionTable::new(2, vec![0.5, 0.5 + 1e-7]).is_ok());
        let problem = ProblemShape {
            n_actions: 2,
            feature_dim: 3,
            n_states: None,
            n_steps: Some(3),
        };
        let e = CandidateArtifact::decode(false, &t.to_bytes(), problem).unwrap_err();
        assert!(e.contains("2 rows, the dataset 3 steps"), "{e}");
        let problem = ProblemShape {
            n_steps: Some(2),
            ..problem
        };
        assert!(matches!(
            CandidateArtifact::decode(false, &t.to_bytes(), problem),
            Ok(CandidateArtifact::Table(_))
        ));
    }

    #[test]
    fn greedy_uniform_and_softened_tables() {
        let p = TabularPolicy::from_greedy_actions(&[2, 0], 4).unwrap();
        assert_eq!(p.row(0), &[0.0, 0.0, 1.0, 0.0]);
        assert_eq!(p.greedy_actions(), vec![2, 0]);
        let s = p.softened(0.03).unwrap();
        assert!((s.prob(0, 2) - 0.97).abs() < 1e-15);
        assert!((s.prob(0, 1) - 0.01).abs() < 1e-15);
        assert!((s.row(1).iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert_eq!(s.greedy_action(1), 0);
        let u = TabularPolicy::uniform(3, 8).unwrap();
        assert_eq!(u.prob(2, 7), 0.125);
        assert!(matches!(
            TabularPolicy::from_greedy_actions(&[8], 8),
            Err(PolicyError::ActionOutOfRange { action: 8, .. })
        ));
        assert!(p.softened(1.5).is_err());
        assert!(TabularPolicy::from_table(1, 2, vec![0.5, 0.6]).is_err());
        assert_eq!(first_argmax(&[1.0, 3.0, 3.0]), 1);
    }
}
