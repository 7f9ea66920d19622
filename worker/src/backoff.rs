//! Exponential backoff with jitter for talking to the coordinator.
//!
//! A worker that loses the coordinator (restart, network cut) must neither hammer it when it
//! comes back nor give up on a computed result. Delays double from `base` up to `max`, each
//! multiplied by a factor drawn uniformly from `[1 − jitter, 1 + jitter]` so that a fleet of
//! workers that lost the coordinator together does not return in lock-step. The jitter comes
//! from a seeded generator: the same seed gives the same delays, which keeps tests exact.

use std::time::Duration;

/// The parameters of a backoff schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackoffPolicy {
    /// Delay before the first retry (before jitter).
    pub base: Duration,
    /// Upper bound of any delay, jitter included.
    pub max: Duration,
    /// Relative jitter in `[0, 1)`.
    pub jitter: f64,
}

impl Default for BackoffPolicy {
    /// 100 ms doubling to 10 s with ±20 % jitter: quick to recover from a blip, gentle on a
    /// coordinator that is restarting.
    fn default() -> Self {
        Self {
            base: Duration::from_millis(100),
            max: Duration::from_secs(10),
            jitter: 0.2,
        }
    }
}

/// One running backoff schedule: call [`Backoff::next_delay`] after each failure and
/// [`Backoff::reset`] after a success.
#[derive(Debug, Clone)]
pub struct Backoff {
    policy: BackoffPolicy,
    failures: u32,
    rng: u64,
}

impl Backoff {
    /// A fresh schedule; `seed` drives the jitter.
    pub fn new(policy: BackoffPolicy, seed: u64) -> Self {
        Self {
            policy,
            failures: 0,
            rng: seed,
        }
    }

    /// The delay to wait after one more consecutive failure.
    pub fn next_delay(&mut self) -> Duration {
        let exponent = self.failures.min(30);
        self.failures = self.failures.saturating_add(1);
        let nominal = self.policy.base.as_secs_f64() * 2f64.powi(exponent as i32);
        let jitter = self.policy.jitter.clamp(0.0, 0.999);
        let factor = 1.0 - jitter + 2.0 * jitter * self.uniform();
        let secs = (nominal * factor).min(self.policy.max.as_secs_f64());
        Duration::from_secs_f64(secs.max(0.0))
    }

    /// Forgets past failures after a success.
    pub fn reset(&mut self) {
        self.failures = 0;
    }

    /// Consecutive failures since the last reset.
    pub fn failures(&self) -> u32 {
        self.failures
    }

    /// SplitMix64 mapped to `[0, 1)`: tiny, seedable, good enough for jitter.
    fn uniform(&mut self) -> f64 {
        self.rng = self.rng.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.rng;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_within_jitter_bounds_and_respect_the_cap() {
        let policy = BackoffPolicy {
            base: Duration::from_millis(100),
            max: Duration::from_secs(5),
            jitter: 0.25,
        };
        for seed in 0..50 {
            let mut backoff = Backoff::new(policy, seed);
            for k in 0..12 {
                let d = backoff.next_delay().as_secs_f64();
                let nominal = 0.1 * 2f64.powi(k);
                let lo = (nominal * 0.75).min(5.0);
                let hi = (nominal * 1.25).min(5.0);
                assert!(
                    d >= lo - 1e-9 && d <= hi + 1e-9,
                    "seed {seed} k {k}: {d} ∉ [{lo}, {hi}]"
                );
            }
        }
    }

    #[test]
    fn same_seed_same_delays_and_reset_starts_over() {
        let mut a = Backoff::new(BackoffPolicy::default(), 7);
        let mut b = Backoff::new(BackoffPolicy::default(), 7);
        let da: Vec<_> = (0..6).map(|_| a.next_delay()).collect();
        let db: Vec<_> = (0..6).map(|_| b.next_delay()).collect();
        assert_eq!(da, db);
        assert_eq!(a.failures(), 6);
        a.reset();
        assert_eq!(a.failures(), 0);
        assert!(a.next_delay() <= Duration::from_millis(120));
        // Different seeds give different jitter.
        let mut c = Backoff::new(BackoffPolicy::default(), 8);
        assert_ne!(c.next_delay(), da[0]);
    }
}
