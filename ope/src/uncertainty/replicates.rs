//! Estimators re-evaluated on resampled counts: weighted importance sampling, a mean over
//! initial states (FQE's and AM's bootstrap), and weighted doubly robust estimation.

use super::resample::{dot, Resamples};

/// WIS on every replicate: `Σ c_j ρ_j G_j / Σ c_j ρ_j` with replicate counts `c`. A replicate
/// whose weights are all zero is `undefined` (the value the caller scores an undefined
/// estimate with).
pub fn wis_replicates(
    weights: &[f64],
    returns: &[f64],
    resamples: &Resamples,
    undefined: f64,
) -> Vec<f64> {
    debug_assert_eq!(weights.len(), returns.len());
    debug_assert_eq!(weights.len(), resamples.n());
    let weighted: Vec<f64> = weights.iter().zip(returns).map(|(w, g)| w * g).collect();
    resamples
        .rows()
        .map(|c| {
            let den = dot(c, weights);
            if den > 0.0 {
                dot(c, &weighted) / den
            } else {
                undefined
            }
        })
        .collect()
}

/// The mean of per-episode `values` on every replicate: `Σ c_j v_j / n`. For FQE and AM this is
/// the bootstrap over initial states: the fitted model is held fixed, so its spread is only
/// that of the initial-state distribution (it under-covers the estimator's real error).
pub fn mean_replicates(values: &[f64], resamples: &Resamples) -> Vec<f64> {
    debug_assert_eq!(values.len(), resamples.n());
    let n = values.len().max(1) as f64;
    resamples.rows().map(|c| dot(c, values) / n).collect()
}

/// The per-slot terms of weighted doubly robust estimation on a grid of `n` episodes ×
/// `horizon` slots:
/// `V = (1/n) Σ_j Σ_{t < len_j} [W_{j,t−1} v_{jt} + W_{jt} r_{jt} − W_{jt} q_{jt}]`
/// with the discount already applied to `v`, `r` and `q` (`γ^t` or the data's `γ^{time}`), `W_{jt} = ρ_{j,1:t} / mean_i ρ_{i,1:t}` (0 where that mean is 0) and `W_{j,−1} = 1`.
///
/// On a replicate the means of the cumulative ratios are taken over the resampled episodes,
/// so the self-normalisation is re-done as the estimator would do it on that sample.
#[derive(Debug, Clone, PartialEq)]
pub struct WdrTerms {
    /// Episodes.
    pub n: usize,
    /// Slots per episode.
    pub horizon: usize,
    /// Steps of each episode (`≤ horizon`).
    pub lengths: Vec<usize>,
    /// `ρ_{j,1:t}`, carried past each episode's end (`n × horizon`).
    pub cum: Vec<f64>,
    /// Discounted `v̂_{jt}` (`n × horizon`, 0 past the end).
    pub v: Vec<f64>,
    /// Discounted `r_{jt}` (`n × horizon`, 0 past the end).
    pub r: Vec<f64>,
    /// Discounted `q̂_{jt}` (`n × horizon`, 0 past the end).
    pub q: Vec<f64>,
}

impl WdrTerms {
    /// An empty grid of `n` episodes × `horizon` slots.
    pub fn zeros(n: usize, horizon: usize) -> Self {
        WdrTerms {
            n,
            horizon,
            lengths: vec![0; n],
            cum: vec![0.0; n * horizon],
            v: vec![0.0; n * horizon],
            r: vec![0.0; n * horizon],
            q: vec![0.0; n * horizon],
        }
    }

    /// The estimate with every episode counted `c_j` times (`None`: once each).
    pub fn value(&self, counts: Option<&[f64]>) -> f64 {
        let (n, h) = (self.n, self.horizon);
        if n == 0 {
            return 0.0;
        }
        let c = |j: usize| counts.map_or(1.0, |c| c[j]);
        let total_count: f64 = (0..n).map(c).sum();
        if total_count <= 0.0 {
            return 0.0;
        }
        let mut mean = vec![0.0; h];
        for j in 0..n {
            let cj = c(j);
            if cj == 0.0 {
                continue;
            }
            for (m, x) in mean.iter_mut().zip(&self.cum[j * h..(j + 1) * h]) {
                *m += cj * x;
            }
        }
        for m in &mut mean {
            *m /= total_count;
        }
        let w = |j: usize, t: usize| {
            if mean[t] > 0.0 {
                self.cum[j * h + t] / mean[t]
            } else {
                0.0
            }
        };
        let mut total = 0.0;
        for j in 0..n {
            let cj = c(j);
            if cj == 0.0 {
                continue;
            }
            let mut ep = 0.0;
            for t in 0..self.lengths[j] {
                let i = j * h + t;
                let w_prev = if t == 0 { 1.0 } else { w(j, t - 1) };
                let w_t = w(j, t);
                ep += w_prev * self.v[i] + w_t * self.r[i] - w_t * self.q[i];
            }
            total += cj * ep;
        }
        total / total_count
    }

    /// The estimate on every replicate.
    pub fn replicates(&self, resamples: &Resamples) -> Vec<f64> {
        resamples.rows().map(|c| self.value(Some(c))).collect()
    }
}
