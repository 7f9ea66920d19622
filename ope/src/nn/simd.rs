//! The element-wise kernels of the training step, compiled twice: once portably and once with
//! AVX2 and once with AVX-512 enabled, the widest the CPU has chosen at run time.
//!
//! The crate is built for the x86-64 baseline (SSE2, four lanes), so a hand loop would run at
//! half the width the machines have. `gemm` already dispatches its own kernels; these are the
//! loops outside it: the structured step's row combinations and dot products, and Adam's update.
//! Both versions perform the same IEEE operations in the same order (no fused multiply-add:
//! Rust never contracts `a * x + y`, and each lane of the dot product keeps its own partial
//! sum), so the choice changes speed only, never a bit of the result — the tests compare them.

#![allow(unsafe_code)] // calling a `#[target_feature]` function needs `unsafe`; see `level()`.

/// The widest build this CPU can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

/// Detected once per process.
fn level() -> Level {
    static LEVEL: std::sync::OnceLock<Level> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Level::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Level::Avx2;
            }
        }
        Level::Portable
    })
}

/// Calls `$f` from the build `level()` chose.
macro_rules! dispatch {
    ($f:ident($($arg:expr),*)) => {
        match level() {
            // SAFETY: `level()` returned this variant only after the standard library's CPU
            // check confirmed every feature the build enables; the functions have no other
            // requirement.
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { x512::$f($($arg),*) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { x256::$f($($arg),*) },
            Level::Portable => portable::$f($($arg),*),
        }
    };
}

/// Adam's constants for one step (see `train::Adam`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamStep {
    pub b1: f32,
    pub c1: f32,
    pub b2: f32,
    pub c2: f32,
    pub lr_t: f32,
    pub eps: f32,
}

/// What [`combine_rows`] does to each result element.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Post<'a> {
    /// Nothing.
    Keep,
    /// ReLU: negative results become 0.
    Relu,
    /// ReLU's backward: 0 where the given activation is not positive.
    MaskBy(&'a [f32]),
}

/// `Σ a_i·b_i` with eight fixed partial sums.
#[inline]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    dispatch!(dot(a, b))
}

/// Four [`dot`]s at once, `out[q] = dot(a[q], b[q])`, each bit for bit what [`dot`] gives: the
/// same lanes summed in the same order. A single dot is one chain of dependent adds (its eight
/// lanes share one register), so it runs at the adds' latency; four independent chains
/// interleaved run at their throughput.
#[inline]
pub(crate) fn dot4(a: [&[f32]; 4], b: [&[f32]; 4]) -> [f32; 4] {
    dispatch!(dot4(a, b))
}

/// `dst[i] = init[i] + Σ_(r, v) v·src[r·w + i]` with `w = dst.len()` (`init` absent: 0), then
/// `post`. The sum runs over `terms` in order for every `i`, reading each source row once per
/// strip of `dst`, so `dst` is written once instead of once per term.
pub(crate) fn combine_rows(
    dst: &mut [f32],
    src: &[f32],
    terms: &[(u32, f32)],
    init: Option<&[f32]>,
    post: Post<'_>,
) {
    dispatch!(combine_rows(dst, src, terms, init, post))
}

/// [`combine_rows`] for every row of a batch at once: row `i` of `dst` (`rows × w`,
/// `rows = starts.len() − 1`) sums the terms `terms[starts[i]..starts[i + 1]]` over the rows of
/// `src` (width `w`); `init` (one row, shared) and `post` as in [`combine_rows`], except that
/// `Post::MaskBy` reads row `i` of a `rows × w` matrix. The work runs strip by strip across all
/// rows, so the source columns of a strip stay in the first-level cache while every row uses
/// them; each element gets exactly the operations [`combine_rows`] gives it, in the same order.
pub(crate) fn combine_batch(
    dst: &mut [f32],
    w: usize,
    src: &[f32],
    starts: &[u32],
    terms: &[(u32, f32)],
    init: Option<&[f32]>,
    post: Post<'_>,
) {
    dispatch!(combine_batch(dst, w, src, starts, terms, init, post))
}

