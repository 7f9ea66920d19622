//! Row views of a dataset that fitters consume: feature transitions for function
//! approximation and discrete rows for tabular methods.
//!
//! Two conventions exist (see the sepsis spec's last section). [`Convention::Native`] keeps every
//! step and masks terminal bootstraps; [`Convention::TangWiens2021`] reproduces the reference
//! study's quirks so its published numbers come out. The choice is made once, when a view is
//! built, and estimators consult it in as few places as possible.

use serde::{Deserialize, Serialize};

use super::{Dataset, DatasetError, EpisodeEnd};

/// Which data and estimator conventions to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Convention {
    /// Nothing dropped, terminal steps masked, values as Σ_a π(a|s) Q(s, a). The default.
    #[default]
    Native,
    /// The reference study's conventions, quirks included (`tang-wiens-2021`).
    #[serde(rename = "tang-wiens-2021")]
    TangWiens2021,
}

/// Feature transitions `(x, a, r, x', done)` stored row-major in flat buffers, the layout the
/// neural fitters train on without further copies.
///
/// Target of row `i`: `rewards[i] + γ · (1 − done[i]) · V(x_next[i])`.
///
/// Under the native convention ([`Dataset::transitions`]) there is one row per step that has
/// an action and a successor step, in episode then time order: `(x_t, a_t, r_t, x_{t+1})`.
/// A transition into the exit step of a terminated episode has the exit reward folded in
/// (`r_t + γ r_exit`) and `done = true` (its `x'` is the exit step's features, never used for
/// bootstrapping); every other row, including one into the final observation of a truncated
/// episode, has `done = false`. A last step that has an action has no recorded successor and
/// gives no row. Under the reference convention terminal rows are replicated once per action
/// with `x' = 0` and `done = false` (no masking), as it did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    /// Columns of every feature row.
    pub feature_dim: usize,
    /// `len() × feature_dim` state features.
    pub x: Vec<f32>,
    /// Action of each row.
    pub actions: Vec<u32>,
    /// Reward of each row (f64: targets and returns are accumulated in f64).
    pub rewards: Vec<f64>,
    /// `len() × feature_dim` successor features.
    pub x_next: Vec<f32>,
    /// True when the successor's value is known to be zero (no bootstrap).
    pub done: Vec<bool>,
    /// Optional per-row weights (merged duplicate rows); empty means every weight is 1.
    pub weights: Vec<f64>,
    /// `n_episodes × feature_dim` features of each episode's first state.
    pub x_init: Vec<f32>,
    /// Offset of each episode's first row in the row buffers (an episode without rows has
    /// the offset of the next one, so `episode_starts[e]..episode_starts[e + 1]` are its rows).
    pub episode_starts: Vec<usize>,
}

impl Transitions {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Number of episodes the rows came from (`x_init` has one row per episode).
    pub fn n_episodes(&self) -> usize {
        self.episode_starts.len()
    }

    /// The state features of row `i` (panics if `i >= len()`, like slice indexing).
    pub fn x_row(&self, i: usize) -> &[f32] {
        &self.x[i * self.feature_dim..(i + 1) * self.feature_dim]
    }

    /// The successor features of row `i` (panics if `i >= len()`, like slice indexing).
    pub fn x_next_row(&self, i: usize) -> &[f32] {
        &self.x_next[i * self.feature_dim..(i + 1) * self.feature_dim]
    }

    /// The weight of row `i`: 1 unless `weights` is filled.
    pub fn weight(&self, i: usize) -> f64 {
        self.weights.get(i).copied().unwrap_or(1.0)
    }
}

