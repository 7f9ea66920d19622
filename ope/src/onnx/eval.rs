//! The evaluator of ONNX policies (feature `onnx`): tract loads, compiles and runs the model.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::Arc;

use tract_onnx::pb;
use tract_onnx::prelude::{
    tvec, DatumType, Framework, InferenceFact, InferenceModelExt, IntoRunnable, IntoTValue, Tensor,
    ToDim, TractError, TractResult, TypedRunnableModel,
};

use super::{split_header, Header, OnnxError, OnnxOutput, ONNX_POLICY_FORMAT, SUM_TOLERANCE};

/// Rows per run of the model (bounds the runtime's memory on large datasets).
const CHUNK_ROWS: usize = 4096;

/// An ONNX model ready to evaluate as a policy.
#[derive(Clone)]
pub struct OnnxPolicy {
    plan: Arc<TypedRunnableModel>,
    output: OnnxOutput,
    inputs: usize,
    /// Output columns: `n_actions` (q, logits, probs) or 1 (action).
    width: usize,
    /// The batch size the graph is fixed to, if any (inputs are run in chunks of it, padded).
    fixed_batch: Option<usize>,
}

impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("output", &self.output)
            .field("inputs", &self.inputs)
            .field("width", &self.width)
            .field("fixed_batch", &self.fixed_batch)
            .finish_non_exhaustive()
    }
}

/// Refuses every tensor stored outside the model (tract would read it from the disk).
struct NoExternalData;

impl tract_onnx::data_resolver::ModelDataResolver for NoExternalData {
    fn read_bytes_from_path(
        &self,
        _buf: &mut Vec<u8>,
        _p: &Path,
        _offset: usize,
        _length: Option<usize>,
    ) -> TractResult<()> {
        Err(TractError::msg(
            "the model keeps tensors in external files: save it with the weights inside",
        ))
    }

    fn read_external(
        &self,
        _buf: &mut Vec<u8>,
        _model_dir: &str,
        location: &str,
        _offset: usize,
        _length: Option<usize>,
    ) -> TractResult<()> {
        Err(TractError::msg(format!(
            "the model keeps tensor data in the external file {location:?}: save it with the \
             weights inside"
        )))
    }
}

/// Runs `f`, turning a panic of the runtime into an error.
fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, OnnxError>) -> Result<T, OnnxError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let detail = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "no message".into());
            Err(OnnxError::Model(format!(
                "the ONNX runtime failed while {what} ({detail})"
            )))
        }
    }
}

fn model_error(context: &str) -> impl Fn(TractError) -> OnnxError + '_ {
    move |e| OnnxError::Model(format!("{context}: {e:#}"))
}

/// `(d, fixed batch)` of the model's only graph input, which must be float32 `(batch, d)`.
fn input_shape(proto: &pb::ModelProto) -> Result<(usize, Option<usize>), OnnxError> {
    use pb::tensor_shape_proto::dimension::Value;
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| OnnxError::Model("the model has no graph".into()))?;
    let initialised: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !initialised.contains(i.name.as_str()))
        .collect();
    let [input] = inputs[..] else {
        return Err(OnnxError::Model(format!(
            "the model has {} inputs; a policy takes one, the float32 features (batch, d)",
            inputs.len()
        )));
    };
    if graph.output.len() != 1 {
        return Err(OnnxError::Model(format!(
            "the model has {} outputs; a policy gives one",
            graph.output.len()
        )));
    }
    let Some(pb::type_proto::Value::TensorType(t)) =
        input.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        return Err(OnnxError::Model(format!(
            "input {:?} is not a tensor",
            input.name
        )));
    };
    if t.elem_type != pb::tensor_proto::DataType::Float as i32 {
        let name = pb::tensor_proto::DataType::try_from(t.elem_type)
            .map(|d| format!("{d:?}"))
            .unwrap_or_else(|_| t.elem_type.to_string());
        return Err(OnnxError::Model(format!(
            "input {:?} is {name}; a policy takes float32 features",
            input.name
        )));
    }
    let dims = t.shape.as_ref().map(|s| &s.dim[..]).unwrap_or_default();
    let dim = |i: usize| match dims.get(i).and_then(|d| d.value.as_ref()) {
        Some(Value::DimValue(v)) if *v > 0 => Some(*v as usize),
        _ => None,
    };
    if dims.len() != 2 {
        return Err(OnnxError::Model(format!(
            "input {:?} has rank {}; a policy takes features of shape (batch, d)",
            input.name,
            dims.len()
        )));
    }
    let d = dim(1).ok_or_else(|| {
        OnnxError::Model(format!(
            "input {:?} does not declare its feature count (shape (batch, d) with a fixed d)",
            input.name
        ))
    })?;
    Ok((d, dim(0)))
}

