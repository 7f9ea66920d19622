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
//!
//! Each product runs over the whole minibatch strip by strip ([`combine_batch`]): a strip of
//! the weights (or of the deltas) stays in the first-level cache while all 64 rows use it. The
//! previous row-by-row loops are kept in [`super::step_reference`]: every element gets the same
//! operations in the same order from both, and the tests compare them bit for bit.

use super::mlp::{bias_gradient, dense_backward, dense_forward, LayerSpan, Mlp, MlpShape, Tape};
use super::simd::{combine_batch, dot, dot4, scale_rows_masked, Post};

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
    pub(super) fn row(&self, r: usize) -> &[(u32, f32)] {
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
    /// Run the row-by-row reference loops ([`super::step_reference`]) instead.
    pub reference: bool,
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
        StepPlan {
            sparse,
            select,
            reference: false,
        }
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
    pub(super) wt: Vec<f32>,
    /// Their gradient, same layout.
    pub(super) dwt: Vec<f32>,
    /// Per column (of the input or of the output): the batch rows with a non-zero there
    /// (the reference step's layout).
    pub(super) columns: Vec<Vec<(u32, f32)>>,
    /// A short list of terms.
    pub(super) terms: Vec<(u32, f32)>,
    /// Terms of each row of a batch product, compressed: row `i` is
    /// `entries[starts[i]..starts[i + 1]]`.
    starts: Vec<u32>,
    entries: Vec<(u32, f32)>,
    /// The same per column.
    col_starts: Vec<u32>,
    col_entries: Vec<(u32, f32)>,
    /// Fill positions of a counting sort.
    cursor: Vec<u32>,
}

impl StepScratch {
    pub(super) fn clear_columns(&mut self, n: usize) {
        if self.columns.len() < n {
            self.columns.resize_with(n, Vec::new);
        }
        for c in &mut self.columns {
            c.clear();
        }
    }
}

/// Regroups `(column, value)` terms given row by row into terms per column (`n` of them),
/// `(row, value)` in increasing row order — what pushing each row's terms onto per-column lists
/// gives — compressed into `starts` (`n + 1` offsets) and `entries`.
fn by_column<'t>(
    n: usize,
    rows: impl Iterator<Item = &'t [(u32, f32)]> + Clone,
    cursor: &mut Vec<u32>,
    starts: &mut Vec<u32>,
    entries: &mut Vec<(u32, f32)>,
) {
    cursor.clear();
    cursor.resize(n + 1, 0);
    for row in rows.clone() {
        for &(j, _) in row {
            cursor[j as usize + 1] += 1;
        }
    }
    for j in 0..n {
        cursor[j + 1] += cursor[j];
    }
    starts.clear();
    starts.extend_from_slice(cursor);
    entries.clear();
    entries.resize(cursor[n] as usize, (0, 0.0));
    for (k, row) in rows.enumerate() {
        for &(j, v) in row {
            let at = &mut cursor[j as usize];
            entries[*at as usize] = (k as u32, v);
            *at += 1;
        }
    }
}

/// `dst (cols × rows) = srcᵀ` for `src` stored `rows × cols`.
pub(super) fn transpose(dst: &mut Vec<f32>, src: &[f32], rows: usize, cols: usize) {
    dst.resize(rows * cols, 0.0);
    transpose_into(dst, src, rows, cols);
}

