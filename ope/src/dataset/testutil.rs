//! Test inputs shared by the dataset tests: arbitrary but deterministic datasets.

use super::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};

/// SplitMix64: a tiny deterministic generator for test inputs.
pub(crate) struct SplitMix(pub(crate) u64);
impl SplitMix {
    pub(crate) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn finite_f32(&mut self) -> f32 {
        loop {
            let v = f32::from_bits(self.next() as u32);
            if v.is_finite() {
                return v;
            }
        }
    }
    fn finite_f64(&mut self) -> f64 {
        loop {
            let v = f64::from_bits(self.next());
            if v.is_finite() {
                return v;
            }
        }
    }
}

/// A dataset of arbitrary finite bit patterns (subnormals, signed zeros, extremes).
pub(crate) fn random_dataset(seed: u64, n_episodes: usize) -> Dataset {
    let mut rng = SplitMix(seed);
    let d = 7;
    let episodes = (0..n_episodes)
        .map(|e| {
            let len = 1 + (rng.next() % 6) as usize;
            let end = if rng.next() & 1 == 0 {
                EpisodeEnd::Terminated
            } else {
                EpisodeEnd::Truncated
            };
            let steps = (0..len)
                .map(|t| {
                    let mut features: Vec<f32> = (0..d).map(|_| rng.finite_f32()).collect();
                    features[0] = [0.0, -0.0, 1.0, f32::MIN_POSITIVE / 3.0][t % 4];
                    let action = if t + 1 == len && rng.next() & 1 == 0 {
                        None
                    } else {
                        Some((rng.next() % 4) as u32)
                    };
                    let reward = if action.is_none() && end == EpisodeEnd::Truncated {
                        0.0
                    } else {
                        rng.finite_f64()
                    };
                    Step {
                        features,
                        state: Some((rng.next() % 9) as u32),
                        action,
                        reward,
                        // Logged propensities on every other episode (no random draws, so
                        // the rest of the stream is unchanged).
                        propensity: action
                            .filter(|_| e % 2 == 0)
                            .map(|a| (f64::from(a) + 1.0) / 7.0),
                    }
                })
                .collect();
            Episode {
                id: 1_000 + e as u64 * 3,
                end,
                steps,
            }
        })
        .collect();
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: d,
        n_actions: 4,
        gamma: 0.99,
        n_states: Some(9),
        episodes,
        feature_names: Vec::new(),
    }
}

pub(crate) fn assert_bit_identical(a: &Dataset, b: &Dataset) {
    assert_eq!(a.episodes.len(), b.episodes.len());
    for (ea, eb) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!((ea.id, ea.end), (eb.id, eb.end));
        for (sa, sb) in ea.steps.iter().zip(&eb.steps) {
            let fa: Vec<u32> = sa.features.iter().map(|v| v.to_bits()).collect();
            let fb: Vec<u32> = sb.features.iter().map(|v| v.to_bits()).collect();
            assert_eq!(fa, fb);
            assert_eq!(sa.reward.to_bits(), sb.reward.to_bits());
            assert_eq!((sa.state, sa.action), (sb.state, sb.action));
        }
    }
    assert_eq!(a.gamma.to_bits(), b.gamma.to_bits());
}
