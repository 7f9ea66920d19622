//! Neural FQE (spec §4.3), WDR-FQE (§4.4) and the FQI-value and RMS-TDE baselines (§4.5).

use super::fqi::{fit_q_net, split_at};
use super::rows::{predict_rows, row_max, EpisodeSlots, MergedRows};
use super::wis::{slot_ratios, slot_ratios_with};
use super::{check_transitions, clip, NetSettings, NeuralError, Speedups};
use crate::dataset::{Convention, DistinctRows, Transitions};
use crate::nn::rng::derive_seed;
use crate::nn::Mlp;
use crate::uncertainty::WdrTerms;

/// Settings of FQE.
#[derive(Debug, Clone, PartialEq)]
pub struct FqeConfig {
    /// Network and fit settings (the paper: 1 × 1000, lr 1e-3, whatever the candidate).
    pub net: NetSettings,
    /// Iterations after the zero fit (the paper: H = 20).
    pub iterations: usize,
    /// Discount.
    pub gamma: f64,
    /// Target clipping bound.
    pub clip: Option<f64>,
    /// Data and scoring convention.
    pub convention: Convention,
    /// Actions.
    pub n_actions: usize,
    /// Base seed of the shuffles.
    pub seed: u64,
    /// Optional speed-ups.
    pub speedups: Speedups,
}

impl FqeConfig {
    /// The paper's FQE settings.
    pub fn paper(convention: Convention) -> Self {
        FqeConfig {
            net: NetSettings::one_layer(1000, 1e-3),
            iterations: 20,
            gamma: 0.99,
            clip: Some(1.0),
            convention,
            n_actions: 8,
            seed: 0,
            speedups: Speedups::exact(),
        }
    }
}

/// The candidate-independent part of FQE on one dataset, computed once and shared by every
/// candidate: the iteration-0 network (a fit to zeros with the same seed for everybody) and
/// its predictions on the successors, plus the distinct-row and merged-row indexes.
#[derive(Debug, Clone)]
pub struct FqeShared {
    q0_next: Vec<f32>,
    distinct_next: Option<DistinctRows>,
    merged: Option<MergedRows>,
    /// Epochs of the zero fit.
    pub q0_epochs: usize,
    /// The zero fit itself (the warm start of iteration 1 when warm-starting).
    q0: Mlp,
}

impl FqeShared {
    /// The zero fit (`Q_0`), e.g. to digest a run's shared models.
    pub fn zero_fit(&self) -> &Mlp {
        &self.q0
    }

    /// Fits the zero network and indexes the rows.
    pub fn new(tr: &Transitions, cfg: &FqeConfig) -> Result<Self, NeuralError> {
        check_transitions(tr, cfg.n_actions)?;
        let distinct_next = cfg.speedups.distinct_rows.then(|| tr.distinct_successors());
        let merged = cfg
            .speedups
            .merge_rows
            .then(|| MergedRows::new(tr, split_at(tr.len(), cfg.net.fit.validation_split)));
        let zeros = vec![0.0; tr.len()];
        let (q0, report) = fit_q_net(
            tr,
            &zeros,
            cfg.n_actions,
            &cfg.net,
            derive_seed(cfg.seed, 0),
            merged.as_ref(),
            None,
        )?;
        let q0_epochs = report.epochs;
        let q0_next = predict_rows(&q0, &tr.x_next, distinct_next.as_ref());
        Ok(FqeShared {
            q0_next,
            distinct_next,
            merged,
            q0_epochs,
            q0,
        })
    }
}

/// The fitted `Q_H` of one candidate and its score.
#[derive(Debug, Clone)]
pub struct FqeResult {
    /// `Q_H`.
    pub q: Mlp,
    /// FQE's estimate of the candidate's value (see [`state_value_score`]).
    pub score: f64,
    /// Epochs of each fit, iteration 1 first (iteration 0 is shared).
    pub epochs: Vec<usize>,
}

/// FQE of the deterministic policy whose action on row `i`'s successor is `next_actions[i]`
/// and on episode `j`'s initial state is `init_actions[j]`:
/// `Q_h` fits `clip(r + γ·[1 − done]·Q_{h−1}(x', π(x')))` (done-masking under the native
/// convention only) with a fresh network each iteration.
pub fn fqe(
    tr: &Transitions,
    shared: &FqeShared,
    next_actions: &[u32],
    init_actions: &[u32],
    cfg: &FqeConfig,
) -> Result<FqeResult, NeuralError> {
    fqe_of(
        tr,
        shared,
        PolicyRows::Actions(next_actions),
        PolicyRows::Actions(init_actions),
        cfg,
    )
}

