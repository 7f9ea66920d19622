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
    use super::super::testutil::{assert_bit_identical, random_dataset};
    use super::*;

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
