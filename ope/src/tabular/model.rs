//! A finite MDP with sparse transition rows, and exact evaluation of deterministic policies.
//!
//! AM's estimated model and any other tabular model are evaluated here. The value of a
//! deterministic policy solves `(I − γ P_π) V = R_π`; instead of one dense solve over every
//! state (1442³ flops for the sepsis MDP) we split the graph of `P_π` into strongly connected
//! components and solve them successors-first, each as a small dense system. Absorbing and
//! terminal states become 1-state components, so the work concentrates on the few hundred
//! states that really communicate.

use super::TabularError;
use crate::linalg::solve_diagonally_dominant;

/// A finite MDP: for every `(s, a)` a sparse distribution over successors and a reward.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularModel {
    n_states: usize,
    n_actions: usize,
    /// Row `s · n_actions + a` spans `entries[offsets[r]..offsets[r + 1]]`.
    offsets: Vec<usize>,
    /// `(s', p)` pairs of every row, sorted by `s'`, without zero entries.
    entries: Vec<(u32, f64)>,
    /// `R(s, a)`, row-major.
    rewards: Vec<f64>,
}

impl TabularModel {
    /// Builds a model from one successor list per `(s, a)` (row-major, `n_states · n_actions`
    /// rows) and the rewards. Each row must be a probability distribution (sum 1 within 1e-9)
    /// over valid states.
    pub fn new(
        n_states: usize,
        n_actions: usize,
        rows: Vec<Vec<(u32, f64)>>,
        rewards: Vec<f64>,
    ) -> Result<Self, TabularError> {
        let n_rows = n_states * n_actions;
        if n_actions == 0 || rows.len() != n_rows || rewards.len() != n_rows {
            return Err(TabularError::InvalidModel(format!(
                "expected {n_rows} rows and rewards, got {} and {}",
                rows.len(),
                rewards.len()
            )));
        }
        let mut offsets = Vec::with_capacity(n_rows + 1);
        let mut entries = Vec::new();
        offsets.push(0);
        for (r, mut row) in rows.into_iter().enumerate() {
            row.retain(|&(_, p)| p != 0.0);
            row.sort_by_key(|&(t, _)| t);
            let mut sum = 0.0;
            for &(t, p) in &row {
                if t as usize >= n_states || !p.is_finite() || p < 0.0 {
                    return Err(TabularError::InvalidModel(format!(
                        "row (s {}, a {}) has entry ({t}, {p})",
                        r / n_actions,
                        r % n_actions
                    )));
                }
                sum += p;
            }
            if (sum - 1.0).abs() > 1e-9 || !rewards[r].is_finite() {
                return Err(TabularError::InvalidModel(format!(
                    "row (s {}, a {}) sums to {sum} (reward {})",
                    r / n_actions,
                    r % n_actions,
                    rewards[r]
                )));
            }
            entries.extend(row);
            offsets.push(entries.len());
        }
        Ok(TabularModel {
            n_states,
            n_actions,
            offsets,
            entries,
            rewards,
        })
    }

    /// Number of states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// Successors of `(s, a)` with their probabilities, sorted by state.
    pub fn row(&self, s: usize, a: usize) -> &[(u32, f64)] {
        let r = s * self.n_actions + a;
        &self.entries[self.offsets[r]..self.offsets[r + 1]]
    }

    /// `R(s, a)`.
    pub fn reward(&self, s: usize, a: usize) -> f64 {
        self.rewards[s * self.n_actions + a]
    }

    fn check_policy(&self, actions: &[u32], gamma: f64) -> Result<(), TabularError> {
        if actions.len() != self.n_states {
            return Err(TabularError::PolicyShape {
                expected: self.n_states,
                got: actions.len(),
            });
        }
        if let Some(s) = actions.iter().position(|&a| a as usize >= self.n_actions) {
            return Err(TabularError::ActionOutOfRange {
                row: s,
                action: actions[s],
                n_actions: self.n_actions,
            });
        }
        if !(0.0..1.0).contains(&gamma) {
            return Err(TabularError::InvalidOption(format!(
                "gamma {gamma} must be in [0, 1)"
            )));
        }
        Ok(())
    }

