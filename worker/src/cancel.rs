//! A cooperative cancellation flag shared by the async side and a kernel thread.
//!
//! A blocking thread cannot be killed safely, so cancellation is cooperative: the heartbeat
//! task sets the flag when the coordinator reports the job cancelled (or its lease lost, or the
//! worker is shutting down), and the job code checks it between units of work (an FQI
//! iteration, a candidate, a batch of episodes) and returns [`crate::JobError::Cancelled`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Cheap to clone; every clone observes the same flag.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the job to stop at its next check.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Release);
    }

    /// True once [`CancelFlag::cancel`] was called on any clone.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Acquire)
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
