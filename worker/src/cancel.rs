//! A cooperative cancellation flag shared by the async side and a kernel thread.
//!
//! A blocking thread cannot be killed safely, so cancellation is cooperative: the heartbeat
//! task sets the flag when the coordinator reports the job cancelled (or its lease lost, or the
//! worker is shutting down), and the job code checks it between units of work (an FQI
//! iteration, a candidate, a batch of episodes) and every neural network fit checks it once
//! per minibatch; either returns [`crate::JobError::Cancelled`].

use ope::nn::CancelToken;

/// Cheap to clone; every clone observes the same flag. It wraps the kernels' own
/// [`CancelToken`], so a long network fit sees the request at its next minibatch rather than
/// at the end of a phase.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(CancelToken);

impl CancelFlag {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the job to stop at its next check.
    pub fn cancel(&self) {
        self.0.cancel();
    }

    /// True once [`CancelFlag::cancel`] was called on any clone.
    pub fn is_cancelled(&self) -> bool {
        self.0.is_cancelled()
    }

    /// The token to put in a kernel's fit settings (`ope::nn::FitConfig::cancel`).
    pub fn token(&self) -> CancelToken {
        self.0.clone()
    }

    /// `Err(Cancelled)` once cancelled: the one-liner for a check point in job code.
    pub fn check(&self) -> Result<(), crate::JobError> {
        if self.is_cancelled() {
            Err(crate::JobError::Cancelled)
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_across_threads() {
        let flag = CancelFlag::new();
        assert!(flag.check().is_ok());
        let other = flag.clone();
        std::thread::spawn(move || other.cancel()).join().unwrap();
        assert!(flag.is_cancelled());
        assert!(matches!(flag.check(), Err(crate::JobError::Cancelled)));
    }
}
