//! Validation of a [`Dataset`] against the semantics documented in the module root.
//!
//! One linear pass, no allocation besides the id set; the first problem found in the stable
//! order (dataset facts, then episodes, steps, fields) is returned.

use std::collections::HashMap;

use super::{Dataset, DatasetError, EpisodeEnd, SCHEMA_VERSION};

/// Largest accepted `feature_dim`: a network's first layer has one weight per feature and
/// unit, so this bounds it (with the networks' own width bound) before anything allocates.
pub const MAX_FEATURE_DIM: usize = 65_536;
/// Largest accepted `n_actions`: every network has one output per action.
pub const MAX_ACTIONS: usize = 4_096;
/// Largest accepted `n_states`.
pub const MAX_STATES: usize = 4_000_000;
/// Largest accepted `n_states · n_actions`: the tabular methods keep several f64 tables of
/// that many entries (16M entries: 128 MB each).
pub const MAX_STATE_ACTIONS: usize = 16 << 20;

impl Dataset {
    /// Checks every invariant an estimator relies on and returns the first violation.
    ///
    /// Order: `schema_version`, `gamma`, `feature_dim`, `n_actions`, `n_states`, `episodes`
    /// non-empty; then for each episode in order its `id` (unique), `steps` (non-empty) and
    /// for each step in order `features` (length, then each value finite), `state`, `action`,
    /// `reward`.
    pub fn validate(&self) -> Result<(), DatasetError> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(DatasetError::UnsupportedSchemaVersion {
                found: u64::from(self.schema_version),
                supported: SCHEMA_VERSION,
            });
        }
        validate_facts(self.gamma, self.feature_dim, self.n_actions, self.n_states)?;
        if self.episodes.is_empty() {
            return Err(DatasetError::NoEpisodes);
        }
        let d = self.feature_dim;
        if !self.feature_names.is_empty() {
            check_feature_names(&self.feature_names, d)?;
        }
        let n_actions = self.n_actions;
        let mut first_index: HashMap<u64, usize> = HashMap::with_capacity(self.episodes.len());
        for (e, episode) in self.episodes.iter().enumerate() {
            let id = episode.id;
            if let Some(&first) = first_index.get(&id) {
                return Err(DatasetError::DuplicateEpisodeId {
                    episode: e,
                    id,
                    first,
                });
            }
            first_index.insert(id, e);
            let Some(last) = episode.steps.len().checked_sub(1) else {
                return Err(DatasetError::EmptyEpisode { episode: e, id });
            };
            for (t, step) in episode.steps.iter().enumerate() {
                if step.features.len() != d {
                    return Err(DatasetError::FeatureLength {
                        episode: e,
                        id,
                        step: t,
                        expected: d,
                        found: step.features.len(),
                    });
                }
                // Cheap all-finite test first; locate the culprit only on failure.
                if !step.features.iter().all(|v| v.is_finite()) {
                    let (index, &value) = step
                        .features
                        .iter()
                        .enumerate()
                        .find(|(_, v)| !v.is_finite())
                        .unwrap_or((0, &f32::NAN));
                    return Err(DatasetError::NonFiniteFeature {
                        episode: e,
                        id,
                        step: t,
                        index,
                        value,
                    });
                }
                if let Some(state) = step.state {
                    match self.n_states {
                        None => {
                            return Err(DatasetError::StateWithoutStateCount {
                                episode: e,
                                id,
                                step: t,
                                state,
                            })
                        }
                        Some(n_states) if state as usize >= n_states => {
                            return Err(DatasetError::StateOutOfRange {
                                episode: e,
                                id,
                                step: t,
                                state,
                                n_states,
                            })
                        }
                        Some(_) => {}
                    }
                }
                match step.action {
                    Some(action) if action as usize >= n_actions => {
                        return Err(DatasetError::ActionOutOfRange {
                            episode: e,
                            id,
                            step: t,
                            action,
                            n_actions,
                        })
                    }
                    None if t != last => {
                        return Err(DatasetError::MissingAction {
                            episode: e,
                            id,
                            step: t,
                        })
                    }
                    _ => {}
                }
                if !step.reward.is_finite() {
                    return Err(DatasetError::NonFiniteReward {
                        episode: e,
                        id,
                        step: t,
                        value: step.reward,
                    });
                }
                if let Some(value) = step.propensity {
                    if step.action.is_none() {
                        return Err(DatasetError::PropensityWithoutAction {
                            episode: e,
                            id,
                            step: t,
                        });
                    }
                    if !(value.is_finite() && value > 0.0 && value <= 1.0) {
                        return Err(DatasetError::InvalidPropensity {
                            episode: e,
                            id,
                            step: t,
                            value,
                        });
                    }
                }
                if t == last
                    && step.action.is_none()
                    && episode.end == EpisodeEnd::Truncated
                    && step.reward != 0.0
                {
                    return Err(DatasetError::TruncatedExitReward {
                        episode: e,
                        id,
                        step: t,
                        reward: step.reward,
                    });
                }
            }
        }
        Ok(())
    }
}

