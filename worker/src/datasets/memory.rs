//! The in-memory tier of the dataset cache: parsed datasets kept for the next job, least
//! recently used evicted first, bounded by an estimate of their bytes.
//!
//! A worker holds a handful of datasets at most, so a linear scan for the oldest entry is
//! simpler than a linked list and costs nothing. The bound counts the datasets held here only:
//! a dataset evicted while a running job still uses it lives until that job ends.

use std::collections::HashMap;
use std::sync::Arc;

use ope::dataset::{Dataset, Episode, Step};
use opesel_protocol::ArtifactHash;

/// Estimated heap and inline bytes of a parsed dataset (vectors at their capacity, plus a
/// small allocator overhead per allocation).
pub fn dataset_bytes(d: &Dataset) -> u64 {
    const ALLOC: usize = 16;
    let names: usize = d.feature_names.iter().map(|n| n.capacity() + ALLOC).sum();
    let episodes: usize = d
        .episodes
        .iter()
        .map(|e| {
            let steps: usize = e
                .steps
                .iter()
                .map(|s| s.features.capacity() * 4 + ALLOC)
                .sum();
            e.steps.capacity() * std::mem::size_of::<Step>() + ALLOC + steps
        })
        .sum();
    (std::mem::size_of::<Dataset>()
        + names
        + d.episodes.capacity() * std::mem::size_of::<Episode>()
        + episodes) as u64
}

struct Entry {
    dataset: Arc<Dataset>,
    bytes: u64,
    last_used: u64,
}

/// Parsed datasets by artifact hash, at most `budget` estimated bytes in all.
pub struct MemoryTier {
    budget: u64,
    used: u64,
    clock: u64,
    entries: HashMap<ArtifactHash, Entry>,
}

impl MemoryTier {
    /// An empty tier holding at most `budget` bytes (0 keeps nothing).
    pub fn new(budget: u64) -> Self {
        Self {
            budget,
            used: 0,
            clock: 0,
            entries: HashMap::new(),
        }
    }

    /// The dataset of `hash`, marked as just used.
    pub fn get(&mut self, hash: &ArtifactHash) -> Option<Arc<Dataset>> {
        self.clock += 1;
        let entry = self.entries.get_mut(hash)?;
        entry.last_used = self.clock;
        Some(Arc::clone(&entry.dataset))
    }

    /// Keeps `dataset` under `hash`, evicting the least recently used entries to make room;
    /// a dataset larger than the whole budget is not kept. Returns whether it was kept.
    pub fn insert(&mut self, hash: ArtifactHash, dataset: Arc<Dataset>) -> bool {
        let bytes = dataset_bytes(&dataset);
        if let Some(old) = self.entries.remove(&hash) {
            self.used -= old.bytes;
        }
        if bytes > self.budget {
            return false;
        }
        while self.used + bytes > self.budget {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, e)| e.last_used)
                .map(|(h, _)| h.clone());
            match oldest.and_then(|h| self.entries.remove(&h)) {
                Some(evicted) => self.used -= evicted.bytes,
                None => break,
            }
        }
        self.clock += 1;
        self.used += bytes;
        self.entries.insert(
            hash,
            Entry {
                dataset,
                bytes,
                last_used: self.clock,
            },
        );
        true
    }

    /// Estimated bytes held.
    pub fn used(&self) -> u64 {
        self.used
    }

    /// Number of datasets held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when nothing is held.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::artifact_hash;
    use ope::dataset::EpisodeEnd;

    fn dataset(steps: usize) -> Arc<Dataset> {
        Arc::new(Dataset {
            schema_version: ope::dataset::SCHEMA_VERSION,
            feature_dim: 4,
            n_actions: 2,
            gamma: 0.9,
            n_states: None,
            feature_names: Vec::new(),
            episodes: vec![Episode {
                id: 0,
                end: EpisodeEnd::Truncated,
                steps: (0..steps)
                    .map(|_| Step {
                        features: vec![0.0; 4],
                        state: None,
                        action: Some(1),
                        reward: 0.0,
                        propensity: None,
                    })
                    .collect(),
            }],
        })
    }

    #[test]
    fn least_recently_used_goes_first_and_the_budget_holds() {
        let (a, b, c) = (dataset(100), dataset(100), dataset(100));
        let size = dataset_bytes(&a);
        let (ha, hb, hc) = (
            artifact_hash(b"a"),
            artifact_hash(b"b"),
            artifact_hash(b"c"),
        );
        let mut tier = MemoryTier::new(2 * size + size / 2);
        assert!(tier.insert(ha.clone(), a));
        assert!(tier.insert(hb.clone(), b));
        // `a` used after `b`: `b` is the least recently used when `c` needs room.
        assert!(tier.get(&ha).is_some());
        assert!(tier.insert(hc.clone(), c));
        assert!(tier.get(&hb).is_none());
        assert!(tier.get(&ha).is_some() && tier.get(&hc).is_some());
        assert_eq!((tier.len(), tier.used()), (2, 2 * size));
    }

    #[test]
    fn a_dataset_over_the_budget_is_not_kept_and_evicts_nothing() {
        let small = dataset(10);
        let mut tier = MemoryTier::new(dataset_bytes(&small) * 2);
        let hs = artifact_hash(b"small");
        tier.insert(hs.clone(), small);
        assert!(!tier.insert(artifact_hash(b"big"), dataset(1_000)));
        assert!(tier.get(&hs).is_some());
        assert!(!MemoryTier::new(0).insert(hs, dataset(1)));
    }

    #[test]
    fn the_estimate_grows_with_the_features() {
        let d = dataset(1_000);
        // At least the feature floats and the inline steps.
        assert!(dataset_bytes(&d) >= (1_000 * (16 + std::mem::size_of::<Step>())) as u64);
    }
}
