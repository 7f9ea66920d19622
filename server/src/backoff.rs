//! Retry delays: exponential with seeded jitter (see [`crate::config::Backoff`]).

use crate::config::Backoff;

/// A 64-bit mix (SplitMix64's finalizer): turns (seed, job, attempt) into an even draw without
/// carrying RNG state across requests or restarts.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The delay before the job may run again after its `failed_attempt`-th attempt failed
/// (`failed_attempt ≥ 1`).
pub fn retry_delay_ms(b: &Backoff, job_id: i64, failed_attempt: u32) -> i64 {
    let exp = failed_attempt.saturating_sub(1).min(40) as i32;
    let nominal = (b.base_ms.max(0) as f64) * 2f64.powi(exp);
    let draw = mix(b.seed ^ mix(job_id as u64) ^ (failed_attempt as u64).rotate_left(32));
    let u = (draw >> 11) as f64 / (1u64 << 53) as f64; // uniform in [0, 1)
    let factor = 1.0 + b.jitter * (2.0 * u - 1.0);
    let delay = (nominal * factor).min(b.max_ms as f64);
    delay.max(0.0).round() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_stay_within_the_jittered_exponential_bounds() {
        let b = Backoff {
            base_ms: 500,
            max_ms: 60_000,
            jitter: 0.3,
            seed: 7,
        };
        for job in 1..200i64 {
            for k in 1..12u32 {
                let d = retry_delay_ms(&b, job, k) as f64;
                let nominal = 500.0 * 2f64.powi(k as i32 - 1);
                let lo = (nominal * 0.7).min(60_000.0);
                let hi = (nominal * 1.3).min(60_000.0);
                assert!(d >= lo.floor() && d <= hi.ceil(), "job {job} k {k}: {d}");
            }
        }
    }

    #[test]
    fn jitter_is_seeded_and_actually_spreads() {
        let b = Backoff::default();
        let a: Vec<i64> = (0..50).map(|j| retry_delay_ms(&b, j, 1)).collect();
        let again: Vec<i64> = (0..50).map(|j| retry_delay_ms(&b, j, 1)).collect();
        assert_eq!(a, again);
        let distinct: std::collections::BTreeSet<_> = a.iter().collect();
        assert!(distinct.len() > 40, "jitter should spread delays");
        let other = Backoff { seed: 1, ..b };
        let c: Vec<i64> = (0..50).map(|j| retry_delay_ms(&other, j, 1)).collect();
        assert_ne!(a, c);
    }
}
