//! The neural behaviour model and weighted importance sampling (spec §4.1).

use super::rows::EpisodeSlots;
use super::{check_transitions, NetSettings, NeuralError};
use crate::dataset::Transitions;
use crate::nn::{fit, FitReport, Mlp, MlpShape, Targets, TrainSet};
use crate::undefined::{finite, Estimate, Undefined};

/// π̂_b: a softmax classifier of the logged action given the state features.
#[derive(Debug, Clone)]
pub struct BehaviourModel {
    /// The logits network (`features → hidden → n_actions`).
    pub net: Mlp,
    /// How its fit went.
    pub report: FitReport,
}

impl BehaviourModel {
    /// Action probabilities for each row of `x`, `rows × n_actions`, in f64.
    pub fn probs(&self, x: &[f32]) -> Vec<f64> {
        let a = self.net.shape().outputs;
        let logits = self.net.predict(x);
        let mut p = Vec::with_capacity(logits.len());
        for row in logits.chunks_exact(a) {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v)) as f64;
            let z: f64 = row.iter().map(|v| (*v as f64 - max).exp()).sum();
            p.extend(row.iter().map(|v| (*v as f64 - max).exp() / z));
        }
        p
    }
}

/// Fits π̂_b on `(x, a)` over all rows (the reference includes its replicated terminal rows,
/// which teach "uniform" at terminal states): sparse categorical cross-entropy, Adam.
pub fn fit_behaviour(
    tr: &Transitions,
    n_actions: usize,
    net: &NetSettings,
) -> Result<BehaviourModel, NeuralError> {
    check_transitions(tr, n_actions)?;
    let mut model = Mlp::glorot(
        MlpShape::new(tr.feature_dim, &net.hidden, n_actions),
        net.init_seed,
    );
    let report = fit(
        &mut model,
        TrainSet {
            x: &tr.x,
            targets: Targets::Classes {
                labels: &tr.actions,
            },
            weights: None,
        },
        &net.fit,
    )?;
    Ok(BehaviourModel { net: model, report })
}

/// Behaviour probabilities (`rows × n_actions`) from logged propensities of the taken
/// actions: `p_i` on row `i`'s action, the rest `(1 − p_i)/(A − 1)` on the others (the ratio
/// estimators read only the taken action's entry).
pub fn logged_behaviour_probs(actions: &[u32], propensities: &[f64], n_actions: usize) -> Vec<f64> {
    let other = |p: f64| {
        if n_actions > 1 {
            (1.0 - p) / (n_actions - 1) as f64
        } else {
            0.0
        }
    };
    let mut probs = Vec::with_capacity(actions.len() * n_actions);
    for (&a, &p) in actions.iter().zip(propensities) {
        probs.extend((0..n_actions).map(|b| if b == a as usize { p } else { other(p) }));
    }
    probs
}

/// π̃(a|s) of the softened greedy policy: 1 − ε on the greedy action, ε/(A − 1) elsewhere.
pub fn softened_prob(a: u32, greedy: u32, eps: f64, n_actions: usize) -> f64 {
    if a == greedy {
        1.0 - eps
    } else {
        eps / (n_actions - 1) as f64
    }
}

/// A WIS estimate and its diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WisEstimate {
    /// `Σ ρ_j G_j / Σ ρ_j` (0 when every ρ is 0).
    pub value: f64,
    /// Episodes with ρ > 0.
    pub n_positive: usize,
    /// `Σ ρ_j` (the reference's "ESS").
    pub sum_rho: f64,
}

impl WisEstimate {
    /// The estimate, or why there is none: [`Undefined::NoSupport`] when no episode of the
    /// `episodes` has a non-zero weight (where [`WisEstimate::value`] holds the reference's 0),
    /// [`Undefined::NonFinite`] when the ratios overflowed.
    pub fn outcome(&self, episodes: usize) -> Estimate {
        if self.n_positive == 0 || self.sum_rho <= 0.0 {
            return Err(Undefined::NoSupport {
                estimator: "WIS",
                episodes,
            });
        }
        finite("WIS", self.value, Some("the importance weights overflowed"))
    }
}

/// Per-step ratios π̃/π̂_b of every decision slot, `1` on non-decision slots.
pub(crate) fn slot_ratios(
    slots: &EpisodeSlots,
    tr: &Transitions,
    behaviour_probs: &[f64],
    greedy: &[u32],
    eps: f64,
    n_actions: usize,
) -> Vec<Vec<f64>> {
    slot_ratios_with(slots, tr, behaviour_probs, n_actions, |row, a| {
        softened_prob(a, greedy[row], eps, n_actions)
    })
}

/// Per-step ratios `π(a|x)/π̂_b(a|x)` of every decision slot with `target(row, a)` the
/// evaluated policy's probability of the row's action; `1` on non-decision slots.
pub(crate) fn slot_ratios_with(
    slots: &EpisodeSlots,
    tr: &Transitions,
    behaviour_probs: &[f64],
    n_actions: usize,
    target: impl Fn(usize, u32) -> f64,
) -> Vec<Vec<f64>> {
    slots
        .episodes
        .iter()
        .map(|ep| {
            ep.iter()
                .map(|s| {
                    if !s.decision {
                        return 1.0;
                    }
                    let a = tr.actions[s.row];
                    let pb = behaviour_probs[s.row * n_actions + a as usize];
                    target(s.row, a) / pb
                })
                .collect()
        })
        .collect()
}