impl OnnxPolicy {
    /// Reads a policy artifact: the header line and the model, or bare `.onnx` bytes whose
    /// output is an integer action.
    pub fn from_artifact(bytes: &[u8]) -> Result<Self, OnnxError> {
        if let Some((line, model)) = split_header(bytes) {
            let header: Header = serde_json::from_slice(line)
                .map_err(|e| OnnxError::Model(format!("ONNX policy header: {e}")))?;
            if header.format != ONNX_POLICY_FORMAT {
                return Err(OnnxError::Model(format!(
                    "ONNX policy format {:?}, expected {ONNX_POLICY_FORMAT:?}",
                    header.format
                )));
            }
            return Self::from_model(model, header.output);
        }
        let policy = Self::load(bytes, None)?;
        if policy.output != OnnxOutput::Action {
            return Err(OnnxError::Model(
                "a bare .onnx model with a float output could give Q-values, logits or \
                 probabilities: upload it with `opesel policy upload FILE --format onnx \
                 --output q|logits|probs`, which stores it with that declaration"
                    .into(),
            ));
        }
        Ok(policy)
    }

    /// Reads `.onnx` bytes as a policy whose output is `output`.
    pub fn from_model(model: &[u8], output: OnnxOutput) -> Result<Self, OnnxError> {
        Self::load(model, Some(output))
    }

    /// Loads and compiles the model; `output: None` reads an integer output as an action and
    /// a float one as Q-values (for [`Self::from_artifact`] to refuse).
    fn load(model: &[u8], output: Option<OnnxOutput>) -> Result<Self, OnnxError> {
        guarded("reading the model", || {
            let mut onnx = tract_onnx::onnx();
            onnx.provider = Arc::new(NoExternalData);
            let proto = onnx
                .proto_model_for_read(&mut &model[..])
                .map_err(model_error("not an ONNX model"))?;
            let (inputs, fixed_batch) = input_shape(&proto)?;
            let inference = onnx
                .model_for_proto_model(&proto)
                .map_err(model_error("the ONNX graph cannot be read"))?;
            let batch = match fixed_batch {
                Some(b) => b.to_dim(),
                None => inference.sym("batch").to_dim(),
            };
            let fact = InferenceFact::dt_shape(DatumType::F32, tvec![batch, inputs.to_dim()]);
            let typed = inference
                .with_input_fact(0, fact)
                .and_then(|m| m.into_optimized())
                .map_err(model_error("the ONNX graph cannot be compiled"))?;
            let out = typed
                .output_fact(0)
                .map_err(model_error("the ONNX graph has no output"))?
                .clone();
            let integer = out.datum_type.is_integer();
            let float = out.datum_type.is_float();
            let output = output.unwrap_or(if integer {
                OnnxOutput::Action
            } else {
                OnnxOutput::Q
            });
            let rank = out.rank();
            let cols = if rank == 2 {
                out.shape[1].as_i64().map(|v| v as usize)
            } else {
                None
            };
            let width = match output {
                OnnxOutput::Action => {
                    if !(integer || float) {
                        return Err(OnnxError::Model(format!(
                            "the output is {:?}; an action is an integer",
                            out.datum_type
                        )));
                    }
                    if !(rank == 1 || (rank == 2 && cols == Some(1))) {
                        return Err(OnnxError::Model(format!(
                            "the output has shape {:?}; an action output is (batch,) or \
                             (batch, 1)",
                            out.shape
                        )));
                    }
                    1
                }
                OnnxOutput::Q | OnnxOutput::Logits | OnnxOutput::Probs => {
                    if !float {
                        return Err(OnnxError::Model(format!(
                            "the output is {:?}; {} are floats (an integer output is \
                             `--output action`)",
                            out.datum_type,
                            match output {
                                OnnxOutput::Q => "Q-values",
                                OnnxOutput::Logits => "logits",
                                _ => "probabilities",
                            }
                        )));
                    }
                    match cols {
                        Some(a) if a > 0 => a,
                        _ => {
                            return Err(OnnxError::Model(format!(
                                "the output has shape {:?}; `{}` is (batch, n_actions) with a \
                                 fixed n_actions",
                                out.shape,
                                output.name()
                            )))
                        }
                    }
                }
            };
            let plan = typed
                .into_runnable()
                .map_err(model_error("the ONNX graph cannot be planned"))?;
            Ok(OnnxPolicy {
                plan,
                output,
                inputs,
                width,
                fixed_batch,
            })
        })
    }

