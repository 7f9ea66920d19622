//! The multilayer perceptron itself: parameters in one flat `f32` buffer, a forward pass that
//! keeps what backprop needs, and manual backpropagation.
//!
//! Layout: for each layer `l` with `n_in → n_out`, the weights are an `n_in × n_out` row-major
//! block (so a batch forward is `X · W`), followed by `n_out` biases. Hidden layers use ReLU,
//! the output layer is linear. Keeping every parameter in one buffer makes Adam a single
//! vectorised loop and serialisation a straight copy.

use super::aligned::Aligned;
use super::gemm::{matmul, Operand};
use super::rng::Rng;

/// The layer widths of a network: `inputs → hidden… → outputs`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct MlpShape {
    /// Width of the input rows.
    pub inputs: usize,
    /// Widths of the hidden ReLU layers, in order.
    pub hidden: Vec<usize>,
    /// Width of the linear output layer.
    pub outputs: usize,
}

impl MlpShape {
    /// A shape from its parts.
    pub fn new(inputs: usize, hidden: &[usize], outputs: usize) -> Self {
        MlpShape {
            inputs,
            hidden: hidden.to_vec(),
            outputs,
        }
    }

    /// Every layer width from input to output.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = Vec::with_capacity(self.hidden.len() + 2);
        w.push(self.inputs);
        w.extend_from_slice(&self.hidden);
        w.push(self.outputs);
        w
    }

    /// Total number of weights and biases.
    pub fn n_params(&self) -> usize {
        self.widths().windows(2).map(|p| p[0] * p[1] + p[1]).sum()
    }

    /// Floating-point operations of one forward + backward pass over one row, by the usual
    /// 6 × parameters rule (used for GFLOP/s figures).
    pub fn train_flops_per_row(&self) -> f64 {
        6.0 * self.n_params() as f64
    }
}

/// Where one layer's parameters sit in the flat buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct LayerSpan {
    pub n_in: usize,
    pub n_out: usize,
    pub w: usize,
    pub b: usize,
}

impl LayerSpan {
    pub(crate) fn w_range(&self) -> std::ops::Range<usize> {
        self.w..self.w + self.n_in * self.n_out
    }
    pub(crate) fn b_range(&self) -> std::ops::Range<usize> {
        self.b..self.b + self.n_out
    }
}

fn spans(shape: &MlpShape) -> Vec<LayerSpan> {
    let mut at = 0;
    shape
        .widths()
        .windows(2)
        .map(|p| {
            let span = LayerSpan {
                n_in: p[0],
                n_out: p[1],
                w: at,
                b: at + p[0] * p[1],
            };
            at += p[0] * p[1] + p[1];
            span
        })
        .collect()
}

/// A fully connected ReLU network with a linear output layer.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    shape: MlpShape,
    spans: Vec<LayerSpan>,
    params: Aligned,
}

impl Mlp {
    /// A network with Glorot-uniform weights (limit √(6 / (fan_in + fan_out))) and zero biases,
    /// the Keras `Dense` defaults the reference study trained with.
    pub fn glorot(shape: MlpShape, seed: u64) -> Self {
        let spans = spans(&shape);
        let mut params = Aligned::zeros(shape.n_params());
        let mut rng = Rng::new(seed);
        for s in &spans {
            let limit = (6.0 / (s.n_in + s.n_out) as f64).sqrt();
            for w in &mut params[s.w_range()] {
                *w = ((rng.next_f64() * 2.0 - 1.0) * limit) as f32;
            }
        }
        Mlp {
            shape,
            spans,
            params,
        }
    }

    /// A network with the given parameters; `None` when their number does not fit the shape.
    pub fn from_params(shape: MlpShape, params: Vec<f32>) -> Option<Self> {
        if params.len() != shape.n_params() {
            return None;
        }
        let spans = spans(&shape);
        Some(Mlp {
            shape,
            spans,
            params: Aligned::from_slice(&params),
        })
    }

    /// The layer widths.
    pub fn shape(&self) -> &MlpShape {
        &self.shape
    }

    /// All weights and biases in layout order (see the module docs).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Mutable access for the optimiser and for tests.
    pub(crate) fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// Outputs for `rows` input rows (`x.len() == rows × inputs`), `rows × outputs` values.
    /// Rows are processed in blocks so memory stays bounded for any row count.
    pub fn predict(&self, x: &[f32]) -> Vec<f32> {
        let inputs = self.shape.inputs;
        let rows = x.len().checked_div(inputs).unwrap_or(0);
        let mut out = vec![0.0f32; rows * self.shape.outputs];
        let mut tape = Tape::new(&self.shape, PREDICT_BLOCK.min(rows.max(1)));
        for (xb, ob) in x[..rows * inputs]
            .chunks(PREDICT_BLOCK * inputs)
            .zip(out.chunks_mut(PREDICT_BLOCK * self.shape.outputs))
        {
            let n = xb.len() / inputs;
            self.forward(xb, n, &mut tape);
            ob.copy_from_slice(tape.output(n));
        }
        out
    }

    /// Forward pass over `rows` rows of `x`, recording every layer's activations in `tape`.
    pub(crate) fn forward(&self, x: &[f32], rows: usize, tape: &mut Tape) {
        tape.ensure(&self.shape, rows);
        let last = self.spans.len() - 1;
        for (l, s) in self.spans.iter().enumerate() {
            let (before, after) = tape.acts.split_at_mut(l + 1);
            let input: &[f32] = if l == 0 {
                x
            } else {
                &before[l][..rows * s.n_in]
            };
            dense_forward(
                s,
                &self.params,
                input,
                &mut after[0][..rows * s.n_out],
                rows,
                l < last,
            );
        }
    }

