//! Splitting one dataset into training and validation parts by episode, so that a cohort
//! export can feed both sides of a study without any episode appearing in both.

use super::{Dataset, DatasetError};
use crate::nn::rng::Rng;

/// Why a split was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SplitError {
    /// The fraction is not strictly between 0 and 1.
    #[error("validation fraction must be in (0, 1), got {0}")]
    Fraction(f64),
    /// One part would be empty.
    #[error(
        "{episodes} episodes cannot be split with validation fraction {fraction}: one part \
         would be empty"
    )]
    TooFewEpisodes {
        /// Episodes in the dataset.
        episodes: usize,
        /// The fraction asked for.
        fraction: f64,
    },
    /// A part failed validation (cannot happen for a valid input; kept for safety).
    #[error(transparent)]
    Invalid(#[from] DatasetError),
}

impl Dataset {
    /// Splits the episodes into `(training, validation)`: `round(fraction · n)` episodes,
    /// chosen by a seeded shuffle, go to validation. Each part keeps the episodes in their
    /// original order and every dataset-level fact (γ, actions, states, feature names). The
    /// same seed always gives the same split.
    pub fn split_episodes(
        &self,
        validation_fraction: f64,
        seed: u64,
    ) -> Result<(Dataset, Dataset), SplitError> {
        if !(validation_fraction > 0.0 && validation_fraction < 1.0) {
            return Err(SplitError::Fraction(validation_fraction));
        }
        let n = self.episodes.len();
        let n_val = (validation_fraction * n as f64).round() as usize;
        if n_val == 0 || n_val == n {
            return Err(SplitError::TooFewEpisodes {
                episodes: n,
                fraction: validation_fraction,
            });
        }
        let mut order: Vec<usize> = (0..n).collect();
        Rng::new(seed).shuffle(&mut order);
        let mut to_validation = vec![false; n];
        for &i in &order[..n_val] {
            to_validation[i] = true;
        }
        let part = |validation: bool| Dataset {
            episodes: self
                .episodes
                .iter()
                .zip(&to_validation)
                .filter(|(_, v)| **v == validation)
                .map(|(e, _)| e.clone())
                .collect(),
            ..self.clone_header()
        };
        let (train, val) = (part(false), part(true));
        train.validate()?;
        val.validate()?;
        Ok((train, val))
    }

    /// Every dataset-level fact, without episodes.
    pub(crate) fn clone_header(&self) -> Dataset {
        Dataset {
            schema_version: self.schema_version,
            feature_dim: self.feature_dim,
            n_actions: self.n_actions,
            gamma: self.gamma,
            n_states: self.n_states,
            feature_names: self.feature_names.clone(),
            episodes: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testutil::random_dataset;
    use super::*;

    #[test]
    fn split_is_a_seeded_partition_of_the_episodes() {
        let d = random_dataset(3, 101);
        let (train, val) = d.split_episodes(0.5, 7).unwrap();
        assert_eq!(val.episodes.len(), 51);
        assert_eq!(train.episodes.len() + val.episodes.len(), 101);
        let mut ids: Vec<u64> = train
            .episodes
            .iter()
            .chain(&val.episodes)
            .map(|e| e.id)
            .collect();
        ids.sort_unstable();
        let mut all: Vec<u64> = d.episodes.iter().map(|e| e.id).collect();
        all.sort_unstable();
        assert_eq!(ids, all, "every episode in exactly one part");
        // Original order kept within each part.
        let pos = |id: u64| d.episodes.iter().position(|e| e.id == id).unwrap();
        assert!(val.episodes.windows(2).all(|w| pos(w[0].id) < pos(w[1].id)));
        // Same seed, same split; another seed, another split.
        assert_eq!(
            d.split_episodes(0.5, 7).unwrap(),
            (train.clone(), val.clone())
        );
        assert_ne!(d.split_episodes(0.5, 8).unwrap().1, val);
        assert_eq!((train.gamma, train.n_actions), (d.gamma, d.n_actions));
    }

    #[test]
    fn bad_fractions_are_refused() {
        let d = random_dataset(3, 3);
        for f in [0.0, 1.0, -0.5, f64::NAN] {
            assert!(matches!(
                d.split_episodes(f, 1),
                Err(SplitError::Fraction(_))
            ));
        }
        assert!(matches!(
            d.split_episodes(0.1, 1),
            Err(SplitError::TooFewEpisodes { episodes: 3, .. })
        ));
    }
}
