//! Tabular FQI and FQE: fitted iterations whose regression step is the sample mean of the
//! targets over the rows of each `(s, a)` (§3.2, §4.3).
//!
//! Both start from the same table:
//! - Q = 0;
//! - states never seen in the data (as a state or a successor) → `G_min`;
//! - unseen actions of seen states → `G_min`, except in states with terminal rows (which stand
//!   for every action);
//! - absorbing states → 0.
//!
//! Each iteration computes `y = r + γ V(s')` for every regression row (`V = 0` without
//! successor), sets each observed `Q(s, a)` to the mean of its targets and each terminal state's
//! whole row to the mean of its terminal rows. FQI uses `V(s') = max_a Q(s', a)`, FQE
//! `V(s') = Q(s', π(s'))` for the deterministic policy being evaluated.

use super::data::{TabularData, NO_SUCCESSOR};
use super::numeric::reduceat_segment;
use super::{TabularError, TabularOptions};

/// The initial Q table shared by FQI and FQE.
pub fn initial_q(data: &TabularData, opts: &TabularOptions) -> Vec<f64> {
    let na = opts.n_actions;
    let mut q = vec![0.0; opts.n_states * na];
    let mut observed_pair = vec![false; opts.n_states * na];
    let mut terminal_state = vec![false; opts.n_states];
    for g in &data.groups {
        match g.action {
            Some(a) => observed_pair[g.state as usize * na + a as usize] = true,
            None => terminal_state[g.state as usize] = true,
        }
    }
    for s in 0..opts.n_states {
        for a in 0..na {
            let seen = data.observed_state[s] && (terminal_state[s] || observed_pair[s * na + a]);
            if !seen {
                q[s * na + a] = opts.g_min;
            }
        }
    }
    for &s in &opts.absorbing {
        q[s as usize * na..(s as usize + 1) * na].fill(0.0);
    }
    q
}

/// One sample-mean update of `q` from successor values `v_next` (one per state).
fn update(
    data: &TabularData,
    opts: &TabularOptions,
    q: &mut [f64],
    v_next: &[f64],
    y: &mut Vec<f64>,
) {
    let na = opts.n_actions;
    y.clear();
    y.extend(
        data.group_rewards
            .iter()
            .zip(&data.group_next)
            .map(|(&r, &n)| {
                let v = if n == NO_SUCCESSOR {
                    0.0
                } else {
                    v_next[n as usize]
                };
                r + opts.gamma * v
            }),
    );
    // Observed pairs first, then terminal rows over whole rows, as the reference assigns them.
    for g in &data.groups {
        if let Some(a) = g.action {
            let (lo, hi) = g.range;
            q[g.state as usize * na + a as usize] = reduceat_segment(&y[lo..hi]) / (hi - lo) as f64;
        }
    }
    for g in &data.groups {
        if g.action.is_none() {
            let (lo, hi) = g.range;
            let mean = reduceat_segment(&y[lo..hi]) / (hi - lo) as f64;
            q[g.state as usize * na..(g.state as usize + 1) * na].fill(mean);
        }
    }
}

/// `max_a Q(s, a)` for every state.
pub fn max_values(q: &[f64], n_actions: usize) -> Vec<f64> {
    q.chunks_exact(n_actions)
        .map(|row| row.iter().copied().fold(f64::NEG_INFINITY, f64::max))
        .collect()
}

/// `Q(s, π(s))` for every state and deterministic policy `actions`.
pub fn policy_values(q: &[f64], actions: &[u32], n_actions: usize) -> Vec<f64> {
    actions
        .iter()
        .enumerate()
        .map(|(s, &a)| q[s * n_actions + a as usize])
        .collect()
}

/// Tabular FQI: the Q tables of iterations `0..=iterations` (iteration 0 is the initial
/// table). Each table's [`greedy_policy`](super::greedy_policy) is a candidate.
pub fn fqi(data: &TabularData, opts: &TabularOptions, iterations: usize) -> Vec<Vec<f64>> {
    let mut q = initial_q(data, opts);
    let mut tables = Vec::with_capacity(iterations + 1);
    tables.push(q.clone());
    let mut y = Vec::new();
    for _ in 0..iterations {
        let v = max_values(&q, opts.n_actions);
        update(data, opts, &mut q, &v, &mut y);
        tables.push(q.clone());
    }
    tables
}

/// Tabular FQE of the deterministic policy `actions`: the Q table after
/// `opts.fqe_iterations` iterations of `y = r + γ Q(s', π(s'))`.
pub fn fqe(
    data: &TabularData,
    opts: &TabularOptions,
    actions: &[u32],
) -> Result<Vec<f64>, TabularError> {
    check_actions(actions, opts)?;
    let mut q = initial_q(data, opts);
    let mut y = Vec::new();
    for _ in 0..opts.fqe_iterations {
        let v = policy_values(&q, actions, opts.n_actions);
        update(data, opts, &mut q, &v, &mut y);
    }
    Ok(q)
}

/// FQE's estimate: `Σ_s μ̂0(s) Q(s, π(s))` with the data's empirical initial distribution.
pub fn fqe_value(q: &[f64], actions: &[u32], mu_hat: &[f64], n_actions: usize) -> f64 {
    let v = policy_values(q, actions, n_actions);
    mu_hat.iter().zip(&v).map(|(m, x)| m * x).sum()
}

pub(crate) fn check_actions(actions: &[u32], opts: &TabularOptions) -> Result<(), TabularError> {
    if actions.len() != opts.n_states {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states,
            got: actions.len(),
        });
    }
    if let Some(s) = actions.iter().position(|&a| a as usize >= opts.n_actions) {
        return Err(TabularError::ActionOutOfRange {
            row: s,
            action: actions[s],
            n_actions: opts.n_actions,
        });
    }
    Ok(())
}