    /// Backpropagates the tape's output delta (∂loss/∂output, `rows × outputs`) through the pass last
    /// recorded in `tape` for input `x`, writing ∂loss/∂params into `grad` (overwritten).
    pub(crate) fn backward(&self, x: &[f32], rows: usize, tape: &mut Tape, grad: &mut [f32]) {
        for l in (0..self.spans.len()).rev() {
            dense_backward(self.spans[l], l, &self.params, x, rows, tape, grad);
        }
    }

    /// The layers' places in the parameter buffer, for the structured training step.
    pub(crate) fn spans(&self) -> &[LayerSpan] {
        &self.spans
    }
}

/// One dense layer forward: `out = input · W + b`, then ReLU when `relu`.
pub(crate) fn dense_forward(
    s: &LayerSpan,
    params: &[f32],
    input: &[f32],
    out: &mut [f32],
    rows: usize,
    relu: bool,
) {
    matmul(
        out,
        rows,
        s.n_out,
        s.n_in,
        Operand::plain(input),
        Operand::plain(&params[s.w_range()]),
        false,
    );
    add_bias(out, &params[s.b_range()], relu);
}

/// Adds the bias to every row of `out` and applies ReLU when `relu`.
fn add_bias(out: &mut [f32], bias: &[f32], relu: bool) {
    if relu {
        for row in out.chunks_exact_mut(bias.len()) {
            for (v, b) in row.iter_mut().zip(bias) {
                let z = *v + b;
                // Branch-free select: vectorises (a branchy ReLU cost 4× here).
                *v = if z > 0.0 { z } else { 0.0 };
            }
        }
    } else {
        for row in out.chunks_exact_mut(bias.len()) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += b;
            }
        }
    }
}

/// Column sums of `delta` (`rows × db.len()`) into `db`: the bias gradient.
pub(crate) fn bias_gradient(db: &mut [f32], delta: &[f32]) {
    db.fill(0.0);
    // chunks_exact + zip so the sum vectorises.
    for row in delta.chunks_exact(db.len()) {
        for (g, d) in db.iter_mut().zip(row) {
            *g += d;
        }
    }
}

/// One dense layer backward (layer `l`, input `x` when `l == 0`): its weight and bias
/// gradients and, below the first layer, the delta of the layer beneath.
pub(crate) fn dense_backward(
    s: LayerSpan,
    l: usize,
    params: &[f32],
    x: &[f32],
    rows: usize,
    tape: &mut Tape,
    grad: &mut [f32],
) {
    let input: &[f32] = if l == 0 {
        x
    } else {
        &tape.acts[l][..rows * s.n_in]
    };
    let delta = &tape.deltas[l][..rows * s.n_out];
    // dW = inputᵀ · δ
    matmul(
        &mut grad[s.w_range()],
        s.n_in,
        s.n_out,
        rows,
        Operand::t(input),
        Operand::plain(delta),
        false,
    );
    bias_gradient(&mut grad[s.b_range()], delta);
    if l > 0 {
        let (lower, upper) = tape.deltas.split_at_mut(l);
        let prev = &mut lower[l - 1][..rows * s.n_in];
        // δ_prev = (δ · Wᵀ) ⊙ 1[activation > 0]
        matmul(
            prev,
            rows,
            s.n_in,
            s.n_out,
            Operand::plain(&upper[0][..rows * s.n_out]),
            Operand::t(&params[s.w_range()]),
            false,
        );
        relu_mask(prev, &tape.acts[l][..rows * s.n_in]);
    }
}

/// `d ← d ⊙ 1[a > 0]`: backprop through ReLU, given the layer's activations.
fn relu_mask(d: &mut [f32], act: &[f32]) {
    for (d, a) in d.iter_mut().zip(act) {
        *d = if *a > 0.0 { *d } else { 0.0 };
    }
}

/// Rows per block in [`Mlp::predict`]: large enough for efficient products, small enough to
/// keep a 1000-unit activation block in cache-friendly memory.
const PREDICT_BLOCK: usize = 1024;

/// Reusable activation and gradient buffers for one batch size, so the training loop never
/// allocates.
#[derive(Debug, Clone, Default)]
pub(crate) struct Tape {
    /// `acts[l + 1]` = output of layer `l` (`acts[0]` unused: the input is borrowed).
    pub acts: Vec<Aligned>,
    /// `deltas[l]` = ∂loss/∂(pre-activation output of layer `l`).
    pub deltas: Vec<Aligned>,
    rows: usize,
}

impl Tape {
    pub fn new(shape: &MlpShape, rows: usize) -> Self {
        let mut t = Tape::default();
        t.ensure(shape, rows);
        t
    }

    pub(crate) fn ensure(&mut self, shape: &MlpShape, rows: usize) {
        let widths = shape.widths();
        if self.acts.len() != widths.len() || self.rows < rows {
            self.rows = rows.max(self.rows);
            self.acts = widths
                .iter()
                .map(|w| Aligned::zeros(self.rows * w))
                .collect();
            self.deltas = widths[1..]
                .iter()
                .map(|w| Aligned::zeros(self.rows * w))
                .collect();
        }
    }

    /// The network output of the last forward pass.
    pub fn output(&self, rows: usize) -> &[f32] {
        let last = self.acts.last().expect("tape has layers");
        &last[..rows * (last.len() / self.rows.max(1))]
    }

    /// The last output and the buffer for ∂loss/∂output, borrowed together.
    pub fn output_and_delta(&mut self, rows: usize) -> (&[f32], &mut [f32]) {
        let width = self.deltas.last().map_or(0, |d| d.len() / self.rows.max(1));
        let out = &self.acts.last().expect("tape has layers")[..rows * width];
        let delta = &mut self.deltas.last_mut().expect("tape has layers")[..rows * width];
        (out, delta)
    }
}
