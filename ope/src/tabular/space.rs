//! The tabular state space of a dataset: which [`TabularOptions`] and which [`TabularRow`]s
//! the estimators get for it, so that the tabular path runs on any discrete MDP and not only
//! on the sepsis simulator's.
//!
//! Two layouts exist:
//! - [`Layout::Sepsis`]: a dataset with the simulator's header (1442 states, 8 actions, 21
//!   features) is read exactly as before: states 1440 (death) and 1441 (discharge) are the
//!   absorbing sinks inside the declared space, an exit step leads to the one its state's class
//!   names, `G_min = −1`, and both conventions apply ([`crate::sepsis::tabular_rows`]);
//! - [`Layout::Sink`]: any other dataset with `n_states = S` gets one more state, `S`, an
//!   absorbing sink with value 0. An exit step (the action-less last step of a terminated
//!   episode) is a terminal row leading to the sink, and so is the last acted step of a
//!   terminated episode without exit step; the last acted step of a truncated episode
//!   bootstraps from its final observation when there is one. An unseen `(s, a)` leads AM to
//!   the sink. `G_min` is the lowest return the data admit,
//!   `min(0, r_min) · Σ_{t<L} γ^t` with `L` the longest episode. Native convention only: the
//!   reference convention is the sepsis reference's reading of its own data.
//!
//! Candidate policies list one action per dataset state (`S` entries); [`TabularSpace::pad`]
//! adds the sink's action 0 for the estimators.

use super::{greedy_policy, TabularError, TabularOptions, TabularRow};
use crate::dataset::{Convention, Dataset, EpisodeEnd};
use crate::sepsis;

/// How the dataset's states map onto the estimators' (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// The sepsis simulator's 1442 states with their two absorbing sinks.
    Sepsis,
    /// The dataset's `S` states plus an absorbing sink at index `S`.
    Sink,
}

/// Whether a dataset header is the sepsis simulator's (and so read in [`Layout::Sepsis`]).
pub fn is_sepsis_layout(n_states: Option<usize>, n_actions: usize, feature_dim: usize) -> bool {
    n_states == Some(sepsis::N_STATES)
        && n_actions == sepsis::N_ACTIONS
        && feature_dim == sepsis::FEATURE_DIM
}

/// A dataset's tabular state space: the layout, the estimators' options and the number of
/// states a candidate policy lists.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularSpace {
    /// The layout.
    pub layout: Layout,
    /// Options for the estimators (`n_states` includes the sink of [`Layout::Sink`]).
    pub options: TabularOptions,
    /// States of the dataset (`n_states` of its header): the length of a candidate's table.
    pub policy_states: usize,
}

impl TabularSpace {
    /// The space of `dataset` under `convention`, with `γ` the dataset's. Refuses a dataset
    /// without discrete states and the reference convention outside the sepsis layout.
    pub fn of(dataset: &Dataset, convention: Convention) -> Result<Self, TabularError> {
        let bad = |m: String| Err(TabularError::InvalidOption(m));
        let Some(n_states) = dataset.n_states else {
            return bad("the tabular estimators need a dataset with discrete states".into());
        };
        if is_sepsis_layout(dataset.n_states, dataset.n_actions, dataset.feature_dim) {
            let mut options = TabularOptions::sepsis(convention);
            options.gamma = dataset.gamma;
            return Ok(TabularSpace {
                layout: Layout::Sepsis,
                options,
                policy_states: n_states,
            });
        }
        if convention != Convention::Native {
            return bad(format!(
                "the {convention:?} convention reads the sepsis simulator's layout \
                 ({} states, {} actions, {} features) only; use the native convention",
                sepsis::N_STATES,
                sepsis::N_ACTIONS,
                sepsis::FEATURE_DIM
            ));
        }
        let sink = n_states as u32;
        let longest = dataset
            .episodes
            .iter()
            .map(|e| e.steps.len())
            .max()
            .unwrap_or(0);
        let r_min = dataset
            .episodes
            .iter()
            .flat_map(|e| e.steps.iter().map(|s| s.reward))
            .fold(0.0_f64, f64::min);
        let horizon_weight: f64 = (0..longest).map(|t| dataset.gamma.powi(t as i32)).sum();
        let options = TabularOptions {
            convention,
            n_states: n_states + 1,
            n_actions: dataset.n_actions,
            gamma: dataset.gamma,
            absorbing: vec![sink],
            unseen_pair_state: sink,
            truncation_state: sink,
            g_min: r_min * horizon_weight,
            epsilon: 0.01,
            fqe_iterations: 50,
        };
        options.validate()?;
        Ok(TabularSpace {
            layout: Layout::Sink,
            options,
            policy_states: n_states,
        })
    }

