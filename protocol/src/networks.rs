//! The settings of the neural networks a study fits ([`NetworkSettings`]): the study spec
//! carries them and the planner copies them into every job that fits a network, so a reduced
//! run (smaller auxiliary networks, fewer epochs, merged rows) is one field of the spec rather
//! than a different build of the worker.
//!
//! Every field defaults to the reference study's value (spec §3.1 and §4: auxiliary networks
//! of one hidden layer of 1000 units with Adam 1e-3, batch 64, at most 100 epochs, patience 10,
//! plain per-row training), so a spec without the block runs the paper's networks.

use serde::{Deserialize, Serialize};

/// Largest accepted width of one hidden layer.
pub const MAX_UNITS: u32 = 16_384;
/// Most hidden layers of an auxiliary network.
pub const MAX_HIDDEN_LAYERS: usize = 16;
/// Largest accepted number of epochs (and patience) of one fit.
pub const MAX_EPOCHS: u32 = 100_000;
/// Largest accepted minibatch.
pub const MAX_BATCH_SIZE: u32 = 1 << 20;

/// Network sizes and fit settings of a neural study (ignored by tabular studies).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct NetworkSettings {
    /// Hidden-layer widths of every auxiliary network: the behaviour model π̂_b, AM's dynamics
    /// and reward models and FQE's Q̂ (default `[1000]`). The candidates' own architectures
    /// come from the FQI grid.
    #[serde(default = "default_auxiliary_hidden")]
    pub auxiliary_hidden: Vec<u32>,
    /// Adam learning rate of every auxiliary network (default 1e-3).
    #[serde(default = "default_auxiliary_learning_rate")]
    pub auxiliary_learning_rate: f64,
    /// Most epochs of each fit of FQI's Q-networks, the candidates (default 100).
    #[serde(default = "default_max_epochs")]
    pub fqi_max_epochs: u32,
    /// Most epochs of each fit of an auxiliary network (default 100).
    #[serde(default = "default_max_epochs")]
    pub auxiliary_max_epochs: u32,
    /// Early-stopping patience in epochs of every fit (default 10).
    #[serde(default = "default_patience")]
    pub patience: u32,
    /// Rows per minibatch of every fit (default 64).
    #[serde(default = "default_batch_size")]
    pub batch_size: u32,
    /// Fit FQI's and FQE's Q-networks on identical `(features, action)` rows merged into one
    /// row weighted by its count (same loss up to a constant, far fewer rows on one-hot
    /// features; changes the minibatch dynamics). Default off, as in the reference.
    #[serde(default)]
    pub merge_rows: bool,
    /// Start each FQI/FQE iteration from the previous iteration's network instead of a fresh
    /// initialisation. Default off, as in the reference.
    #[serde(default)]
    pub warm_start: bool,
}

fn default_auxiliary_hidden() -> Vec<u32> {
    vec![1000]
}

fn default_auxiliary_learning_rate() -> f64 {
    1e-3
}

fn default_max_epochs() -> u32 {
    100
}

fn default_patience() -> u32 {
    10
}

fn default_batch_size() -> u32 {
    64
}

impl Default for NetworkSettings {
    /// The reference study's networks.
    fn default() -> Self {
        NetworkSettings {
            auxiliary_hidden: default_auxiliary_hidden(),
            auxiliary_learning_rate: default_auxiliary_learning_rate(),
            fqi_max_epochs: default_max_epochs(),
            auxiliary_max_epochs: default_max_epochs(),
            patience: default_patience(),
            batch_size: default_batch_size(),
            merge_rows: false,
            warm_start: false,
        }
    }
}

/// A setting outside its accepted range: the field (relative to the settings block, e.g.
/// `auxiliary_hidden[0]`) and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidSetting {
    /// Field path inside the block.
    pub field: String,
    /// What the field must be.
    pub message: String,
}

impl std::fmt::Display for InvalidSetting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

impl std::error::Error for InvalidSetting {}

impl NetworkSettings {
    /// Checks every field, so the coordinator can reject a spec (naming the field) and a
    /// worker can refuse a job spec that did not come through it.
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        let bad = |field: String, message: String| Err(InvalidSetting { field, message });
        if self.auxiliary_hidden.is_empty() || self.auxiliary_hidden.len() > MAX_HIDDEN_LAYERS {
            return bad(
                "auxiliary_hidden".into(),
                format!("must list 1 to {MAX_HIDDEN_LAYERS} layer widths"),
            );
        }
        for (i, &u) in self.auxiliary_hidden.iter().enumerate() {
            if !(1..=MAX_UNITS).contains(&u) {
                return bad(
                    format!("auxiliary_hidden[{i}]"),
                    format!("must be in 1..={MAX_UNITS}"),
                );
            }
        }
        let lr = self.auxiliary_learning_rate;
        if !(lr.is_finite() && lr > 0.0 && lr <= 10.0) {
            return bad(
                "auxiliary_learning_rate".into(),
                "must be a number in (0, 10]".into(),
            );
        }
        for (field, v, max) in [
            ("fqi_max_epochs", self.fqi_max_epochs, MAX_EPOCHS),
            (
                "auxiliary_max_epochs",
                self.auxiliary_max_epochs,
                MAX_EPOCHS,
            ),
            ("patience", self.patience, MAX_EPOCHS),
            ("batch_size", self.batch_size, MAX_BATCH_SIZE),
        ] {
            if !(1..=max).contains(&v) {
                return bad(field.into(), format!("must be in 1..={max}"));
            }
        }
        Ok(())
    }

    /// True when every field has the reference study's value.
    pub fn is_default(&self) -> bool {
        *self == NetworkSettings::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_fields_take_the_papers_values() {
        let s: NetworkSettings = serde_json::from_str("{}").unwrap();
        assert!(s.is_default());
        assert_eq!(s.auxiliary_hidden, vec![1000]);
        assert_eq!(
            (
                s.fqi_max_epochs,
                s.auxiliary_max_epochs,
                s.patience,
                s.batch_size
            ),
            (100, 100, 10, 64)
        );
        assert!(s.validate().is_ok());
        let s: NetworkSettings =
            serde_json::from_str(r#"{"auxiliary_hidden":[32,16],"fqi_max_epochs":5}"#).unwrap();
        assert_eq!(s.auxiliary_hidden, vec![32, 16]);
        assert_eq!(s.auxiliary_learning_rate, 1e-3);
        assert!(!s.is_default());
    }

    #[test]
    fn invalid_values_name_their_field() {
        let field = |s: NetworkSettings| s.validate().unwrap_err().field;
        let d = NetworkSettings::default;
        assert_eq!(
            field(NetworkSettings {
                auxiliary_hidden: vec![],
                ..d()
            }),
            "auxiliary_hidden"
        );
        assert_eq!(
            field(NetworkSettings {
                auxiliary_hidden: vec![10, 0],
                ..d()
            }),
            "auxiliary_hidden[1]"
        );
        assert_eq!(
            field(NetworkSettings {
                auxiliary_learning_rate: f64::NAN,
                ..d()
            }),
            "auxiliary_learning_rate"
        );
        assert_eq!(
            field(NetworkSettings {
                fqi_max_epochs: 0,
                ..d()
            }),
            "fqi_max_epochs"
        );
        assert_eq!(
            field(NetworkSettings {
                auxiliary_max_epochs: 0,
                ..d()
            }),
            "auxiliary_max_epochs"
        );
        assert_eq!(field(NetworkSettings { patience: 0, ..d() }), "patience");
        assert_eq!(
            field(NetworkSettings {
                batch_size: 0,
                ..d()
            }),
            "batch_size"
        );
    }
}
