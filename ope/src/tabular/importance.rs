//! Weighted importance sampling and weighted doubly robust estimation (§4.1, §4.4).
//!
//! Episodes are laid out on a grid of `T` slots (the longest episode; at least the reference's
//! 20 under `tang-wiens-2021`, so that its sums group the same way). A slot's per-step ratio is
//! `π_e(a|s) / π_b(a|s)`; action-less rows (terminal rows) and padding get ratio 1, so that
//! the self-normalised weight of a short episode equals its full product.

use serde::Serialize;

use super::numeric::{np_mean, np_sum};
use super::{Convention, TabularData, TabularError, TabularOptions};
use crate::policy::TabularPolicy;
use crate::uncertainty::WdrTerms;
use crate::undefined::{finite, Estimate, Undefined};

/// Number of slots of the reference's episode tensor (`NSTEPS`).
const REFERENCE_SLOTS: usize = 20;

/// A WIS estimate with the diagnostics a user needs to judge it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WisEstimate {
    /// `Σ_j ρ_j G_j / Σ_j ρ_j`.
    pub value: f64,
    /// Number of episodes with a non-zero weight ρ_j.
    pub nonzero_episodes: usize,
    /// `Σ_j ρ_j`, which the reference reports as "ESS".
    pub weight_sum: f64,
    /// Kish's effective sample size `(Σ ρ)² / Σ ρ²`.
    pub effective_sample_size: f64,
}

fn ratio(
    row: usize,
    state: u32,
    action: Option<u32>,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
) -> Result<f64, TabularError> {
    match action {
        None => Ok(1.0),
        Some(a) => {
            let (s, a) = (state as usize, a as usize);
            let pb = pi_b.prob(s, a);
            if pb <= 0.0 {
                return Err(TabularError::ZeroBehaviourProbability { row });
            }
            Ok(pi_e.prob(s, a) / pb)
        }
    }
}

fn check_policies(
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    opts: &TabularOptions,
) -> Result<(), TabularError> {
    for p in [pi_b, pi_e] {
        if p.n_states() != opts.n_states || p.n_actions() != opts.n_actions {
            return Err(TabularError::PolicyShape {
                expected: opts.n_states * opts.n_actions,
                got: p.n_states() * p.n_actions(),
            });
        }
    }
    Ok(())
}

fn slots(data: &TabularData, opts: &TabularOptions) -> usize {
    let longest = data.episodes.iter().map(|r| r.len()).max().unwrap_or(0);
    match opts.convention {
        Convention::TangWiens2021 => longest.max(REFERENCE_SLOTS),
        Convention::Native => longest,
    }
}

/// Per-episode cumulative ratios `ρ_{1:t}` on the slot grid (row-major, `n_episodes × T`).
fn cumulative_ratios(
    data: &TabularData,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    t_slots: usize,
) -> Result<Vec<f64>, TabularError> {
    let mut rho = vec![1.0; data.n_episodes() * t_slots];
    for (j, range) in data.episodes.iter().enumerate() {
        let mut acc = 1.0;
        for (k, i) in range.clone().enumerate() {
            let r = &data.rows()[i];
            acc *= ratio(i, r.state, r.action, pi_b, pi_e)?;
            rho[j * t_slots + k] = acc;
        }
        rho[j * t_slots + range.len()..(j + 1) * t_slots].fill(acc);
    }
    Ok(rho)
}

/// The typed outcome of a ratio estimate (`estimator` is `WIS` or `WDR-FQE`) on `data`:
/// [`TabularError::ZeroWeights`] becomes [`Undefined::NoSupport`] and a non-finite value
/// [`Undefined::NonFinite`]; every other error stays an error (bad inputs, not an estimate
/// that cannot be computed).
pub fn outcome(
    r: Result<f64, TabularError>,
    estimator: &'static str,
    data: &TabularData,
) -> Result<Estimate, TabularError> {
    match r {
        Ok(v) => Ok(finite(estimator, v, None)),
        Err(TabularError::ZeroWeights) => Ok(Err(Undefined::NoSupport {
            estimator,
            episodes: data.n_episodes(),
        })),
        Err(e) => Err(e),
    }
}

/// WIS: `Σ_j ρ_j G_j / Σ_j ρ_j` with `G_j = Σ_t γ^t r_t` and `ρ_j` the product of the per-step
/// ratios of `pi_e` (already softened) over the estimated behaviour `pi_b`.
pub fn wis(
    data: &TabularData,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    opts: &TabularOptions,
) -> Result<WisEstimate, TabularError> {
    let (weights, returns) = wis_terms(data, pi_b, pi_e, opts)?;
    let weight_sum = np_sum(&weights);
    if weight_sum == 0.0 {
        return Err(TabularError::ZeroWeights);
    }
    let weighted: Vec<f64> = returns.iter().zip(&weights).map(|(g, w)| g * w).collect();
    let squares: Vec<f64> = weights.iter().map(|w| w * w).collect();
    Ok(WisEstimate {
        value: np_sum(&weighted) / weight_sum,
        nonzero_episodes: weights.iter().filter(|&&w| w > 0.0).count(),
        weight_sum,
        effective_sample_size: weight_sum * weight_sum / np_sum(&squares),
    })
}