    /// The dataset's tabular rows in this layout. Under [`Layout::Sink`] every step must carry
    /// its state (the error names the first that does not).
    pub fn rows(&self, dataset: &Dataset) -> Result<Vec<TabularRow>, TabularError> {
        match self.layout {
            Layout::Sepsis => Ok(sepsis::tabular_rows(dataset, self.options.convention)),
            Layout::Sink => sink_rows(dataset, self.policy_states as u32),
        }
    }

    /// A candidate's actions over the dataset's states, extended to the estimators' states
    /// (the sink takes action 0). The length must be [`TabularSpace::policy_states`].
    pub fn pad(&self, actions: &[u32]) -> Result<Vec<u32>, TabularError> {
        if actions.len() != self.policy_states {
            return Err(TabularError::PolicyShape {
                expected: self.policy_states,
                got: actions.len(),
            });
        }
        let mut out = actions.to_vec();
        out.resize(self.options.n_states, 0);
        Ok(out)
    }

    /// The greedy policy of a Q table over the dataset's states (what a trained candidate
    /// stores; [`TabularSpace::pad`] restores the sink).
    pub fn greedy(&self, q: &[f64]) -> Vec<u32> {
        let mut actions = greedy_policy(q, &self.options);
        actions.truncate(self.policy_states);
        actions
    }
}