/// [`transpose`] into a slice of `rows × cols` elements.
fn transpose_into(dst: &mut [f32], src: &[f32], rows: usize, cols: usize) {
    for (j, out) in dst[..rows * cols].chunks_exact_mut(rows).enumerate() {
        for (d, row) in out.iter_mut().zip(src.chunks_exact(cols)) {
            *d = row[j];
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
    if plan.reference {
        return super::step_reference::forward(model, plan, idx, xb, tape, scratch);
    }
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
                // h = ReLU(b + Σ_j x_j·W[j, :]) over each row's non-zeros (layer 0 is hidden).
                scratch.starts.clear();
                scratch.entries.clear();
                scratch.starts.push(0);
                for &r in idx {
                    scratch.entries.extend_from_slice(sparse.row(r));
                    scratch.starts.push(scratch.entries.len() as u32);
                }
                combine_batch(
                    out,
                    s.n_out,
                    &params[s.w_range()],
                    &scratch.starts,
                    &scratch.entries,
                    Some(&params[s.b_range()]),
                    Post::Relu,
                );
            }
            (l, _, Some((select, block))) if l == last => {
                transpose(&mut scratch.wt, &params[s.w_range()], s.n_in, s.n_out);
                let bias = &params[s.b_range()];
                let input = &before[l][..n * s.n_in];
                out.fill(0.0);
                // Every (row, selected output) pair, four dots at a time.
                let wt = &scratch.wt;
                let pairs = idx.iter().enumerate().flat_map(|(k, &r)| {
                    let b0 = select[r] as usize * block;
                    (b0..b0 + block).map(move |c| (k, c))
                });
                let (h, w) = (
                    |k: usize| &input[k * s.n_in..(k + 1) * s.n_in],
                    |c: usize| &wt[c * s.n_in..(c + 1) * s.n_in],
                );
                let mut quad = [(0usize, 0usize); 4];
                let mut filled = 0;
                for pair in pairs {
                    quad[filled] = pair;
                    filled += 1;
                    if filled == 4 {
                        let d = dot4(quad.map(|(k, _)| h(k)), quad.map(|(_, c)| w(c)));
                        for ((k, c), d) in quad.into_iter().zip(d) {
                            out[k * s.n_out + c] = bias[c] + d;
                        }
                        filled = 0;
                    }
                }
                for &(k, c) in &quad[..filled] {
                    out[k * s.n_out + c] = bias[c] + dot(h(k), w(c));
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
    if plan.reference {
        return super::step_reference::backward(model, plan, idx, xb, tape, grad, scratch);
    }
    let n = idx.len();
    let params = model.params();
    let spans = model.spans();
    let last = spans.len() - 1;
    for l in (0..spans.len()).rev() {
        let s: LayerSpan = spans[l];
        match (l, plan.sparse, plan.select) {
            (0, Some(sparse), _) => {
                // dW[j, :] = Σ_rows x_j·δ_row per input column j, then the bias row
                // Σ_rows 1·δ_row (the bias follows the weights in the buffer); no delta below.
                let StepScratch {
                    col_starts,
                    col_entries,
                    cursor,
                    ..
                } = scratch;
                by_column(
                    s.n_in,
                    idx.iter().map(|&r| sparse.row(r)),
                    cursor,
                    col_starts,
                    col_entries,
                );
                col_entries.extend((0..n as u32).map(|k| (k, 1.0)));
                col_starts.push(col_entries.len() as u32);
                debug_assert_eq!(s.b, s.w + s.n_in * s.n_out);
                combine_batch(
                    &mut grad[s.w..s.b + s.n_out],
                    s.n_out,
                    &tape.deltas[0][..n * s.n_out],
                    col_starts,
                    col_entries,
                    None,
                    Post::Keep,
                );
            }
            (l, _, Some((select, block))) if l == last => {
                // Only the selected block of δ is non-zero.
                let (lower, upper) = tape.deltas.split_at_mut(l);
                let delta = &upper[0][..n * s.n_out];
                let prev = &mut lower[l - 1][..n * s.n_in];
                let input = &tape.acts[l][..n * s.n_in];
                // δ_prev = (Σ_c δ_c·W[:, c]) ⊙ 1[h > 0], row by row over the block.
                scratch.starts.clear();
                scratch.entries.clear();
                scratch.starts.push(0);
                for (d, &r) in delta.chunks_exact(s.n_out).zip(idx) {
                    let b0 = select[r] as usize * block;
                    for (c, dc) in d.iter().enumerate().skip(b0).take(block) {
                        scratch.entries.push((c as u32, *dc));
                    }
                    scratch.starts.push(scratch.entries.len() as u32);
                }
                if block == 1 {
                    // One term per row (a Q-network's taken action).
                    scale_rows_masked(prev, s.n_in, &scratch.wt, &scratch.entries, input);
                } else {
                    combine_batch(
                        prev,
                        s.n_in,
                        &scratch.wt,
                        &scratch.starts,
                        &scratch.entries,
                        None,
                        Post::MaskBy(input),
                    );
                }
                // dWᵀ[c, :] = Σ_rows δ_c·h_row, per output column.
                let StepScratch {
                    starts,
                    entries,
                    col_starts,
                    col_entries,
                    cursor,
                    dwt,
                    ..
                } = scratch;
                by_column(
                    s.n_out,
                    (0..n).map(|k| &entries[starts[k] as usize..starts[k + 1] as usize]),
                    cursor,
                    col_starts,
                    col_entries,
                );
                dwt.resize(s.n_in * s.n_out, 0.0);
                combine_batch(
                    dwt,
                    s.n_in,
                    input,
                    col_starts,
                    col_entries,
                    None,
                    Post::Keep,
                );
                transpose_into(&mut grad[s.w_range()], dwt, s.n_out, s.n_in);
                bias_gradient(&mut grad[s.b_range()], delta);
            }
            _ => dense_backward(s, l, params, xb, n, tape, grad),
        }
    }
}
