//! The exact 1442-state MDP of §1.6–1.9 and exact policy evaluation.
//!
//! The tensor is built by enumerating every branch of the §1.5 rules (not by sampling), so
//! each row is exact up to floating-point rounding. Evaluation exploits two facts of the
//! model: terminal-type and absorbing states have policy-independent successors, and diab
//! never changes, so `(I − γ P_π) V = R_π` reduces to two dense 303 × 303 systems over the
//! non-terminating states of each half, solved directly.

use super::dynamics::exact_outcomes;
use super::state::{
    non_terminating_states, state_class, Action, State, StateClass, DEATH, DISCHARGE, GAMMA, HALF,
    N_ACTIONS, N_REAL_STATES, N_STATES,
};
use super::SepsisError;
use crate::linalg::{solve_diagonally_dominant, solve_partial_pivoting};
use crate::policy::{first_argmax, TabularPolicy};

/// The exact sepsis MDP: sparse transition rows, rewards and the initial distribution.
///
/// Built once (a few milliseconds) and then shared read-only.
#[derive(Debug, Clone)]
pub struct SepsisMdp {
    /// Row `s · N_ACTIONS + a` spans `entries[offsets[r]..offsets[r + 1]]`.
    offsets: Vec<usize>,
    /// `(s', p)` pairs of every row, sorted by `s'`, zero entries omitted.
    entries: Vec<(u32, f64)>,
    /// `R[s][a]`, row-major.
    rewards: Vec<f64>,
    /// μ0 over all states.
    mu0: Vec<f64>,
    /// Class of every state.
    classes: Vec<StateClass>,
    /// Non-terminating states of each half, in index order.
    transient: [Vec<u32>; 2],
    /// Position of a non-terminating state within its half's list; `usize::MAX` otherwise.
    local: Vec<usize>,
}

impl Default for SepsisMdp {
    fn default() -> Self {
        Self::new()
    }
}

impl SepsisMdp {
    /// Builds the exact tensor, rewards and μ0.
    pub fn new() -> Self {
        let mut offsets = Vec::with_capacity(N_STATES * N_ACTIONS + 1);
        let mut entries = Vec::with_capacity(N_STATES * N_ACTIONS * 12);
        let mut rewards = vec![0.0; N_STATES * N_ACTIONS];
        let classes: Vec<StateClass> = (0..N_STATES as u32)
            .map(|s| state_class(s).expect("index in range"))
            .collect();
        offsets.push(0);
        for s in 0..N_STATES as u32 {
            for a in 0..N_ACTIONS as u32 {
                match classes[s as usize] {
                    StateClass::DeathType => {
                        entries.push((DEATH, 1.0));
                        rewards[s as usize * N_ACTIONS + a as usize] = -1.0;
                    }
                    StateClass::DischargeType => {
                        entries.push((DISCHARGE, 1.0));
                        rewards[s as usize * N_ACTIONS + a as usize] = 1.0;
                    }
                    StateClass::Absorbing => entries.push((s, 1.0)),
                    StateClass::NonTerminating => {
                        let state = State::decode(s).expect("real state");
                        let action = Action::decode(a).expect("action in range");
                        entries.extend(exact_outcomes(state, action));
                    }
                }
                offsets.push(entries.len());
            }
        }
        let transient = [non_terminating_states(0), non_terminating_states(1)];
        let mut local = vec![usize::MAX; N_STATES];
        let mut mu0 = vec![0.0; N_STATES];
        for (h, list) in transient.iter().enumerate() {
            let mass = if h == 0 { 0.8 } else { 0.2 };
            for (i, &s) in list.iter().enumerate() {
                local[s as usize] = i;
                mu0[s as usize] = mass / list.len() as f64;
            }
        }
        SepsisMdp {
            offsets,
            entries,
            rewards,
            mu0,
            classes,
            transient,
            local,
        }
    }

    /// `P[a][s][·]` as `(s', p)` pairs sorted by `s'`, zero entries omitted. Panics when
    /// `s ≥ N_STATES` or `a ≥ N_ACTIONS` (check with [`SepsisMdp::check_state_action`]).
    pub fn transition_row(&self, s: u32, a: u32) -> &[(u32, f64)] {
        let r = s as usize * N_ACTIONS + a as usize;
        &self.entries[self.offsets[r]..self.offsets[r + 1]]
    }

