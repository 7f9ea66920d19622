use super::*;
use crate::nn::rng::Rng;

#[test]
fn resamples_are_seeded_paired_and_independent_of_their_number() {
    let a = Resamples::new(50, 8, 7);
    assert_eq!(a, Resamples::new(50, 8, 7), "same seed, same multisets");
    for b in 0..8 {
        assert_eq!(a.counts(b).iter().sum::<f64>(), 50.0);
        assert!(a.counts(b).iter().all(|c| c.fract() == 0.0 && *c >= 0.0));
    }
    // Replicate 3 is the same whether 8 or 40 replicates were drawn.
    assert_eq!(Resamples::new(50, 40, 7).counts(3), a.counts(3));
    assert_ne!(Resamples::new(50, 8, 8).counts(0), a.counts(0));
    assert_ne!(a.counts(0), a.counts(1));
}

#[test]
fn percentile_interval_and_standard_error() {
    let reps: Vec<f64> = (0..=100).rev().map(f64::from).collect();
    let i = summarize(&reps, 0.9).unwrap();
    assert!(
        (i.lower - 5.0).abs() < 1e-9 && (i.upper - 95.0).abs() < 1e-9,
        "{i:?}"
    );
    // Sample sd of 0..=100 is sqrt(101·102/12) = 29.3002…
    assert!((i.se - (101.0f64 * 102.0 / 12.0).sqrt()).abs() < 1e-12);
    let i = summarize(&[0.0, 1.0], 0.5).unwrap();
    assert_eq!((i.lower, i.upper), (0.25, 0.75));
    assert!(summarize(&[1.0], 0.9).is_none());
    assert!(summarize(&[1.0, f64::NAN], 0.9).is_none());
}

/// WIS of explicitly listed episodes (the definition the replicates must agree with).
fn wis_of(episodes: &[(f64, f64)]) -> f64 {
    let num: f64 = episodes.iter().map(|(w, g)| w * g).sum();
    let den: f64 = episodes.iter().map(|(w, _)| w).sum();
    num / den
}

#[test]
fn wis_replicates_equal_wis_on_the_resampled_episodes() {
    let mut rng = Rng::new(1);
    let n = 37;
    let w: Vec<f64> = (0..n)
        .map(|i| {
            if i % 5 == 0 {
                0.0
            } else {
                rng.next_f64() * 3.0
            }
        })
        .collect();
    let g: Vec<f64> = (0..n).map(|_| rng.next_f64() * 2.0 - 1.0).collect();
    let res = Resamples::new(n, 20, 3);
    let reps = wis_replicates(&w, &g, &res, -1.0);
    assert_eq!(reps.len(), 20);
    for (b, r) in reps.iter().enumerate() {
        let mut eps = Vec::new();
        for (j, c) in res.counts(b).iter().enumerate() {
            for _ in 0..*c as usize {
                eps.push((w[j], g[j]));
            }
        }
        assert!((r - wis_of(&eps)).abs() < 1e-12, "replicate {b}");
    }
    // All weights zero: every replicate is the caller's value for an undefined estimate.
    let zero = wis_replicates(&vec![0.0; n], &g, &res, -1.0);
    assert!(zero.iter().all(|r| *r == -1.0));
}

#[test]
fn mean_replicates_are_means_of_the_resampled_values() {
    let v: Vec<f64> = (0..10).map(f64::from).collect();
    let res = Resamples::new(10, 5, 11);
    for (b, r) in mean_replicates(&v, &res).iter().enumerate() {
        let direct: f64 = res
            .counts(b)
            .iter()
            .zip(&v)
            .map(|(c, x)| c * x)
            .sum::<f64>()
            / 10.0;
        assert_eq!(*r, direct);
    }
}

/// Terms of a few random episodes of different lengths.
fn random_terms(n: usize, h: usize, seed: u64) -> WdrTerms {
    let mut rng = Rng::new(seed);
    let mut t = WdrTerms::zeros(n, h);
    for j in 0..n {
        t.lengths[j] = 1 + rng.below(h);
        let mut rho = 1.0;
        for s in 0..h {
            if s < t.lengths[j] {
                rho *= if rng.next_f64() < 0.2 {
                    0.0
                } else {
                    0.5 + rng.next_f64()
                };
                t.v[j * h + s] = rng.next_f64();
                t.r[j * h + s] = rng.next_f64() - 0.5;
                t.q[j * h + s] = rng.next_f64();
            }
            t.cum[j * h + s] = rho;
        }
    }
    t
}

/// The same terms with episode `j` repeated `counts[j]` times.
fn repeated(t: &WdrTerms, counts: &[f64]) -> WdrTerms {
    let h = t.horizon;
    let total: usize = counts.iter().map(|c| *c as usize).sum();
    let mut out = WdrTerms::zeros(total, h);
    let mut k = 0;
    for (j, c) in counts.iter().enumerate() {
        for _ in 0..*c as usize {
            out.lengths[k] = t.lengths[j];
            for (dst, src) in [
                (&mut out.cum, &t.cum),
                (&mut out.v, &t.v),
                (&mut out.r, &t.r),
                (&mut out.q, &t.q),
            ] {
                dst[k * h..(k + 1) * h].copy_from_slice(&src[j * h..(j + 1) * h]);
            }
            k += 1;
        }
    }
    out
}

