//! The neural approximate model (AM, spec §4.2): a Δx dynamics network, a reward model and
//! deterministic H-step rollouts of the candidate's greedy policy from the observed initial
//! states.

use super::rows::greedy_actions;
use super::{check_transitions, NetSettings, NeuralError};
use crate::dataset::{Convention, Transitions};
use crate::nn::{fit, Mlp, MlpShape, Targets, TrainSet};

/// AM's fitted models (candidate-independent: fitted once per dataset).
#[derive(Debug, Clone)]
pub struct AmModels {
    /// `x → n_actions · d`: the block of the taken action predicts `Δx = x' − x`.
    pub dynamics: Mlp,
    /// Reference: `x → 1`, the reward of a state (predicted on the *next* state in rollouts).
    /// Native: `x → 2 · n_actions`, per action the reward and the continuation probability
    /// `1 − done` of the step.
    pub reward: Mlp,
    /// Convention the models were fitted under.
    pub convention: Convention,
}

/// Fits AM's models on all rows (MSE).
pub fn fit_am(
    tr: &Transitions,
    n_actions: usize,
    convention: Convention,
    net: &NetSettings,
) -> Result<AmModels, NeuralError> {
    check_transitions(tr, n_actions)?;
    let d = tr.feature_dim;
    let delta: Vec<f64> = tr
        .x_next
        .iter()
        .zip(&tr.x)
        .map(|(n, x)| (*n - *x) as f64)
        .collect();
    let mut dynamics = Mlp::glorot(MlpShape::new(d, &net.hidden, n_actions * d), net.init_seed);
    fit(
        &mut dynamics,
        TrainSet {
            x: &tr.x,
            targets: Targets::BlockMse {
                block: d,
                select: Some(&tr.actions),
                y: &delta,
            },
            weights: None,
        },
        &net.fit,
    )?;
    let reward = match convention {
        Convention::TangWiens2021 => {
            let mut m = Mlp::glorot(MlpShape::new(d, &net.hidden, 1), net.init_seed);
            fit(
                &mut m,
                TrainSet {
                    x: &tr.x,
                    targets: Targets::BlockMse {
                        block: 1,
                        select: None,
                        y: &tr.rewards,
                    },
                    weights: None,
                },
                &net.fit,
            )?;
            m
        }
        Convention::Native => {
            let y: Vec<f64> = tr
                .rewards
                .iter()
                .zip(&tr.done)
                .flat_map(|(r, done)| [*r, if *done { 0.0 } else { 1.0 }])
                .collect();
            let mut m = Mlp::glorot(MlpShape::new(d, &net.hidden, 2 * n_actions), net.init_seed);
            fit(
                &mut m,
                TrainSet {
                    x: &tr.x,
                    targets: Targets::BlockMse {
                        block: 2,
                        select: Some(&tr.actions),
                        y: &y,
                    },
                    weights: None,
                },
                &net.fit,
            )?;
            m
        }
    };
    Ok(AmModels {
        dynamics,
        reward,
        convention,
    })
}

/// AM's estimate for the greedy policy of `policy` (a Q-network): the mean over the initial
/// states `x_init` of an `horizon`-step deterministic rollout, `x_{t+1} = clip(x_t + Δ̂, 0, 1)`.
///
/// - `tang-wiens-2021`: `Σ_{t<H} γ^t clip(r̂(x_{t+1}), −1, 1)`, no termination (the code's
///   `G_est2`).
/// - Native: `Σ_{t<H} γ^t c_t r̂(x_t, a_t)` with `c_0 = 1`, `c_{t+1} = c_t · clip(ĉ(x_t, a_t), 0, 1)`:
///   the reward of the step taken, and the predicted continuation as a soft termination.
pub fn am_score(
    models: &AmModels,
    policy: &Mlp,
    x_init: &[f32],
    horizon: usize,
    gamma: f64,
) -> f64 {
    let total = am_values(models, policy, x_init, horizon, gamma);
    if total.is_empty() {
        return 0.0;
    }
    total.iter().sum::<f64>() / total.len() as f64
}

