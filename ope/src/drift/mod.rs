//! A second simulated environment, with continuous features: the proof that the estimators
//! work on data that is not the sepsis simulator's, with logged propensities and candidates in
//! the forms users bring (action tables, stochastic softmax policies, Q networks).
//!
//! "Drift": the state is a vector `x ∈ ℝ^d`, drawn `N(0, I)` at the start. Action `a` pays
//! `r(x, a) = w·x − c_a` and moves the state to `x' = ρ x + u_a + σ ε` with `ε ~ N(0, I)`;
//! after each step the episode ends with probability `p_end` (terminated: an action-less exit
//! step with `x'` and reward 0 follows), and it is truncated after `max_steps` actions (its
//! final observation kept). `w`, `u_a` and `c_a` are drawn once from the environment's seed.
//! The features are `x` itself; there are no discrete states. Every acted step logs the
//! behaviour policy's probability of its action.
//!
//! True values have no closed form (the policies are nonlinear in `x`), so they are Monte
//! Carlo means over seeded rollouts of the same process, reported with their standard error
//! ([`DriftEnv::value`]).

use crate::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
use crate::nn::rng::{derive_seed, Rng};
use crate::nn::Mlp;
use crate::policy::ActionTable;

#[cfg(test)]
mod tests;

/// The environment's parameters (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct DriftEnv {
    /// `d`, the number of features.
    pub feature_dim: usize,
    /// Number of actions.
    pub n_actions: usize,
    /// Discount factor.
    pub gamma: f64,
    /// Probability that an episode ends after a step.
    pub end_probability: f64,
    /// Actions after which an episode is truncated.
    pub max_steps: usize,
    /// Persistence `ρ` of the state.
    pub persistence: f64,
    /// Noise scale `σ`.
    pub noise: f64,
    /// `w`: reward weights of the features.
    pub reward_weights: Vec<f64>,
    /// `u_a`: the drift of each action, row-major `n_actions × d`.
    pub drifts: Vec<f64>,
    /// `c_a`: the cost of each action.
    pub costs: Vec<f64>,
}

