//! A dataset's statistics for people: episode lengths, action frequencies and rewards,
//! computed from the validated dataset (the stored canonical bytes). Datasets never change, so
//! [`StatsCache`] keeps the last few computed.

use std::sync::{Arc, Mutex};

use opesel_protocol::views::{DatasetStats, HistogramBin, RewardSummary};
use opesel_protocol::ArtifactHash;

/// Most distinct lengths shown one bin per length; wider ranges get [`WIDE_BINS`] bins.
const MAX_UNIT_BINS: u64 = 40;
const WIDE_BINS: u64 = 20;

/// The statistics of a dataset.
pub fn dataset_stats(d: &ope::dataset::Dataset) -> DatasetStats {
    let lengths: Vec<u64> = d.episodes.iter().map(|e| e.steps.len() as u64).collect();
    let mut action_counts = vec![0u64; d.n_actions];
    let mut step_rewards = Summary::default();
    let mut returns = Summary::default();
    let mut terminated = 0;
    for e in &d.episodes {
        if e.end == ope::dataset::EpisodeEnd::Terminated {
            terminated += 1;
        }
        let mut ret = 0.0;
        for s in &e.steps {
            if let Some(slot) = s.action.and_then(|a| action_counts.get_mut(a as usize)) {
                *slot += 1;
            }
            step_rewards.add(s.reward);
            ret += s.reward;
        }
        returns.add(ret);
    }
    let steps: u64 = lengths.iter().sum();
    DatasetStats {
        episodes: lengths.len() as u64,
        steps,
        terminated,
        min_length: lengths.iter().copied().min().unwrap_or(0),
        max_length: lengths.iter().copied().max().unwrap_or(0),
        mean_length: if lengths.is_empty() {
            0.0
        } else {
            steps as f64 / lengths.len() as f64
        },
        length_histogram: histogram(&lengths),
        action_counts,
        step_reward: step_rewards.finish(),
        episode_return: returns.finish(),
    }
}

/// One bin per value when the values span at most [`MAX_UNIT_BINS`], else [`WIDE_BINS`]
/// equal-width integer bins; every bin between the smallest and largest value is present.
pub fn histogram(values: &[u64]) -> Vec<HistogramBin> {
    let (Some(&lo), Some(&hi)) = (values.iter().min(), values.iter().max()) else {
        return Vec::new();
    };
    let span = hi - lo + 1;
    let width = if span <= MAX_UNIT_BINS {
        1
    } else {
        span.div_ceil(WIDE_BINS)
    };
    let n = span.div_ceil(width);
    let mut bins: Vec<HistogramBin> = (0..n)
        .map(|i| HistogramBin {
            lo: lo + i * width,
            hi: (lo + (i + 1) * width - 1).min(hi),
            count: 0,
        })
        .collect();
    for &v in values {
        bins[((v - lo) / width) as usize].count += 1;
    }
    bins
}

#[derive(Default)]
struct Summary {
    count: u64,
    sum: f64,
    min: f64,
    max: f64,
    positive: u64,
    negative: u64,
}

impl Summary {
    fn add(&mut self, v: f64) {
        if self.count == 0 {
            self.min = v;
            self.max = v;
        }
        self.count += 1;
        self.sum += v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        self.positive += u64::from(v > 0.0);
        self.negative += u64::from(v < 0.0);
    }

    fn finish(self) -> RewardSummary {
        RewardSummary {
            count: self.count,
            mean: if self.count == 0 {
                0.0
            } else {
                self.sum / self.count as f64
            },
            min: self.min,
            max: self.max,
            positive: self.positive,
            negative: self.negative,
        }
    }
}

/// The statistics of the last few datasets asked for (each is a parse of the whole dataset).
#[derive(Default)]
pub struct StatsCache {
    entries: Mutex<Vec<(ArtifactHash, Arc<DatasetStats>)>>,
}

/// How many datasets' statistics are kept.
const CACHED: usize = 8;

impl StatsCache {
    /// The cached statistics of `id`, if computed recently.
    pub fn get(&self, id: &ArtifactHash) -> Option<Arc<DatasetStats>> {
        let entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        entries
            .iter()
            .find(|(k, _)| k == id)
            .map(|(_, v)| v.clone())
    }

    /// Remembers `stats` for `id`, forgetting the oldest entry when full.
    pub fn put(&self, id: ArtifactHash, stats: Arc<DatasetStats>) {
        let mut entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        entries.retain(|(k, _)| *k != id);
        if entries.len() >= CACHED {
            entries.remove(0);
        }
        entries.push((id, stats));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope::dataset::{Dataset, Episode, EpisodeEnd, Step};

    fn step(action: Option<u32>, reward: f64) -> Step {
        Step {
            features: vec![0.0],
            state: None,
            action,
            reward,
            propensity: None,
        }
    }

    #[test]
    fn counts_lengths_actions_and_rewards() {
        let d = Dataset {
            schema_version: 1,
            feature_dim: 1,
            n_actions: 3,
            gamma: 0.9,
            n_states: None,
            feature_names: vec![],
            episodes: vec![
                Episode {
                    id: 0,
                    end: EpisodeEnd::Terminated,
                    steps: vec![step(Some(0), 0.0), step(Some(2), 0.0), step(None, 1.0)],
                },
                Episode {
                    id: 1,
                    end: EpisodeEnd::Truncated,
                    steps: vec![step(Some(2), -1.0)],
                },
            ],
        };
        let s = dataset_stats(&d);
        assert_eq!((s.episodes, s.steps, s.terminated), (2, 4, 1));
        assert_eq!((s.min_length, s.max_length, s.mean_length), (1, 3, 2.0));
        assert_eq!(s.action_counts, [1, 0, 2], "the exit step has no action");
        let counts: Vec<(u64, u64)> = s.length_histogram.iter().map(|b| (b.lo, b.count)).collect();
        assert_eq!(counts, [(1, 1), (2, 0), (3, 1)]);
        assert_eq!(s.step_reward.count, 4);
        assert_eq!((s.step_reward.min, s.step_reward.max), (-1.0, 1.0));
        assert_eq!((s.step_reward.positive, s.step_reward.negative), (1, 1));
        assert_eq!(s.episode_return.mean, 0.0);
        assert_eq!((s.episode_return.min, s.episode_return.max), (-1.0, 1.0));
    }

    #[test]
    fn wide_ranges_get_twenty_bins_that_hold_every_value() {
        let values: Vec<u64> = (5..=104).collect();
        let bins = histogram(&values);
        assert_eq!(bins.len(), 20);
        assert_eq!((bins[0].lo, bins[0].hi), (5, 9));
        assert_eq!(bins.last().map(|b| b.hi), Some(104));
        assert!(bins.iter().all(|b| b.count == 5));
        assert!(histogram(&[]).is_empty());
    }

    #[test]
    fn the_cache_keeps_the_newest_entries() {
        let cache = StatsCache::default();
        let d = Dataset {
            schema_version: 1,
            feature_dim: 1,
            n_actions: 1,
            gamma: 0.9,
            n_states: None,
            feature_names: vec![],
            episodes: vec![],
        };
        let stats = Arc::new(dataset_stats(&d));
        let id = |i: usize| ArtifactHash::parse(&format!("{i:064x}")).unwrap();
        for i in 0..=CACHED {
            cache.put(id(i), stats.clone());
        }
        assert!(cache.get(&id(0)).is_none(), "the oldest was dropped");
        assert!(cache.get(&id(CACHED)).is_some());
    }
}