/// The rows of [`Layout::Sink`] (native convention; see the module docs).
fn sink_rows(dataset: &Dataset, sink: u32) -> Result<Vec<TabularRow>, TabularError> {
    let mut rows = Vec::with_capacity(dataset.n_steps());
    for (e, ep) in dataset.episodes.iter().enumerate() {
        let state = |t: usize| {
            ep.steps[t].state.ok_or(TabularError::MissingState {
                episode: e,
                step: t,
            })
        };
        let acted = ep.steps.iter().take_while(|s| s.action.is_some()).count();
        for t in 0..acted {
            let next = if t + 1 < ep.steps.len() {
                Some(state(t + 1)?)
            } else {
                match ep.end {
                    EpisodeEnd::Terminated => Some(sink),
                    EpisodeEnd::Truncated => None,
                }
            };
            let step = &ep.steps[t];
            rows.push(TabularRow {
                episode: e as u32,
                time: t as u32,
                state: state(t)?,
                action: step.action,
                reward: step.reward,
                next_state: next,
            });
        }
        if acted < ep.steps.len() && ep.end == EpisodeEnd::Terminated {
            rows.push(TabularRow {
                episode: e as u32,
                time: acted as u32,
                state: state(acted)?,
                action: None,
                reward: ep.steps[acted].reward,
                next_state: Some(sink),
            });
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Episode, Step, SCHEMA_VERSION};

    fn step(state: u32, action: Option<u32>, reward: f64) -> Step {
        Step {
            features: vec![state as f32],
            state: Some(state),
            action,
            reward,
            propensity: None,
        }
    }

    fn dataset(episodes: Vec<(EpisodeEnd, Vec<Step>)>) -> Dataset {
        Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: 1,
            n_actions: 2,
            gamma: 0.5,
            n_states: Some(3),
            feature_names: vec![],
            episodes: episodes
                .into_iter()
                .enumerate()
                .map(|(id, (end, steps))| Episode {
                    id: id as u64,
                    end,
                    steps,
                })
                .collect(),
        }
    }

    #[test]
    fn a_non_sepsis_dataset_gets_a_sink_and_its_rows_lead_there() {
        let d = dataset(vec![
            // terminated with an exit step
            (
                EpisodeEnd::Terminated,
                vec![step(0, Some(1), -1.0), step(2, None, 3.0)],
            ),
            // terminated on an acted step
            (EpisodeEnd::Terminated, vec![step(1, Some(0), 0.0)]),
            // truncated with its final observation
            (
                EpisodeEnd::Truncated,
                vec![step(0, Some(0), 0.0), step(1, None, 0.0)],
            ),
            // truncated on an acted step: no successor
            (EpisodeEnd::Truncated, vec![step(1, Some(1), 2.0)]),
        ]);
        let space = TabularSpace::of(&d, Convention::Native).unwrap();
        assert_eq!(space.layout, Layout::Sink);
        assert_eq!((space.options.n_states, space.policy_states), (4, 3));
        assert_eq!(space.options.absorbing, vec![3]);
        // r_min = −1 over episodes of at most 2 steps: −1 · (1 + 0.5).
        assert_eq!(space.options.g_min, -1.5);
        let rows = space.rows(&d).unwrap();
        let view: Vec<_> = rows
            .iter()
            .map(|r| (r.episode, r.state, r.action, r.reward, r.next_state))
            .collect();
        assert_eq!(
            view,
            vec![
                (0, 0, Some(1), -1.0, Some(2)),
                (0, 2, None, 3.0, Some(3)),
                (1, 1, Some(0), 0.0, Some(3)),
                (2, 0, Some(0), 0.0, Some(1)),
                (3, 1, Some(1), 2.0, None),
            ]
        );
        assert_eq!(space.pad(&[1, 0, 1]).unwrap(), vec![1, 0, 1, 0]);
        assert!(matches!(
            space.pad(&[1, 0, 1, 0]),
            Err(TabularError::PolicyShape {
                expected: 3,
                got: 4
            })
        ));
        assert_eq!(
            space.greedy(&[0.0, 1.0, 2.0, 1.0, 0.0, 0.0, 5.0, 6.0]),
            [1, 0, 0]
        );
    }

    #[test]
    fn refusals_name_the_problem() {
        let mut d = dataset(vec![(
            EpisodeEnd::Terminated,
            vec![step(0, Some(1), 0.0), step(2, None, 1.0)],
        )]);
        let e = TabularSpace::of(&d, Convention::TangWiens2021).unwrap_err();
        assert!(e.to_string().contains("native convention"), "{e}");
        d.episodes[0].steps[1].state = None;
        let space = TabularSpace::of(&d, Convention::Native).unwrap();
        assert_eq!(
            space.rows(&d).unwrap_err(),
            TabularError::MissingState {
                episode: 0,
                step: 1
            }
        );
        d.n_states = None;
        assert!(TabularSpace::of(&d, Convention::Native).is_err());
    }

    #[test]
    fn the_simulator_header_keeps_the_sepsis_layout() {
        let d = sepsis::convert::generate(
            &sepsis::SepsisMdp::new(),
            &sepsis::GenerateOptions {
                behavior: sepsis::Behavior::Uniform,
                episodes: 20,
                seed: 3,
                skip: 0,
                convention: Convention::Native,
            },
        )
        .unwrap();
        for convention in [Convention::Native, Convention::TangWiens2021] {
            let space = TabularSpace::of(&d, convention).unwrap();
            assert_eq!(space.layout, Layout::Sepsis);
            let mut expected = TabularOptions::sepsis(convention);
            expected.gamma = d.gamma;
            assert_eq!(space.options, expected);
            assert_eq!(
                space.rows(&d).unwrap(),
                sepsis::tabular_rows(&d, convention)
            );
            let actions = vec![3; sepsis::N_STATES];
            assert_eq!(space.pad(&actions).unwrap(), actions);
        }
    }
}
