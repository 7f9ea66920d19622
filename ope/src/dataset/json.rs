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

/// The error of a failed parse: a syntax error keeps serde's line and column; a shape error
/// (well-formed JSON, wrong type or value, missing or unknown field) is parsed again, only now
/// that it failed, with path tracking, so it names the JSON path of the offending value.
fn locate(bytes: &[u8], err: serde_json::Error) -> DatasetError {
    locate_in(serde_json::Deserializer::from_slice(bytes), err)
}

/// [`locate`] over any input: `de` reads the same bytes again from their start.
fn locate_in<'de, R: serde_json::de::Read<'de>>(
    mut de: serde_json::Deserializer<R>,
    err: serde_json::Error,
) -> DatasetError {
    let json_error = |err: &serde_json::Error| DatasetError::Json {
        line: err.line(),
        column: err.column(),
        message: err.to_string(),
    };
    if err.is_syntax() || err.is_eof() {
        return json_error(&err);
    }
    match serde_path_to_error::deserialize::<_, Dataset>(&mut de) {
        Err(located) if located.inner().is_data() => {
            let message = located.inner().to_string();
            let path = field_path(&located.path().to_string(), &message);
            DatasetError::Shape { path, message }
        }
        _ => json_error(&err),
    }
}

/// The path of the value serde complained about: `serde_path_to_error` reports a missing or
/// unknown field at its parent, so the field's own name is appended.
fn field_path(parent: &str, message: &str) -> String {
    let named = ["missing field `", "unknown field `"]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|rest| rest.split('`').next());
    match (parent, named) {
        (".", Some(f)) => f.to_owned(),
        (p, Some(f)) if p.ends_with(&format!(".{f}")) || p == f => p.to_owned(),
        (p, Some(f)) => format!("{p}.{f}"),
        (".", None) => "(root)".to_owned(),
        (p, None) => p.to_owned(),
    }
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
                return Err(locate(bytes, err));
            }
        };
        dataset.validate()?;
        Ok(dataset)
    }

    /// [`Dataset::from_json_slice`] on bytes read from `open()`, which is called again (to
    /// read the bytes from their start) only to describe a parse error; a large upload is
    /// parsed from a file this way rather than from a copy in memory. The outer error is a
    /// failure to read, the inner one the input's.
    pub fn from_json_reader<R: std::io::Read>(
        mut open: impl FnMut() -> std::io::Result<R>,
    ) -> std::io::Result<Result<Dataset, DatasetError>> {
        let dataset: Dataset = match serde_json::from_reader(open()?) {
            Ok(dataset) => dataset,
            Err(err) if err.is_io() => return Err(std::io::Error::other(err)),
            Err(err) => {
                if let Ok(probe) = serde_json::from_reader::<_, VersionProbe>(open()?) {
                    if probe.schema_version != u64::from(SCHEMA_VERSION) {
                        return Ok(Err(DatasetError::UnsupportedSchemaVersion {
                            found: probe.schema_version,
                            supported: SCHEMA_VERSION,
                        }));
                    }
                }
                let de = serde_json::Deserializer::from_reader(open()?);
                return Ok(Err(locate_in(de, err)));
            }
        };
        Ok(dataset.validate().map(|()| dataset))
    }

    /// Writes the dataset in the canonical JSON format (compact) to `w`.
    pub fn write_json<W: std::io::Write>(&self, mut w: W) -> std::io::Result<()> {
        serde_json::to_writer(&mut w, self).map_err(std::io::Error::other)?;
        w.flush()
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
    fn reading_from_a_reader_is_reading_from_the_slice() {
        let original = random_dataset(3, 500);
        let bytes = original.to_json_vec();
        let back = Dataset::from_json_reader(|| Ok(&bytes[..]))
            .unwrap()
            .unwrap();
        assert_bit_identical(&original, &back);
        let mut written = Vec::new();
        back.write_json(&mut written).unwrap();
        assert_eq!(written, bytes);
        // Errors are the slice's, located at the same field (serde's column may differ by
        // one between a reader and a slice).
        let bad = String::from_utf8(bytes)
            .unwrap()
            .replacen("\"action\":", "\"action\":-", 1);
        let from_slice = Dataset::from_json_slice(bad.as_bytes()).unwrap_err();
        let from_reader = Dataset::from_json_reader(|| Ok(bad.as_bytes()))
            .unwrap()
            .unwrap_err();
        let before_column =
            |e: &DatasetError| e.to_string().split(" at line").next().map(str::to_owned);
        assert_eq!(before_column(&from_reader), before_column(&from_slice));
        assert_eq!(from_reader.field(), from_slice.field());
        assert!(from_reader.field().is_some());
        assert_eq!(from_reader.code(), from_slice.code());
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
        // A shape error (a string where a number belongs) names the field instead.
        let text = br#"{"schema_version":1,"feature_dim":"two"}"#;
        let e = Dataset::from_json_slice(text).unwrap_err();
        assert_eq!(e.field().as_deref(), Some("feature_dim"), "{e:?}");
        assert_eq!(e.code(), "invalid_dataset");
    }

    #[test]
    fn shape_errors_name_the_field() {
        let good = br#"{"schema_version":1,"feature_dim":1,"n_actions":2,"gamma":0.5,
            "episodes":[{"id":4,"end":"terminated","steps":[
              {"features":[0.25],"action":1,"reward":0.0}]}]}"#;
        let good = std::str::from_utf8(good).unwrap();
        Dataset::from_json_slice(good.as_bytes()).unwrap();
        let cases = [
            ("\"schema_version\":1,", "", "schema_version"),
            (
                "\"action\":1",
                "\"action\":-1",
                "episodes[0].steps[0].action",
            ),
            ("\"terminated\"", "\"exploded\"", "episodes[0].end"),
            // NaN written by a careless producer arrives as null.
            ("[0.25]", "[null]", "episodes[0].steps[0].features[0]"),
            (
                "\"gamma\":0.5",
                "\"gamma\":0.5,\"ground_truht\":true",
                "ground_truht",
            ),
            (
                "\"reward\":0.0",
                "\"reward\":0.0,\"rewrd\":1",
                "episodes[0].steps[0].rewrd",
            ),
        ];
        for (from, to, field) in cases {
            let text = good.replacen(from, to, 1);
            assert_ne!(text, good);
            let e = Dataset::from_json_slice(text.as_bytes()).unwrap_err();
            assert_eq!(e.field().as_deref(), Some(field), "{text}: {e:?}");
            assert_eq!(e.code(), "invalid_dataset", "{e:?}");
        }
    }

    #[test]
    fn sizes_are_bounded_not_truncated() {
        for (field, value) in [
            ("n_actions", 4_294_967_299u64),
            ("feature_dim", 1 << 40),
            ("n_states", 1 << 33),
        ] {
            let mut v: serde_json::Value =
                serde_json::from_slice(&random_dataset(2, 3).to_json_vec()).unwrap();
            v[field] = value.into();
            let e = Dataset::from_json_slice(&serde_json::to_vec(&v).unwrap()).unwrap_err();
            assert_eq!(e.field().as_deref(), Some(field), "{e:?}");
            assert!(e.to_string().contains("must be at most"), "{e}");
        }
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