    /// `V^π` over all states for the deterministic policy taking `actions[s]` in `s`.
    pub fn values(&self, actions: &[u32], gamma: f64) -> Result<Vec<f64>, TabularError> {
        self.check_policy(actions, gamma)?;
        let succ = |s: usize| self.row(s, actions[s] as usize);
        let mut v = vec![0.0; self.n_states];
        let mut position = vec![usize::MAX; self.n_states];
        for component in strongly_connected_components(self.n_states, succ) {
            let n = component.len();
            if n == 1 {
                let s = component[0];
                let mut known = 0.0;
                let mut self_loop = 0.0;
                for &(t, p) in succ(s) {
                    if t as usize == s {
                        self_loop += p;
                    } else {
                        known += p * v[t as usize];
                    }
                }
                v[s] = (self.reward(s, actions[s] as usize) + gamma * known)
                    / (1.0 - gamma * self_loop);
                continue;
            }
            for (i, &s) in component.iter().enumerate() {
                position[s] = i;
            }
            let mut m = vec![0.0; n * n];
            let mut b = vec![0.0; n];
            for (i, &s) in component.iter().enumerate() {
                m[i * n + i] += 1.0;
                let mut known = 0.0;
                for &(t, p) in succ(s) {
                    match position[t as usize] {
                        usize::MAX => known += p * v[t as usize],
                        j => m[i * n + j] -= gamma * p,
                    }
                }
                b[i] = self.reward(s, actions[s] as usize) + gamma * known;
            }
            solve_diagonally_dominant(&mut m, &mut b, n);
            for (i, &s) in component.iter().enumerate() {
                v[s] = b[i];
                position[s] = usize::MAX;
            }
        }
        Ok(v)
    }

    /// `J(π) = μ · V^π` for an initial distribution `mu` over the states.
    pub fn evaluate(&self, actions: &[u32], gamma: f64, mu: &[f64]) -> Result<f64, TabularError> {
        if mu.len() != self.n_states {
            return Err(TabularError::PolicyShape {
                expected: self.n_states,
                got: mu.len(),
            });
        }
        let v = self.values(actions, gamma)?;
        Ok(mu.iter().zip(&v).map(|(m, x)| m * x).sum())
    }

    /// `Q(s, a) = Σ_s' P(s'|s, a) (R(s, a) + γ V(s'))`, row-major: the action values that go with
    /// a state-value function (the reference's `V2Q`, summed in the same order).
    pub fn q_values(&self, v: &[f64], gamma: f64) -> Vec<f64> {
        let mut q = vec![0.0; self.n_states * self.n_actions];
        for s in 0..self.n_states {
            for a in 0..self.n_actions {
                let r = self.reward(s, a);
                let mut total = 0.0;
                for &(t, p) in self.row(s, a) {
                    total += p * (r + gamma * v[t as usize]);
                }
                q[s * self.n_actions + a] = total;
            }
        }
        q
    }
}