/// The probability the stochastic policy `target_probs` (`rows × n_actions`) gives each row's
/// own action, as a ratio numerator.
fn stochastic_target(target_probs: &[f64], n_actions: usize) -> impl Fn(usize, u32) -> f64 + '_ {
    move |row, a| target_probs[row * n_actions + a as usize]
}

/// WIS of the ε-softened greedy policy whose greedy action on row `i`'s state is `greedy[i]`,
/// with π̂_b's probabilities `behaviour_probs` (`rows × n_actions`).
pub fn wis(
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    greedy: &[u32],
    eps: f64,
    gamma: f64,
    n_actions: usize,
) -> Result<WisEstimate, NeuralError> {
    let (weights, returns) =
        wis_episode_terms(tr, slots, behaviour_probs, greedy, eps, gamma, n_actions)?;
    let (mut num, mut den, mut n_positive) = (0.0, 0.0, 0);
    for (&rho, &g) in weights.iter().zip(&returns) {
        num += rho * g;
        den += rho;
        if rho > 0.0 {
            n_positive += 1;
        }
    }
    Ok(WisEstimate {
        value: if den > 0.0 { num / den } else { 0.0 },
        n_positive,
        sum_rho: den,
    })
}

/// WIS's per-episode terms: the importance weight `ρ_j` and the discounted return `G_j` of
/// every episode (what [`wis`] sums, and what its bootstrap resamples).
pub fn wis_episode_terms(
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    greedy: &[u32],
    eps: f64,
    gamma: f64,
    n_actions: usize,
) -> Result<(Vec<f64>, Vec<f64>), NeuralError> {
    if behaviour_probs.len() != tr.len() * n_actions {
        return Err(NeuralError::Length {
            what: "behaviour probabilities",
            got: behaviour_probs.len(),
            expected: tr.len() * n_actions,
        });
    }
    if greedy.len() != tr.len() {
        return Err(NeuralError::Length {
            what: "greedy actions",
            got: greedy.len(),
            expected: tr.len(),
        });
    }
    if !(0.0..=1.0).contains(&eps) {
        return Err(NeuralError::Config("ε must be in [0, 1]"));
    }
    let ratios = slot_ratios(slots, tr, behaviour_probs, greedy, eps, n_actions);
    let mut weights = Vec::with_capacity(ratios.len());
    let mut returns = Vec::with_capacity(ratios.len());
    for (ep, r) in slots.episodes.iter().zip(&ratios) {
        weights.push(r.iter().product());
        returns.push(
            ep.iter()
                .enumerate()
                .map(|(t, s)| gamma.powi(t as i32) * s.reward)
                .sum(),
        );
    }
    Ok((weights, returns))
}

/// The estimated behaviour probability of the candidate's (greedy) action at every decision
/// step of the validation episodes: what [`crate::uncertainty::support`] thresholds.
pub fn candidate_behaviour_probs<'a>(
    slots: &'a EpisodeSlots,
    behaviour_probs: &'a [f64],
    greedy: &'a [u32],
    n_actions: usize,
) -> impl Iterator<Item = f64> + 'a {
    slots
        .episodes
        .iter()
        .flatten()
        .filter(|s| s.decision)
        .map(move |s| behaviour_probs[s.row * n_actions + greedy[s.row] as usize])
}

/// WIS of a stochastic policy given by its action probabilities on every row
/// (`target_probs`, `rows × n_actions`), used as they are: no softening.
pub fn wis_stochastic(
    tr: &Transitions,
    slots: &EpisodeSlots,
    behaviour_probs: &[f64],
    target_probs: &[f64],
    gamma: f64,
    n_actions: usize,
) -> Result<WisEstimate, NeuralError> {
    for (what, got) in [
        ("behaviour probabilities", behaviour_probs.len()),
        ("target probabilities", target_probs.len()),
    ] {
        if got != tr.len() * n_actions {
            return Err(NeuralError::Length {
                what,
                got,
                expected: tr.len() * n_actions,
            });
        }
    }
    let target = stochastic_target(target_probs, n_actions);
    let ratios = slot_ratios_with(slots, tr, behaviour_probs, n_actions, target);
    Ok(wis_of_ratios(slots, &ratios, gamma))
}

/// `Σ ρ_j G_j / Σ ρ_j` over the episodes' per-step ratios.
fn wis_of_ratios(slots: &EpisodeSlots, ratios: &[Vec<f64>], gamma: f64) -> WisEstimate {
    let (mut num, mut den, mut n_positive) = (0.0, 0.0, 0);
    for (ep, r) in slots.episodes.iter().zip(ratios) {
        let rho: f64 = r.iter().product();
        let g: f64 = ep
            .iter()
            .enumerate()
            .map(|(t, s)| gamma.powi(t as i32) * s.reward)
            .sum();
        num += rho * g;
        den += rho;
        if rho > 0.0 {
            n_positive += 1;
        }
    }
    WisEstimate {
        value: if den > 0.0 { num / den } else { 0.0 },
        n_positive,
        sum_rho: den,
    }
}
