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
    let d = models.dynamics.shape().inputs;
    let a = policy.shape().outputs;
    let m = x_init.len() / d.max(1);
    if m == 0 {
        return Vec::new();
    }
    let mut x = x_init.to_vec();
    let mut total = vec![0.0f64; m];
    let mut alive = vec![1.0f64; m];
    let mut disc = 1.0;
    let dyn_width = models.dynamics.shape().outputs;
    let rew_width = models.reward.shape().outputs;
    for _ in 0..horizon {
        let acts = greedy_actions(&policy.predict(&x), a);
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
    total
}
