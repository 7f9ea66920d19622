//! Row bookkeeping shared by the estimators: distinct feature vectors, greedy actions, merged
//! `(x, a)` rows and the per-episode slots of WIS and WDR.

use crate::dataset::{Convention, DistinctRows, Transitions};
use crate::nn::Mlp;

/// Outputs of `model` on `x`, through [`DistinctRows`] when `distinct` is on.
pub(crate) fn predict_rows(model: &Mlp, x: &[f32], distinct: Option<&DistinctRows>) -> Vec<f32> {
    match distinct {
        Some(d) => {
            let out = model.shape().outputs;
            let u = model.predict(&d.x);
            let mut full = Vec::with_capacity(d.row_index.len() * out);
            for &i in &d.row_index {
                full.extend_from_slice(&u[i as usize * out..(i as usize + 1) * out]);
            }
            full
        }
        None => model.predict(x),
    }
}

/// First-maximum argmax of each row of `q` (`rows × n_actions`): the greedy policy of a
/// Q-network, with ties broken towards the lower action as `numpy.argmax` does.
pub fn greedy_actions(q: &[f32], n_actions: usize) -> Vec<u32> {
    q.chunks_exact(n_actions)
        .map(|row| {
            let mut best = 0;
            for (a, v) in row.iter().enumerate() {
                if *v > row[best] {
                    best = a;
                }
            }
            best as u32
        })
        .collect()
}

/// Row maxima of `q` (`rows × n_actions`), in f64.
pub(crate) fn row_max(q: &[f32], n_actions: usize) -> Vec<f64> {
    q.chunks_exact(n_actions)
        .map(|r| r.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v)) as f64)
        .collect()
}

/// Identical `(x, a)` rows merged: every original row maps to a group; fitting the group
/// means with the group sizes as weights has the same MSE minimiser as fitting the rows.
#[derive(Debug, Clone)]
pub(crate) struct MergedRows {
    /// `groups × dim` features.
    pub x: Vec<f32>,
    /// Action of each group.
    pub actions: Vec<u32>,
    /// Rows per group (the loss weight).
    pub weights: Vec<f64>,
    /// Group of each original row.
    pub group: Vec<u32>,
}

impl MergedRows {
    /// Merges rows `0..split` and `split..n` separately so the early-stopping hold-out stays
    /// the last 10 % of the original rows, placed after every training group.
    pub fn new(tr: &Transitions, split: usize) -> Self {
        let d = tr.feature_dim;
        let mut m = MergedRows {
            x: Vec::new(),
            actions: Vec::new(),
            weights: Vec::new(),
            group: Vec::with_capacity(tr.len()),
        };
        for range in [0..split, split..tr.len()] {
            let part = Transitions {
                feature_dim: d,
                x: tr.x[range.start * d..range.end * d].to_vec(),
                actions: tr.actions[range.clone()].to_vec(),
                weights: if tr.weights.is_empty() {
                    Vec::new()
                } else {
                    tr.weights[range.clone()].to_vec()
                },
                ..Transitions::default()
            };
            let groups = part.group_state_actions();
            let offset = m.actions.len() as u32;
            m.x.extend_from_slice(&groups.x);
            m.actions.extend_from_slice(&groups.actions);
            m.weights.extend_from_slice(&groups.weights);
            m.group.extend(groups.row_group.iter().map(|g| g + offset));
        }
        m
    }

    /// Weighted mean target of each group.
    pub fn mean_targets(&self, tr: &Transitions, y: &[f64]) -> Vec<f64> {
        let mut sum = vec![0.0; self.actions.len()];
        for (i, g) in self.group.iter().enumerate() {
            sum[*g as usize] += tr.weight(i) * y[i];
        }
        sum.iter().zip(&self.weights).map(|(s, w)| s / w).collect()
    }
}

/// What one slot of an episode contributes to WIS and WDR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slot {
    /// Row of the transitions it reads its features (and action) from.
    pub row: usize,
    /// True for a real decision (its ratio π/π_b counts); false for the reference's terminal
    /// slot (`a = −1`, ratio 1).
    pub decision: bool,
    /// Reward of the slot.
    pub reward: f64,
}

/// The per-episode slots of WIS/WDR, derived from the transition rows.
///
/// - Native: one decision slot per row, in time order (exit rewards are folded into the last
///   row, so `Σ γ^t r_t` is the episode's discounted return).
/// - `tang-wiens-2021`: the rows with reward 0 are the decisions; the block of rows that carry
///   the ±1 exit reward (the terminal row replicated once per action) becomes **one** slot with
///   ratio 1, as the reference's `a = −1` terminal row. Under this convention only terminal rows
///   carry reward (spec §2.3: Reward ≠ 0 ⇔ terminal row).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSlots {
    /// Slots of each episode.
    pub episodes: Vec<Vec<Slot>>,
}

impl EpisodeSlots {
    /// Slots of every episode of `tr`.
    pub fn new(tr: &Transitions, convention: Convention) -> Self {
        let n = tr.len();
        let mut episodes = Vec::with_capacity(tr.n_episodes());
        for (e, &start) in tr.episode_starts.iter().enumerate() {
            let end = tr.episode_starts.get(e + 1).copied().unwrap_or(n);
            let mut slots = Vec::with_capacity(end - start);
            for row in start..end {
                let reward = tr.rewards[row];
                match convention {
                    Convention::Native => slots.push(Slot {
                        row,
                        decision: true,
                        reward,
                    }),
                    Convention::TangWiens2021 => {
                        if reward == 0.0 {
                            slots.push(Slot {
                                row,
                                decision: true,
                                reward,
                            });
                        } else {
                            slots.push(Slot {
                                row,
                                decision: false,
                                reward,
                            });
                            break; // the remaining replicas are the same terminal row
                        }
                    }
                }
            }
            episodes.push(slots);
        }
        EpisodeSlots { episodes }
    }

    /// The longest episode, in slots.
    pub fn horizon(&self) -> usize {
        self.episodes.iter().map(Vec::len).max().unwrap_or(0)
    }
}