    /// Validates a user-supplied `(s, a)` pair.
    pub fn check_state_action(s: u64, a: u64) -> Result<(u32, u32), SepsisError> {
        if s >= N_STATES as u64 {
            return Err(SepsisError::StateOutOfRange(s));
        }
        if a >= N_ACTIONS as u64 {
            return Err(SepsisError::ActionOutOfRange(a));
        }
        Ok((s as u32, a as u32))
    }

    /// `R[s][a]`: ±1 on terminal-type rows, 0 elsewhere.
    pub fn reward(&self, s: u32, a: u32) -> f64 {
        self.rewards[s as usize * N_ACTIONS + a as usize]
    }

    /// μ0 over the 1442 states (§1.8).
    pub fn initial_distribution(&self) -> &[f64] {
        &self.mu0
    }

    /// Class of a state.
    pub fn class(&self, s: u32) -> StateClass {
        self.classes[s as usize]
    }

    /// Number of states of each class, in the order death-type, discharge-type,
    /// non-terminating, absorbing.
    pub fn class_counts(&self) -> [usize; 4] {
        let mut c = [0; 4];
        for k in &self.classes {
            c[match k {
                StateClass::DeathType => 0,
                StateClass::DischargeType => 1,
                StateClass::NonTerminating => 2,
                StateClass::Absorbing => 3,
            }] += 1;
        }
        c
    }

    fn check(policy: &TabularPolicy, gamma: f64) -> Result<(), SepsisError> {
        if policy.n_states() != N_STATES || policy.n_actions() != N_ACTIONS {
            return Err(SepsisError::PolicyShape {
                n_states: policy.n_states(),
                n_actions: policy.n_actions(),
            });
        }
        if !(0.0..1.0).contains(&gamma) {
            return Err(SepsisError::BadGamma(gamma));
        }
        Ok(())
    }

    /// `V^π` over all 1442 states: the solution of `(I − γ P_π) V = R_π`.
    pub fn values(&self, policy: &TabularPolicy, gamma: f64) -> Result<Vec<f64>, SepsisError> {
        Self::check(policy, gamma)?;
        let mut v = vec![0.0; N_STATES];
        let r_pi = |s: usize| -> f64 {
            let row = policy.row(s);
            (0..N_ACTIONS)
                .map(|a| row[a] * self.rewards[s * N_ACTIONS + a])
                .sum()
        };
        // Absorbing states loop on themselves: V = R_π / (1 − γ).
        for s in [DEATH, DISCHARGE] {
            v[s as usize] = r_pi(s as usize) / (1.0 - gamma);
        }
        // Terminal-type states move to an absorbing state whatever the action.
        for s in 0..N_REAL_STATES {
            if matches!(
                self.classes[s],
                StateClass::DeathType | StateClass::DischargeType
            ) {
                let row = policy.row(s);
                let mut next = 0.0;
                for (a, &pa) in row.iter().enumerate() {
                    if pa != 0.0 {
                        for &(t, p) in self.transition_row(s as u32, a as u32) {
                            next += pa * p * v[t as usize];
                        }
                    }
                }
                v[s] = r_pi(s) + gamma * next;
            }
        }
        // The non-terminating states of each half: one dense solve each.
        for list in &self.transient {
            let n = list.len();
            let mut m = vec![0.0; n * n];
            let mut b = vec![0.0; n];
            for (i, &s) in list.iter().enumerate() {
                m[i * n + i] = 1.0;
                let mut known = 0.0;
                for (a, &pa) in policy.row(s as usize).iter().enumerate() {
                    if pa == 0.0 {
                        continue;
                    }
                    for &(t, p) in self.transition_row(s, a as u32) {
                        let j = self.local[t as usize];
                        if j == usize::MAX {
                            known += pa * p * v[t as usize];
                        } else {
                            m[i * n + j] -= gamma * pa * p;
                        }
                    }
                }
                b[i] = r_pi(s as usize) + gamma * known;
            }
            solve_diagonally_dominant(&mut m, &mut b, n);
            for (i, &s) in list.iter().enumerate() {
                v[s as usize] = b[i];
            }
        }
        Ok(v)
    }

