//! The behaviour policy by counts (§4.1), and the evaluation policy WIS and WDR weight with.

use super::{TabularData, TabularError, TabularOptions};
use crate::policy::TabularPolicy;

/// `π̂_b(a|s) = count(s, a) / count(s)` over all rows. A terminal row (no action) counts for
/// every action of its state, which makes terminal states uniform; unseen states are uniform.
pub fn behaviour_policy(
    data: &TabularData,
    opts: &TabularOptions,
) -> Result<TabularPolicy, TabularError> {
    let na = opts.n_actions;
    let mut counts = vec![0.0f64; opts.n_states * na];
    for r in data.rows() {
        let s = r.state as usize;
        match r.action {
            Some(a) => counts[s * na + a as usize] += 1.0,
            None => counts[s * na..(s + 1) * na]
                .iter_mut()
                .for_each(|c| *c += 1.0),
        }
    }
    for row in counts.chunks_exact_mut(na) {
        let total: f64 = row.iter().sum();
        if total == 0.0 {
            row.fill(1.0 / na as f64);
        } else {
            row.iter_mut().for_each(|c| *c /= total);
        }
    }
    TabularPolicy::from_table(opts.n_states, na, counts)
        .map_err(|e| TabularError::InvalidModel(e.to_string()))
}

/// The evaluation policy of a deterministic candidate: `1 − ε` on its action, `ε / (A − 1)` on
/// each other one (ε = 0 gives the deterministic policy itself).
pub fn softened_policy(
    actions: &[u32],
    opts: &TabularOptions,
) -> Result<TabularPolicy, TabularError> {
    super::fitted::check_actions(actions, opts)?;
    let greedy = TabularPolicy::from_greedy_actions(actions, opts.n_actions)
        .map_err(|e| TabularError::InvalidOption(e.to_string()))?;
    if opts.epsilon == 0.0 {
        return Ok(greedy);
    }
    greedy
        .softened(opts.epsilon)
        .map_err(|e| TabularError::InvalidOption(e.to_string()))
}
