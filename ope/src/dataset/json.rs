//! The canonical JSON format: the serde form of [`Dataset`], carrying its `schema_version`.
//!
//! Numbers round-trip bit for bit: f32 features are written in their shortest exact form and
//! f64 rewards are parsed with correct rounding (serde_json's `float_roundtrip`).

use serde::Deserialize;

use super::{Dataset, DatasetError, SCHEMA_VERSION};

/// Just the version field, read when a full parse fails so that a file of another version
/// is reported as such rather than as a confusing shape error.
#[derive(Deserialize)]
struct VersionProbe {
    schema_version: u64,
}

impl Dataset {
    /// Parses and validates a dataset in the canonical JSON format.
    ///
    /// Errors, in this order: a JSON syntax or shape error (with serde's line and column),
    /// unless the input declares another `schema_version`, which is reported as
    /// [`DatasetError::UnsupportedSchemaVersion`]; then the schema version; then
    /// [`Dataset::validate`].
    pub fn from_json_slice(bytes: &[u8]) -> Result<Dataset, DatasetError> {
        let dataset: Dataset = match serde_json::from_slice(bytes) {
            Ok(dataset) => dataset,
            Err(err) => {
                if let Ok(probe) = serde_json::from_slice::<VersionProbe>(bytes) {
                    if probe.schema_version != u64::from(SCHEMA_VERSION) {
                        return Err(DatasetError::UnsupportedSchemaVersion {
                            found: probe.schema_version,
                            supported: SCHEMA_VERSION,
                        });
                    }
                }
                return Err(DatasetError::Json {
                    line: err.line(),
                    column: err.column(),
                    message: err.to_string(),
                });
            }
        };
        dataset.validate()?;
        Ok(dataset)
    }

    /// Writes the dataset in the canonical JSON format (compact).
    pub fn to_json_vec(&self) -> Vec<u8> {
        // Serializing plain structs, vectors and numbers into memory has no failure mode
        // (non-finite floats become `null`, which validation on reading rejects).
        serde_json::to_vec(self).expect("serializing a Dataset into memory cannot fail")
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Episode, EpisodeEnd, Step};
    use super::*;

    /// SplitMix64: a tiny deterministic generator for test inputs.
    struct SplitMix(u64);
    impl SplitMix {
        fn next(&mut self) -> u64 {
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
    fn random_dataset(seed: u64, n_episodes: usize) -> Dataset {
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
        }
    }

    fn assert_bit_identical(a: &Dataset, b: &Dataset) {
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

    #[test]
    fn json_round_trip_is_bit_exact() {
        let original = random_dataset(7, 3_000);
        original.validate().unwrap();
        let bytes = original.to_json_vec();
        let back = Dataset::from_json_slice(&bytes).unwrap();
        assert_bit_identical(&original, &back);
        assert_eq!(back.to_json_vec(), bytes);
    }

    #[test]
    fn optional_fields_are_omitted_and_defaulted() {
        let text = br#"{"schema_version":1,"feature_dim":1,"n_actions":2,"gamma":0.5,
            "episodes":[{"id":4,"end":"terminated","steps":[
              {"features":[0.25],"action":1,"reward":0.0},
              {"features":[1.0],"reward":-1.0}]}]}"#;
        let d = Dataset::from_json_slice(text).unwrap();
        assert_eq!(d.n_states, None);
        assert_eq!(d.episodes[0].steps[1].action, None);
        assert_eq!(d.episodes[0].steps[1].state, None);
        let written = String::from_utf8(d.to_json_vec()).unwrap();
        assert!(!written.contains("n_states") && !written.contains("null"));
    }

    #[test]
    fn syntax_errors_carry_line_and_column() {
        let text = b"{\"schema_version\": 1,\n  \"feature_dim\": 2,\n  \"n_actions\": x}";
        let e = Dataset::from_json_slice(text).unwrap_err();
        match &e {
            DatasetError::Json { line, column, .. } => assert_eq!((*line, *column), (3, 16)),
            other => panic!("expected a JSON error, got {other:?}"),
        }
        assert_eq!(e.code(), "invalid_json");
        assert!(e
            .to_string()
            .starts_with("invalid JSON at line 3, column 16: "));
        // A shape error (a string where a number belongs) is reported the same way.
        let text = br#"{"schema_version":1,"feature_dim":"two"}"#;
        let e = Dataset::from_json_slice(text).unwrap_err();
        assert!(matches!(e, DatasetError::Json { line: 1, .. }), "{e:?}");
        // NaN written by a careless producer arrives as null and is rejected at its place.
        let text = br#"{"schema_version":1,"feature_dim":1,"n_actions":2,"gamma":0.5,
            "episodes":[{"id":4,"end":"terminated","steps":[
              {"features":[null],"action":1,"reward":0.0}]}]}"#;
        let e = Dataset::from_json_slice(text).unwrap_err();
        assert!(matches!(e, DatasetError::Json { line: 3, .. }), "{e:?}");
    }

    #[test]
    fn another_schema_version_is_reported_as_such() {
        // A future format whose shape no longer parses as version 1 still gets the right error.
        let text = br#"{"schema_version":2,"episodes":{"columnar":true}}"#;
        assert_eq!(
            Dataset::from_json_slice(text).unwrap_err(),
            DatasetError::UnsupportedSchemaVersion {
                found: 2,
                supported: SCHEMA_VERSION
            }
        );
        // One that does parse is caught by the version check before validation.
        let mut d = random_dataset(1, 2);
        d.schema_version = 3;
        d.n_actions = 0;
        let e = Dataset::from_json_slice(&d.to_json_vec()).unwrap_err();
        assert_eq!(e.code(), "unsupported_schema_version");
        assert_eq!(e.field().as_deref(), Some("schema_version"));
    }

    #[test]
    fn parsed_datasets_are_validated() {
        let mut d = random_dataset(3, 5);
        d.episodes[4].steps[0].action = Some(4);
        let e = Dataset::from_json_slice(&d.to_json_vec()).unwrap_err();
        assert_eq!(e.field().as_deref(), Some("episodes[4].steps[0].action"));
    }
}
