//! Summation in numpy's order.
//!
//! The reference computes its sample means with `np.add.reduceat` and its averages with
//! `ndarray.sum`, both of which use numpy's pairwise summation. Summing in the same order makes
//! our FQI iterates bitwise identical to the reference's, which matters where two actions'
//! Q-values are mathematically equal: a last-bit difference would flip the greedy action and
//! with it a candidate policy.

/// numpy's `pairwise_sum` for f64 (`PW_BLOCKSIZE` = 128, 8-way unrolled blocks).
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &x in a {
            res += x;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let blocks_end = n - n % 8;
        let mut i = 8;
        while i < blocks_end {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[blocks_end..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.sum` of a contiguous 1-D f64 array (`0.0` for an empty one).
pub fn np_sum(a: &[f64]) -> f64 {
    pairwise_sum(a)
}

/// One segment of `np.add.reduceat`: the first element, plus the pairwise sum of the rest.
pub fn reduceat_segment(a: &[f64]) -> f64 {
    match a.split_first() {
        Some((&first, rest)) => first + pairwise_sum(rest),
        None => 0.0,
    }
}

/// `np.mean` of a contiguous 1-D array.
pub fn np_mean(a: &[f64]) -> f64 {
    np_sum(a) / a.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_sum_equals_exact_sum_on_integers() {
        for n in [0usize, 1, 7, 8, 9, 16, 127, 128, 129, 1000, 10_001] {
            let a: Vec<f64> = (0..n).map(|i| (i % 13) as f64).collect();
            let exact: f64 = (0..n).map(|i| (i % 13) as f64).sum();
            assert_eq!(pairwise_sum(&a), exact, "n = {n}");
        }
    }

    #[test]
    fn pairwise_order_differs_from_sequential_where_numpy_does() {
        // With 8 values the unrolled block pairs (a0 + a1) first: numpy gives 0.0 here, a
        // sequential sum 1.0.
        let a = [1e16, 1.0, -1e16, 1.0, 0.0, 0.0, 0.0, 0.0];
        let sequential: f64 = a.iter().sum();
        assert_eq!(pairwise_sum(&a), (1e16 + 1.0) + (-1e16 + 1.0));
        assert_ne!(pairwise_sum(&a), sequential);
        assert_eq!(reduceat_segment(&[2.0, 3.0]), 5.0);
    }
}