/// Tarjan's algorithm (iterative), returning the components in reverse topological order:
/// every component comes after all components it can reach.
fn strongly_connected_components<'a>(
    n: usize,
    succ: impl Fn(usize) -> &'a [(u32, f64)],
) -> Vec<Vec<usize>> {
    const UNSEEN: usize = usize::MAX;
    let mut index = vec![UNSEEN; n];
    let mut low = vec![0; n];
    let mut on_stack = vec![false; n];
    let mut stack = Vec::new();
    let mut components = Vec::new();
    let mut next_index = 0;
    // Call stack of (node, position in its successor list).
    let mut calls: Vec<(usize, usize)> = Vec::new();
    for root in 0..n {
        if index[root] != UNSEEN {
            continue;
        }
        calls.push((root, 0));
        index[root] = next_index;
        low[root] = next_index;
        next_index += 1;
        stack.push(root);
        on_stack[root] = true;
        while let Some(&mut (node, ref mut pos)) = calls.last_mut() {
            let edges = succ(node);
            if *pos < edges.len() {
                let t = edges[*pos].0 as usize;
                *pos += 1;
                if index[t] == UNSEEN {
                    index[t] = next_index;
                    low[t] = next_index;
                    next_index += 1;
                    stack.push(t);
                    on_stack[t] = true;
                    calls.push((t, 0));
                } else if on_stack[t] {
                    low[node] = low[node].min(index[t]);
                }
                continue;
            }
            calls.pop();
            if let Some(&(parent, _)) = calls.last() {
                low[parent] = low[parent].min(low[node]);
            }
            if low[node] == index[node] {
                let mut component = Vec::new();
                while let Some(x) = stack.pop() {
                    on_stack[x] = false;
                    component.push(x);
                    if x == node {
                        break;
                    }
                }
                component.sort_unstable();
                components.push(component);
            }
        }
    }
    components
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Value iteration to convergence: the slow, obviously correct reference.
    fn value_iteration(m: &TabularModel, actions: &[u32], gamma: f64) -> Vec<f64> {
        let mut v = vec![0.0; m.n_states()];
        for _ in 0..20_000 {
            v = (0..m.n_states())
                .map(|s| {
                    let a = actions[s] as usize;
                    m.reward(s, a)
                        + gamma
                            * m.row(s, a)
                                .iter()
                                .map(|&(t, p)| p * v[t as usize])
                                .sum::<f64>()
                })
                .collect();
        }
        v
    }

    /// A 5-state chain with a cycle {0, 1, 2}, a terminal 3 and an absorbing 4.
    fn chain() -> TabularModel {
        let rows = vec![
            vec![(1, 0.5), (0, 0.5)],
            vec![(3, 1.0)],
            vec![(2, 0.3), (0, 0.7)],
            vec![(1, 0.2), (3, 0.8)],
            vec![(2, 0.4), (1, 0.4), (0, 0.2)],
            vec![(3, 0.5), (2, 0.5)],
            vec![(4, 1.0)],
            vec![(4, 1.0)],
            vec![(4, 1.0)],
            vec![(4, 1.0)],
        ];
        let rewards = vec![0.0, 0.1, -0.2, 0.0, 0.3, 0.0, 1.0, 1.0, 0.0, 0.0];
        TabularModel::new(5, 2, rows, rewards).unwrap()
    }

    #[test]
    fn scc_solve_matches_value_iteration() {
        let m = chain();
        for actions in [
            [0, 0, 0, 0, 0],
            [1, 0, 1, 0, 0],
            [0, 1, 0, 1, 1],
            [1, 1, 1, 0, 1],
        ] {
            let v = m.values(&actions, 0.9).unwrap();
            let reference = value_iteration(&m, &actions, 0.9);
            for (a, b) in v.iter().zip(&reference) {
                assert!((a - b).abs() < 1e-12, "{v:?} vs {reference:?}");
            }
        }
    }

    #[test]
    fn hand_computed_two_state_value() {
        // s0 --(a0, r = 1)--> s0 w.p. 0.5, s1 w.p. 0.5; s1 absorbing with reward 0.
        // V0 = 1 + γ 0.5 V0 → V0 = 1 / (1 − 0.45) at γ = 0.9.
        let m = TabularModel::new(
            2,
            1,
            vec![vec![(0, 0.5), (1, 0.5)], vec![(1, 1.0)]],
            vec![1.0, 0.0],
        )
        .unwrap();
        let v = m.values(&[0, 0], 0.9).unwrap();
        assert!((v[0] - 1.0 / 0.55).abs() < 1e-15);
        assert_eq!(v[1], 0.0);
        let q = m.q_values(&v, 0.9);
        assert!((q[0] - v[0]).abs() < 1e-15);
        assert!((m.evaluate(&[0, 0], 0.9, &[0.5, 0.5]).unwrap() - 0.5 / 0.55).abs() < 1e-15);
    }

    #[test]
    fn bad_models_and_policies_are_rejected() {
        assert!(TabularModel::new(1, 1, vec![vec![(0, 0.5)]], vec![0.0]).is_err());
        assert!(TabularModel::new(1, 1, vec![vec![(3, 1.0)]], vec![0.0]).is_err());
        let m = chain();
        assert!(m.values(&[0, 0, 0], 0.9).is_err());
        assert!(m.values(&[0, 0, 0, 0, 2], 0.9).is_err());
        assert!(m.values(&[0, 0, 0, 0, 0], 1.0).is_err());
    }
}
