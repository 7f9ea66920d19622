//! The training step without the zero terms: sparse input rows and selected output blocks.
//!
//! The sepsis features are one-hot groups (8 of 21 entries non-zero), a Q-network's loss reads
//! one output of eight (the taken action's) and AM's dynamics net one 21-wide block of 168. A
//! dense step multiplies by all those zeros. This step does the same sums without them:
//! - the first layer adds the weight rows of the non-zero inputs (`h = b + Σ_j x_j·W[j, :]`)
//!   and its weight gradient updates only those rows;
//! - the output layer computes, and backpropagates, only each row's selected block, from a
//!   transposed copy of its weights (one copy per step, so the dot products are contiguous).
//!
//! Outputs outside the selected block are left at zero: no loss reads them. Everything else
//! (hidden layers, biases, Adam) is the dense code. The sums are the same terms in another
//! order, so a fit agrees with the dense step to rounding, and it is as deterministic.

use super::mlp::{bias_gradient, dense_backward, dense_forward, LayerSpan, Mlp, MlpShape, Tape};
use super::simd::{combine_rows, dot, Post};

/// Input density at or below which the first layer runs sparse (sepsis features: 0.38). Above
/// it the dense product's better arithmetic intensity wins.
const SPARSE_DENSITY: f64 = 0.5;

/// The non-zero entries of every input row (compressed sparse rows).
#[derive(Debug, Clone)]
pub(crate) struct SparseRows {
    starts: Vec<usize>,
    entries: Vec<(u32, f32)>,
}

impl SparseRows {
    /// The non-zeros of `x` (`rows × inputs`), or `None` when `x` is too dense to gain.
    pub fn if_sparse(x: &[f32], inputs: usize) -> Option<SparseRows> {
        if inputs == 0 || x.is_empty() {
            return None;
        }
        let nnz = x.iter().filter(|v| **v != 0.0).count();
        if nnz as f64 > SPARSE_DENSITY * x.len() as f64 {
            return None;
        }
        let mut starts = Vec::with_capacity(x.len() / inputs + 1);
        let mut entries = Vec::with_capacity(nnz);
        starts.push(0);
        for row in x.chunks_exact(inputs) {
            for (j, v) in row.iter().enumerate() {
                if *v != 0.0 {
                    entries.push((j as u32, *v));
                }
            }
            starts.push(entries.len());
        }
        Some(SparseRows { starts, entries })
    }

    /// Row `r`'s (column, value) pairs.
    fn row(&self, r: usize) -> &[(u32, f32)] {
        &self.entries[self.starts[r]..self.starts[r + 1]]
    }
}

/// What one fit's steps can skip, decided once per fit.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StepPlan<'a> {
    /// The first layer's inputs are sparse.
    pub sparse: Option<&'a SparseRows>,
    /// The loss reads only block `select[row]` of width `block` of the output.
    pub select: Option<(&'a [u32], usize)>,
}

