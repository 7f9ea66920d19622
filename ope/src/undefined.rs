//! Estimates that cannot be computed, and why.
//!
//! An estimator can fail to produce a number for a candidate without anything being wrong
//! with its inputs: WIS has nothing to average when no validation episode has a non-zero
//! importance weight (the candidate takes, somewhere in every episode, an action the
//! behaviour policy never took), WDR divides by a zero mean weight, and a fitted estimator
//! (FQE, AM rollouts) can diverge to a non-finite value. [`Undefined`] names the reason so
//! that a caller can leave the candidate out of a selection and say why, instead of failing
//! or ranking it by a made-up number.
//!
//! The estimators keep their own conventions for such a case (the reference study's WIS
//! scores it 0, the tabular experiment leaves it out): [`Estimate`] is the typed outcome a
//! caller asks for on top of them, so reproductions of the study keep their numbers.

/// Why an estimate cannot be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Undefined {
    /// Every validation episode has importance weight zero under the candidate: the data hold
    /// no episode the candidate could have produced.
    #[error(
        "{estimator} has no support: every one of the {episodes} validation episodes has \
         importance weight 0 under the candidate (it takes an action the behaviour policy \
         never took)"
    )]
    NoSupport {
        /// The estimator (`WIS`, `WDR-FQE`).
        estimator: &'static str,
        /// Validation episodes.
        episodes: usize,
    },
    /// The estimator computed a NaN or infinite value (e.g. FQE or AM diverged).
    #[error("{estimator} is not finite ({value}){}", detail_suffix(.detail))]
    NonFinite {
        /// The estimator.
        estimator: &'static str,
        /// The value as text (`NaN`, `inf`, `-inf`).
        value: String,
        /// What diverged, when known.
        detail: Option<String>,
    },
}

fn detail_suffix(detail: &Option<String>) -> String {
    detail
        .as_deref()
        .map(|d| format!(": {d}"))
        .unwrap_or_default()
}

impl Undefined {
    /// A non-finite value of `estimator`.
    pub fn non_finite(estimator: &'static str, value: f64, detail: Option<String>) -> Self {
        Undefined::NonFinite {
            estimator,
            value: value.to_string(),
            detail,
        }
    }
}

/// An estimate, or why there is none.
pub type Estimate = Result<f64, Undefined>;

/// `value` when finite, else [`Undefined::NonFinite`].
pub fn finite(estimator: &'static str, value: f64, detail: Option<&str>) -> Estimate {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(Undefined::non_finite(
            estimator,
            value,
            detail.map(str::to_owned),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasons_name_the_estimator_and_the_cause() {
        let u = Undefined::NoSupport {
            estimator: "WIS",
            episodes: 12,
        };
        assert_eq!(
            u.to_string(),
            "WIS has no support: every one of the 12 validation episodes has importance \
             weight 0 under the candidate (it takes an action the behaviour policy never took)"
        );
        assert_eq!(finite("FQE", 1.5, None), Ok(1.5));
        let e = finite("FQE", f64::NAN, Some("Q-network diverged")).unwrap_err();
        assert_eq!(e.to_string(), "FQE is not finite (NaN): Q-network diverged");
        let e = finite("AM", f64::INFINITY, None).unwrap_err();
        assert_eq!(e.to_string(), "AM is not finite (inf)");
    }
}
