//! Dense linear solves for exact policy evaluation, shared by the simulator's ground truth and
//! the tabular AM model.
//!
//! The systems are `(I − γ P_π) v = b` restricted to a set of transient states (one diabetes
//! half of the sepsis MDP, or one strongly connected component of a fitted model). Such a matrix is strictly row diagonally dominant (its diagonal is at least
//! `1 − γ p_ss` and its off-diagonal row sum at most `γ (1 − p_ss)`), a property every Schur
//! complement keeps, so Gaussian elimination without pivoting is stable (growth factor ≤ 2)
//! and no pivot can vanish.

/// Solves `a · x = b` in place by Gaussian elimination without pivoting; `a` is `n × n`
/// row-major and is destroyed, `b` becomes `x`. The caller guarantees diagonal dominance.
pub fn solve_diagonally_dominant(a: &mut [f64], b: &mut [f64], n: usize) {
    debug_assert_eq!(a.len(), n * n);
    debug_assert_eq!(b.len(), n);
    for k in 0..n {
        let (top, rest) = a.split_at_mut((k + 1) * n);
        let pivot_row = &top[k * n..];
        let inv = 1.0 / pivot_row[k];
        let pivot_tail = &pivot_row[k + 1..];
        let bk = b[k];
        for (off, row) in rest.chunks_exact_mut(n).enumerate() {
            let l = row[k] * inv;
            if l == 0.0 {
                continue;
            }
            row[k] = 0.0;
            for (x, &u) in row[k + 1..].iter_mut().zip(pivot_tail) {
                *x -= l * u;
            }
            b[k + 1 + off] -= l * bk;
        }
    }
    for k in (0..n).rev() {
        let row = &a[k * n..(k + 1) * n];
        let mut s = b[k];
        for (j, &u) in row.iter().enumerate().skip(k + 1) {
            s -= u * b[j];
        }
        b[k] = s / row[k];
    }
}

/// Solves a general dense system with partial pivoting: the slow, obviously correct reference
/// the fast path is checked against. Returns `None` for a singular matrix.
pub fn solve_partial_pivoting(a: &mut [f64], b: &mut [f64], n: usize) -> Option<()> {
    for k in 0..n {
        let p = (k..n).max_by(|&i, &j| a[i * n + k].abs().total_cmp(&a[j * n + k].abs()))?;
        if a[p * n + k] == 0.0 {
            return None;
        }
        if p != k {
            for j in 0..n {
                a.swap(k * n + j, p * n + j);
            }
            b.swap(k, p);
        }
        for i in k + 1..n {
            let l = a[i * n + k] / a[k * n + k];
            if l != 0.0 {
                for j in k..n {
                    a[i * n + j] -= l * a[k * n + j];
                }
                b[i] -= l * b[k];
            }
        }
    }
    for k in (0..n).rev() {
        let mut s = b[k];
        for j in k + 1..n {
            s -= a[k * n + j] * b[j];
        }
        b[k] = s / a[k * n + k];
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_solvers_agree_on_a_dominant_system() {
        let n = 5;
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = if i == j {
                    3.0
                } else {
                    ((i * 7 + j * 3) % 5) as f64 * 0.1
                };
            }
        }
        let x_true = [1.0, -2.0, 0.5, 3.0, -1.0];
        let mut b: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| a[i * n + j] * x_true[j]).sum())
            .collect();
        let mut b2 = b.clone();
        let mut a2 = a.clone();
        solve_diagonally_dominant(&mut a, &mut b, n);
        solve_partial_pivoting(&mut a2, &mut b2, n).unwrap();
        for i in 0..n {
            assert!((b[i] - x_true[i]).abs() < 1e-13);
            assert!((b2[i] - x_true[i]).abs() < 1e-13);
        }
        let mut singular = vec![1.0, 2.0, 2.0, 4.0];
        assert!(solve_partial_pivoting(&mut singular, &mut [1.0, 1.0], 2).is_none());
    }
}
