//! Uncertainty on the wire: a study's bootstrap settings, the bootstrap a job is asked to run,
//! the interval and diagnostics a score carries, and the selection and gate rules that use
//! them.
//!
//! Every estimator job of a study runs the same seeded, paired bootstrap: replicate `b`
//! resamples the same validation episodes for every candidate (the resample is a function of
//! the study's seed, `b` and the number of episodes), so replicates of different candidates,
//! even from different jobs, can be compared replicate by replicate.

use serde::{Deserialize, Serialize};

use crate::networks::InvalidSetting;

/// Fewest bootstrap replicates accepted.
pub const MIN_REPLICATES: u32 = 10;
/// Most bootstrap replicates accepted (each is carried on the wire for every candidate).
pub const MAX_REPLICATES: u32 = 5_000;
/// Fewest FQE refits accepted (when any are asked for).
pub const MIN_FQE_REFITS: u32 = 10;
/// Most FQE refits accepted: each is a full FQE fit, one job per kept candidate.
pub const MAX_FQE_REFITS: u32 = 1_000;

/// The study spec's `uncertainty` block (every field optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct UncertaintySettings {
    /// Bootstrap replicates B, in `10..=5000` (default 200).
    #[serde(default = "default_replicates")]
    pub replicates: u32,
    /// Level of the percentile intervals, in (0, 1) (default 0.9).
    #[serde(default = "default_level")]
    pub level: f64,
    /// Support threshold τ on the estimated behaviour probability of a candidate's action, in
    /// [0, 1] (default 0.01).
    #[serde(default = "default_tau")]
    pub tau: f64,
    /// FQE refits B: FQE fitted again on each of the first B paired bootstrap resamples of the
    /// validation episodes, one `fqe_refit` job per kept candidate and resample, planned by
    /// the gate; their spread gives the FQE interval (`refit_bootstrap`). 0 (the default):
    /// none; else in `10..=1000`, and within the study's job cap.
    #[serde(default)]
    pub fqe_refits: u32,
}

fn default_replicates() -> u32 {
    200
}

fn default_level() -> f64 {
    0.9
}

fn default_tau() -> f64 {
    0.01
}

impl Default for UncertaintySettings {
    fn default() -> Self {
        UncertaintySettings {
            replicates: default_replicates(),
            level: default_level(),
            tau: default_tau(),
            fqe_refits: 0,
        }
    }
}

impl UncertaintySettings {
    /// Checks every field (the field named relative to the block, e.g. `level`).
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        let bad = |field: &str, message: String| {
            Err(InvalidSetting {
                field: field.into(),
                message,
            })
        };
        if !(MIN_REPLICATES..=MAX_REPLICATES).contains(&self.replicates) {
            return bad(
                "replicates",
                format!("must be in {MIN_REPLICATES}..={MAX_REPLICATES}"),
            );
        }
        if !(self.level.is_finite() && self.level > 0.0 && self.level < 1.0) {
            return bad("level", "must be a number in (0, 1)".into());
        }
        if !(self.tau.is_finite() && (0.0..=1.0).contains(&self.tau)) {
            return bad("tau", "must be a number in [0, 1]".into());
        }
        if self.fqe_refits != 0 && !(MIN_FQE_REFITS..=MAX_FQE_REFITS).contains(&self.fqe_refits) {
            return bad(
                "fqe_refits",
                format!("must be 0 (none) or in {MIN_FQE_REFITS}..={MAX_FQE_REFITS}"),
            );
        }
        Ok(())
    }

    /// The bootstrap an estimator job of a study with this seed runs.
    pub fn bootstrap(&self, seed: u64) -> BootstrapSpec {
        BootstrapSpec {
            replicates: self.replicates,
            level: self.level,
            tau: self.tau,
            seed,
        }
    }
}

/// The bootstrap an estimator job runs (in its spec; absent: no bootstrap).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BootstrapSpec {
    /// Replicates B.
    pub replicates: u32,
    /// Interval level.
    pub level: f64,
    /// Support threshold τ.
    pub tau: f64,
    /// The study's seed: replicate `b` resamples the episodes drawn from `(seed, b)`.
    pub seed: u64,
}

impl BootstrapSpec {
    /// The settings part, checked as the coordinator checks a study's (for a worker given a
    /// spec that did not come through it).
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        UncertaintySettings {
            replicates: self.replicates,
            level: self.level,
            tau: self.tau,
            fqe_refits: 0,
        }
        .validate()
    }
}

/// What was resampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum UncertaintyMethod {
    /// Validation episodes resampled and the estimator re-evaluated on each resample (WIS,
    /// WDR): the estimator's sampling error given its fitted models.
    EpisodeBootstrap,
    /// Initial states resampled with the fitted model held fixed (FQE, AM): only the spread of
    /// the start distribution, not of the fit, so it is expected to under-cover.
    InitialStateBootstrap,
    /// The model fitted again on each resample of the validation episodes (FQE with
    /// `fqe_refits`): the spread of the fit as well, at the cost of one fit per replicate.
    RefitBootstrap,
}

/// How much an importance-weighted estimate rests on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WeightDiagnostics {
    /// Validation episodes.
    pub episodes: u32,
    /// Kish's effective sample size `(Σ ρ)² / Σ ρ²`.
    pub ess: f64,
    /// `ess / episodes`.
    pub ess_fraction: f64,
    /// Episodes with a non-zero weight.
    pub nonzero_episodes: u32,
    /// The largest single episode's share of `Σ ρ`.
    pub max_weight_share: f64,
    /// Share of validation decision steps where the candidate's action has an estimated
    /// behaviour probability of at least `tau`.
    pub support: f64,
    /// The threshold of `support`.
    pub tau: f64,
}

