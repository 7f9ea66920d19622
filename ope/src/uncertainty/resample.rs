//! The bootstrap's resampled episode multisets, as counts.

use crate::dataset::{Dataset, Episode};
use crate::nn::rng::{derive_seed, Rng};

/// Stream label of the bootstrap (keeps it apart from every other use of a study's seed).
const BOOTSTRAP_STREAM: u64 = 0xB007_57A9;

/// `replicates` resamples with replacement of `n` episodes: replicate `b` draws `n` episode
/// indices uniformly from its own stream `derive_seed(seed', b)`, so it is the same multiset
/// whoever computes it, for any candidate and estimator (the pairing), and replicate `b` does
/// not depend on how many replicates were asked for.
///
/// Stored as counts (`replicates × n`, row-major, in f64 so that a replicate's weighted sums
/// are plain dot products).
#[derive(Debug, Clone, PartialEq)]
pub struct Resamples {
    n: usize,
    replicates: usize,
    counts: Vec<f64>,
}

impl Resamples {
    /// Draws the counts of `replicates` resamples of `n` episodes from `seed`.
    pub fn new(n: usize, replicates: usize, seed: u64) -> Self {
        let mut counts = vec![0.0; replicates * n];
        if n > 0 {
            for (b, row) in counts.chunks_exact_mut(n).enumerate() {
                fill_replicate(row, seed, b as u64);
            }
        }
        Resamples {
            n,
            replicates,
            counts,
        }
    }

    /// Episodes per resample.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Number of replicates.
    pub fn replicates(&self) -> usize {
        self.replicates
    }

    /// How often each episode appears in replicate `b` (`n` counts summing to `n`).
    pub fn counts(&self, b: usize) -> &[f64] {
        &self.counts[b * self.n..(b + 1) * self.n]
    }

    /// The counts of replicate `b` alone, the same as row `b` of [`Resamples::new`] with any
    /// number of replicates above `b`: what one job that refits on one resample draws.
    pub fn replicate(n: usize, seed: u64, b: u64) -> Vec<f64> {
        let mut row = vec![0.0; n];
        if n > 0 {
            fill_replicate(&mut row, seed, b);
        }
        row
    }

    /// Every replicate's counts, in order.
    pub fn rows(&self) -> impl Iterator<Item = &[f64]> {
        self.counts
            .chunks_exact(self.n.max(1))
            .take(self.replicates)
    }
}

/// Draws replicate `b`'s counts into `row` (zeroed, length `n > 0`).
fn fill_replicate(row: &mut [f64], seed: u64, b: u64) {
    let n = row.len();
    let mut rng = Rng::new(derive_seed(derive_seed(seed, BOOTSTRAP_STREAM), b));
    for _ in 0..n {
        row[rng.below(n)] += 1.0;
    }
}

/// The episode indices of a resample given by its counts: episode `j` listed `counts[j]` times,
/// in episode order. Refitting an estimator on a resample fits it on these episodes, each copy
/// a new episode.
pub fn resample_indices(counts: &[f64]) -> Vec<usize> {
    counts
        .iter()
        .enumerate()
        .flat_map(|(j, &c)| std::iter::repeat_n(j, c.max(0.0) as usize))
        .collect()
}

/// A dataset of the episodes of one resample ([`resample_indices`]): the copies of an episode
/// become distinct episodes, numbered `0..` in their new order (episode ids must be unique).
/// FQE refitted on it is one replicate of the refit bootstrap, in the service and in the
/// calibration experiments alike.
pub fn resample_dataset(dataset: &Dataset, counts: &[f64]) -> Dataset {
    let episodes = resample_indices(counts)
        .into_iter()
        .filter_map(|j| dataset.episodes.get(j))
        .enumerate()
        .map(|(i, ep)| Episode {
            id: i as u64,
            ..ep.clone()
        })
        .collect();
    Dataset {
        episodes,
        ..dataset.clone_header()
    }
}

/// `Σ a_i b_i` with eight independent accumulators (so that the compiler vectorises it); the
/// order of the additions is fixed, so the result is deterministic.
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}