/// A candidate's choice on a set of rows: one action per row (a deterministic policy), or
/// `rows × n_actions` probabilities (a stochastic one).
#[derive(Debug, Clone, Copy)]
pub enum PolicyRows<'a> {
    /// The action taken on each row.
    Actions(&'a [u32]),
    /// The action distribution on each row, row-major.
    Probs(&'a [f64]),
}

impl PolicyRows<'_> {
    fn rows(&self, n_actions: usize) -> usize {
        match self {
            PolicyRows::Actions(a) => a.len(),
            PolicyRows::Probs(p) => p.len() / n_actions.max(1),
        }
    }

    /// `Σ_a π(a | row) · q[a]`: `q` at the action, or its expectation under the row's
    /// distribution.
    fn value(&self, row: usize, q: &[f32]) -> f64 {
        match self {
            PolicyRows::Actions(a) => q[a[row] as usize] as f64,
            PolicyRows::Probs(p) => {
                let n = q.len();
                p[row * n..(row + 1) * n]
                    .iter()
                    .zip(q)
                    .map(|(p, q)| p * *q as f64)
                    .sum()
            }
        }
    }
}

/// FQE of a deterministic or stochastic policy (`next` on every row's successor, `init` on
/// every episode's initial state): targets `clip(r + γ·[1 − done]·E_π[Q_{h−1}(x', ·)])`. A
/// stochastic policy needs the native convention (its score is `mean_j E_π[Q(x_0, ·)]`).
pub fn fqe_of(
    tr: &Transitions,
    shared: &FqeShared,
    next: PolicyRows<'_>,
    init: PolicyRows<'_>,
    cfg: &FqeConfig,
) -> Result<FqeResult, NeuralError> {
    if matches!(next, PolicyRows::Probs(_)) && cfg.convention != Convention::Native {
        return Err(NeuralError::Config(
            "a stochastic policy needs the native convention",
        ));
    }
    let next_actions_len = next.rows(cfg.n_actions);
    let init_len = init.rows(cfg.n_actions);
    if next_actions_len != tr.len() {
        return Err(NeuralError::Length {
            what: "successor actions",
            got: next_actions_len,
            expected: tr.len(),
        });
    }
    if init_len != tr.n_episodes() {
        return Err(NeuralError::Length {
            what: "initial actions",
            got: init_len,
            expected: tr.n_episodes(),
        });
    }
    if cfg.iterations == 0 {
        return Err(NeuralError::Config("FQE needs at least one iteration"));
    }
    let a = cfg.n_actions;
    let mut q_next = shared.q0_next.clone();
    let mut y = vec![0.0; tr.len()];
    let mut epochs = Vec::with_capacity(cfg.iterations);
    let mut q: Option<Mlp> = None;
    for h in 1..=cfg.iterations {
        for i in 0..tr.len() {
            let mask = cfg.convention == Convention::Native && tr.done[i];
            let v = next.value(i, &q_next[i * a..(i + 1) * a]);
            let boot = if mask { 0.0 } else { cfg.gamma * v };
            y[i] = clip(tr.rewards[i] + boot, cfg.clip);
        }
        let (model, report) = fit_q_net(
            tr,
            &y,
            a,
            &cfg.net,
            derive_seed(cfg.seed, h as u64),
            shared.merged.as_ref(),
            if cfg.speedups.warm_start {
                Some(q.as_ref().unwrap_or(&shared.q0))
            } else {
                None
            },
        )?;
        epochs.push(report.epochs);
        if h < cfg.iterations {
            q_next = predict_rows(&model, &tr.x_next, shared.distinct_next.as_ref());
        }
        q = Some(model);
    }
    let q = q.ok_or(NeuralError::Config("FQE needs at least one iteration"))?;
    let score = match init {
        PolicyRows::Actions(init_actions) => {
            state_value_score(&q, &tr.x_init, init_actions, cfg.convention)
        }
        PolicyRows::Probs(_) => {
            let out = q.predict(&tr.x_init);
            let n = out.len() / a;
            let total: f64 = (0..n)
                .map(|j| init.value(j, &out[j * a..(j + 1) * a]))
                .sum();
            if n == 0 {
                0.0
            } else {
                total / n as f64
            }
        }
    };
    Ok(FqeResult { q, score, epochs })
}

/// Mean value of `q` over the initial states: `Q(x, π(x))` under the native convention, the
/// reference's `max_a Q(x, a)` under `tang-wiens-2021`. This is FQE's score and, with the FQI
/// network itself, the FQI-value baseline (where both rules agree, π being greedy in `q`).
pub fn state_value_score(
    q: &Mlp,
    x_init: &[f32],
    init_actions: &[u32],
    convention: Convention,
) -> f64 {
    let values = initial_state_values(q, x_init, init_actions, convention);
    if values.is_empty() {
        return 0.0;
    }
    let total: f64 = values.iter().sum();
    total / values.len() as f64
}