/// [`combine_batch`] with one term per row, no `init` and `Post::MaskBy(mask)`: row `i` of
/// `dst` is `0 + v_i·src[r_i]` where `mask` row `i` is positive, else 0 — the same operations
/// `combine_batch` gives each element (`1·x` is `x`), in a plain element-wise loop instead of
/// its term loop, which for one term per row spent more on bookkeeping than on sums.
pub(crate) fn scale_rows_masked(
    dst: &mut [f32],
    w: usize,
    src: &[f32],
    picks: &[(u32, f32)],
    mask: &[f32],
) {
    dispatch!(scale_rows_masked(dst, w, src, picks, mask))
}

/// One Adam update of every parameter, with moments below the smallest normal `f32` flushed to
/// zero.
pub(crate) fn adam_update(
    params: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    k: AdamStep,
) {
    dispatch!(adam_update(params, grad, m, v, k))
}

/// A build of the portable bodies inlined into functions compiled with `$features`.
macro_rules! wide_build {
    ($name:ident, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        mod $name {
            use super::{portable, AdamStep, Post};

            #[target_feature(enable = $features)]
            pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
                portable::dot(a, b)
            }

            #[target_feature(enable = $features)]
            pub(super) fn dot4(a: [&[f32]; 4], b: [&[f32]; 4]) -> [f32; 4] {
                portable::dot4(a, b)
            }

            #[target_feature(enable = $features)]
            pub(super) fn combine_rows(
                dst: &mut [f32],
                src: &[f32],
                terms: &[(u32, f32)],
                init: Option<&[f32]>,
                post: Post<'_>,
            ) {
                portable::combine_rows(dst, src, terms, init, post)
            }

            #[target_feature(enable = $features)]
            pub(super) fn combine_batch(
                dst: &mut [f32],
                w: usize,
                src: &[f32],
                starts: &[u32],
                terms: &[(u32, f32)],
                init: Option<&[f32]>,
                post: Post<'_>,
            ) {
                portable::combine_batch(dst, w, src, starts, terms, init, post)
            }

            #[target_feature(enable = $features)]
            pub(super) fn scale_rows_masked(
                dst: &mut [f32],
                w: usize,
                src: &[f32],
                picks: &[(u32, f32)],
                mask: &[f32],
            ) {
                portable::scale_rows_masked(dst, w, src, picks, mask)
            }

            #[target_feature(enable = $features)]
            pub(super) fn adam_update(
                params: &mut [f32],
                grad: &[f32],
                m: &mut [f32],
                v: &mut [f32],
                k: AdamStep,
            ) {
                portable::adam_update(params, grad, m, v, k)
            }
        }
    };
}

wide_build!(x256, "avx2");
wide_build!(x512, "avx512f");

/// The bodies, written so they vectorise (no reductions across lanes, branch-free selects).
pub(crate) mod portable {
    use super::{AdamStep, Post};

    /// Strip width of [`combine_rows`]: eight AVX2 (four AVX-512) registers of independent
    /// add chains, enough to hide the adds' latency.
    const STRIP: usize = 64;

    #[inline(always)]
    fn finish<const N: usize>(acc: &mut [f32; N], post: Post<'_>, at: usize) {
        match post {
            Post::Keep => {}
            Post::Relu => {
                for a in acc.iter_mut() {
                    *a = if *a > 0.0 { *a } else { 0.0 };
                }
            }
            Post::MaskBy(act) => {
                for (a, m) in acc.iter_mut().zip(&act[at..at + N]) {
                    *a = if *m > 0.0 { *a } else { 0.0 };
                }
            }
        }
    }

    /// One strip `dst[at..at + N]` of [`combine_rows`], accumulated in an `N`-wide array the
    /// compiler keeps in registers.
    #[inline(always)]
    fn combine_strip<const N: usize>(
        dst: &mut [f32],
        src: &[f32],
        terms: &[(u32, f32)],
        init: Option<&[f32]>,
        post: Post<'_>,
        at: usize,
    ) {
        let w = dst.len();
        let mut acc = [0.0f32; N];
        if let Some(init) = init {
            acc.copy_from_slice(&init[at..at + N]);
        }
        for &(r, v) in terms {
            let row = &src[r as usize * w + at..r as usize * w + at + N];
            for (a, x) in acc.iter_mut().zip(row) {
                *a += v * x;
            }
        }
        finish(&mut acc, post, at);
        dst[at..at + N].copy_from_slice(&acc);
    }