/// WIS's per-episode terms: the weight `ρ_j` and the discounted return `G_j` of every episode
/// (what [`wis`] sums, and what its bootstrap resamples).
pub fn wis_terms(
    data: &TabularData,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    opts: &TabularOptions,
) -> Result<(Vec<f64>, Vec<f64>), TabularError> {
    check_policies(pi_b, pi_e, opts)?;
    let n = data.n_episodes();
    let mut weights = Vec::with_capacity(n);
    let mut returns = Vec::with_capacity(n);
    for range in &data.episodes {
        let mut rho = 1.0;
        let mut g = 0.0;
        for i in range.clone() {
            let r = &data.rows()[i];
            rho *= ratio(i, r.state, r.action, pi_b, pi_e)?;
            g += r.reward * opts.gamma.powf(r.time as f64);
        }
        weights.push(rho);
        returns.push(g);
    }
    Ok((weights, returns))
}

/// The estimated behaviour probability `π̂_b(π(s) | s)` of the candidate's greedy action at
/// every validation decision step (what [`crate::uncertainty::support`] thresholds).
pub fn candidate_behaviour_probs<'a>(
    data: &'a TabularData,
    pi_b: &'a TabularPolicy,
    greedy: &'a [u32],
) -> impl Iterator<Item = f64> + 'a {
    data.rows()
        .iter()
        .filter(|r| r.action.is_some())
        .map(move |r| {
            let s = r.state as usize;
            pi_b.prob(s, greedy[s] as usize)
        })
}

/// WDR's per-slot terms (discounted `V̂`, `r`, `Q̂` and the cumulative ratios) for its
/// bootstrap, from the same inputs as [`wdr`].
pub fn wdr_terms(
    data: &TabularData,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    q_hat: &[f64],
    v_hat: &[f64],
    opts: &TabularOptions,
) -> Result<WdrTerms, TabularError> {
    check_policies(pi_b, pi_e, opts)?;
    if q_hat.len() != opts.n_states * opts.n_actions || v_hat.len() != opts.n_states {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states * opts.n_actions,
            got: q_hat.len(),
        });
    }
    let t_slots = slots(data, opts);
    let mut terms = WdrTerms::zeros(data.n_episodes(), t_slots);
    terms.cum = cumulative_ratios(data, pi_b, pi_e, t_slots)?;
    for (j, range) in data.episodes.iter().enumerate() {
        terms.lengths[j] = range.len();
        for (k, i) in range.clone().enumerate() {
            let r = &data.rows()[i];
            let s = r.state as usize;
            let q = match r.action {
                Some(a) => q_hat[s * opts.n_actions + a as usize],
                None => opts.q_of_actionless_row(q_hat, v_hat, s),
            };
            let disc = opts.gamma.powf(r.time as f64);
            let x = j * t_slots + k;
            terms.v[x] = disc * v_hat[s];
            terms.r[x] = disc * r.reward;
            terms.q[x] = disc * q;
        }
    }
    Ok(terms)
}

/// WDR in the γ^t form: `mean_j Σ_t γ^t [W_{t−1} V̂(s_t) + W_t r_t − W_t Q̂(s_t, a_t)]` with
/// `W_t = ρ_{1:t} / mean_j ρ_{1:t}` and `W_{−1} = 1`. `q_hat` is row-major `n_states × n_actions`
/// and `v_hat` one value per state; padding contributes nothing.
pub fn wdr(
    data: &TabularData,
    pi_b: &TabularPolicy,
    pi_e: &TabularPolicy,
    q_hat: &[f64],
    v_hat: &[f64],
    opts: &TabularOptions,
) -> Result<f64, TabularError> {
    check_policies(pi_b, pi_e, opts)?;
    if q_hat.len() != opts.n_states * opts.n_actions || v_hat.len() != opts.n_states {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states * opts.n_actions,
            got: q_hat.len(),
        });
    }
    let n = data.n_episodes();
    let t_slots = slots(data, opts);
    let rho = cumulative_ratios(data, pi_b, pi_e, t_slots)?;
    // mean over episodes of ρ_{1:t}: numpy reduces axis 0 row by row.
    let mut mean_rho = vec![0.0; t_slots];
    for row in rho.chunks_exact(t_slots) {
        for (m, &x) in mean_rho.iter_mut().zip(row) {
            *m += x;
        }
    }
    for m in &mut mean_rho {
        *m /= n as f64;
    }
    if mean_rho.contains(&0.0) {
        return Err(TabularError::ZeroWeights);
    }
    let mut per_episode = Vec::with_capacity(n);
    let mut terms = vec![0.0; t_slots];
    for (j, range) in data.episodes.iter().enumerate() {
        terms.fill(0.0);
        for (k, i) in range.clone().enumerate() {
            let r = &data.rows()[i];
            let s = r.state as usize;
            let w = rho[j * t_slots + k] / mean_rho[k];
            let w_prev = if k == 0 {
                1.0
            } else {
                rho[j * t_slots + k - 1] / mean_rho[k - 1]
            };
            let q = match r.action {
                Some(a) => q_hat[s * opts.n_actions + a as usize],
                None => opts.q_of_actionless_row(q_hat, v_hat, s),
            };
            terms[k] = opts.gamma.powf(r.time as f64) * (w_prev * v_hat[s] + w * r.reward - w * q);
        }
        per_episode.push(np_sum(&terms));
    }
    Ok(np_mean(&per_episode))
}