    /// What the output is.
    pub fn output(&self) -> OnnxOutput {
        self.output
    }

    /// Whether the policy is stochastic (logits or probabilities).
    pub fn is_stochastic(&self) -> bool {
        self.output.is_stochastic()
    }

    /// The feature count `d` of the input.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Output columns: `n_actions` for q, logits and probs, 1 for an action.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Checks the model fits `feature_dim` features and `n_actions` actions.
    pub fn check_shape(&self, feature_dim: usize, n_actions: usize) -> Result<(), OnnxError> {
        if self.inputs != feature_dim {
            return Err(OnnxError::Shape(format!(
                "the ONNX model takes {} features, the data has {feature_dim}",
                self.inputs
            )));
        }
        if self.output != OnnxOutput::Action && self.width != n_actions {
            return Err(OnnxError::Shape(format!(
                "the ONNX model gives {} {} per row, the data has {n_actions} actions",
                self.width,
                self.output.name()
            )));
        }
        Ok(())
    }

    /// The model's raw output on `x` (`rows × d`, row-major), `rows × width` as f64.
    pub fn run(&self, x: &[f32]) -> Result<Vec<f64>, OnnxError> {
        let d = self.inputs;
        if !x.len().is_multiple_of(d) {
            return Err(OnnxError::Shape(format!(
                "{} feature values do not make rows of {d}",
                x.len()
            )));
        }
        let rows = x.len() / d;
        let chunk = self.fixed_batch.unwrap_or(CHUNK_ROWS);
        let mut out = Vec::with_capacity(rows * self.width);
        let mut padded = Vec::new();
        for (c, block) in x.chunks(chunk * d).enumerate() {
            let n = block.len() / d;
            let input = if self.fixed_batch.is_some() && n < chunk {
                padded.clear();
                padded.extend_from_slice(block);
                padded.resize(chunk * d, 0.0);
                &padded[..]
            } else {
                block
            };
            let values = guarded("running the model", || {
                let fail = |e: TractError| OnnxError::Output {
                    row: c * chunk,
                    message: format!("the ONNX model failed: {e:#}"),
                };
                let tensor = Tensor::from_shape(&[input.len() / d, d], input).map_err(fail)?;
                let result = self.plan.run(tvec![tensor.into_tvalue()]).map_err(fail)?;
                let first = result.first().ok_or_else(|| OnnxError::Output {
                    row: c * chunk,
                    message: "the ONNX model returned nothing".into(),
                })?;
                let cast = first.cast_to::<f64>().map_err(fail)?;
                let values = cast.to_plain_array_view::<f64>().map_err(fail)?;
                Ok(values.iter().copied().collect::<Vec<f64>>())
            })?;
            let expected = (input.len() / d) * self.width;
            if values.len() != expected {
                return Err(OnnxError::Output {
                    row: c * chunk,
                    message: format!(
                        "the ONNX model returned {} values for {} rows of width {}",
                        values.len(),
                        input.len() / d,
                        self.width
                    ),
                });
            }
            out.extend_from_slice(&values[..n * self.width]);
        }
        Ok(out)
    }