impl<'a> StepPlan<'a> {
    /// The plan for a network of `shape`: both shortcuts need at least one hidden layer (so
    /// the first and the output layer differ); without one the step is dense.
    pub fn new(
        shape: &MlpShape,
        sparse: Option<&'a SparseRows>,
        select: Option<(&'a [u32], usize)>,
    ) -> Self {
        if shape.hidden.is_empty() {
            return StepPlan::default();
        }
        StepPlan { sparse, select }
    }

    /// True when the step needs the batch's dense input rows.
    pub fn needs_dense_input(&self) -> bool {
        self.sparse.is_none()
    }
}

/// Reused buffers of the structured step.
#[derive(Debug, Clone, Default)]
pub(crate) struct StepScratch {
    /// The output layer's weights transposed (`n_out × n_in`).
    wt: Vec<f32>,
    /// Their gradient, same layout.
    dwt: Vec<f32>,
    /// Per column (of the input or of the output): the batch rows with a non-zero there.
    columns: Vec<Vec<(u32, f32)>>,
    /// A short list of terms.
    terms: Vec<(u32, f32)>,
}

impl StepScratch {
    fn clear_columns(&mut self, n: usize) {
        if self.columns.len() < n {
            self.columns.resize_with(n, Vec::new);
        }
        for c in &mut self.columns {
            c.clear();
        }
    }
}

/// `dst (cols × rows) = srcᵀ` for `src` stored `rows × cols`.
fn transpose(dst: &mut Vec<f32>, src: &[f32], rows: usize, cols: usize) {
    dst.resize(rows * cols, 0.0);
    for (i, row) in src.chunks_exact(cols).enumerate() {
        for (j, v) in row.iter().enumerate() {
            dst[j * rows + i] = *v;
        }
    }
}

/// Forward pass over the batch rows `idx` (dataset row numbers); `xb` holds their dense
/// inputs when [`StepPlan::needs_dense_input`].
pub(crate) fn forward(
    model: &Mlp,
    plan: &StepPlan<'_>,
    idx: &[usize],
    xb: &[f32],
    tape: &mut Tape,
    scratch: &mut StepScratch,
) {
    let n = idx.len();
    tape.ensure(model.shape(), n);
    let params = model.params();
    let spans = model.spans();
    let last = spans.len() - 1;
    for (l, s) in spans.iter().enumerate() {
        let (before, after) = tape.acts.split_at_mut(l + 1);
        let out = &mut after[0][..n * s.n_out];
        match (l, plan.sparse, plan.select) {
            (0, Some(sparse), _) => {
                // h = ReLU(b + Σ_j x_j·W[j, :]) over the row's non-zeros (layer 0 is hidden).
                let w = &params[s.w_range()];
                let bias = &params[s.b_range()];
                for (row, &r) in out.chunks_exact_mut(s.n_out).zip(idx) {
                    combine_rows(row, w, sparse.row(r), Some(bias), Post::Relu);
                }
            }
            (l, _, Some((select, block))) if l == last => {
                transpose(&mut scratch.wt, &params[s.w_range()], s.n_in, s.n_out);
                let bias = &params[s.b_range()];
                let input = &before[l][..n * s.n_in];
                out.fill(0.0);
                for ((o, h), &r) in out
                    .chunks_exact_mut(s.n_out)
                    .zip(input.chunks_exact(s.n_in))
                    .zip(idx)
                {
                    let b0 = select[r] as usize * block;
                    for c in b0..b0 + block {
                        o[c] = bias[c] + dot(h, &scratch.wt[c * s.n_in..(c + 1) * s.n_in]);
                    }
                }
            }
            _ => {
                let input: &[f32] = if l == 0 { xb } else { &before[l][..n * s.n_in] };
                dense_forward(s, params, input, out, n, l < last);
            }
        }
    }
}

/// Backpropagates the tape's output delta through the pass [`forward`] recorded for the same
/// `idx`, `xb` and `scratch`, writing ∂loss/∂params into `grad` (overwritten).
pub(crate) fn backward(
    model: &Mlp,
    plan: &StepPlan<'_>,
    idx: &[usize],
    xb: &[f32],
    tape: &mut Tape,
    grad: &mut [f32],
    scratch: &mut StepScratch,
) {
    let n = idx.len();
    let params = model.params();
    let spans = model.spans();
    let last = spans.len() - 1;
    for l in (0..spans.len()).rev() {
        let s: LayerSpan = spans[l];
        match (l, plan.sparse, plan.select) {
            (0, Some(sparse), _) => {
                // dW[j, :] = Σ_rows x_j·δ_row, gathered per input column; no delta below.
                scratch.clear_columns(s.n_in);
                for (k, &r) in idx.iter().enumerate() {
                    for &(j, v) in sparse.row(r) {
                        scratch.columns[j as usize].push((k as u32, v));
                    }
                }
                let delta = &tape.deltas[0][..n * s.n_out];
                let dw = &mut grad[s.w_range()];
                for (d, terms) in dw.chunks_exact_mut(s.n_out).zip(&scratch.columns) {
                    combine_rows(d, delta, terms, None, Post::Keep);
                }
                scratch.terms.clear();
                scratch.terms.extend((0..n as u32).map(|k| (k, 1.0)));
                combine_rows(
                    &mut grad[s.b_range()],
                    delta,
                    &scratch.terms,
                    None,
                    Post::Keep,
                );
            }
            (l, _, Some((select, block))) if l == last => {
                // Only the selected block of δ is non-zero: gather it per output column.
                scratch.clear_columns(s.n_out);
                let (lower, upper) = tape.deltas.split_at_mut(l);
                let delta = &upper[0][..n * s.n_out];
                let prev = &mut lower[l - 1][..n * s.n_in];
                let input = &tape.acts[l][..n * s.n_in];
                for (((k, d), p), &r) in delta
                    .chunks_exact(s.n_out)
                    .enumerate()
                    .zip(prev.chunks_exact_mut(s.n_in))
                    .zip(idx)
                {
                    let b0 = select[r] as usize * block;
                    scratch.terms.clear();
                    for (c, dc) in d.iter().enumerate().skip(b0).take(block) {
                        scratch.columns[c].push((k as u32, *dc));
                        scratch.terms.push((c as u32, *dc));
                    }
                    // δ_prev = (Σ_c δ_c·W[:, c]) ⊙ 1[h > 0]
                    let h = &input[k * s.n_in..(k + 1) * s.n_in];
                    combine_rows(p, &scratch.wt, &scratch.terms, None, Post::MaskBy(h));
                }
                scratch.dwt.resize(s.n_in * s.n_out, 0.0);
                for (dwt, terms) in scratch.dwt.chunks_exact_mut(s.n_in).zip(&scratch.columns) {
                    combine_rows(dwt, input, terms, None, Post::Keep);
                }
                let dw = &mut grad[s.w_range()];
                for (c, col) in scratch.dwt.chunks_exact(s.n_in).enumerate() {
                    for (i, v) in col.iter().enumerate() {
                        dw[i * s.n_out + c] = *v;
                    }
                }
                bias_gradient(&mut grad[s.b_range()], delta);
            }
            _ => dense_backward(s, l, params, xb, n, tape, grad),
        }
    }
}
