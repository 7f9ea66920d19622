//! Across candidates, from paired replicates: how often each is the best, and the range of
//! ranks it takes.

/// P(best) of each candidate: the share of replicates in which it has the highest value (ties
/// to the lower index, as every other rule). `replicates[k]` holds candidate `k`'s paired
/// replicates; replicates beyond the shortest list are ignored. Empty input gives zeros.
// Replicate `i` is read across every candidate's list, so the index is the natural loop.
#[allow(clippy::needless_range_loop)]
pub fn p_best(replicates: &[&[f64]]) -> Vec<f64> {
    let k = replicates.len();
    let b = replicates.iter().map(|r| r.len()).min().unwrap_or(0);
    let mut wins = vec![0usize; k];
    for i in 0..b {
        let mut best = 0;
        for c in 1..k {
            if replicates[c][i].total_cmp(&replicates[best][i]).is_gt() {
                best = c;
            }
        }
        if k > 0 {
            wins[best] += 1;
        }
    }
    wins.iter()
        .map(|&w| if b > 0 { w as f64 / b as f64 } else { 0.0 })
        .collect()
}

/// The rank interval of each candidate (1 = best): the `(1 − level)/2` and `(1 + level)/2`
/// quantiles (nearest rank) of its rank across the paired replicates.
#[allow(clippy::needless_range_loop)]
pub fn rank_intervals(replicates: &[&[f64]], level: f64) -> Vec<(u32, u32)> {
    let k = replicates.len();
    let b = replicates.iter().map(|r| r.len()).min().unwrap_or(0);
    if b == 0 {
        return vec![(1, k as u32); k];
    }
    let mut ranks = vec![Vec::with_capacity(b); k];
    let mut order: Vec<usize> = (0..k).collect();
    for i in 0..b {
        order.sort_by(|&x, &y| {
            replicates[y][i]
                .total_cmp(&replicates[x][i])
                .then(x.cmp(&y))
        });
        for (pos, &c) in order.iter().enumerate() {
            ranks[c].push(pos as u32 + 1);
        }
    }
    let at = |sorted: &[u32], q: f64| {
        let i = ((b - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        sorted[i]
    };
    ranks
        .into_iter()
        .map(|mut r| {
            r.sort_unstable();
            (at(&r, (1.0 - level) / 2.0), at(&r, (1.0 + level) / 2.0))
        })
        .collect()
}