#[test]
fn wdr_replicates_redo_the_self_normalisation_on_the_resample() {
    let t = random_terms(25, 6, 5);
    // The plain estimate by the definition, slot by slot.
    let (n, h) = (t.n, t.horizon);
    let mean: Vec<f64> = (0..h)
        .map(|s| (0..n).map(|j| t.cum[j * h + s]).sum::<f64>() / n as f64)
        .collect();
    let w = |j: usize, s: usize| {
        if mean[s] > 0.0 {
            t.cum[j * h + s] / mean[s]
        } else {
            0.0
        }
    };
    let mut direct = 0.0;
    for j in 0..n {
        for s in 0..t.lengths[j] {
            let wp = if s == 0 { 1.0 } else { w(j, s - 1) };
            let i = j * h + s;
            direct += wp * t.v[i] + w(j, s) * (t.r[i] - t.q[i]);
        }
    }
    direct /= n as f64;
    assert!((t.value(None) - direct).abs() < 1e-12);
    let res = Resamples::new(n, 6, 9);
    for (b, r) in t.replicates(&res).iter().enumerate() {
        let again = repeated(&t, res.counts(b)).value(None);
        assert!((r - again).abs() < 1e-12, "replicate {b}: {r} vs {again}");
    }
}

#[test]
fn weight_diagnostics_and_support() {
    let d = weight_diagnostics(&[1.0, 1.0, 0.0, 2.0]);
    assert_eq!(d.episodes, 4);
    assert_eq!(d.nonzero_episodes, 3);
    assert!((d.ess - 16.0 / 6.0).abs() < 1e-12);
    assert!((d.ess_fraction - 16.0 / 24.0).abs() < 1e-12);
    assert_eq!(d.max_weight_share, 0.5);
    let z = weight_diagnostics(&[0.0, 0.0]);
    assert_eq!(
        (z.ess, z.nonzero_episodes, z.max_weight_share),
        (0.0, 0, 0.0)
    );
    assert_eq!(support([0.5, 0.005, 0.01, 0.2], 0.01), 0.75);
    assert_eq!(support(std::iter::empty(), 0.01), 0.0);
}

#[test]
fn p_best_and_rank_intervals_follow_the_paired_replicates() {
    // Candidate 1 beats 0 in every replicate although their marginal spreads overlap: only
    // pairing can tell.
    let a: Vec<f64> = (0..100).map(|i| f64::from(i) / 100.0).collect();
    let b: Vec<f64> = a.iter().map(|x| x + 0.01).collect();
    let c: Vec<f64> = vec![-1.0; 100];
    let p = p_best(&[&a, &b, &c]);
    assert_eq!(p, vec![0.0, 1.0, 0.0]);
    assert_eq!(
        rank_intervals(&[&a, &b, &c], 0.9),
        vec![(2, 2), (1, 1), (3, 3)]
    );
    // Exact ties go to the lower index, as in every other rule.
    assert_eq!(p_best(&[&c, &c]), vec![1.0, 0.0]);
    let p = p_best(&[&a, &a.iter().rev().copied().collect::<Vec<_>>()]);
    assert_eq!(p.iter().sum::<f64>(), 1.0);
    assert_eq!(
        rank_intervals(&[&a, &a.iter().rev().copied().collect::<Vec<_>>()], 0.9),
        vec![(1, 2), (1, 2)]
    );
}

#[test]
fn the_bootstrap_interval_of_a_mean_covers_about_as_often_as_it_says() {
    // 300 data sets of 100 exponential draws (skewed, true mean 1): the nominal 90 % interval
    // of the mean must cover the truth in roughly 90 % of them.
    let mut rng = Rng::new(42);
    let mut covered = 0;
    for s in 0..300 {
        let x: Vec<f64> = (0..100).map(|_| -(1.0 - rng.next_f64()).ln()).collect();
        let reps = mean_replicates(&x, &Resamples::new(100, 200, s));
        let i = summarize(&reps, 0.9).unwrap();
        if i.lower <= 1.0 && 1.0 <= i.upper {
            covered += 1;
        }
    }
    let rate = covered as f64 / 300.0;
    assert!((0.83..=0.95).contains(&rate), "coverage {rate}");
}

#[test]
fn best_index_breaks_ties_by_score_then_lower_index() {
    assert_eq!(best_index(&[], &[]), None);
    assert_eq!(best_index(&[0.1, 0.3, 0.2], &[0.0, 0.0, 0.0]), Some(1));
    // Equal keys: the higher score wins; equal both: the lower index.
    assert_eq!(best_index(&[0.3, 0.3], &[0.1, 0.2]), Some(1));
    assert_eq!(best_index(&[0.3, 0.3, 0.3], &[0.2, 0.2, 0.2]), Some(0));
}

#[test]
fn one_replicate_alone_is_the_row_of_the_full_draw_and_expands_to_episode_indices() {
    let all = Resamples::new(7, 12, 42);
    for b in [0usize, 5, 11] {
        assert_eq!(Resamples::replicate(7, 42, b as u64), all.counts(b));
    }
    assert!(Resamples::replicate(0, 42, 3).is_empty());
    assert_eq!(
        super::resample_indices(&[2.0, 0.0, 1.0, 3.0]),
        vec![0, 0, 2, 3, 3, 3]
    );
}
