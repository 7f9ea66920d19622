//! What an importance-sampling estimate rests on: effective sample size, episodes with weight,
//! the largest episode's share, and the support of the candidate in the behaviour model.

/// Weight diagnostics of one candidate's per-episode importance weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightDiagnostics {
    /// Episodes.
    pub episodes: usize,
    /// Kish's effective sample size `(Σ ρ)² / Σ ρ²` (0 when every weight is 0).
    pub ess: f64,
    /// `ess / episodes`.
    pub ess_fraction: f64,
    /// Episodes with a non-zero weight.
    pub nonzero_episodes: usize,
    /// The largest single weight's share of `Σ ρ` (0 when every weight is 0).
    pub max_weight_share: f64,
}

/// The diagnostics of `weights` (one per episode, ≥ 0).
pub fn weight_diagnostics(weights: &[f64]) -> WeightDiagnostics {
    let sum: f64 = weights.iter().sum();
    let squares: f64 = weights.iter().map(|w| w * w).sum();
    let max = weights.iter().fold(0.0f64, |m, w| m.max(*w));
    let episodes = weights.len();
    let ess = if squares > 0.0 {
        sum * sum / squares
    } else {
        0.0
    };
    WeightDiagnostics {
        episodes,
        ess,
        ess_fraction: if episodes > 0 {
            ess / episodes as f64
        } else {
            0.0
        },
        nonzero_episodes: weights.iter().filter(|w| **w > 0.0).count(),
        max_weight_share: if sum > 0.0 { max / sum } else { 0.0 },
    }
}

/// Support: the share of `behaviour_probs` (the estimated behaviour probability of the
/// candidate's action at each validation decision step) that are at least `tau`; 0 when
/// there are no steps.
pub fn support(behaviour_probs: impl IntoIterator<Item = f64>, tau: f64) -> f64 {
    let (mut n, mut ok) = (0usize, 0usize);
    for p in behaviour_probs {
        n += 1;
        if p >= tau {
            ok += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        ok as f64 / n as f64
    }
}