    #[inline(always)]
    pub(crate) fn combine_rows(
        dst: &mut [f32],
        src: &[f32],
        terms: &[(u32, f32)],
        init: Option<&[f32]>,
        post: Post<'_>,
    ) {
        let w = dst.len();
        let mut at = 0;
        while at + STRIP <= w {
            combine_strip::<STRIP>(dst, src, terms, init, post, at);
            at += STRIP;
        }
        while at + 8 <= w {
            combine_strip::<8>(dst, src, terms, init, post, at);
            at += 8;
        }
        while at < w {
            combine_strip::<1>(dst, src, terms, init, post, at);
            at += 1;
        }
    }

    /// [`combine_strip`] for the batch kernel: a term of weight exactly 1 adds the source value
    /// itself (`1·x` is `x`, bit for bit), which spares the one-hot inputs' multiplications.
    #[inline(always)]
    fn batch_strip<const N: usize>(
        dst: &mut [f32],
        src: &[f32],
        terms: &[(u32, f32)],
        init: Option<&[f32]>,
        post: Post<'_>,
        at: usize,
    ) {
        let w = dst.len();
        let mut acc = [0.0f32; N];
        if let Some(init) = init {
            acc.copy_from_slice(&init[at..at + N]);
        }
        for &(r, v) in terms {
            let row = &src[r as usize * w + at..r as usize * w + at + N];
            if v == 1.0 {
                for (a, x) in acc.iter_mut().zip(row) {
                    *a += x;
                }
            } else {
                for (a, x) in acc.iter_mut().zip(row) {
                    *a += v * x;
                }
            }
        }
        finish(&mut acc, post, at);
        dst[at..at + N].copy_from_slice(&acc);
    }

    #[inline(always)]
    pub(crate) fn combine_batch(
        dst: &mut [f32],
        w: usize,
        src: &[f32],
        starts: &[u32],
        terms: &[(u32, f32)],
        init: Option<&[f32]>,
        post: Post<'_>,
    ) {
        let rows = starts.len().saturating_sub(1);
        assert!(dst.len() >= rows * w, "combine_batch: dst too short");
        if let Post::MaskBy(act) = post {
            assert!(act.len() >= rows * w, "combine_batch: mask too short");
        }
        let row_post = |i: usize| match post {
            Post::MaskBy(act) => Post::MaskBy(&act[i * w..(i + 1) * w]),
            p => p,
        };
        let row_terms = |i: usize| &terms[starts[i] as usize..starts[i + 1] as usize];
        let mut at = 0;
        macro_rules! strips {
            ($n:expr) => {
                while at + $n <= w {
                    for i in 0..rows {
                        let d = &mut dst[i * w..(i + 1) * w];
                        batch_strip::<{ $n }>(d, src, row_terms(i), init, row_post(i), at);
                    }
                    at += $n;
                }
            };
        }
        strips!(STRIP);
        strips!(32);
        strips!(16);
        strips!(8);
        while at < w {
            for i in 0..rows {
                let d = &mut dst[i * w..(i + 1) * w];
                batch_strip::<1>(d, src, row_terms(i), init, row_post(i), at);
            }
            at += 1;
        }
    }

    /// The horizontal sum and the tail of [`dot`], given its eight lane sums.
    #[inline(always)]
    fn dot_finish(acc: &[f32; 8], a: &[f32], b: &[f32]) -> f32 {
        let mut s =
            ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
        for (x, y) in a.iter().zip(b) {
            s += x * y;
        }
        s
    }

