//! The worker's circuit breaker: a worker whose own machine is failing stops claiming.
//!
//! A job that fails because of the worker's machine (its cache directory read-only or full,
//! results that cannot be made durable) is retried by the coordinator, and the first worker to
//! ask for work gets the retry: that is usually the broken worker itself, which fails it again
//! within milliseconds. Left alone, one broken worker burns every attempt of every job and
//! fails whole studies while healthy workers sit idle.
//!
//! So infrastructure failures are counted apart from job failures. After `threshold` of them
//! in a row (a job that completes resets the count) the breaker opens: the claim loop stops
//! claiming, says why in its log and metrics, and probes the machine (writes, reads and removes
//! a file through the same paths a result takes) on a backoff schedule; the first probe that
//! succeeds closes the breaker and claiming resumes. Jobs already running are not touched.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::backoff::BackoffPolicy;

/// When the breaker opens and how often it probes while open.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BreakerPolicy {
    /// Consecutive infrastructure failures that open the breaker (at least 1).
    pub threshold: u32,
    /// Delays between probes while open.
    pub probe: BackoffPolicy,
}

impl Default for BreakerPolicy {
    /// Three failures in a row; probes from 1 s doubling to 60 s. One failure can be a blip
    /// (a full disk freed a moment later); three in a row is this machine.
    fn default() -> Self {
        Self {
            threshold: 3,
            probe: BackoffPolicy {
                base: Duration::from_secs(1),
                max: Duration::from_secs(60),
                jitter: 0.2,
            },
        }
    }
}

/// What the breaker says about claiming.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BreakerState {
    /// Claiming; `consecutive` infrastructure failures since the last success.
    Closed {
        /// Failures in a row so far.
        consecutive: u32,
    },
    /// Not claiming until a probe succeeds.
    Open {
        /// The last failure that kept it open.
        reason: String,
        /// When it opened.
        since: Instant,
    },
}

/// The breaker, shared by the claim loop and every job task.
#[derive(Debug)]
pub struct CircuitBreaker {
    threshold: u32,
    state: Mutex<BreakerState>,
}

impl CircuitBreaker {
    /// A closed breaker.
    pub fn new(policy: BreakerPolicy) -> Self {
        Self {
            threshold: policy.threshold.max(1),
            state: Mutex::new(BreakerState::Closed { consecutive: 0 }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BreakerState> {
        // The state is a plain value: a panic elsewhere cannot leave it half-written.
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// A job's work reached the coordinator: the machine works.
    pub fn record_success(&self) {
        let mut state = self.lock();
        if let BreakerState::Closed { consecutive } = &mut *state {
            *consecutive = 0;
        }
    }

    /// The machine failed a job (or a step of one); returns true when this failure opened
    /// the breaker.
    pub fn record_failure(&self, reason: &str) -> bool {
        let mut state = self.lock();
        match &mut *state {
            BreakerState::Closed { consecutive } => {
                *consecutive += 1;
                if *consecutive >= self.threshold {
                    *state = BreakerState::Open {
                        reason: reason.to_owned(),
                        since: Instant::now(),
                    };
                    true
                } else {
                    false
                }
            }
            BreakerState::Open { reason: last, .. } => {
                reason.clone_into(last);
                false
            }
        }
    }

    /// A probe succeeded: claim again.
    pub fn close(&self) {
        *self.lock() = BreakerState::Closed { consecutive: 0 };
    }

    /// The current state.
    pub fn state(&self) -> BreakerState {
        self.lock().clone()
    }

    /// Why claiming is paused, if it is.
    pub fn open_reason(&self) -> Option<String> {
        match &*self.lock() {
            BreakerState::Open { reason, .. } => Some(reason.clone()),
            BreakerState::Closed { .. } => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn breaker(threshold: u32) -> CircuitBreaker {
        CircuitBreaker::new(BreakerPolicy {
            threshold,
            ..BreakerPolicy::default()
        })
    }

    #[test]
    fn opens_after_threshold_consecutive_failures_only() {
        let b = breaker(3);
        assert!(!b.record_failure("disk full"));
        assert!(!b.record_failure("disk full"));
        assert_eq!(b.open_reason(), None);
        assert!(b.record_failure("read-only file system"));
        assert_eq!(b.open_reason().as_deref(), Some("read-only file system"));
        // Further failures while open do not "open" it again, but keep the latest reason.
        assert!(!b.record_failure("still read-only"));
        assert_eq!(b.open_reason().as_deref(), Some("still read-only"));
    }

    #[test]
    fn a_success_resets_the_count() {
        let b = breaker(2);
        assert!(!b.record_failure("x"));
        b.record_success();
        assert!(!b.record_failure("x"));
        assert_eq!(b.state(), BreakerState::Closed { consecutive: 1 });
        assert!(b.record_failure("x"));
    }

    #[test]
    fn a_success_does_not_close_an_open_breaker_only_a_probe_does() {
        let b = breaker(1);
        assert!(b.record_failure("enospc"));
        // A result of a job claimed before the breaker opened can still arrive.
        b.record_success();
        assert!(b.open_reason().is_some());
        b.close();
        assert_eq!(b.state(), BreakerState::Closed { consecutive: 0 });
    }

    #[test]
    fn a_zero_threshold_means_one() {
        let b = breaker(0);
        assert!(b.record_failure("x"));
    }
}
