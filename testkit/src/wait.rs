//! Bounded waiting: every wait in a test has a deadline and polls at a fixed period, so a
//! broken guarantee fails the test with what it waited for instead of hanging it.

use std::time::{Duration, Instant};

/// The period of every poll.
pub const POLL: Duration = Duration::from_millis(50);

/// Polls `condition` every [`POLL`] until it holds; panics naming `what` after `limit`.
pub async fn until(limit: Duration, what: &str, mut condition: impl FnMut() -> bool) {
    let started = Instant::now();
    while !condition() {
        assert!(
            started.elapsed() < limit,
            "timed out after {limit:?} waiting for {what}"
        );
        tokio::time::sleep(POLL).await;
    }
}