/// The value of `q` at each initial state (what [`state_value_score`] averages, and what
/// FQE's bootstrap over initial states resamples).
pub fn initial_state_values(
    q: &Mlp,
    x_init: &[f32],
    init_actions: &[u32],
    convention: Convention,
) -> Vec<f64> {
    let a = q.shape().outputs;
    let out = q.predict(x_init);
    match convention {
        Convention::Native => out
            .chunks_exact(a)
            .zip(init_actions)
            .map(|(r, act)| r[*act as usize] as f64)
            .collect(),
        Convention::TangWiens2021 => row_max(&out, a),
    }
}

/// RMS-TDE of a Q-network: `√(mean_i w_i (Q(x_i, a_i) − [r_i + γ·[1 − done]·max_a Q(x'_i, a)])²)`
/// with an unclipped target (done-masking under native only). The selection score is its
/// negative.
pub fn rms_tde(q: &Mlp, tr: &Transitions, gamma: f64, convention: Convention) -> f64 {
    let a = q.shape().outputs;
    let cur = q.predict(&tr.x);
    let next = row_max(&q.predict(&tr.x_next), a);
    let (mut sum, mut wsum) = (0.0, 0.0);
    for i in 0..tr.len() {
        let mask = convention == Convention::Native && tr.done[i];
        let target = tr.rewards[i] + if mask { 0.0 } else { gamma * next[i] };
        let d = cur[i * a + tr.actions[i] as usize] as f64 - target;
        let w = tr.weight(i);
        sum += w * d * d;
        wsum += w;
    }
    if wsum > 0.0 {
        (sum / wsum).sqrt()
    } else {
        0.0
    }
}

/// WDR with FQE's network as the model (spec §4.4):
/// `mean_j Σ_t γ^t [W_{t−1} V̂(s_t) + W_t r_t − W_t Q̂(s_t, a_t)]`, `W_t = ρ_{1:t} / mean_j ρ_{1:t}`
/// (episodes that have ended carry their last ρ, the reference's ratio-1 padding, and
/// contribute nothing).
///
/// Native: `V̂(s) = Q̂(s, π(s))`. `tang-wiens-2021`: `V̂ = max_a Q̂` and the terminal slot reads
/// `Q̂(s, A − 1)` (the reference indexed action −1, the last column).
#[allow(clippy::too_many_arguments)]
pub fn wdr(
    q: &Mlp,
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    greedy: &[u32],
    eps: f64,
    gamma: f64,
    convention: Convention,
) -> Result<f64, NeuralError> {
    let a = q.shape().outputs;
    if behaviour_probs.len() != tr.len() * a || greedy.len() != tr.len() {
        return Err(NeuralError::Length {
            what: "behaviour probabilities or greedy actions",
            got: greedy.len(),
            expected: tr.len(),
        });
    }
    let ratios = slot_ratios(slots, tr, behaviour_probs, greedy, eps, a);
    Ok(wdr_of_ratios(
        q,
        tr,
        slots,
        &ratios,
        PolicyRows::Actions(greedy),
        gamma,
        convention,
    ))
}

/// WDR of a stochastic policy given by its action probabilities on every row
/// (`target_probs`, `rows × n_actions`, used as they are: no softening) under the native
/// convention: ratios `π(a|x)/π̂_b(a|x)` and `V̂(x) = E_π[Q̂(x, ·)]`.
pub fn wdr_stochastic(
    q: &Mlp,
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    target_probs: &[f64],
    gamma: f64,
) -> Result<f64, NeuralError> {
    let a = q.shape().outputs;
    if behaviour_probs.len() != tr.len() * a || target_probs.len() != tr.len() * a {
        return Err(NeuralError::Length {
            what: "behaviour or target probabilities",
            got: target_probs.len(),
            expected: tr.len() * a,
        });
    }
    let ratios = slot_ratios_with(slots, tr, behaviour_probs, a, |row, act| {
        target_probs[row * a + act as usize]
    });
    Ok(wdr_of_ratios(
        q,
        tr,
        slots,
        &ratios,
        PolicyRows::Probs(target_probs),
        gamma,
        Convention::Native,
    ))
}

