//! The one place that calls the pointer-based `gemm` kernels: a safe, shape-checked matrix
//! product over row-major `f32` slices.
//!
//! `gemm` was the fastest single-core SGEMM measured on the target machines (it is the engine
//! inside candle and burn-flex). Its API takes raw pointers and strides, so this module checks
//! every length against the declared shapes before handing pointers over; callers never touch
//! `unsafe`. Products always run single-threaded (`Parallelism::None`): the workers run one
//! model per core, and a single-threaded product is bit-reproducible.
#![allow(unsafe_code)] // one of two unsafe modules in `ope` (with `nn::simd`); see the module docs and `matmul`'s SAFETY note.

/// A row-major matrix operand, optionally read transposed.
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    /// The stored elements.
    pub data: &'a [f32],
    /// When true the operand is used as the transpose of what is stored.
    pub transposed: bool,
}

impl<'a> Operand<'a> {
    /// The stored matrix as is.
    pub fn plain(data: &'a [f32]) -> Self {
        Operand {
            data,
            transposed: false,
        }
    }

    /// The transpose of the stored matrix.
    pub fn t(data: &'a [f32]) -> Self {
        Operand {
            data,
            transposed: true,
        }
    }

    /// (row stride, column stride) of the logical `rows × cols` operand.
    fn strides(&self, rows: usize, cols: usize) -> (isize, isize) {
        if self.transposed {
            // Stored as cols × rows: logical (i, j) lives at j * rows + i.
            (1, rows as isize)
        } else {
            (cols as isize, 1)
        }
    }
}

/// `dst (m × n) = [dst +] lhs (m × k) · rhs (k × n)`, all row-major.
///
/// With `accumulate` the product is added to `dst`; otherwise `dst` is overwritten.
///
/// # Panics
/// When a slice is shorter than its declared shape: shapes are internal invariants of the
/// network code, never user input.
pub fn matmul(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    lhs: Operand<'_>,
    rhs: Operand<'_>,
    accumulate: bool,
) {
    assert!(
        dst.len() >= m * n,
        "matmul: dst holds {} < {m}×{n}",
        dst.len()
    );
    assert!(
        lhs.data.len() >= m * k,
        "matmul: lhs holds {} < {m}×{k}",
        lhs.data.len()
    );
    assert!(
        rhs.data.len() >= k * n,
        "matmul: rhs holds {} < {k}×{n}",
        rhs.data.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    let (lhs_rs, lhs_cs) = lhs.strides(m, k);
    let (rhs_rs, rhs_cs) = rhs.strides(k, n);
    // SAFETY: the asserts above guarantee that every index the kernel forms — (i·rs + j·cs) for
    // i < rows, j < cols of each operand with the strides computed for exactly those shapes — is
    // inside its slice; `dst` is borrowed mutably and cannot alias the shared `lhs`/`rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs_cs,
            lhs_rs,
            rhs.data.as_ptr(),
            rhs_cs,
            rhs_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::rng::Rng;

    fn random(len: usize, rng: &mut Rng) -> Vec<f32> {
        (0..len)
            .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            .collect()
    }

    /// The second backend: `matrixmultiply`'s sgemm with the same logical operands.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        m: usize,
        n: usize,
        k: usize,
        lhs: Operand<'_>,
        rhs: Operand<'_>,
        dst: &mut [f32],
        accumulate: bool,
    ) {
        let (ars, acs) = lhs.strides(m, k);
        let (brs, bcs) = rhs.strides(k, n);
        // SAFETY: same shapes and strides as `matmul`, whose asserts the caller already passed.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                lhs.data.as_ptr(),
                ars,
                acs,
                rhs.data.as_ptr(),
                brs,
                bcs,
                if accumulate { 1.0 } else { 0.0 },
                dst.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    }

    #[test]
    fn gemm_matches_matrixmultiply_in_every_transpose_and_shape_used_by_the_mlp() {
        let mut rng = Rng::new(11);
        // (m, n, k): forward 64×21·21×1000, backward Xᵀ·δ, δ·Wᵀ, odd sizes and a tall predict.
        let shapes = [
            (64, 1000, 21),
            (21, 1000, 64),
            (64, 21, 1000),
            (1000, 8, 64),
            (64, 8, 1000),
            (7, 5, 3),
            (1, 1, 1),
            (513, 37, 129),
        ];
        for &(m, n, k) in &shapes {
            for (lt, rt) in [(false, false), (true, false), (false, true), (true, true)] {
                for accumulate in [false, true] {
                    let a = random(m * k, &mut rng);
                    let b = random(k * n, &mut rng);
                    let init = random(m * n, &mut rng);
                    let lhs = Operand {
                        data: &a,
                        transposed: lt,
                    };
                    let rhs = Operand {
                        data: &b,
                        transposed: rt,
                    };
                    let mut got = init.clone();
                    matmul(&mut got, m, n, k, lhs, rhs, accumulate);
                    let mut want = init.clone();
                    reference(m, n, k, lhs, rhs, &mut want, accumulate);
                    let worst = got
                        .iter()
                        .zip(&want)
                        .map(|(g, w)| (g - w).abs())
                        .fold(0.0f32, f32::max);
                    // Both sum k products of values in [-1, 1] in different orders.
                    assert!(
                        worst <= 1e-5 * (k as f32).sqrt().max(1.0) * 4.0,
                        "{m}×{n}×{k} t=({lt},{rt}) acc={accumulate}: max diff {worst}"
                    );
                }
            }
        }
    }

    #[test]
    fn matmul_agrees_with_a_hand_computed_product() {
        // [[1, 2], [3, 4]] · [[5, 6], [7, 8]] = [[19, 22], [43, 50]]
        let a = [1.0, 2.0, 3.0, 4.0];
        let b = [5.0, 6.0, 7.0, 8.0];
        let mut c = [0.0; 4];
        matmul(
            &mut c,
            2,
            2,
            2,
            Operand::plain(&a),
            Operand::plain(&b),
            false,
        );
        assert_eq!(c, [19.0, 22.0, 43.0, 50.0]);
        // aᵀ · b = [[1, 3], [2, 4]] · b = [[26, 30], [38, 44]], accumulated onto c.
        matmul(&mut c, 2, 2, 2, Operand::t(&a), Operand::plain(&b), true);
        assert_eq!(c, [19.0 + 26.0, 22.0 + 30.0, 43.0 + 38.0, 50.0 + 44.0]);
    }

    #[test]
    fn empty_inner_dimension_zeroes_or_keeps_dst() {
        let mut c = [3.0f32; 6];
        matmul(
            &mut c,
            2,
            3,
            0,
            Operand::plain(&[]),
            Operand::plain(&[]),
            true,
        );
        assert_eq!(c, [3.0; 6]);
        matmul(
            &mut c,
            2,
            3,
            0,
            Operand::plain(&[]),
            Operand::plain(&[]),
            false,
        );
        assert_eq!(c, [0.0; 6]);
    }
}