    /// The greedy action on every row of `x` (q: first maximum; action: as returned), checked
    /// to be below `n_actions`. A stochastic policy has no greedy action here (an error).
    pub fn greedy_actions(&self, x: &[f32], n_actions: usize) -> Result<Vec<u32>, OnnxError> {
        let raw = self.run(x)?;
        match self.output {
            OnnxOutput::Q => raw
                .chunks_exact(self.width)
                .enumerate()
                .map(|(row, q)| {
                    if let Some(a) = q.iter().position(|v| !v.is_finite()) {
                        return Err(OnnxError::Output {
                            row,
                            message: format!("Q-value {a} is {}, not finite", q[a]),
                        });
                    }
                    Ok(crate::policy::first_argmax(q) as u32)
                })
                .collect(),
            OnnxOutput::Action => raw
                .iter()
                .enumerate()
                .map(|(row, &a)| {
                    if a.is_finite() && a >= 0.0 && a.fract() == 0.0 && a < n_actions as f64 {
                        Ok(a as u32)
                    } else {
                        Err(OnnxError::Output {
                            row,
                            message: format!("action {a} is not one of 0..{n_actions}"),
                        })
                    }
                })
                .collect(),
            OnnxOutput::Logits | OnnxOutput::Probs => Err(OnnxError::Model(format!(
                "a `{}` policy is stochastic: it has probabilities, not one action",
                self.output.name()
            ))),
        }
    }

    /// `π(a | x)` on every row of `x`: `rows × n_actions`, row-major. One-hot for q and action,
    /// `softmax` of logits, probabilities as given (checked non-negative, summing to 1 within
    /// 1e-6). The error names the first row with an unusable output.
    pub fn probs(&self, x: &[f32], n_actions: usize) -> Result<Vec<f64>, OnnxError> {
        if matches!(self.output, OnnxOutput::Q | OnnxOutput::Action) {
            let actions = self.greedy_actions(x, n_actions)?;
            let mut out = vec![0.0; actions.len() * n_actions];
            for (row, a) in actions.iter().enumerate() {
                out[row * n_actions + *a as usize] = 1.0;
            }
            return Ok(out);
        }
        if self.width != n_actions {
            return Err(OnnxError::Shape(format!(
                "the ONNX model gives {} {} per row, the data has {n_actions} actions",
                self.width,
                self.output.name()
            )));
        }
        let mut raw = self.run(x)?;
        for (row, r) in raw.chunks_exact_mut(n_actions).enumerate() {
            if let Some(a) = r.iter().position(|v| !v.is_finite()) {
                return Err(OnnxError::Output {
                    row,
                    message: format!("{} {a} is {}, not finite", self.output.name(), r[a]),
                });
            }
            match self.output {
                OnnxOutput::Logits => softmax_in_place(r),
                _ => {
                    if let Some(a) = r.iter().position(|p| *p < 0.0) {
                        return Err(OnnxError::Output {
                            row,
                            message: format!("p{a} = {} is negative", r[a]),
                        });
                    }
                    let sum: f64 = r.iter().sum();
                    if (sum - 1.0).abs() > SUM_TOLERANCE {
                        return Err(OnnxError::Output {
                            row,
                            message: format!("the probabilities sum to {sum}, not 1 (within 1e-6)"),
                        });
                    }
                }
            }
        }
        Ok(raw)
    }

    /// Checks the model on every state of `data` (every step's features, in dataset order):
    /// it fits the data's features and actions and gives a usable output on each state. The
    /// error names the first bad step as `episodes[e].steps[t]`.
    pub fn check_on(&self, data: &crate::dataset::Dataset) -> Result<(), OnnxError> {
        self.check_shape(data.feature_dim, data.n_actions)?;
        let x: Vec<f32> = data
            .episodes
            .iter()
            .flat_map(|e| &e.steps)
            .flat_map(|s| s.features.iter().copied())
            .collect();
        match self.probs(&x, data.n_actions) {
            Ok(_) => Ok(()),
            Err(OnnxError::Output { row, message }) => {
                let mut left = row;
                for (e, episode) in data.episodes.iter().enumerate() {
                    if left < episode.steps.len() {
                        return Err(OnnxError::Shape(format!(
                            "on the state of episodes[{e}].steps[{left}]: {message}"
                        )));
                    }
                    left -= episode.steps.len();
                }
                Err(OnnxError::Output { row, message })
            }
            Err(other) => Err(other),
        }
    }
}

/// `softmax` of one row, in place, in f64 (shifted by the maximum).
fn softmax_in_place(row: &mut [f64]) {
    let max = row.iter().fold(f64::NEG_INFINITY, |m, v| m.max(*v));
    let mut sum = 0.0;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in row.iter_mut() {
        *v /= sum;
    }
}
