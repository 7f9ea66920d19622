//! Metrics that compare OPE scores with true values, and the rules that turn scores into a
//! selection (argmax, two-stage, average score, average rank).
//!
//! Every function takes one value per candidate, in the candidates' canonical order, and that
//! order decides every tie.
//!
//! # Ties
//!
//! The reference study picks with `np.argmax` (first maximum) and keeps the top `n` with
//! `np.argsort(score)[-n:]`. numpy's default argsort is an unstable introsort (and on some CPUs
//! a SIMD sort), so the order it gives tied scores is unspecified and platform-dependent. We
//! therefore use one rule everywhere: **among tied scores, the candidate with the lower index
//! counts as better**. Consequences:
//! - the top-1 of [`top_n`] is the [`argmax`], so two-stage with α = 1 is the stage-1 argmax;
//! - ranks ([`ordinal_ranks`], `argsort(argsort(score))`) give the lower index the higher rank.
//!
//! This reproduces the reference exactly whenever tied candidates have equal true values, which
//! is how ties arise in practice: two FQI iterates with the same greedy policy get bitwise
//! identical scores from every estimator.
//!
//! # Errors
//!
//! Lengths must agree, inputs must be non-empty and finite (an estimator that failed produces a
//! NaN; the caller decides how to report it, the metric does not silently propagate it).

use thiserror::Error;

/// Why a metric or selection rule could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MetricError {
    /// No candidates.
    #[error("no candidates")]
    Empty,
    /// Two per-candidate series of different lengths.
    #[error("length mismatch: {left} values vs {right} values")]
    LengthMismatch {
        /// Length of the first series.
        left: usize,
        /// Length of the second series.
        right: usize,
    },
    /// A NaN or infinite value.
    #[error("non-finite value at candidate {index}")]
    NonFinite {
        /// Candidate index of the offending value.
        index: usize,
    },
    /// A rank correlation with a constant series is undefined (scipy returns NaN).
    #[error("correlation undefined: a series is constant")]
    Constant,
    /// A count parameter (`n`, `α`, …) outside its valid range.
    #[error("invalid {name} = {value}: must be in 1..={max}")]
    InvalidCount {
        /// Name of the parameter.
        name: &'static str,
        /// The value given.
        value: usize,
        /// Largest valid value.
        max: usize,
    },
}

fn check_finite(values: &[f64]) -> Result<(), MetricError> {
    if values.is_empty() {
        return Err(MetricError::Empty);
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(MetricError::NonFinite { index }),
        None => Ok(()),
    }
}

fn check_pair(left: &[f64], right: &[f64]) -> Result<(), MetricError> {
    if left.len() != right.len() {
        return Err(MetricError::LengthMismatch {
            left: left.len(),
            right: right.len(),
        });
    }
    check_finite(left)?;
    check_finite(right)
}

fn check_count(name: &'static str, value: usize, max: usize) -> Result<(), MetricError> {
    if value == 0 || value > max {
        return Err(MetricError::InvalidCount { name, value, max });
    }
    Ok(())
}

/// Candidate indices from best to worst: descending score, lower index first among ties.
fn order_best_first(scores: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // A stable sort on a descending comparison keeps tied candidates in index order.
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order
}

/// Average ranks (1-based, ties get the mean of the ranks they span), as
/// `scipy.stats.rankdata(method="average")`.
pub fn average_ranks(values: &[f64]) -> Result<Vec<f64>, MetricError> {
    check_finite(values)?;
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && values[order[end]] == values[order[start]] {
            end += 1;
        }
        // Positions start..end hold 1-based ranks start+1..=end; their mean:
        let rank = (start + 1 + end) as f64 / 2.0;
        for &i in &order[start..end] {
            ranks[i] = rank;
        }
        start = end;
    }
    Ok(ranks)
}

