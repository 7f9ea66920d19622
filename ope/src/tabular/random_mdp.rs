//! A small random discrete MDP with a terminal goal state, whose policy values are exact: the
//! tabular path's proof on data that is not the sepsis simulator (its datasets go through the
//! generic [`super::space::Layout::Sink`] layout).
//!
//! States `0..S`; state `S − 1` is the goal. Every other `(s, a)` moves to one of three
//! successors drawn once from the seed (the goal among them with some chance) with random
//! weights, and pays a reward in `[−1, 0)`. Entering the goal ends the episode: its exit step
//! pays `goal_reward`. Episodes start in state 0 and are truncated after `max_steps` actions,
//! keeping the final observation. The features are the state's one-hot vector; each acted step
//! logs its behaviour probability. True values solve `(I − γ P_π) V = R_π` exactly
//! ([`TabularModel`]), infinite horizon with the goal's exit reward.

use super::{TabularError, TabularModel};
use crate::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
use crate::nn::rng::Rng;
use crate::policy::TabularPolicy;

/// Successors per `(s, a)`.
const BRANCHES: usize = 3;

/// The MDP (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct RandomMdp {
    n_states: usize,
    n_actions: usize,
    gamma: f64,
    goal_reward: f64,
    /// `(s, a)` row-major: successors with probabilities (empty for the goal).
    successors: Vec<Vec<(u32, f64)>>,
    /// `R(s, a)` row-major (0 for the goal, whose reward is the exit step's).
    rewards: Vec<f64>,
}

impl RandomMdp {
    /// A random MDP of `n_states ≥ 2` states (the last is the goal) and `n_actions ≥ 1`
    /// actions, drawn from `seed`.
    pub fn new(n_states: usize, n_actions: usize, gamma: f64, seed: u64) -> Self {
        assert!(n_states >= 2 && n_actions >= 1, "need a goal and an action");
        let goal = (n_states - 1) as u32;
        let mut rng = Rng::new(seed);
        let mut successors = Vec::with_capacity(n_states * n_actions);
        let mut rewards = Vec::with_capacity(n_states * n_actions);
        for s in 0..n_states as u32 {
            for _ in 0..n_actions {
                if s == goal {
                    successors.push(Vec::new());
                    rewards.push(0.0);
                    continue;
                }
                let mut row: Vec<(u32, f64)> = Vec::with_capacity(BRANCHES);
                for _ in 0..BRANCHES {
                    // One successor in five is the goal, the rest uniform over the states.
                    let to = if rng.next_f64() < 0.2 {
                        goal
                    } else {
                        rng.below(n_states) as u32
                    };
                    let w = 0.1 + rng.next_f64();
                    match row.iter_mut().find(|(t, _)| *t == to) {
                        Some(e) => e.1 += w,
                        None => row.push((to, w)),
                    }
                }
                let total: f64 = row.iter().map(|e| e.1).sum();
                row.iter_mut().for_each(|e| e.1 /= total);
                successors.push(row);
                rewards.push(-rng.next_f64());
            }
        }
        RandomMdp {
            n_states,
            n_actions,
            gamma,
            goal_reward: 1.0,
            successors,
            rewards,
        }
    }

    /// Number of states (the goal included).
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// The exact value of every state under the deterministic policy `actions` (one per state).
    pub fn values(&self, actions: &[u32]) -> Result<Vec<f64>, TabularError> {
        let (ns, na) = (self.n_states, self.n_actions);
        let goal = (ns - 1) as u32;
        let sink = ns as u32;
        // The goal pays its exit reward and moves to an absorbing sink.
        let mut rows = Vec::with_capacity((ns + 1) * na);
        let mut rewards = Vec::with_capacity((ns + 1) * na);
        for s in 0..=ns as u32 {
            for a in 0..na {
                if s == goal {
                    rows.push(vec![(sink, 1.0)]);
                    rewards.push(self.goal_reward);
                } else if s == sink {
                    rows.push(vec![(sink, 1.0)]);
                    rewards.push(0.0);
                } else {
                    let r = s as usize * na + a;
                    rows.push(self.successors[r].clone());
                    rewards.push(self.rewards[r]);
                }
            }
        }
        let model = TabularModel::new(ns + 1, na, rows, rewards)?;
        let mut padded = actions.to_vec();
        if padded.len() != ns {
            return Err(TabularError::PolicyShape {
                expected: ns,
                got: padded.len(),
            });
        }
        padded.push(0);
        let mut v = model.values(&padded, self.gamma)?;
        v.truncate(ns);
        Ok(v)
    }

    /// The exact value of `actions` from the initial state 0.
    pub fn value(&self, actions: &[u32]) -> Result<f64, TabularError> {
        Ok(self.values(actions)?[0])
    }