/// The WDR sum given the per-step ratios and the policy that defines `V̂` (native) .
fn wdr_of_ratios(
    q: &Mlp,
    tr: &Transitions,
    slots: &EpisodeSlots,
    ratios: &[Vec<f64>],
    policy: PolicyRows<'_>,
    gamma: f64,
    convention: Convention,
) -> f64 {
    let a = q.shape().outputs;
    let qx = q.predict(&tr.x);
    let n = slots.episodes.len();
    let horizon = slots.horizon();
    if n == 0 {
        return 0.0;
    }
    // Cumulative ρ_{1:t}, carried past each episode's end.
    let mut cum = vec![0.0; n * horizon];
    for (j, r) in ratios.iter().enumerate() {
        let mut rho = 1.0;
        for t in 0..horizon {
            if let Some(x) = r.get(t) {
                rho *= x;
            }
            cum[j * horizon + t] = rho;
        }
    }
    let mut w_mean = vec![0.0; horizon];
    for j in 0..n {
        for t in 0..horizon {
            w_mean[t] += cum[j * horizon + t];
        }
    }
    for w in &mut w_mean {
        *w /= n as f64;
    }
    let big_w = |j: usize, t: usize| -> f64 {
        if w_mean[t] > 0.0 {
            cum[j * horizon + t] / w_mean[t]
        } else {
            0.0
        }
    };
    let mut total = 0.0;
    for (j, ep) in slots.episodes.iter().enumerate() {
        for (t, s) in ep.iter().enumerate() {
            let row = &qx[s.row * a..(s.row + 1) * a];
            let (v_hat, q_hat) = match convention {
                Convention::Native => (
                    policy.value(s.row, row),
                    row[tr.actions[s.row] as usize] as f64,
                ),
                Convention::TangWiens2021 => {
                    let v = row.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v)) as f64;
                    let qa = if s.decision {
                        row[tr.actions[s.row] as usize]
                    } else {
                        row[a - 1]
                    };
                    (v, qa as f64)
                }
            };
            let w_prev = if t == 0 { 1.0 } else { big_w(j, t - 1) };
            let w_t = big_w(j, t);
            total += gamma.powi(t as i32) * (w_prev * v_hat + w_t * s.reward - w_t * q_hat);
        }
    }
    total / n as f64
}

/// `(V̂, Q̂)` of one slot: `Q̂(x, π(x))` and `Q̂(x, a)` under the native convention, the
/// reference's `max_a Q̂(x, a)` and `Q̂(x, a)` (the last action's on terminal rows) under
/// `tang-wiens-2021`.
fn slot_values(
    qx: &[f32],
    a: usize,
    s: &super::rows::Slot,
    tr: &Transitions,
    greedy: &[u32],
    convention: Convention,
) -> (f64, f64) {
    let row = &qx[s.row * a..(s.row + 1) * a];
    match convention {
        Convention::Native => (
            row[greedy[s.row] as usize] as f64,
            row[tr.actions[s.row] as usize] as f64,
        ),
        Convention::TangWiens2021 => {
            let v = row.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v)) as f64;
            let qa = if s.decision {
                row[tr.actions[s.row] as usize]
            } else {
                row[a - 1]
            };
            (v, qa as f64)
        }
    }
}

/// WDR's per-slot terms (discounted `V̂`, `r`, `Q̂` and the cumulative ratios) for its
/// bootstrap, from the same inputs as [`wdr`].
#[allow(clippy::too_many_arguments)]
pub fn wdr_terms(
    q: &Mlp,
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    greedy: &[u32],
    eps: f64,
    gamma: f64,
    convention: Convention,
) -> Result<WdrTerms, NeuralError> {
    let a = q.shape().outputs;
    if behaviour_probs.len() != tr.len() * a || greedy.len() != tr.len() {
        return Err(NeuralError::Length {
            what: "behaviour probabilities or greedy actions",
            got: greedy.len(),
            expected: tr.len(),
        });
    }
    let qx = q.predict(&tr.x);
    let ratios = slot_ratios(slots, tr, behaviour_probs, greedy, eps, a);
    let horizon = slots.horizon();
    let mut terms = WdrTerms::zeros(slots.episodes.len(), horizon);
    for (j, (ep, r)) in slots.episodes.iter().zip(&ratios).enumerate() {
        let mut rho = 1.0;
        for t in 0..horizon {
            if let Some(x) = r.get(t) {
                rho *= x;
            }
            terms.cum[j * horizon + t] = rho;
        }
        terms.lengths[j] = ep.len();
        for (t, s) in ep.iter().enumerate() {
            let (v_hat, q_hat) = slot_values(&qx, a, s, tr, greedy, convention);
            let disc = gamma.powi(t as i32);
            let i = j * horizon + t;
            terms.v[i] = disc * v_hat;
            terms.r[i] = disc * s.reward;
            terms.q[i] = disc * q_hat;
        }
    }
    Ok(terms)
}
