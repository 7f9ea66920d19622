//! Baselines that score a candidate from its own FQI table (§4.5): the FQI value and RMS-TDE.

use super::data::NO_SUCCESSOR;
use super::fitted::max_values;
use super::{TabularData, TabularError, TabularOptions};

/// The FQI value `Σ_s μ(s) max_a Q(s, a)`: FQI's own estimate of its greedy policy's value.
/// `mu` is the true μ0 under `tang-wiens-2021` (as the reference) and the validation data's
/// empirical μ̂0 under `native`; the caller picks it (see the experiment).
pub fn fqi_value(q: &[f64], mu: &[f64], opts: &TabularOptions) -> Result<f64, TabularError> {
    if mu.len() != opts.n_states || q.len() != opts.n_states * opts.n_actions {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states,
            got: mu.len(),
        });
    }
    let v = max_values(q, opts.n_actions);
    Ok(mu.iter().zip(&v).map(|(m, x)| m * x).sum())
}

/// RMS-TDE: `sqrt(mean over regression rows of (Q(s, a) − [r + γ max_a' Q(s', a')])²)` on the
/// (validation) data, unclipped; 0 successor value without successor. Lower is better, so the
/// selection score is its negation.
pub fn rms_tde(q: &[f64], data: &TabularData, opts: &TabularOptions) -> Result<f64, TabularError> {
    if q.len() != opts.n_states * opts.n_actions {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states * opts.n_actions,
            got: q.len(),
        });
    }
    let v = max_values(q, opts.n_actions);
    let mut sum = 0.0;
    let mut n = 0usize;
    for g in &data.groups {
        let s = g.state as usize;
        let q_sa = match g.action {
            Some(a) => q[s * opts.n_actions + a as usize],
            None => opts.q_of_actionless_row(q, &v, s),
        };
        for i in g.range.0..g.range.1 {
            let next = match data.group_next[i] {
                NO_SUCCESSOR => 0.0,
                t => v[t as usize],
            };
            let err = q_sa - (data.group_rewards[i] + opts.gamma * next);
            sum += err * err;
            n += 1;
        }
    }
    if n == 0 {
        return Err(TabularError::Empty);
    }
    Ok((sum / n as f64).sqrt())
}