    /// `V^π` by one dense partial-pivoting solve over all 1442 states: the slow, obviously
    /// correct reference that [`SepsisMdp::values`] is tested and benchmarked against.
    pub fn values_dense_reference(
        &self,
        policy: &TabularPolicy,
        gamma: f64,
    ) -> Result<Vec<f64>, SepsisError> {
        Self::check(policy, gamma)?;
        let n = N_STATES;
        let mut m = vec![0.0; n * n];
        let mut b = vec![0.0; n];
        for s in 0..n {
            m[s * n + s] += 1.0;
            for a in 0..N_ACTIONS {
                let pa = policy.prob(s, a);
                b[s] += pa * self.reward(s as u32, a as u32);
                for &(t, p) in self.transition_row(s as u32, a as u32) {
                    m[s * n + t as usize] -= gamma * pa * p;
                }
            }
        }
        // I − γ P_π is non-singular for γ < 1.
        solve_partial_pivoting(&mut m, &mut b, n).ok_or(SepsisError::NoConvergence)?;
        Ok(b)
    }

    /// `J(π) = μ0 · V^π`.
    pub fn evaluate(&self, policy: &TabularPolicy, gamma: f64) -> Result<f64, SepsisError> {
        let v = self.values(policy, gamma)?;
        Ok(self.mu0.iter().zip(&v).map(|(m, x)| m * x).sum())
    }

    /// `J` of the deterministic policy taking `actions[s]` (1442 entries), at γ = 0.99: the
    /// ground truth of a greedy candidate.
    pub fn evaluate_greedy(&self, actions: &[u32]) -> Result<f64, SepsisError> {
        if actions.len() != N_STATES {
            return Err(SepsisError::PolicyShape {
                n_states: actions.len(),
                n_actions: N_ACTIONS,
            });
        }
        let policy = TabularPolicy::from_greedy_actions(actions, N_ACTIONS)?;
        self.evaluate(&policy, GAMMA)
    }

    /// `Q(s, a) = R[s][a] + γ Σ_s' P[a][s][s'] V(s')` for all states, row-major.
    pub fn q_values(&self, v: &[f64], gamma: f64) -> Vec<f64> {
        let mut q = vec![0.0; N_STATES * N_ACTIONS];
        for s in 0..N_STATES {
            for a in 0..N_ACTIONS {
                let next: f64 = self
                    .transition_row(s as u32, a as u32)
                    .iter()
                    .map(|&(t, p)| p * v[t as usize])
                    .sum();
                q[s * N_ACTIONS + a] = self.rewards[s * N_ACTIONS + a] + gamma * next;
            }
        }
        q
    }

    /// π* by policy iteration (the reference's `mdptoolbox.PolicyIteration`): start greedy on
    /// R, then evaluate and improve with the first maximum on ties until the policy repeats.
    /// Terminal-type and absorbing states get action 0 (all their actions are equal).
    pub fn optimal_policy(&self, gamma: f64) -> Result<Vec<u32>, SepsisError> {
        if !(0.0..1.0).contains(&gamma) {
            return Err(SepsisError::BadGamma(gamma));
        }
        let zero = vec![0.0; N_STATES];
        let mut actions = self.greedy(&self.q_values(&zero, gamma));
        for _ in 0..1000 {
            let policy = TabularPolicy::from_greedy_actions(&actions, N_ACTIONS)?;
            let v = self.values(&policy, gamma)?;
            let next = self.greedy(&self.q_values(&v, gamma));
            if next == actions {
                return Ok(actions);
            }
            actions = next;
        }
        Err(SepsisError::NoConvergence)
    }

    fn greedy(&self, q: &[f64]) -> Vec<u32> {
        (0..N_STATES)
            .map(|s| match self.classes[s] {
                StateClass::NonTerminating => {
                    first_argmax(&q[s * N_ACTIONS..(s + 1) * N_ACTIONS]) as u32
                }
                _ => 0,
            })
            .collect()
    }

