//! ONNX candidate policies: a network from float32 features `(batch, d)` to Q-values, logits,
//! probabilities or a greedy action, run by tract (pure Rust) on any batch of states.
//!
//! Why it lives here: the coordinator checks an uploaded model against the study's dataset
//! when the study is created, and every worker job evaluates it, so both run this one
//! evaluator. The artifact format is always known (any build recognises an ONNX candidate);
//! the evaluator, [`OnnxPolicy`], is behind `ope`'s `onnx` feature so that `ope`'s own builds
//! and benches do not compile the runtime.
//!
//! What a model means ([`OnnxOutput`]): `q` and `action` are deterministic (the greedy action
//! `argmax_a Q(x, a)`, first maximum on ties, or the action the model returns), `logits` is
//! `softmax(z)` and `probs` is used as given (rows non-negative, summing to 1 within 1e-6).
//! [`OnnxPolicy::probs`] gives `π(a | x)` on any rows, one-hot for the deterministic forms.
//!
//! The artifact ([`ONNX_POLICY_FORMAT`]) is one JSON header line, `{"format":
//! "opesel.onnx_policy.v1", "output": "q"}` and a newline, followed by the `.onnx` file's bytes
//! unchanged. Bare `.onnx` bytes are read too when their output is an integer tensor (the
//! greedy action of a d3rlpy `save_policy` export): a float output needs the header to say
//! what it is.
//!
//! A model that tract cannot read is an [`OnnxError`], never a panic: loading and every run
//! are guarded with `catch_unwind`, and tensors kept in external files are refused (the
//! weights must be inside the uploaded bytes; nothing is read from the disk).

#[cfg(feature = "onnx")]
mod eval;
#[cfg(feature = "onnx")]
pub use eval::OnnxPolicy;

use thiserror::Error;

/// The `format` of the artifact's header line.
pub const ONNX_POLICY_FORMAT: &str = "opesel.onnx_policy.v1";

/// Tolerance of a `probs` row's sum, as for action tables.
pub const SUM_TOLERANCE: f64 = 1e-6;

/// What the model's output is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnnxOutput {
    /// One Q-value per action, `(batch, n_actions)`; the policy is the greedy action.
    Q,
    /// Unnormalised log-probabilities, `(batch, n_actions)`; the policy is their softmax.
    Logits,
    /// Action probabilities, `(batch, n_actions)`, used as given.
    Probs,
    /// The action taken, `(batch,)` or `(batch, 1)`, an integer (or integral float) in
    /// `0..n_actions`: d3rlpy's `save_policy` export.
    Action,
}

impl OnnxOutput {
    /// Whether the policy is stochastic (scored with `π(a|x)`, never ε-softened).
    pub fn is_stochastic(self) -> bool {
        matches!(self, OnnxOutput::Logits | OnnxOutput::Probs)
    }

    /// The name used on the command line and in the artifact header.
    pub fn name(self) -> &'static str {
        match self {
            OnnxOutput::Q => "q",
            OnnxOutput::Logits => "logits",
            OnnxOutput::Probs => "probs",
            OnnxOutput::Action => "action",
        }
    }
}

/// Why an ONNX policy could not be read or evaluated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OnnxError {
    /// The bytes are not a model this evaluator can run as a policy.
    #[error("{0}")]
    Model(String),
    /// The model does not fit the problem (feature or action count).
    #[error("{0}")]
    Shape(String),
    /// The model gave an unusable output on input row `row`.
    #[error("row {row}: {message}")]
    Output {
        /// The input row.
        row: usize,
        /// What is wrong with its output.
        message: String,
    },
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[cfg_attr(not(feature = "onnx"), allow(dead_code))]
pub(crate) struct Header {
    pub(crate) format: String,
    pub(crate) output: OnnxOutput,
}

/// The artifact bytes of an `.onnx` model read as `output`.
pub fn artifact(output: OnnxOutput, model: &[u8]) -> Vec<u8> {
    let header = Header {
        format: ONNX_POLICY_FORMAT.to_owned(),
        output,
    };
    let mut out = serde_json::to_vec(&header).unwrap_or_else(|_| unreachable!("plain data"));
    out.push(b'\n');
    out.extend_from_slice(model);
    out
}

/// Whether `bytes` are an ONNX policy artifact or bare `.onnx` bytes (a protobuf
/// `ModelProto`, whose first field is the varint `ir_version`), to be read by
/// [`OnnxPolicy::from_artifact`]. opesel's other formats start with `OPNN` or `{` and a
/// `format` other than [`ONNX_POLICY_FORMAT`].
pub fn is_onnx(bytes: &[u8]) -> bool {
    bytes.first() == Some(&0x08) || split_header(bytes).is_some()
}

/// The output an ONNX policy artifact's header declares, read without loading the model;
/// `None` for bare `.onnx` bytes (read as an `action` model, the only bare form accepted) and
/// for anything else.
pub fn declared_output(bytes: &[u8]) -> Option<OnnxOutput> {
    let (line, _) = split_header(bytes)?;
    serde_json::from_slice::<Header>(line)
        .ok()
        .map(|h| h.output)
}

/// The header line and the model bytes, when `bytes` start with an ONNX policy header.
pub(crate) fn split_header(bytes: &[u8]) -> Option<(&[u8], &[u8])> {
    if !bytes.starts_with(b"{") {
        return None;
    }
    let end = bytes.iter().take(4096).position(|&b| b == b'\n')?;
    let line = &bytes[..end];
    let probe = b"\"opesel.onnx_policy.";
    line.windows(probe.len())
        .any(|w| w == probe)
        .then(|| (line, &bytes[end + 1..]))
}