    #[inline(always)]
    pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let body = n - n % 8;
        let mut acc = [0.0f32; 8];
        for (x, y) in a[..body].chunks_exact(8).zip(b[..body].chunks_exact(8)) {
            for k in 0..8 {
                acc[k] += x[k] * y[k];
            }
        }
        dot_finish(&acc, &a[body..n], &b[body..n])
    }

    #[inline(always)]
    pub(crate) fn dot4(a: [&[f32]; 4], b: [&[f32]; 4]) -> [f32; 4] {
        let n = a[0].len();
        if a.iter().chain(&b).any(|v| v.len() != n) {
            // Unequal lengths: one plain dot each (never on the training path).
            return [0, 1, 2, 3].map(|q| dot(a[q], b[q]));
        }
        let body = n - n % 8;
        let (mut s0, mut s1, mut s2, mut s3) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
        fn chunks(v: &[f32], body: usize) -> std::slice::ChunksExact<'_, f32> {
            v[..body].chunks_exact(8)
        }
        let a4 = chunks(a[0], body)
            .zip(chunks(a[1], body))
            .zip(chunks(a[2], body).zip(chunks(a[3], body)));
        let b4 = chunks(b[0], body)
            .zip(chunks(b[1], body))
            .zip(chunks(b[2], body).zip(chunks(b[3], body)));
        for (((x0, x1), (x2, x3)), ((y0, y1), (y2, y3))) in a4.zip(b4) {
            // One loop per dot: each is one eight-lane register, which the vectoriser keeps.
            for k in 0..8 {
                s0[k] += x0[k] * y0[k];
            }
            for k in 0..8 {
                s1[k] += x1[k] * y1[k];
            }
            for k in 0..8 {
                s2[k] += x2[k] * y2[k];
            }
            for k in 0..8 {
                s3[k] += x3[k] * y3[k];
            }
        }
        let acc = [s0, s1, s2, s3];
        [0, 1, 2, 3].map(|q| dot_finish(&acc[q], &a[q][body..], &b[q][body..]))
    }

    #[inline(always)]
    pub(crate) fn scale_rows_masked(
        dst: &mut [f32],
        w: usize,
        src: &[f32],
        picks: &[(u32, f32)],
        mask: &[f32],
    ) {
        if w == 0 {
            return;
        }
        let rows = dst.chunks_exact_mut(w).zip(mask.chunks_exact(w)).zip(picks);
        for ((d, m), &(r, v)) in rows {
            let x = &src[r as usize * w..(r as usize + 1) * w];
            for ((d, m), x) in d.iter_mut().zip(m).zip(x) {
                let a = 0.0 + v * x;
                *d = if *m > 0.0 { a } else { 0.0 };
            }
        }
    }

    #[inline(always)]
    pub(crate) fn adam_update(
        params: &mut [f32],
        grad: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        k: AdamStep,
    ) {
        for (((p, g), m), v) in params.iter_mut().zip(grad).zip(m).zip(v) {
            let mi = k.b1 * *m + k.c1 * g;
            let vi = k.b2 * *v + k.c2 * g * g;
            *m = if mi.abs() < f32::MIN_POSITIVE {
                0.0
            } else {
                mi
            };
            *v = if vi < f32::MIN_POSITIVE { 0.0 } else { vi };
            *p -= k.lr_t * *m / (v.sqrt() + k.eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::rng::Rng;

    fn random(n: usize, rng: &mut Rng) -> Vec<f32> {
        (0..n)
            .map(|_| ((rng.next_f64() - 0.5) * 2e-2) as f32)
            .collect()
    }

    #[test]
    fn dispatched_kernels_equal_the_portable_ones_bit_for_bit() {
        let mut rng = Rng::new(4);
        for n in [0usize, 1, 7, 8, 9, 100, 1000, 1003] {
            let x = random(n, &mut rng);
            let y0 = random(n, &mut rng);
            assert_eq!(dot(&x, &y0).to_bits(), portable::dot(&x, &y0).to_bits());
            let (x1, x2) = (random(n, &mut rng), random(n, &mut rng));
            let short = &x2[..n / 2];
            let four = dot4([&x, &x1, &x2, short], [&y0, &x, &y0, &x1[..n / 2]]);
            let one = [
                dot(&x, &y0),
                dot(&x1, &x),
                dot(&x2, &y0),
                dot(short, &x1[..n / 2]),
            ];
            assert_eq!(four.map(f32::to_bits), one.map(f32::to_bits), "n = {n}");
            assert_eq!(
                portable::dot4([&x, &x1, &x2, short], [&y0, &x, &y0, &x1[..n / 2]])
                    .map(f32::to_bits),
                one.map(f32::to_bits)
            );
            let exact: f64 = x.iter().zip(&y0).map(|(a, b)| *a as f64 * *b as f64).sum();
            assert!((dot(&x, &y0) as f64 - exact).abs() <= 1e-6);

            // combine_rows against a plain f64 sum, and dispatched against portable.
            let src = random(5 * n, &mut rng);
            let terms = [(3u32, 0.5f32), (0, -1.0), (4, 2.0), (3, 1.0)];
            for post in [Post::Keep, Post::Relu, Post::MaskBy(&x)] {
                let (mut d1, mut d2) = (vec![9.0; n], vec![9.0; n]);
                combine_rows(&mut d1, &src, &terms, Some(&y0), post);
                portable::combine_rows(&mut d2, &src, &terms, Some(&y0), post);
                assert_eq!(d1, d2);
                for i in 0..n {
                    let mut e = y0[i] as f64;
                    for (r, v) in terms {
                        e += v as f64 * src[r as usize * n + i] as f64;
                    }
                    let e = match post {
                        Post::Keep => e,
                        Post::Relu => e.max(0.0),
                        Post::MaskBy(a) => {
                            if a[i] > 0.0 {
                                e
                            } else {
                                0.0
                            }
                        }
                    };
                    assert!((d1[i] as f64 - e).abs() <= 1e-6, "{i}: {} vs {e}", d1[i]);
                }
            }

            let g = random(n, &mut rng);
            // Tiny moments exercise the flush to zero.
            let m0: Vec<f32> = random(n, &mut rng).iter().map(|v| v * 1e-36).collect();
            let v0: Vec<f32> = random(n, &mut rng).iter().map(|v| v.abs()).collect();
            let k = AdamStep {
                b1: 0.9,
                c1: 0.1,
                b2: 0.999,
                c2: 0.001,
                lr_t: 1e-3,
                eps: 1e-7,
            };
            let (mut p1, mut m1, mut v1) = (y0.clone(), m0.clone(), v0.clone());
            let (mut p2, mut m2, mut v2) = (y0.clone(), m0, v0);
            adam_update(&mut p1, &g, &mut m1, &mut v1, k);
            portable::adam_update(&mut p2, &g, &mut m2, &mut v2, k);
            assert_eq!((p1, m1, v1), (p2, m2, v2));
        }
    }

    #[test]
    fn one_term_masked_rows_equal_combine_batch_bit_for_bit() {
        let mut rng = Rng::new(21);
        for w in [1usize, 7, 8, 64, 71, 1000] {
            let rows = 6;
            let src = random(8 * w, &mut rng);
            let mut mask = random(rows * w, &mut rng);
            mask[0] = 0.0;
            // Values of both signs, 1, 0 and -0 (0 + -0 is +0 in both).
            let vals = [0.5f32, -2.0, 1.0, 0.0, -0.0, 3e-3];
            let picks: Vec<(u32, f32)> = (0..rows)
                .map(|i| (((i * 5 + 3) % 8) as u32, vals[i]))
                .collect();
            let starts: Vec<u32> = (0..=rows as u32).collect();
            let mut want = vec![7.0; rows * w];
            combine_batch(
                &mut want,
                w,
                &src,
                &starts,
                &picks,
                None,
                Post::MaskBy(&mask),
            );
            for fast in [true, false] {
                let mut got = vec![7.0; rows * w];
                if fast {
                    scale_rows_masked(&mut got, w, &src, &picks, &mask);
                } else {
                    portable::scale_rows_masked(&mut got, w, &src, &picks, &mask);
                }
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "w = {w}");
            }
        }
    }

    #[test]
    fn batch_kernels_equal_the_row_kernels_bit_for_bit() {
        let mut rng = Rng::new(9);
        for w in [1usize, 7, 8, 64, 71, 200] {
            let rows = 5;
            let src = random(6 * w, &mut rng);
            let init = random(w, &mut rng);
            let act = random(rows * w, &mut rng);
            let row_terms: Vec<Vec<(u32, f32)>> = (0..rows)
                .map(|i| {
                    (0..i)
                        .map(|t| ((t * 7 + i) as u32 % 6, 0.25 * t as f32 - 0.5))
                        .collect()
                })
                .collect();
            let mut starts = vec![0u32];
            let mut terms = Vec::new();
            for t in &row_terms {
                terms.extend_from_slice(t);
                starts.push(terms.len() as u32);
            }
            for post in [Post::Keep, Post::Relu, Post::MaskBy(&act)] {
                for with_init in [false, true] {
                    let init = with_init.then_some(&init[..]);
                    let mut batch = vec![3.0; rows * w];
                    combine_batch(&mut batch, w, &src, &starts, &terms, init, post);
                    let mut rows_out = vec![3.0; rows * w];
                    for (i, d) in rows_out.chunks_exact_mut(w).enumerate() {
                        let p = match post {
                            Post::MaskBy(a) => Post::MaskBy(&a[i * w..(i + 1) * w]),
                            p => p,
                        };
                        combine_rows(d, &src, &row_terms[i], init, p);
                    }
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&batch), bits(&rows_out), "w = {w}");
                }
            }
        }
    }
}