    /// The states of one diabetes half (`0..720` or `720..1440`).
    pub fn half_range(diab: u8) -> std::ops::Range<u32> {
        let base = diab as u32 * HALF as u32;
        base..base + HALF as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dense_reference_values(mdp: &SepsisMdp, policy: &TabularPolicy, gamma: f64) -> Vec<f64> {
        mdp.values_dense_reference(policy, gamma).unwrap()
    }

    #[test]
    fn rows_are_distributions_sorted_and_terminal_rows_are_exact() {
        let mdp = SepsisMdp::new();
        for s in 0..N_STATES as u32 {
            for a in 0..N_ACTIONS as u32 {
                let row = mdp.transition_row(s, a);
                let sum: f64 = row.iter().map(|e| e.1).sum();
                assert!((sum - 1.0).abs() < 1e-12, "row ({s}, {a}) sums to {sum}");
                assert!(row.windows(2).all(|w| w[0].0 < w[1].0));
                assert!(row.iter().all(|e| e.1 > 0.0));
            }
        }
        // Worked row (E).
        for a in 0..8 {
            assert_eq!(mdp.transition_row(1370, a), &[(DEATH, 1.0)]);
            assert_eq!(mdp.reward(1370, a), -1.0);
            assert_eq!(mdp.reward(376, a), 1.0);
            assert_eq!(mdp.transition_row(1096, a), &[(DISCHARGE, 1.0)]);
            assert_eq!(mdp.transition_row(DEATH, a), &[(DEATH, 1.0)]);
            assert_eq!(mdp.reward(DEATH, a), 0.0);
        }
        assert_eq!(mdp.class_counts(), [832, 2, 606, 2]);
        let mu_sum: f64 = mdp.initial_distribution().iter().sum();
        assert!((mu_sum - 1.0).abs() < 1e-12);
        assert!((mdp.initial_distribution()[56] - 0.8 / 303.0).abs() < 1e-18);
    }

    #[test]
    fn worked_row_d_matches_the_product_of_four_factors() {
        let mdp = SepsisMdp::new();
        let row = mdp.transition_row(856, 0);
        assert_eq!(row.len(), 36);
        let hr = [(0u32, 0.9), (1, 0.1)];
        let sbp = [(0u32, 0.1), (1, 0.8), (2, 0.1)];
        let o2 = [(1u32, 0.9), (0, 0.1)];
        let glu = [(1u32, 0.3), (2, 0.4), (3, 0.3)];
        let mut expected = Vec::new();
        for &(h, ph) in &hr {
            for &(b, pb) in &sbp {
                for &(o, po) in &o2 {
                    for &(g, pg) in &glu {
                        expected.push((720 + h * 240 + b * 80 + o * 40 + g * 8, ph * pb * po * pg));
                    }
                }
            }
        }
        expected.sort_by_key(|e| e.0);
        for (got, want) in row.iter().zip(&expected) {
            assert_eq!(got.0, want.0);
            assert!((got.1 - want.1).abs() < 1e-15, "{got:?} vs {want:?}");
        }
        let p = |t| row.iter().find(|e| e.0 == t).unwrap().1;
        assert!((p(856) - 0.2592).abs() < 1e-15);
        assert!((p(848) - 0.1944).abs() < 1e-15);
        assert!((p(1096) - 0.0288).abs() < 1e-15);
    }

    #[test]
    fn optimal_policy_value_matches_the_reference_and_the_dense_solve() {
        let mdp = SepsisMdp::new();
        let pi = mdp.optimal_policy(GAMMA).unwrap();
        let j = mdp.evaluate_greedy(&pi).unwrap();
        assert!((j - 0.677_541_811_936_878_6).abs() < 1e-12, "J(π*) = {j}");
        let policy = TabularPolicy::from_greedy_actions(&pi, N_ACTIONS).unwrap();
        let fast = mdp.values(&policy, GAMMA).unwrap();
        let dense = dense_reference_values(&mdp, &policy, GAMMA);
        for s in 0..N_STATES {
            assert!((fast[s] - dense[s]).abs() < 1e-10, "state {s}");
        }
        // A stochastic policy too.
        let soft = policy.softened(0.3).unwrap();
        let fast = mdp.values(&soft, GAMMA).unwrap();
        let dense = dense_reference_values(&mdp, &soft, GAMMA);
        for s in 0..N_STATES {
            assert!((fast[s] - dense[s]).abs() < 1e-10, "state {s}");
        }
        // π* is optimal: no single-state deviation improves any state.
        let q = mdp.q_values(&mdp.values(&policy, GAMMA).unwrap(), GAMMA);
        for s in 0..N_STATES {
            let best = q[s * 8..s * 8 + 8].iter().cloned().fold(f64::MIN, f64::max);
            assert!(q[s * 8 + pi[s] as usize] >= best - 1e-12);
        }
        // γ must be below 1.
        assert!(mdp.evaluate(&policy, 1.5).is_err());
    }
}