/// The rollout return from each initial state of `x_init` (what [`am_score`] averages, and
/// what AM's bootstrap over initial states resamples).
pub fn am_values(
    models: &AmModels,
    policy: &Mlp,
    x_init: &[f32],
    horizon: usize,
    gamma: f64,
) -> Vec<f64> {
    let a = policy.shape().outputs;
    let m = x_init.len() / models.dynamics.shape().inputs.max(1);
    am_values_with(models, x_init, horizon, gamma, |x| {
        Ok(greedy_actions(&policy.predict(x), a))
    })
    // Only a network with more actions than the models can fail here: its values are
    // undefined (NaN), which callers refuse as a non-finite estimate.
    .unwrap_or_else(|_| vec![f64::NAN; m])
}

/// [`am_values`] for any policy, given by the actions `act(x)` it takes in each row of the
/// batch of states `x` (`m × d`): an ONNX model's greedy action, or one drawn from a
/// stochastic policy ([`am_values_sampled`]). The error is `act`'s, or says which row got an
/// action outside the models' actions.
pub fn am_values_with(
    models: &AmModels,
    x_init: &[f32],
    horizon: usize,
    gamma: f64,
    mut act: impl FnMut(&[f32]) -> Result<Vec<u32>, String>,
) -> Result<Vec<f64>, String> {
    let d = models.dynamics.shape().inputs;
    let m = x_init.len() / d.max(1);
    if m == 0 {
        return Ok(Vec::new());
    }
    let mut x = x_init.to_vec();
    let mut total = vec![0.0f64; m];
    let mut alive = vec![1.0f64; m];
    let mut disc = 1.0;
    let dyn_width = models.dynamics.shape().outputs;
    let n_actions = dyn_width / d.max(1);
    let rew_width = models.reward.shape().outputs;
    for _ in 0..horizon {
        let acts = act(&x)?;
        if acts.len() != m {
            return Err(format!("{} actions for {m} states", acts.len()));
        }
        if let Some(j) = acts.iter().position(|&a| a as usize >= n_actions) {
            return Err(format!(
                "action {} in rollout {j} is not one of the {n_actions} actions",
                acts[j]
            ));
        }
        let delta = models.dynamics.predict(&x);
        if models.convention == Convention::Native {
            let out = models.reward.predict(&x);
            for j in 0..m {
                let k = 2 * acts[j] as usize;
                let o = &out[j * rew_width..(j + 1) * rew_width];
                total[j] += disc * alive[j] * (o[k] as f64).clamp(-1.0, 1.0);
                alive[j] *= (o[k + 1] as f64).clamp(0.0, 1.0);
            }
        }
        for j in 0..m {
            let blk = acts[j] as usize * d;
            for c in 0..d {
                let v = x[j * d + c] + delta[j * dyn_width + blk + c];
                x[j * d + c] = v.clamp(0.0, 1.0);
            }
        }
        if models.convention == Convention::TangWiens2021 {
            let r = models.reward.predict(&x);
            for j in 0..m {
                total[j] += disc * (r[j] as f64).clamp(-1.0, 1.0);
            }
        }
        disc *= gamma;
    }
    Ok(total)
}

/// Rollouts per initial state of AM on a stochastic policy ([`am_values_sampled`]).
pub const AM_SAMPLED_ROLLOUTS: usize = 16;

/// AM's value of each initial state for a stochastic policy: `rollouts` rollouts from each,
/// every step's action drawn from `π(· | x_t)` (`probs(x)`: `m × n_actions`, row-major) by a
/// generator seeded with `seed`, averaged. The fitted model is deterministic, so this is a
/// Monte Carlo estimate of the model's value of the policy (its error shrinks as
/// `1/√rollouts` per initial state); the same seed gives the same numbers.
pub fn am_values_sampled(
    models: &AmModels,
    x_init: &[f32],
    horizon: usize,
    gamma: f64,
    rollouts: usize,
    seed: u64,
    mut probs: impl FnMut(&[f32]) -> Result<Vec<f64>, String>,
) -> Result<Vec<f64>, String> {
    let d = models.dynamics.shape().inputs.max(1);
    let k = rollouts.max(1);
    let m = x_init.len() / d;
    let mut starts = Vec::with_capacity(x_init.len() * k);
    for row in x_init.chunks_exact(d) {
        for _ in 0..k {
            starts.extend_from_slice(row);
        }
    }
    let mut rng = crate::nn::rng::Rng::new(seed);
    let values = am_values_with(models, &starts, horizon, gamma, |x| {
        let p = probs(x)?;
        let rows = x.len() / d;
        if rows == 0 || !p.len().is_multiple_of(rows) {
            return Err(format!("{} probabilities for {rows} states", p.len()));
        }
        let n_actions = p.len() / rows;
        Ok(p.chunks_exact(n_actions)
            .map(|row| sample(row, rng.next_f64()))
            .collect())
    })?;
    Ok((0..m)
        .map(|i| values[i * k..(i + 1) * k].iter().sum::<f64>() / k as f64)
        .collect())
}

