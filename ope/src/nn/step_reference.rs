//! The structured training step as it was before its products ran over the whole minibatch
//! ([`super::step`]): one input row at a time. Kept as the reference the faster step is tested
//! against bit for bit (both give every element the same operations in the same order) and
//! measured against in the `kernels` bench; `FitConfig::reference_kernels` selects it.

use super::mlp::{bias_gradient, dense_backward, dense_forward, LayerSpan, Mlp, Tape};
use super::simd::{combine_rows, dot, Post};
use super::step::{transpose, StepPlan, StepScratch};

/// Forward pass over the batch rows `idx` (dataset row numbers); `xb` holds their dense
/// inputs when [`StepPlan::needs_dense_input`].
pub(super) fn forward(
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
pub(super) fn backward(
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