/// A standard normal draw (Box–Muller on two uniforms).
fn normal(rng: &mut Rng) -> f64 {
    let u1 = 1.0 - rng.next_f64();
    let u2 = rng.next_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Index drawn from `probs` with one uniform (the last index absorbs rounding).
fn draw(rng: &mut Rng, probs: &[f64]) -> usize {
    let u = rng.next_f64();
    let mut acc = 0.0;
    for (i, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len().saturating_sub(1)
}

impl DriftEnv {
    /// An environment of `feature_dim` features and `n_actions` actions drawn from `seed`:
    /// γ = 0.9, `p_end` = 0.25, at most 20 steps, ρ = 0.7, σ = 0.3.
    pub fn new(feature_dim: usize, n_actions: usize, seed: u64) -> Self {
        let mut rng = Rng::new(derive_seed(seed, 0xD21F));
        let scale = 1.0 / (feature_dim.max(1) as f64).sqrt();
        let reward_weights = (0..feature_dim).map(|_| scale * normal(&mut rng)).collect();
        let drifts = (0..n_actions * feature_dim)
            .map(|_| 0.5 * scale * normal(&mut rng))
            .collect();
        let costs = (0..n_actions).map(|_| 0.2 * rng.next_f64()).collect();
        DriftEnv {
            feature_dim,
            n_actions,
            gamma: 0.9,
            end_probability: 0.25,
            max_steps: 20,
            persistence: 0.7,
            noise: 0.3,
            reward_weights,
            drifts,
            costs,
        }
    }

    /// `r(x, a)`.
    pub fn reward(&self, x: &[f64], a: usize) -> f64 {
        let wx: f64 = self.reward_weights.iter().zip(x).map(|(w, x)| w * x).sum();
        wx - self.costs[a]
    }

    /// How much action `a` raises the next reward, `w · u_a − c_a`: the direction the
    /// softmax candidates are built along.
    pub fn action_merit(&self, a: usize) -> f64 {
        let d = self.feature_dim;
        let wu: f64 = self
            .reward_weights
            .iter()
            .zip(&self.drifts[a * d..(a + 1) * d])
            .map(|(w, u)| w * u)
            .sum();
        wu - self.costs[a]
    }

    fn initial(&self, rng: &mut Rng) -> Vec<f64> {
        (0..self.feature_dim).map(|_| normal(rng)).collect()
    }

    fn next(&self, x: &[f64], a: usize, rng: &mut Rng) -> Vec<f64> {
        let d = self.feature_dim;
        x.iter()
            .zip(&self.drifts[a * d..(a + 1) * d])
            .map(|(x, u)| self.persistence * x + u + self.noise * normal(rng))
            .collect()
    }

    /// One episode of `policy` from `rng`: the steps (features as f32, logged propensities)
    /// and how it ended.
    fn episode(
        &self,
        policy: &dyn Fn(&[f32]) -> Vec<f64>,
        rng: &mut Rng,
    ) -> (Vec<Step>, EpisodeEnd) {
        let features = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<f32>>();
        let mut x = self.initial(rng);
        let mut steps = Vec::new();
        loop {
            if steps.len() == self.max_steps {
                steps.push(Step {
                    features: features(&x),
                    state: None,
                    action: None,
                    reward: 0.0,
                    propensity: None,
                });
                return (steps, EpisodeEnd::Truncated);
            }
            // The policy sees the features the data record (f32), as a scorer will.
            let f = features(&x);
            let probs = policy(&f);
            let a = draw(rng, &probs);
            let reward = self.reward(&x, a);
            let next = self.next(&x, a, rng);
            steps.push(Step {
                features: f,
                state: None,
                action: Some(a as u32),
                reward,
                propensity: Some(probs[a]),
            });
            if rng.next_f64() < self.end_probability {
                steps.push(Step {
                    features: features(&next),
                    state: None,
                    action: None,
                    reward: 0.0,
                    propensity: None,
                });
                return (steps, EpisodeEnd::Terminated);
            }
            x = next;
        }
    }

    /// `episodes` episodes of `behaviour` from `seed`, each acted step logging its propensity.
    pub fn sample(&self, behaviour: &DriftPolicy, episodes: usize, seed: u64) -> Dataset {
        let mut rng = Rng::new(derive_seed(seed, 0x5A3B));
        let episodes = (0..episodes)
            .map(|id| {
                let (steps, end) = self.episode(&|x| behaviour.probs(x), &mut rng);
                Episode {
                    id: id as u64,
                    end,
                    steps,
                }
            })
            .collect();
        Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: self.feature_dim,
            n_actions: self.n_actions,
            gamma: self.gamma,
            n_states: None,
            feature_names: (0..self.feature_dim).map(|i| format!("x{i}")).collect(),
            episodes,
        }
    }

    /// The Monte Carlo value of `policy`: the mean discounted return of `rollouts` seeded
    /// episodes and its standard error.
    pub fn value(&self, policy: &DriftPolicy, rollouts: usize, seed: u64) -> MonteCarlo {
        self.value_of(&|x| policy.probs(x), rollouts, seed)
    }

    /// [`DriftEnv::value`] of a policy given as its `π(·|x)` on the (f32) features, such as an
    /// ONNX model's: the same rollouts as `value` for the same probabilities.
    pub fn value_of(
        &self,
        probs: &dyn Fn(&[f32]) -> Vec<f64>,
        rollouts: usize,
        seed: u64,
    ) -> MonteCarlo {
        let mut rng = Rng::new(derive_seed(seed, 0x7A1E));
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for _ in 0..rollouts {
            let (steps, _) = self.episode(probs, &mut rng);
            let g: f64 = steps
                .iter()
                .enumerate()
                .map(|(t, s)| self.gamma.powi(t as i32) * s.reward)
                .sum();
            sum += g;
            sum_sq += g * g;
        }
        let n = rollouts.max(1) as f64;
        let mean = sum / n;
        let var = (sum_sq / n - mean * mean).max(0.0) * n / (n - 1.0).max(1.0);
        MonteCarlo {
            mean,
            standard_error: (var / n).sqrt(),
        }
    }
}

/// A Monte Carlo estimate and its standard error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonteCarlo {
    /// The mean.
    pub mean: f64,
    /// Its standard error.
    pub standard_error: f64,
}