/// The action whose cumulative probability first exceeds `u ∈ [0, 1)` (the last action with
/// a positive probability when rounding leaves `u` above the total).
fn sample(row: &[f64], u: f64) -> u32 {
    let mut acc = 0.0;
    let mut last = 0;
    for (a, &p) in row.iter().enumerate() {
        if p > 0.0 {
            acc += p;
            last = a;
            if u < acc {
                return a as u32;
            }
        }
    }
    last as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn models(d: usize, a: usize) -> AmModels {
        AmModels {
            dynamics: Mlp::glorot(MlpShape::new(d, &[6], a * d), 1),
            reward: Mlp::glorot(MlpShape::new(d, &[6], 2 * a), 2),
            convention: Convention::Native,
        }
    }

    #[test]
    fn sampling_a_deterministic_policy_gives_its_greedy_rollouts() {
        let (d, a) = (3, 4);
        let m = models(d, a);
        let q = Mlp::glorot(MlpShape::new(d, &[5], a), 3);
        let x_init: Vec<f32> = (0..5 * d).map(|i| (i % 7) as f32 / 7.0).collect();
        let greedy = am_values(&m, &q, &x_init, 4, 0.9);
        let one_hot = |x: &[f32]| {
            let acts = greedy_actions(&q.predict(x), a);
            let mut p = vec![0.0; acts.len() * a];
            for (j, &k) in acts.iter().enumerate() {
                p[j * a + k as usize] = 1.0;
            }
            Ok(p)
        };
        let sampled = am_values_sampled(&m, &x_init, 4, 0.9, 8, 5, one_hot).unwrap();
        assert_eq!(greedy, sampled);
        // An action outside the models' is an error naming it, not a panic.
        let e = am_values_with(&m, &x_init, 2, 0.9, |x| Ok(vec![a as u32; x.len() / d]));
        assert!(e.unwrap_err().contains("action 4 in rollout 0"));
    }

    #[test]
    fn sampled_rollouts_average_the_policy_and_repeat_with_the_seed() {
        let (d, a) = (2, 2);
        let m = models(d, a);
        let x_init = vec![0.5f32; 3 * d];
        let fixed =
            |k: u32| am_values_with(&m, &x_init, 1, 0.9, |x| Ok(vec![k; x.len() / d])).unwrap()[0];
        let (v0, v1) = (fixed(0), fixed(1));
        assert_ne!(v0, v1);
        let half = |x: &[f32]| Ok(vec![0.5; x.len() / d * a]);
        let s = am_values_sampled(&m, &x_init, 1, 0.9, 4000, 9, half).unwrap();
        // One step: the mean over 4000 fair draws of the two actions' values.
        let mid = 0.5 * (v0 + v1);
        assert!(
            (s[0] - mid).abs() < 0.05 * (v0 - v1).abs(),
            "{s:?} vs {mid}"
        );
        assert_eq!(
            s,
            am_values_sampled(&m, &x_init, 1, 0.9, 4000, 9, half).unwrap()
        );
        assert_eq!(sample(&[0.0, 0.3, 0.7], 0.0), 1);
        assert_eq!(sample(&[0.0, 0.3, 0.7], 0.31), 2);
        assert_eq!(sample(&[0.5, 0.5, 0.0], 0.999_999_999), 1);
    }
}