impl Dataset {
    /// The feature transitions under the native convention (see [`Transitions`]).
    ///
    /// Linear time, with every buffer allocated once at its final size. The dataset should be
    /// valid ([`Dataset::validate`]); on an invalid one nothing panics, a feature vector of the
    /// wrong length is cut or zero-padded to `feature_dim` and a non-final step without an
    /// action gives no row.
    pub fn transitions(&self) -> Transitions {
        let d = self.feature_dim;
        let n_rows: usize = self
            .episodes
            .iter()
            .map(|ep| {
                let n = ep.steps.len().saturating_sub(1);
                ep.steps[..n].iter().filter(|s| s.action.is_some()).count()
            })
            .sum();
        let n_episodes = self.episodes.len();
        let mut out = Transitions {
            feature_dim: d,
            x: Vec::with_capacity(n_rows * d),
            actions: Vec::with_capacity(n_rows),
            rewards: Vec::with_capacity(n_rows),
            x_next: Vec::with_capacity(n_rows * d),
            done: Vec::with_capacity(n_rows),
            weights: Vec::new(),
            x_init: Vec::with_capacity(n_episodes * d),
            episode_starts: Vec::with_capacity(n_episodes),
        };
        for episode in &self.episodes {
            out.episode_starts.push(out.actions.len());
            match episode.steps.first() {
                Some(first) => push_features(&mut out.x_init, &first.features, d),
                None => out.x_init.resize(out.x_init.len() + d, 0.0),
            }
            let terminated = episode.end == EpisodeEnd::Terminated;
            let len = episode.steps.len();
            for (t, pair) in episode.steps.windows(2).enumerate() {
                let (step, next) = (&pair[0], &pair[1]);
                let Some(action) = step.action else { continue };
                let into_exit = terminated && t + 2 == len && next.action.is_none();
                let (reward, done) = if into_exit {
                    (step.reward + self.gamma * next.reward, true)
                } else {
                    (step.reward, false)
                };
                push_features(&mut out.x, &step.features, d);
                push_features(&mut out.x_next, &next.features, d);
                out.actions.push(action);
                out.rewards.push(reward);
                out.done.push(done);
            }
        }
        out
    }
}

/// Where the rows of [`Dataset::transitions`] come from: indices of steps in dataset order
/// (episode by episode, every step counted, action-less final steps included).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StepRows {
    /// The step of each row's state `x`.
    pub x: Vec<usize>,
    /// The step of each row's successor `x'`.
    pub x_next: Vec<usize>,
    /// The first step of each episode (`x_init`).
    pub init: Vec<usize>,
}

impl Dataset {
    /// The step index behind every row of [`Dataset::transitions`] (see [`StepRows`]): what an
    /// action table with one row per step is gathered with.
    pub fn transition_step_rows(&self) -> StepRows {
        let mut out = StepRows::default();
        let mut offset = 0;
        for episode in &self.episodes {
            out.init.push(offset);
            for (t, pair) in episode.steps.windows(2).enumerate() {
                if pair[0].action.is_some() {
                    out.x.push(offset + t);
                    out.x_next.push(offset + t + 1);
                }
            }
            offset += episode.steps.len();
        }
        out
    }