fn pearson(x: &[f64], y: &[f64]) -> Result<f64, MetricError> {
    let n = x.len() as f64;
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        let (da, db) = (a - mx, b - my);
        sxy += da * db;
        sxx += da * da;
        syy += db * db;
    }
    if sxx == 0.0 || syy == 0.0 {
        return Err(MetricError::Constant);
    }
    // Rounding can push |r| a hair past 1; scipy clips too.
    Ok((sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
}

/// Spearman's rank correlation ρ between true values and scores: the Pearson correlation of
/// their average ranks (`scipy.stats.spearmanr`).
pub fn spearman(true_values: &[f64], scores: &[f64]) -> Result<f64, MetricError> {
    check_pair(true_values, scores)?;
    let rx = average_ranks(true_values)?;
    let ry = average_ranks(scores)?;
    pearson(&rx, &ry)
}

/// Mean squared difference between scores and true values (how well an estimator estimates,
/// as opposed to how well it ranks).
pub fn mse(true_values: &[f64], scores: &[f64]) -> Result<f64, MetricError> {
    check_pair(true_values, scores)?;
    let sum: f64 = true_values
        .iter()
        .zip(scores)
        .map(|(t, s)| (t - s) * (t - s))
        .sum();
    Ok(sum / true_values.len() as f64)
}

/// Index of the highest score, the first one on ties (`np.argmax`).
pub fn argmax(scores: &[f64]) -> Result<usize, MetricError> {
    check_finite(scores)?;
    let mut best = 0;
    for (i, &s) in scores.iter().enumerate().skip(1) {
        if s > scores[best] {
            best = i;
        }
    }
    Ok(best)
}

/// The `n` candidates with the highest scores, best first (the set `argsort(score)[-n:]`, ties
/// broken toward the lower index; see the module docs).
pub fn top_n(scores: &[f64], n: usize) -> Result<Vec<usize>, MetricError> {
    check_finite(scores)?;
    check_count("n", n, scores.len())?;
    let mut order = order_best_first(scores);
    order.truncate(n);
    Ok(order)
}

/// Ordinal ranks `argsort(argsort(score))`: 0 for the worst candidate, K − 1 for the best, the
/// lower index ranked higher among ties.
pub fn ordinal_ranks(scores: &[f64]) -> Result<Vec<usize>, MetricError> {
    check_finite(scores)?;
    let order = order_best_first(scores);
    let k = scores.len();
    let mut ranks = vec![0; k];
    for (position, &i) in order.iter().enumerate() {
        ranks[i] = k - 1 - position;
    }
    Ok(ranks)
}

fn max_of(values: impl IntoIterator<Item = f64>) -> f64 {
    values.into_iter().fold(f64::NEG_INFINITY, f64::max)
}

/// Regret of selecting `selected`: the best true value minus the selected one's (≥ 0).
pub fn regret_of(true_values: &[f64], selected: usize) -> Result<f64, MetricError> {
    check_finite(true_values)?;
    check_count("selected + 1", selected + 1, true_values.len())?;
    Ok(max_of(true_values.iter().copied()) - true_values[selected])
}

/// Regret of the argmax of `scores`: `max_k v_k − v_{argmax(score)}`.
pub fn regret(true_values: &[f64], scores: &[f64]) -> Result<f64, MetricError> {
    check_pair(true_values, scores)?;
    regret_of(true_values, argmax(scores)?)
}

/// Regret@n: the best true value minus the best true value among the `n` top-scored candidates,
/// i.e. what an analyst loses who may try the `n` best-scored policies. For an error-like score
/// (RMS-TDE, lower is better) pass its negation.
pub fn regret_at(true_values: &[f64], scores: &[f64], n: usize) -> Result<f64, MetricError> {
    check_pair(true_values, scores)?;
    let top = top_n(scores, n)?;
    let best_kept = max_of(top.iter().map(|&i| true_values[i]));
    Ok(max_of(true_values.iter().copied()) - best_kept)
}

/// Suboptimality of the argmax of `scores`: `J* − v_{argmax(score)}`, the gap to the optimal
/// policy rather than to the best candidate.
pub fn suboptimality(j_star: f64, true_values: &[f64], scores: &[f64]) -> Result<f64, MetricError> {
    check_pair(true_values, scores)?;
    Ok(j_star - true_values[argmax(scores)?])
}

/// Two-stage selection: keep the `alpha` candidates with the highest stage-1 score (cheap, e.g.
/// WIS), then pick the highest stage-2 score (expensive, e.g. FQE) among them. Ties in stage 2
/// go to the lower candidate index. α = 1 is the stage-1 argmax, α = K the stage-2 argmax.
pub fn two_stage(stage1: &[f64], stage2: &[f64], alpha: usize) -> Result<usize, MetricError> {
    check_pair(stage1, stage2)?;
    let mut kept = top_n(stage1, alpha)?;
    kept.sort_unstable();
    let mut best = kept[0];
    for &i in &kept[1..] {
        if stage2[i] > stage2[best] {
            best = i;
        }
    }
    Ok(best)
}

/// Average-score combination: the argmax of `(a + b) / 2`.
pub fn average_score(a: &[f64], b: &[f64]) -> Result<usize, MetricError> {
    check_pair(a, b)?;
    let mean: Vec<f64> = a.iter().zip(b).map(|(x, y)| (x + y) / 2.0).collect();
    argmax(&mean)
}

/// Average-rank combination: the argmax of the sum of the two ordinal ranks (0 = worst).
pub fn average_rank(a: &[f64], b: &[f64]) -> Result<usize, MetricError> {
    check_pair(a, b)?;
    let ra = ordinal_ranks(a)?;
    let rb = ordinal_ranks(b)?;
    let sum: Vec<f64> = ra.iter().zip(&rb).map(|(x, y)| (x + y) as f64).collect();
    argmax(&sum)
}

/// Cost of two-stage(α) relative to running the stage-2 estimator on all `k` candidates, as the
/// reference's illustrative bar chart draws it: α/K, except α = 1 ("stage 1 only"), drawn as
/// 0.01 because fitting the WIS behaviour model is treated as negligible. Full FQE, WDR-FQE,
/// average score and average rank all cost 1.
pub fn two_stage_relative_cost(alpha: usize, k: usize) -> Result<f64, MetricError> {
    check_count("k", k, usize::MAX)?;
    check_count("alpha", alpha, k)?;
    Ok(if alpha == 1 {
        0.01
    } else {
        alpha as f64 / k as f64
    })
}

/// Probability that the top `a` of a uniformly random ranking of `c` candidates contains at
/// least one of the `b` truly best: `1 − (c−a)!(c−b)! / (c!(c−a−b)!)` when `a + b ≤ c`, else 1.
/// This is the theory appendix's argument for why a cheap, noisy first stage loses little.
pub fn prob_top_a_contains_top_b(c: usize, a: usize, b: usize) -> Result<f64, MetricError> {
    check_count("c", c, usize::MAX)?;
    check_count("a", a, c)?;
    check_count("b", b, c)?;
    if a + b > c {
        return Ok(1.0);
    }
    // (c−a)!/(c−a−b)! · (c−b)!/c! = Π_{i<b} (c−a−i)/(c−i): the chance that all b best land
    // outside the top a, computed as a product so that nothing overflows.
    let miss: f64 = (0..b)
        .map(|i| (c - a - i) as f64 / (c - i) as f64)
        .product();
    Ok(1.0 - miss)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64: a tiny deterministic generator for the property tests.
    struct Rng(u64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next_u64() % n as u64) as usize
        }
        /// Values on a coarse grid so that ties occur often.
        fn series(&mut self, k: usize, levels: usize) -> Vec<f64> {
            (0..k)
                .map(|_| self.below(levels) as f64 / levels as f64 - 0.5)
                .collect()
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn average_ranks_match_scipy_rankdata() {
        // scipy.stats.rankdata([3, 1, 4, 1, 5, 9, 2, 6, 5]) =
        // [4, 1.5, 5, 1.5, 6.5, 9, 3, 8, 6.5]
        let r = average_ranks(&[3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0, 5.0]).unwrap();
        assert_eq!(r, vec![4.0, 1.5, 5.0, 1.5, 6.5, 9.0, 3.0, 8.0, 6.5]);
    }

    #[test]
    fn spearman_matches_hand_values() {
        // No ties: d = rank differences (0, 1, −1, 0, 0) → ρ = 1 − 6·2/(5·24) = 0.9.
        let rho = spearman(&[1.0, 2.0, 3.0, 4.0, 5.0], &[10.0, 30.0, 20.0, 40.0, 50.0]).unwrap();
        assert!(close(rho, 0.9));
        // With ties: scipy.stats.spearmanr([1,2,3,4], [1,1,2,2]) = 0.8944271909999159.
        let rho = spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 1.0, 2.0, 2.0]).unwrap();
        assert!(close(rho, 0.894_427_190_999_915_9));
        let rho = spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap();
        assert!(close(rho, -1.0));
    }

    #[test]
    fn spearman_rejects_bad_input() {
        assert_eq!(
            spearman(&[1.0, 2.0], &[1.0]),
            Err(MetricError::LengthMismatch { left: 2, right: 1 })
        );
        assert_eq!(spearman(&[], &[]), Err(MetricError::Empty));
        assert_eq!(
            spearman(&[1.0, 2.0], &[1.0, f64::NAN]),
            Err(MetricError::NonFinite { index: 1 })
        );
        assert_eq!(
            spearman(&[1.0, 2.0], &[3.0, 3.0]),
            Err(MetricError::Constant)
        );
    }

    #[test]
    fn property_spearman_is_one_under_strictly_monotone_transforms() {
        let mut rng = Rng(7);
        for _ in 0..200 {
            let k = 2 + rng.below(60);
            let x = rng.series(k, 10);
            if x.iter().all(|&v| v == x[0]) {
                continue;
            }
            let transforms: [fn(f64) -> f64; 3] = [
                |v| v.exp(),
                |v| 3.0 * v * v * v + v,
                |v| (v + 1.0).ln() * 7.0 - 2.0,
            ];
            for f in transforms {
                let y: Vec<f64> = x.iter().map(|&v| f(v)).collect();
                assert!(close(spearman(&x, &y).unwrap(), 1.0));
                let z: Vec<f64> = y.iter().map(|v| -v).collect();
                assert!(close(spearman(&x, &z).unwrap(), -1.0));
            }
        }
    }

    #[test]
    fn argmax_takes_first_maximum() {
        assert_eq!(argmax(&[1.0, 3.0, 2.0, 3.0]).unwrap(), 1);
        assert_eq!(argmax(&[-1.0]).unwrap(), 0);
    }

    #[test]
    fn regret_and_regret_at_by_hand() {
        let truth = [0.1, 0.5, 0.3, 0.4];
        let scores = [0.9, 0.2, 0.8, 0.7];
        // argmax(score) = 0 → regret 0.5 − 0.1.
        assert!(close(regret(&truth, &scores).unwrap(), 0.4));
        // Top 2 by score = {0, 2} → best kept 0.3.
        assert!(close(regret_at(&truth, &scores, 2).unwrap(), 0.2));
        assert!(close(regret_at(&truth, &scores, 3).unwrap(), 0.1));
        assert!(close(regret_at(&truth, &scores, 4).unwrap(), 0.0));
        assert!(close(
            regret_at(&truth, &scores, 1).unwrap(),
            regret(&truth, &scores).unwrap()
        ));
        assert!(close(suboptimality(0.6, &truth, &scores).unwrap(), 0.5));
        assert!(close(
            mse(&truth, &scores).unwrap(),
            (0.64 + 0.09 + 0.25 + 0.09) / 4.0
        ));
        assert!(matches!(
            regret_at(&truth, &scores, 0),
            Err(MetricError::InvalidCount { .. })
        ));
        assert!(matches!(
            regret_at(&truth, &scores, 5),
            Err(MetricError::InvalidCount { .. })
        ));
    }

    #[test]
    fn top_n_breaks_ties_toward_lower_index() {
        assert_eq!(top_n(&[1.0, 2.0, 2.0, 0.0, 2.0], 2).unwrap(), vec![1, 2]);
        assert_eq!(
            ordinal_ranks(&[1.0, 2.0, 2.0, 0.0]).unwrap(),
            vec![1, 3, 2, 0]
        );
    }

    #[test]
    fn property_regret_is_nonnegative_and_monotone_in_n() {
        let mut rng = Rng(11);
        for _ in 0..300 {
            let k = 1 + rng.below(40);
            let truth: Vec<f64> = (0..k).map(|_| rng.uniform()).collect();
            let scores = rng.series(k, 6);
            let r = regret(&truth, &scores).unwrap();
            assert!(r >= 0.0);
            let mut previous = f64::INFINITY;
            for n in 1..=k {
                let rn = regret_at(&truth, &scores, n).unwrap();
                assert!(rn >= 0.0 && rn <= previous);
                previous = rn;
            }
            assert_eq!(previous, 0.0);
            assert!(close(regret_at(&truth, &scores, 1).unwrap(), r));
        }
    }

    #[test]
    fn property_two_stage_endpoints() {
        let mut rng = Rng(13);
        for _ in 0..300 {
            let k = 1 + rng.below(40);
            let s1 = rng.series(k, 5);
            let s2 = rng.series(k, 5);
            assert_eq!(two_stage(&s1, &s2, 1).unwrap(), argmax(&s1).unwrap());
            assert_eq!(two_stage(&s1, &s2, k).unwrap(), argmax(&s2).unwrap());
            let alpha = 1 + rng.below(k);
            let chosen = two_stage(&s1, &s2, alpha).unwrap();
            assert!(top_n(&s1, alpha).unwrap().contains(&chosen));
        }
    }

    #[test]
    fn combinations_by_hand() {
        let wis = [0.0, 1.0, 0.4, 0.2];
        let fqe = [0.9, 0.0, 0.5, 0.6];
        // Means: 0.45, 0.5, 0.45, 0.4 → candidate 1.
        assert_eq!(average_score(&wis, &fqe).unwrap(), 1);
        // Ranks WIS [0, 3, 2, 1], FQE [3, 0, 1, 2]; sums [3, 3, 3, 3] → first, 0.
        assert_eq!(average_rank(&wis, &fqe).unwrap(), 0);
        // Two-stage α = 2 keeps {1, 2}; FQE prefers 2.
        assert_eq!(two_stage(&wis, &fqe, 2).unwrap(), 2);
    }

    #[test]
    fn cost_model_matches_the_reference_chart() {
        let costs: Vec<f64> = [1, 6, 12, 24, 48, 96]
            .iter()
            .map(|&a| two_stage_relative_cost(a, 96).unwrap())
            .collect();
        assert_eq!(costs, vec![0.01, 1.0 / 16.0, 0.125, 0.25, 0.5, 1.0]);
        assert!(two_stage_relative_cost(97, 96).is_err());
    }

    #[test]
    fn theory_probability_by_hand() {
        // c = 4, a = 1, b = 1: 1/4.
        assert!(close(prob_top_a_contains_top_b(4, 1, 1).unwrap(), 0.25));
        // c = 5, a = 2, b = 2: 1 − 3!·3!/(5!·1!) = 1 − 36/120 = 0.7.
        assert!(close(prob_top_a_contains_top_b(5, 2, 2).unwrap(), 0.7));
        assert_eq!(prob_top_a_contains_top_b(5, 3, 3).unwrap(), 1.0);
        // Factorial form for K = 96 with small arguments (exact in f64 up to 170!).
        let fact = |n: usize| (1..=n).map(|i| i as f64).product::<f64>();
        let (c, a, b) = (96, 24, 5);
        let expected = 1.0 - fact(c - a) * fact(c - b) / (fact(c) * fact(c - a - b));
        assert!((prob_top_a_contains_top_b(c, a, b).unwrap() - expected).abs() < 1e-12);
    }
}