/// The uncertainty of one score, computed by the job that computed the score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ScoreUncertainty {
    /// What the bootstrap resampled.
    pub method: UncertaintyMethod,
    /// Level of the interval.
    pub level: f64,
    /// Lower end of the percentile interval.
    pub lower: f64,
    /// Upper end of the percentile interval.
    pub upper: f64,
    /// Bootstrap standard error.
    pub se: f64,
    /// The paired replicates, replicate `b` first to last (omitted in reports).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub replicates: Vec<f64>,
    /// Weight diagnostics (importance-weighted estimators only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diagnostics: Option<WeightDiagnostics>,
}

impl ScoreUncertainty {
    /// Checks that every number is finite, the interval ordered and the replicates as many
    /// as asked; the error names the field relative to the uncertainty block.
    pub fn validate(&self, replicates: Option<u32>) -> Result<(), InvalidSetting> {
        let bad = |field: &str, message: &str| {
            Err(InvalidSetting {
                field: field.into(),
                message: message.into(),
            })
        };
        for (f, x) in [
            ("level", self.level),
            ("lower", self.lower),
            ("upper", self.upper),
            ("se", self.se),
        ] {
            if !x.is_finite() {
                return bad(f, "must be a finite number");
            }
        }
        if self.lower > self.upper {
            return bad("lower", "must not exceed upper");
        }
        if let Some(i) = self.replicates.iter().position(|x| !x.is_finite()) {
            return Err(InvalidSetting {
                field: format!("replicates[{i}]"),
                message: "must be a finite number".into(),
            });
        }
        if let Some(b) = replicates {
            if self.replicates.len() != b as usize {
                return Err(InvalidSetting {
                    field: "replicates".into(),
                    message: format!("must list the job's {b} replicates"),
                });
            }
        }
        Ok(())
    }
}

/// How the chosen policy is picked among the kept candidates' stage-2 scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SelectionRule {
    /// The best point estimate (the default).
    #[default]
    Argmax,
    /// The best lower end of the interval: the candidate that is good with most confidence.
    LowerBound,
    /// The highest P(best) over the paired replicates.
    PBest,
}

/// Which candidates the two-stage gate keeps for stage 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum GateRule {
    /// The α best by stage-1 score (the default).
    #[default]
    TopAlpha,
    /// Every candidate whose stage-1 upper bound reaches the α-th best stage-1 lower bound:
    /// as many as stage 1 cannot tell apart from its α best, so α adapts to how sure it is.
    Overlap,
}

/// Where a candidate stands across the paired replicates of one estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CandidateRanking {
    /// Share of replicates in which it scores best (among the candidates ranked together).
    pub p_best: f64,
    /// Best rank of its rank interval (1 = best).
    pub rank_lower: u32,
    /// Worst rank of its rank interval.
    pub rank_upper: u32,
    /// Which replicates ranked it: the estimator's own bootstrap (`episode_bootstrap`,
    /// `initial_state_bootstrap`) or, for FQE with `uncertainty.fqe_refits`, its refits
    /// (`refit_bootstrap`).
    pub method: UncertaintyMethod,
    /// How many paired replicates ranked it (the study's `replicates`, or `fqe_refits`).
    pub replicates: u32,
    /// How many candidates were ranked together (P(best) sums to 1 over them).
    pub among: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_default_and_validate_naming_the_field() {
        let s: UncertaintySettings = serde_json::from_str("{}").unwrap();
        assert_eq!(s, UncertaintySettings::default());
        assert_eq!((s.replicates, s.level, s.tau), (200, 0.9, 0.01));
        assert_eq!(s.fqe_refits, 0);
        for ok in [0, 10, 1000] {
            let s = UncertaintySettings {
                fqe_refits: ok,
                ..UncertaintySettings::default()
            };
            assert!(s.validate().is_ok(), "{ok}");
        }
        assert!(s.validate().is_ok());
        // A misspelt setting is refused rather than silently defaulted.
        assert!(serde_json::from_str::<UncertaintySettings>(r#"{"levl":0.5}"#).is_err());
        for (json, field) in [
            (r#"{"level":1.0}"#, "level"),
            (r#"{"level":0}"#, "level"),
            (r#"{"replicates":9}"#, "replicates"),
            (r#"{"replicates":1000000}"#, "replicates"),
            (r#"{"tau":-0.1}"#, "tau"),
            (r#"{"tau":1.5}"#, "tau"),
            (r#"{"fqe_refits":9}"#, "fqe_refits"),
            (r#"{"fqe_refits":1001}"#, "fqe_refits"),
        ] {
            let s: UncertaintySettings = serde_json::from_str(json).unwrap();
            assert_eq!(s.validate().unwrap_err().field, field, "{json}");
        }
    }

    #[test]
    fn uncertainty_round_trips_and_reports_omit_replicates() {
        let u = ScoreUncertainty {
            method: UncertaintyMethod::EpisodeBootstrap,
            level: 0.9,
            lower: 0.1,
            upper: 0.3,
            se: 0.05,
            replicates: vec![],
            diagnostics: None,
        };
        let v = serde_json::to_value(&u).unwrap();
        assert_eq!(v["method"], "episode_bootstrap");
        assert!(v.get("replicates").is_none() && v.get("diagnostics").is_none());
        let back: ScoreUncertainty = serde_json::from_value(v).unwrap();
        assert_eq!(back, u);
        assert!(u.validate(Some(3)).is_err());
        assert!(u.validate(None).is_ok());
    }
}
