//! When each worker last claimed: an idle worker long-polls for jobs and holds no lease, so
//! only its claims say it is alive. Kept in memory (a restart forgets idle workers until they
//! claim again) and bounded.

use std::collections::HashMap;
use std::sync::Mutex;

/// Most workers remembered; beyond it the longest-unseen are forgotten.
const MAX_WORKERS: usize = 1024;

/// The last claim time of each worker.
#[derive(Default)]
pub struct Sightings {
    last_claim: Mutex<HashMap<String, i64>>,
}

impl Sightings {
    /// Records a claim by `worker` at `now` (Unix ms).
    pub fn saw(&self, worker: &str, now: i64) {
        let mut m = self.last_claim.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(t) = m.get_mut(worker) {
            *t = (*t).max(now);
            return;
        }
        if m.len() >= MAX_WORKERS {
            if let Some(oldest) = m.iter().min_by_key(|(_, t)| **t).map(|(w, _)| w.clone()) {
                m.remove(&oldest);
            }
        }
        m.insert(worker.to_owned(), now);
    }

    /// Workers that claimed at or after `since`, with their last claim time.
    pub fn since(&self, since: i64) -> Vec<(String, i64)> {
        let m = self.last_claim.lock().unwrap_or_else(|p| p.into_inner());
        m.iter()
            .filter(|(_, t)| **t >= since)
            .map(|(w, t)| (w.clone(), *t))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_latest_claim_and_forgets_the_oldest_worker_when_full() {
        let s = Sightings::default();
        s.saw("a", 10);
        s.saw("a", 5);
        assert_eq!(s.since(0), [("a".to_owned(), 10)]);
        assert!(s.since(11).is_empty());
        for i in 0..MAX_WORKERS {
            s.saw(&format!("w{i}"), 100 + i as i64);
        }
        let seen = s.since(0);
        assert_eq!(seen.len(), MAX_WORKERS);
        assert!(
            !seen.iter().any(|(w, _)| w == "a"),
            "a was the longest unseen"
        );
    }
}