/// A policy on the environment's features.
#[derive(Debug, Clone, PartialEq)]
pub enum DriftPolicy {
    /// `π(a|x) ∝ exp(θ_a · x + b_a)`: a stochastic policy.
    Softmax {
        /// `θ`, row-major `n_actions × d`.
        weights: Vec<f64>,
        /// `b`, one per action.
        bias: Vec<f64>,
    },
    /// The greedy policy of a Q network (first maximum), as opesel scores one.
    Greedy(Mlp),
}

impl DriftPolicy {
    /// A softmax policy preferring actions of high [`DriftEnv::action_merit`] with strength
    /// `beta` (negative: avoiding them), plus state-dependent logits drawn from `seed`.
    pub fn softmax_along_merit(env: &DriftEnv, beta: f64, seed: u64) -> Self {
        let mut rng = Rng::new(derive_seed(seed, 0x50F7));
        let scale = 1.0 / (env.feature_dim.max(1) as f64).sqrt();
        let weights = (0..env.n_actions * env.feature_dim)
            .map(|_| 0.5 * scale * normal(&mut rng))
            .collect();
        let merits: Vec<f64> = (0..env.n_actions).map(|a| env.action_merit(a)).collect();
        let spread = merits
            .iter()
            .fold(0.0_f64, |m, v| m.max(v.abs()))
            .max(1e-12);
        let bias = merits.iter().map(|m| beta * m / spread).collect();
        DriftPolicy::Softmax { weights, bias }
    }

    /// The behaviour the tests and `opesel sim drift` log data with:
    /// [`DriftPolicy::softmax_along_merit`] with β = 0.5 and seed 100.
    pub fn behaviour(env: &DriftEnv) -> Self {
        Self::softmax_along_merit(env, 0.5, 100)
    }

    /// Nine stochastic softmax candidates near [`DriftPolicy::behaviour`], with their β: they
    /// share its state-dependent logits (seed 100) and differ from it only in how strongly
    /// they lean along the merit direction (β from −1.5 to 2.5 in steps of 0.5), so their true
    /// values are apart while the importance ratios stay bounded.
    pub fn near_candidates(env: &DriftEnv) -> Vec<(f64, Self)> {
        (0..9)
            .map(|k| {
                let beta = -1.5 + 0.5 * k as f64;
                (beta, Self::softmax_along_merit(env, beta, 100))
            })
            .collect()
    }

    /// `π(·|x)`.
    pub fn probs(&self, x: &[f32]) -> Vec<f64> {
        match self {
            DriftPolicy::Softmax { weights, bias } => {
                let d = x.len();
                let logits: Vec<f64> = bias
                    .iter()
                    .enumerate()
                    .map(|(a, b)| {
                        b + weights[a * d..(a + 1) * d]
                            .iter()
                            .zip(x)
                            .map(|(w, &x)| w * x as f64)
                            .sum::<f64>()
                    })
                    .collect();
                let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let exp: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
                let total: f64 = exp.iter().sum();
                exp.iter().map(|e| e / total).collect()
            }
            DriftPolicy::Greedy(q) => {
                let values = q.predict(x);
                let a = crate::neural::greedy_actions(&values, values.len())[0] as usize;
                let mut p = vec![0.0; values.len()];
                p[a] = 1.0;
                p
            }
        }
    }

    /// The policy as an action table of `dataset`: its probabilities on every step, in the
    /// order `opesel dataset states` lists (episode by episode, every step).
    pub fn action_table(&self, dataset: &Dataset) -> Result<ActionTable, String> {
        let mut probs = Vec::with_capacity(dataset.n_steps() * dataset.n_actions);
        for s in dataset.episodes.iter().flat_map(|e| &e.steps) {
            probs.extend(self.probs(&s.features));
        }
        ActionTable::new(dataset.n_actions, probs)
    }
}
