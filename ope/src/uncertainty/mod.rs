//! Uncertainty of every estimate: a seeded, paired episode bootstrap, percentile intervals,
//! the weight diagnostics that say how much an importance-sampling estimate rests on, and the
//! across-candidate summaries (P(best), rank intervals) that selection under uncertainty uses.
//!
//! Pairing is what makes differences between candidates meaningful: replicate `b` resamples
//! the same multiset of validation episodes for every candidate and every estimator, because
//! the multiset is a function of `(seed, b, n)` only ([`Resamples`]). Jobs that score one
//! candidate each therefore pair up without talking to each other.
//!
//! Nothing here changes an estimator's point value: the kernels compute it as before, and the
//! bootstrap re-evaluates the estimator's per-episode terms under resampled counts.

mod diagnostics;
mod ranking;
mod replicates;
mod resample;

pub use diagnostics::{support, weight_diagnostics, WeightDiagnostics};
pub use ranking::{p_best, rank_intervals};
pub use replicates::{mean_replicates, wis_replicates, WdrTerms};
pub use resample::{resample_dataset, resample_indices, Resamples};

/// Default number of bootstrap replicates.
pub const DEFAULT_REPLICATES: usize = 200;
/// Default level of the percentile intervals.
pub const DEFAULT_LEVEL: f64 = 0.9;
/// Default support threshold τ on the estimated behaviour probability.
pub const DEFAULT_TAU: f64 = 0.01;

/// The index of the highest `keys[i]`, ties to the higher `scores[i]`, then to the lower index
/// (the tie rule of every selection); `None` when empty. Only the first
/// `min(keys.len(), scores.len())` entries are read.
pub fn best_index(keys: &[f64], scores: &[f64]) -> Option<usize> {
    (0..keys.len().min(scores.len())).reduce(|b, i| {
        let ord = keys[i]
            .total_cmp(&keys[b])
            .then(scores[i].total_cmp(&scores[b]));
        if ord.is_gt() {
            i
        } else {
            b
        }
    })
}

/// A percentile interval and the bootstrap standard error of one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Lower end: the `(1 − level) / 2` quantile of the replicates.
    pub lower: f64,
    /// Upper end: the `(1 + level) / 2` quantile.
    pub upper: f64,
    /// Sample standard deviation of the replicates.
    pub se: f64,
}

/// The `q`-quantile of sorted values, linearly interpolated between order statistics
/// (numpy's default, "type 7"). `sorted` must be non-empty.
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = h.ceil() as usize;
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The percentile interval at `level` and the standard error of `replicates`; `None` when
/// there are fewer than two replicates or one of them is not finite.
pub fn summarize(replicates: &[f64], level: f64) -> Option<Interval> {
    if replicates.len() < 2 || replicates.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let mut sorted = replicates.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len() as f64;
    let mean = sorted.iter().sum::<f64>() / n;
    let var = sorted.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0);
    Some(Interval {
        lower: quantile_sorted(&sorted, (1.0 - level) / 2.0),
        upper: quantile_sorted(&sorted, (1.0 + level) / 2.0),
        se: var.sqrt(),
    })
}

#[cfg(test)]
mod tests;