    /// The logged propensity of every row of [`Dataset::transitions`], in row order, or the
    /// first step that gives a row but has no propensity.
    pub fn transition_propensities(&self) -> Result<Vec<f64>, DatasetError> {
        let mut out = Vec::new();
        for (e, episode) in self.episodes.iter().enumerate() {
            let n = episode.steps.len().saturating_sub(1);
            for (t, step) in episode.steps[..n].iter().enumerate() {
                if step.action.is_none() {
                    continue;
                }
                match step.propensity {
                    Some(p) => out.push(p),
                    None => {
                        return Err(DatasetError::MissingPropensity {
                            episode: e,
                            id: episode.id,
                            step: t,
                        })
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Appends exactly `d` values: the row itself when it has the declared length.
fn push_features(buf: &mut Vec<f32>, row: &[f32], d: usize) {
    if row.len() == d {
        buf.extend_from_slice(row);
    } else {
        let keep = row.len().min(d);
        buf.extend_from_slice(&row[..keep]);
        buf.resize(buf.len() + d - keep, 0.0);
    }
}

/// One row of the tabular view (the reference's `*-features.csv` with its `NextState`).
///
/// `action = None` marks a terminal row (the reference's `Action = −1`), which counts for every
/// action; `next_state = None` marks the last row of a truncated episode (the reference's `−1`,
/// read as "value 0 afterwards").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TabularRow {
    /// Index of the episode in the dataset.
    pub episode: u32,
    /// Time index within the episode.
    pub time: u32,
    /// Discrete state.
    pub state: u32,
    /// Action, or `None` on a terminal row.
    pub action: Option<u32>,
    /// Reward of the row.
    pub reward: f64,
    /// Successor state, or `None` after truncation.
    pub next_state: Option<u32>,
}

#[cfg(test)]
mod tests {
    use super::super::{Episode, Step, SCHEMA_VERSION};
    use super::*;

    fn step(x: f32, action: Option<u32>, reward: f64) -> Step {
        Step {
            features: vec![x, -x],
            state: None,
            action,
            reward,
            propensity: None,
        }
    }

    fn dataset(episodes: Vec<Episode>) -> Dataset {
        let d = Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: 2,
            n_actions: 3,
            gamma: 0.5,
            n_states: None,
            episodes,
            feature_names: Vec::new(),
        };
        d.validate().unwrap();
        d
    }

    #[test]
    fn terminated_episode_folds_the_exit_reward_into_its_last_transition() {
        let d = dataset(vec![Episode {
            id: 1,
            end: EpisodeEnd::Terminated,
            steps: vec![
                step(1.0, Some(0), 0.25),
                step(2.0, Some(2), 0.5),
                step(3.0, None, -1.0),
            ],
        }]);
        let tr = d.transitions();
        assert_eq!(tr.len(), 2);
        assert_eq!(tr.feature_dim, 2);
        assert_eq!(tr.x, vec![1.0, -1.0, 2.0, -2.0]);
        assert_eq!(tr.x_next, vec![2.0, -2.0, 3.0, -3.0]);
        assert_eq!(tr.actions, vec![0, 2]);
        // 0.5 + γ·(−1) with γ = 0.5.
        assert_eq!(tr.rewards, vec![0.25, 0.0]);
        assert_eq!(tr.done, vec![false, true]);
        assert_eq!(tr.x_init, vec![1.0, -1.0]);
        assert_eq!(tr.episode_starts, vec![0]);
        assert!(tr.weights.is_empty());
        assert_eq!(tr.weight(1), 1.0);
        // The discounted return is preserved: Σ γ^t r_t = 0.25 + 0.5·0.5 + 0.25·(−1) = 0.25.
        let ret: f64 = tr.rewards.iter().zip([1.0, 0.5]).map(|(r, g)| r * g).sum();
        assert_eq!(ret, 0.25);
    }

    #[test]
    fn truncated_episode_bootstraps_from_its_final_observation() {
        let d = dataset(vec![
            Episode {
                id: 1,
                end: EpisodeEnd::Truncated,
                steps: vec![step(1.0, Some(1), 0.0), step(2.0, None, 0.0)],
            },
            // A last step with an action has no successor: one row, not two.
            Episode {
                id: 2,
                end: EpisodeEnd::Truncated,
                steps: vec![step(5.0, Some(0), 1.0), step(6.0, Some(1), 2.0)],
            },
            // A single action-less step (a terminal start state) gives no row at all.
            Episode {
                id: 3,
                end: EpisodeEnd::Terminated,
                steps: vec![step(7.0, None, 1.0)],
            },
            // A terminated episode cut before its exit step has no terminal row.
            Episode {
                id: 4,
                end: EpisodeEnd::Terminated,
                steps: vec![step(8.0, Some(2), 0.0), step(9.0, Some(2), 0.0)],
            },
        ]);
        let tr = d.transitions();
        assert_eq!(tr.len(), 3);
        assert_eq!(tr.actions, vec![1, 0, 2]);
        assert_eq!(tr.rewards, vec![0.0, 1.0, 0.0]);
        assert_eq!(tr.done, vec![false, false, false]);
        assert_eq!(tr.x, vec![1.0, -1.0, 5.0, -5.0, 8.0, -8.0]);
        assert_eq!(tr.x_next, vec![2.0, -2.0, 6.0, -6.0, 9.0, -9.0]);
        assert_eq!(tr.episode_starts, vec![0, 1, 2, 2]);
        assert_eq!(tr.n_episodes(), 4);
        assert_eq!(tr.x_init, vec![1.0, -1.0, 5.0, -5.0, 7.0, -7.0, 8.0, -8.0]);
        assert_eq!(tr.x_row(2), &[8.0, -8.0]);
        assert_eq!(tr.x_next_row(0), &[2.0, -2.0]);
    }

    #[test]
    fn transition_propensities_follow_the_rows() {
        let mut d = dataset(vec![
            Episode {
                id: 1,
                end: EpisodeEnd::Terminated,
                steps: vec![
                    step(1.0, Some(0), 0.0),
                    step(2.0, Some(1), 0.0),
                    step(3.0, None, 1.0),
                ],
            },
            Episode {
                id: 2,
                end: EpisodeEnd::Truncated,
                steps: vec![step(5.0, Some(0), 1.0), step(6.0, Some(1), 2.0)],
            },
        ]);
        let e = d.transition_propensities().unwrap_err();
        assert_eq!(
            e.field().as_deref(),
            Some("episodes[0].steps[0].propensity")
        );
        d.episodes[0].steps[0].propensity = Some(0.5);
        d.episodes[0].steps[1].propensity = Some(0.25);
        d.episodes[1].steps[0].propensity = Some(0.125);
        // The last step of episode 2 gives no row, so it needs no propensity.
        assert_eq!(d.transition_propensities().unwrap(), vec![0.5, 0.25, 0.125]);
        assert_eq!(d.transitions().len(), 3);
    }

    #[test]
    fn step_rows_locate_every_transition() {
        let d = dataset(vec![
            Episode {
                id: 1,
                end: EpisodeEnd::Terminated,
                steps: vec![
                    step(1.0, Some(0), 0.0),
                    step(2.0, Some(1), 0.0),
                    step(3.0, None, 1.0),
                ],
            },
            Episode {
                id: 2,
                end: EpisodeEnd::Truncated,
                steps: vec![step(5.0, Some(0), 1.0), step(6.0, Some(1), 2.0)],
            },
        ]);
        let rows = d.transition_step_rows();
        assert_eq!(rows.x, vec![0, 1, 3]);
        assert_eq!(rows.x_next, vec![1, 2, 4]);
        assert_eq!(rows.init, vec![0, 3]);
        let tr = d.transitions();
        let all: Vec<&[f32]> = d
            .episodes
            .iter()
            .flat_map(|e| &e.steps)
            .map(|s| &s.features[..])
            .collect();
        for (i, (&s, &n)) in rows.x.iter().zip(&rows.x_next).enumerate() {
            assert_eq!(tr.x_row(i), all[s]);
            assert_eq!(tr.x_next_row(i), all[n]);
        }
    }

    #[test]
    fn invalid_input_does_not_panic_and_keeps_rows_aligned() {
        let mut d = dataset(vec![Episode {
            id: 1,
            end: EpisodeEnd::Truncated,
            steps: vec![step(1.0, Some(1), 0.0), step(2.0, Some(0), 0.0)],
        }]);
        d.episodes[0].steps[0].features.push(4.0);
        d.episodes[0].steps[1].features.pop();
        d.episodes.push(Episode {
            id: 2,
            end: EpisodeEnd::Truncated,
            steps: vec![],
        });
        let tr = d.transitions();
        assert_eq!(tr.x, vec![1.0, -1.0]);
        assert_eq!(tr.x_next, vec![2.0, 0.0]);
        assert_eq!(tr.x_init.len(), 4);
    }
}