/// `names` names `feature_dim` features, each once and none empty.
pub(crate) fn check_feature_names(
    names: &[String],
    feature_dim: usize,
) -> Result<(), DatasetError> {
    if names.len() != feature_dim {
        return Err(DatasetError::FeatureNames {
            message: format!(
                "{} names for feature_dim = {feature_dim} features",
                names.len()
            ),
        });
    }
    let mut seen = std::collections::HashSet::with_capacity(names.len());
    for (k, name) in names.iter().enumerate() {
        if name.is_empty() {
            return Err(DatasetError::FeatureNames {
                message: format!("name {k} is empty"),
            });
        }
        if !seen.insert(name.as_str()) {
            return Err(DatasetError::FeatureNames {
                message: format!("{name:?} names two features"),
            });
        }
    }
    Ok(())
}

/// The dataset-level checks, shared with the CSV importer which knows these facts before it
/// reads a row.
pub(crate) fn validate_facts(
    gamma: f64,
    feature_dim: usize,
    n_actions: usize,
    n_states: Option<usize>,
) -> Result<(), DatasetError> {
    if !(gamma.is_finite() && (0.0..=1.0).contains(&gamma)) {
        return Err(DatasetError::InvalidGamma { gamma });
    }
    if feature_dim == 0 {
        return Err(DatasetError::ZeroFeatureDim);
    }
    if n_actions == 0 {
        return Err(DatasetError::ZeroActions);
    }
    if n_states == Some(0) {
        return Err(DatasetError::ZeroStates);
    }
    let bound = |field, value: usize, max: usize| {
        if value > max {
            Err(DatasetError::TooLarge {
                field,
                value: value as u64,
                max: max as u64,
            })
        } else {
            Ok(())
        }
    };
    bound("feature_dim", feature_dim, MAX_FEATURE_DIM)?;
    bound("n_actions", n_actions, MAX_ACTIONS)?;
    if let Some(n) = n_states {
        bound("n_states", n, MAX_STATES)?;
        // Tabular methods keep tables of one value per (state, action) pair.
        bound("n_states", n.saturating_mul(n_actions), MAX_STATE_ACTIONS)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::{Episode, Step};
    use super::*;

    fn step(features: &[f32], action: Option<u32>, reward: f64) -> Step {
        Step {
            features: features.to_vec(),
            state: None,
            action,
            reward,
            propensity: None,
        }
    }

    /// Two valid episodes: a terminated one with an exit reward, a truncated one.
    fn valid() -> Dataset {
        Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: 2,
            n_actions: 3,
            gamma: 0.9,
            n_states: None,
            episodes: vec![
                Episode {
                    id: 10,
                    end: EpisodeEnd::Terminated,
                    steps: vec![
                        step(&[0.0, 1.0], Some(0), 0.0),
                        step(&[1.0, 0.0], Some(2), 0.5),
                        step(&[1.0, 1.0], None, -1.0),
                    ],
                },
                Episode {
                    id: 11,
                    end: EpisodeEnd::Truncated,
                    steps: vec![
                        step(&[0.5, 0.5], Some(1), 0.25),
                        step(&[0.0, 0.0], Some(1), 0.0),
                        step(&[0.0, 0.5], None, 0.0),
                    ],
                },
            ],
            feature_names: Vec::new(),
        }
    }

    fn err_of(mutate: impl FnOnce(&mut Dataset)) -> DatasetError {
        let mut d = valid();
        mutate(&mut d);
        d.validate().expect_err("mutated dataset must be invalid")
    }

    #[test]
    fn the_valid_dataset_is_valid() {
        valid().validate().unwrap();
        // A last step that has an action is fine in both kinds of episode.
        let mut d = valid();
        d.episodes[0].steps.pop();
        d.episodes[1].steps.pop();
        d.validate().unwrap();
        // States within range with n_states declared.
        let mut d = valid();
        d.n_states = Some(4);
        d.episodes[1].steps[2].state = Some(3);
        d.validate().unwrap();
    }

    #[test]
    fn dataset_level_errors() {
        let e = err_of(|d| d.schema_version = 2);
        assert_eq!(
            e,
            DatasetError::UnsupportedSchemaVersion {
                found: 2,
                supported: 1
            }
        );
        assert_eq!(e.code(), "unsupported_schema_version");
        assert_eq!(e.field().as_deref(), Some("schema_version"));

        for gamma in [f64::NAN, f64::INFINITY, -0.1, 1.0000001] {
            let e = err_of(|d| d.gamma = gamma);
            assert!(matches!(e, DatasetError::InvalidGamma { .. }), "{e:?}");
            assert_eq!(e.field().as_deref(), Some("gamma"));
            assert_eq!(e.code(), "invalid_dataset");
        }
        for gamma in [0.0, 1.0] {
            let mut d = valid();
            d.gamma = gamma;
            d.validate().unwrap();
        }
        let e = err_of(|d| d.feature_dim = 0);
        assert_eq!(e, DatasetError::ZeroFeatureDim);
        assert_eq!(e.field().as_deref(), Some("feature_dim"));
        let e = err_of(|d| d.n_actions = 0);
        assert_eq!(e, DatasetError::ZeroActions);
        assert_eq!(e.field().as_deref(), Some("n_actions"));
        let e = err_of(|d| d.n_states = Some(0));
        assert_eq!(e, DatasetError::ZeroStates);
        assert_eq!(e.field().as_deref(), Some("n_states"));
        let e = err_of(|d| d.episodes.clear());
        assert_eq!(e, DatasetError::NoEpisodes);
        assert_eq!(e.field().as_deref(), Some("episodes"));
    }

    #[test]
    fn episode_level_errors() {
        let e = err_of(|d| d.episodes[1].id = 10);
        assert_eq!(
            e,
            DatasetError::DuplicateEpisodeId {
                episode: 1,
                id: 10,
                first: 0
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].id"));
        let e = err_of(|d| d.episodes[1].steps.clear());
        assert_eq!(e, DatasetError::EmptyEpisode { episode: 1, id: 11 });
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps"));
    }

    #[test]
    fn step_level_errors_name_episode_step_and_field() {
        let e = err_of(|d| d.episodes[1].steps[2].features.push(0.0));
        assert_eq!(
            e,
            DatasetError::FeatureLength {
                episode: 1,
                id: 11,
                step: 2,
                expected: 2,
                found: 3
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps[2].features"));

        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let e = err_of(|d| d.episodes[0].steps[1].features[1] = bad);
            assert!(
                matches!(
                    e,
                    DatasetError::NonFiniteFeature {
                        episode: 0,
                        id: 10,
                        step: 1,
                        index: 1,
                        ..
                    }
                ),
                "{e:?}"
            );
            assert_eq!(
                e.field().as_deref(),
                Some("episodes[0].steps[1].features[1]")
            );
        }

        let e = err_of(|d| d.episodes[0].steps[0].state = Some(0));
        assert_eq!(
            e,
            DatasetError::StateWithoutStateCount {
                episode: 0,
                id: 10,
                step: 0,
                state: 0
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[0].steps[0].state"));
        let e = err_of(|d| {
            d.n_states = Some(5);
            d.episodes[1].steps[1].state = Some(5);
        });
        assert_eq!(
            e,
            DatasetError::StateOutOfRange {
                episode: 1,
                id: 11,
                step: 1,
                state: 5,
                n_states: 5
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps[1].state"));

        let e = err_of(|d| d.episodes[1].steps[1].action = Some(3));
        assert_eq!(
            e,
            DatasetError::ActionOutOfRange {
                episode: 1,
                id: 11,
                step: 1,
                action: 3,
                n_actions: 3
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps[1].action"));
        let e = err_of(|d| d.episodes[0].steps[1].action = None);
        assert_eq!(
            e,
            DatasetError::MissingAction {
                episode: 0,
                id: 10,
                step: 1
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[0].steps[1].action"));

        let e = err_of(|d| d.episodes[1].steps[0].reward = f64::NAN);
        assert!(
            matches!(
                e,
                DatasetError::NonFiniteReward {
                    episode: 1,
                    id: 11,
                    step: 0,
                    ..
                }
            ),
            "{e:?}"
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps[0].reward"));

        let e = err_of(|d| d.episodes[1].steps[2].reward = 1.0);
        assert_eq!(
            e,
            DatasetError::TruncatedExitReward {
                episode: 1,
                id: 11,
                step: 2,
                reward: 1.0
            }
        );
        assert_eq!(e.field().as_deref(), Some("episodes[1].steps[2].reward"));
        assert_eq!(e.code(), "invalid_dataset");
        // The same reward on a truncated episode's last step *with* an action is fine.
        let mut d = valid();
        d.episodes[1].steps[2].action = Some(0);
        d.episodes[1].steps[2].reward = 1.0;
        d.validate().unwrap();
    }

    #[test]
    fn first_error_wins_in_episode_step_field_order() {
        let e = err_of(|d| {
            d.episodes[1].steps[0].action = Some(9);
            d.episodes[0].steps[2].reward = f64::NAN;
        });
        assert_eq!(e.field().as_deref(), Some("episodes[0].steps[2].reward"));
        let e = err_of(|d| {
            d.episodes[0].steps[1].reward = f64::NAN;
            d.episodes[0].steps[1].action = Some(9);
            d.episodes[0].steps[1].features[0] = f32::NAN;
        });
        assert_eq!(
            e.field().as_deref(),
            Some("episodes[0].steps[1].features[0]")
        );
        let e = err_of(|d| {
            d.episodes[0].steps[1].reward = f64::NAN;
            d.episodes[0].steps[1].action = Some(9);
        });
        assert_eq!(e.field().as_deref(), Some("episodes[0].steps[1].action"));
        // Messages are one line and name the place.
        let text = e.to_string();
        assert_eq!(
            text,
            "episode 0 (id 10), step 1: action 9 is out of range 0..3"
        );
    }

    #[test]
    fn logged_propensities_and_feature_names() {
        let mut d = valid();
        d.episodes[0].steps[0].propensity = Some(1.0);
        d.episodes[0].steps[1].propensity = Some(1e-9);
        d.feature_names = vec!["hr".into(), "sbp".into()];
        d.validate().unwrap();
        for value in [0.0, -0.5, 1.0 + 1e-12, f64::NAN, f64::INFINITY] {
            let e = err_of(|d| d.episodes[1].steps[1].propensity = Some(value));
            assert!(
                matches!(
                    e,
                    DatasetError::InvalidPropensity {
                        episode: 1,
                        step: 1,
                        ..
                    }
                ),
                "{value}: {e:?}"
            );
            assert_eq!(
                e.field().as_deref(),
                Some("episodes[1].steps[1].propensity")
            );
            assert!(e.to_string().contains("(0, 1]"), "{e}");
        }
        // The exit step has no action, so it cannot have a propensity.
        let e = err_of(|d| d.episodes[1].steps[2].propensity = Some(0.5));
        assert!(
            matches!(e, DatasetError::PropensityWithoutAction { step: 2, .. }),
            "{e:?}"
        );
        let e = err_of(|d| d.feature_names = vec!["hr".into()]);
        assert_eq!(e.field().as_deref(), Some("feature_names"));
        assert!(e.to_string().contains("1 names for feature_dim = 2"), "{e}");
        let e = err_of(|d| d.feature_names = vec!["hr".into(), "hr".into()]);
        assert!(e.to_string().contains("\"hr\" names two features"), "{e}");
        let e = err_of(|d| d.feature_names = vec!["hr".into(), String::new()]);
        assert!(e.to_string().contains("name 1 is empty"), "{e}");
    }
}