    /// `episodes` episodes of the stochastic `behaviour` (one row per state) from `seed`,
    /// truncated after `max_steps` actions.
    pub fn sample(
        &self,
        behaviour: &TabularPolicy,
        episodes: usize,
        max_steps: usize,
        seed: u64,
    ) -> Dataset {
        let goal = (self.n_states - 1) as u32;
        let mut rng = Rng::new(seed);
        let one_hot = |s: u32| {
            let mut x = vec![0.0f32; self.n_states];
            x[s as usize] = 1.0;
            x
        };
        let draw = |rng: &mut Rng, probs: &mut dyn Iterator<Item = f64>| -> usize {
            let u = rng.next_f64();
            let mut acc = 0.0;
            let mut last = 0;
            for (i, p) in probs.enumerate() {
                acc += p;
                last = i;
                if u < acc {
                    return i;
                }
            }
            last
        };
        let mut out = Vec::with_capacity(episodes);
        for id in 0..episodes {
            let mut steps = Vec::new();
            let mut s = 0u32;
            let end = loop {
                if s == goal {
                    steps.push(Step {
                        features: one_hot(s),
                        state: Some(s),
                        action: None,
                        reward: self.goal_reward,
                        propensity: None,
                    });
                    break EpisodeEnd::Terminated;
                }
                if steps.len() == max_steps {
                    steps.push(Step {
                        features: one_hot(s),
                        state: Some(s),
                        action: None,
                        reward: 0.0,
                        propensity: None,
                    });
                    break EpisodeEnd::Truncated;
                }
                let row = behaviour.row(s as usize);
                let a = draw(&mut rng, &mut row.iter().copied());
                let r = s as usize * self.n_actions + a;
                let succ = &self.successors[r];
                let next = succ[draw(&mut rng, &mut succ.iter().map(|e| e.1))].0;
                steps.push(Step {
                    features: one_hot(s),
                    state: Some(s),
                    action: Some(a as u32),
                    reward: self.rewards[r],
                    propensity: Some(row[a]),
                });
                s = next;
            };
            out.push(Episode {
                id: id as u64,
                end,
                steps,
            });
        }
        Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: self.n_states,
            n_actions: self.n_actions,
            gamma: self.gamma,
            n_states: Some(self.n_states),
            feature_names: vec![],
            episodes: out,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Convention;
    use crate::tabular::fitted::{fqe, fqe_value};
    use crate::tabular::space::TabularSpace;
    use crate::tabular::TabularData;

    /// Tabular FQE on this MDP's data converges to the exact values: the generic layout is
    /// the right reading of the data. At 10,000 uniform episodes the errors are 0.06, 0.01
    /// and 0.003 (they shrink as 1/√n: 0.015 at 40,000, 0.007 at 200,000).
    #[test]
    fn tabular_fqe_on_its_data_matches_the_exact_values() {
        let mdp = RandomMdp::new(6, 3, 0.9, 11);
        let behaviour = TabularPolicy::uniform(6, 3).unwrap();
        let data = mdp.sample(&behaviour, 10_000, 30, 5);
        data.validate().unwrap();
        let space = TabularSpace::of(&data, Convention::Native).unwrap();
        let mut opts = space.options.clone();
        opts.fqe_iterations = 200;
        let rows = space.rows(&data).unwrap();
        let td = TabularData::new(&rows, &opts).unwrap();
        let mu = td.initial_distribution(opts.n_states);
        for policy in [
            [0u32, 0, 0, 0, 0, 0],
            [1, 2, 0, 1, 2, 0],
            [2, 2, 2, 2, 2, 2],
        ] {
            let actions = space.pad(&policy).unwrap();
            let q = fqe(&td, &opts, &actions).unwrap();
            let estimate = fqe_value(&q, &actions, &mu, opts.n_actions);
            let truth = mdp.value(&policy).unwrap();
            assert!(
                (estimate - truth).abs() < 0.1,
                "{policy:?}: FQE {estimate}, exact {truth}"
            );
        }
        // The policies differ in value, so the match is not a coincidence.
        let v0 = mdp.value(&[0; 6]).unwrap();
        let v2 = mdp.value(&[2; 6]).unwrap();
        assert!((v0 - v2).abs() > 1.0, "{v0} vs {v2}");
    }

    #[test]
    fn episodes_log_their_propensities_and_end_at_the_goal_or_truncate() {
        let mdp = RandomMdp::new(5, 2, 0.9, 2);
        let behaviour = TabularPolicy::from_table(5, 2, [0.25, 0.75].repeat(5)).unwrap();
        let d = mdp.sample(&behaviour, 200, 8, 9);
        d.validate().unwrap();
        assert_eq!(d, mdp.sample(&behaviour, 200, 8, 9));
        let mut terminated = 0;
        for e in &d.episodes {
            let last = e.steps.last().unwrap();
            assert!(last.action.is_none());
            match e.end {
                EpisodeEnd::Terminated => {
                    terminated += 1;
                    assert_eq!((last.state, last.reward), (Some(4), 1.0));
                }
                EpisodeEnd::Truncated => assert_eq!(e.steps.len(), 9),
            }
            for s in &e.steps[..e.steps.len() - 1] {
                let p = s.propensity.unwrap();
                assert_eq!(p, [0.25, 0.75][s.action.unwrap() as usize]);
            }
        }
        assert!(terminated > 20 && terminated < 200, "{terminated}");
    }
}
