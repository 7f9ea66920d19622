//! Calibration of the bootstrap intervals and of the selection rules, measured on simulated
//! data where the truth is known exactly: many independent sepsis datasets, the tabular FQI
//! iterates as candidates, exact true values from the MDP.
//!
//! Per dataset (seed `s`): training and validation episodes of the behaviour policy from their
//! own streams, tabular FQI for `iterations` iterations (candidates: iterates
//! `0..=iterations`), then every candidate scored on the validation data by WIS, AM, FQE and
//! WDR-FQE with the paired bootstrap the service runs (seeded by `s`), and optionally by FQE
//! refitted on `fqe_refits` bootstrap resamples of the validation episodes. Reported per
//! estimator: how often the nominal interval covers the true value, and how often each
//! selection rule (over every candidate, by that estimator alone) picks one within
//! `tolerance` of the best true value.
//!
//! It exists because an interval is only worth reporting if it covers about as often as it
//! claims; on real data nobody can check, so this is where it is checked.

use serde::Serialize;

use super::am::ApproximateModel;
use super::behavior::{behaviour_policy, softened_policy};
use super::fitted::{fqe, fqe_value, fqi, policy_values};
use super::importance::{wdr, wdr_terms, wis, wis_terms};
use super::{greedy_policy, Convention, TabularData, TabularError, TabularOptions};
use crate::dataset::Dataset;
use crate::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};
use crate::uncertainty::{
    best_index, mean_replicates, p_best, resample_dataset, summarize, wis_replicates, Resamples,
};

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationOptions {
    /// Independent datasets (seeds `0..seeds`).
    pub seeds: u32,
    /// Training episodes per dataset.
    pub train_episodes: u64,
    /// Validation episodes per dataset.
    pub validation_episodes: u64,
    /// Behaviour policy of both datasets, in the CLI spelling (`random`, `epsilon-greedy:0.2`).
    pub behavior: String,
    /// FQI iterations; the candidates are iterates `0..=iterations`.
    pub iterations: usize,
    /// FQE iterations (the service's `selection.horizon`, default 20).
    pub horizon: usize,
    /// Bootstrap replicates.
    pub replicates: usize,
    /// FQE refits on bootstrap resamples of the validation episodes (0: none).
    pub fqe_refits: usize,
    /// Nominal interval level.
    pub level: f64,
    /// A pick within this of the best true value counts as good.
    pub tolerance: f64,
    /// Data and estimator conventions.
    pub convention: Convention,
    /// Worker threads (over datasets).
    pub threads: usize,
}

impl CalibrationOptions {
    /// The reference run: 100 seeds × 1,000 validation episodes, 200 replicates, 90 %.
    pub fn reference() -> Self {
        CalibrationOptions {
            seeds: 100,
            train_episodes: 1_000,
            validation_episodes: 1_000,
            behavior: "random".into(),
            iterations: 10,
            horizon: 20,
            replicates: 200,
            fqe_refits: 0,
            level: 0.9,
            tolerance: 0.05,
            convention: Convention::Native,
            threads: 1,
        }
    }
}

/// The estimators measured, in report order (`fqe_refit` only with `fqe_refits > 0`).
pub const ESTIMATORS: [&str; 5] = ["wis", "am", "fqe", "wdr_fqe", "fqe_refit"];
/// The selection rules measured, in report order.
pub const RULES: [&str; 3] = ["argmax", "lower_bound", "p_best"];

/// How one selection rule did with one estimator.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RuleResult {
    /// `argmax`, `lower_bound` or `p_best`.
    pub rule: &'static str,
    /// Datasets where the pick was within the tolerance of the best.
    pub good_picks: usize,
    /// `good_picks / datasets`.
    pub good_rate: f64,
    /// Mean regret of the pick (best true value − the pick's).
    pub mean_regret: f64,
}

/// One estimator's calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatorResult {
    /// `wis`, `am`, `fqe`, `wdr_fqe` or `fqe_refit`.
    pub estimator: &'static str,
    /// What its bootstrap resamples.
    pub bootstrap: &'static str,
    /// Candidate × dataset intervals.
    pub intervals: usize,
    /// Of which covered the true value.
    pub covered: usize,
    /// `covered / intervals`.
    pub coverage: f64,
    /// Mean interval width.
    pub mean_width: f64,
    /// Mean |score − true value|.
    pub mean_abs_error: f64,
    /// Mean score − true value.
    pub mean_bias: f64,
    /// Each rule's picks.
    pub rules: Vec<RuleResult>,
}

/// The experiment's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationReport {
    /// What was run.
    pub options: CalibrationOptions,
    /// Candidates per dataset.
    pub candidates: usize,
    /// Per estimator, in [`ESTIMATORS`] order.
    pub estimators: Vec<EstimatorResult>,
}

/// One candidate's estimate under one estimator: point, interval, replicates.
#[derive(Debug, Clone)]
pub(crate) struct Scored {
    pub(crate) score: f64,
    pub(crate) lower: f64,
    pub(crate) upper: f64,
    pub(crate) replicates: Vec<f64>,
}

/// Per dataset: the true values and, per estimator, every candidate's estimate.
pub(crate) struct SeedResult {
    pub(crate) truth: Vec<f64>,
    pub(crate) per_estimator: Vec<Vec<Scored>>,
}

fn dataset(
    mdp: &SepsisMdp,
    behavior: &Behavior,
    seed: u32,
    episodes: u64,
    convention: Convention,
) -> Result<Dataset, TabularError> {
    sepsis::generate(
        mdp,
        &GenerateOptions {
            behavior: behavior.clone(),
            episodes,
            seed,
            skip: 0,
            convention,
        },
    )
    .map_err(|e| TabularError::InvalidOption(e.to_string()))
}

pub(crate) fn scored(score: f64, replicates: Vec<f64>, level: f64) -> Result<Scored, TabularError> {
    let i = summarize(&replicates, level)
        .ok_or_else(|| TabularError::InvalidOption("a non-finite bootstrap replicate".into()))?;
    Ok(Scored {
        score,
        lower: i.lower,
        upper: i.upper,
        replicates,
    })
}

fn run_seed(
    mdp: &SepsisMdp,
    behavior: &Behavior,
    s: u32,
    o: &CalibrationOptions,
    opts: &TabularOptions,
) -> Result<SeedResult, TabularError> {
    let conv = opts.convention;
    let train_ds = dataset(mdp, behavior, 2 * s + 1, o.train_episodes, conv)?;
    let train = TabularData::new(&sepsis::tabular_rows(&train_ds, conv), opts)?;
    let val_ds = dataset(mdp, behavior, 2 * s + 2, o.validation_episodes, conv)?;
    let val = TabularData::new(&sepsis::tabular_rows(&val_ds, conv), opts)?;
    let policies: Vec<Vec<u32>> = fqi(&train, opts, o.iterations)
        .iter()
        .map(|q| greedy_policy(q, opts))
        .collect();
    let pi_b = behaviour_policy(&val, opts)?;
    let am = ApproximateModel::fit(&val, opts)?;
    let res = Resamples::new(val.n_episodes(), o.replicates, u64::from(s));
    let init = val.initial_states();
    let at_init = |v: &[f64]| -> Vec<f64> { init.iter().map(|&s| v[s as usize]).collect() };
    let mu_hat = val.initial_distribution(opts.n_states);
    let mut truth = Vec::with_capacity(policies.len());
    let mut per_estimator: Vec<Vec<Scored>> = (0..ESTIMATORS.len()).map(|_| Vec::new()).collect();
    for actions in &policies {
        truth.push(
            mdp.evaluate_greedy(actions)
                .map_err(|e| TabularError::InvalidOption(e.to_string()))?,
        );
        let pi_e = softened_policy(actions, opts)?;
        // WIS; an undefined estimate is scored G_min, as the worker scores it.
        let wis_point = match wis(&val, &pi_b, &pi_e, opts) {
            Ok(w) => w.value,
            Err(TabularError::ZeroWeights) => opts.g_min,
            Err(e) => return Err(e),
        };
        let (w, g) = wis_terms(&val, &pi_b, &pi_e, opts)?;
        let reps = wis_replicates(&w, &g, &res, opts.g_min);
        per_estimator[0].push(scored(wis_point, reps, o.level)?);
        // AM and FQE: the bootstrap over initial states, the fitted model held fixed.
        let v_am = am.values(actions, opts.gamma)?;
        let am_point = am.value(actions, opts.gamma)?;
        per_estimator[1].push(scored(
            am_point,
            mean_replicates(&at_init(&v_am), &res),
            o.level,
        )?);
        let q = fqe(&val, opts, actions)?;
        let v = policy_values(&q, actions, opts.n_actions);
        let fqe_point = fqe_value(&q, actions, &mu_hat, opts.n_actions);
        per_estimator[2].push(scored(
            fqe_point,
            mean_replicates(&at_init(&v), &res),
            o.level,
        )?);
        // WDR-FQE: the episode bootstrap; undefined is G_min in every replicate.
        let (wdr_point, reps) = match wdr(&val, &pi_b, &pi_e, &q, &v, opts) {
            Ok(x) => (
                x,
                wdr_terms(&val, &pi_b, &pi_e, &q, &v, opts)?.replicates(&res),
            ),
            Err(TabularError::ZeroWeights) => (opts.g_min, vec![opts.g_min; o.replicates]),
            Err(e) => return Err(e),
        };
        per_estimator[3].push(scored(wdr_point, reps, o.level)?);
        // The refit bootstrap's point is FQE's own.
        if o.fqe_refits > 0 {
            per_estimator[4].push(Scored {
                score: fqe_point,
                lower: 0.0,
                upper: 0.0,
                replicates: Vec::with_capacity(o.fqe_refits),
            });
        }
    }
    if o.fqe_refits > 0 {
        // Refits: FQE fitted again on each resample (the first `fqe_refits` of the same
        // paired resamples), every candidate on the same resample.
        let refit_res = Resamples::new(val.n_episodes(), o.fqe_refits, u64::from(s));
        for counts in refit_res.rows() {
            let resample = resample_dataset(&val_ds, counts);
            let data = TabularData::new(&sepsis::tabular_rows(&resample, conv), opts)?;
            let mu = data.initial_distribution(opts.n_states);
            for (actions, est) in policies.iter().zip(per_estimator[4].iter_mut()) {
                let q = fqe(&data, opts, actions)?;
                est.replicates
                    .push(fqe_value(&q, actions, &mu, opts.n_actions));
            }
        }
        for est in &mut per_estimator[4] {
            let i = summarize(&est.replicates, o.level)
                .ok_or_else(|| TabularError::InvalidOption("a non-finite FQE refit".into()))?;
            (est.lower, est.upper) = (i.lower, i.upper);
        }
    }
    Ok(SeedResult {
        truth,
        per_estimator,
    })
}

/// The candidate a rule picks from one estimator's `(score, lower bound, replicates)`: the
/// best score, the best lower bound, or the highest P(best); ties to the higher score, then
/// the lower index.
pub fn pick(rule: &str, estimates: &[(f64, f64, &[f64])]) -> Option<usize> {
    let scores: Vec<f64> = estimates.iter().map(|e| e.0).collect();
    let keys: Vec<f64> = match rule {
        "lower_bound" => estimates.iter().map(|e| e.1).collect(),
        "p_best" => {
            let reps: Vec<&[f64]> = estimates.iter().map(|e| e.2).collect();
            p_best(&reps)
        }
        _ => scores.clone(),
    };
    best_index(&keys, &scores)
}

fn check(o: &CalibrationOptions) -> Result<Behavior, TabularError> {
    let bad = |m: &str| Err(TabularError::InvalidOption(m.into()));
    if o.seeds == 0 {
        return bad("calibration needs at least 1 seed");
    }
    if o.replicates < 2 || (o.fqe_refits == 1) {
        return bad("calibration needs at least 2 replicates (and 0 or at least 2 FQE refits)");
    }
    if !(o.level > 0.0 && o.level < 1.0) {
        return bad("the level must be in (0, 1)");
    }
    if o.train_episodes == 0 || o.validation_episodes == 0 || o.horizon == 0 {
        return bad("episodes and the FQE horizon must be at least 1");
    }
    Behavior::parse(&o.behavior).map_err(|e| TabularError::InvalidOption(e.to_string()))
}

/// Runs the experiment.
pub fn run(o: &CalibrationOptions) -> Result<CalibrationReport, TabularError> {
    let behavior = check(o)?;
    let mut opts = TabularOptions::sepsis(o.convention);
    opts.fqe_iterations = o.horizon;
    let mdp = SepsisMdp::new();
    let threads = o.threads.clamp(1, o.seeds as usize);
    let seeds: Vec<u32> = (0..o.seeds).collect();
    let chunk = seeds.len().div_ceil(threads);
    let parts: Vec<Result<Vec<SeedResult>, TabularError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                let (mdp, opts, behavior) = (&mdp, &opts, &behavior);
                scope.spawn(move || {
                    part.iter()
                        .map(|&s| run_seed(mdp, behavior, s, o, opts))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(TabularError::InvalidOption(
                        "a calibration thread panicked".into(),
                    ))
                })
            })
            .collect()
    });
    let mut results = Vec::with_capacity(seeds.len());
    for p in parts {
        results.extend(p?);
    }
    let n_estimators = if o.fqe_refits > 0 { 5 } else { 4 };
    let estimators = ESTIMATORS[..n_estimators]
        .iter()
        .enumerate()
        .map(|(e, &name)| summarize_estimator(e, name, &results, o.tolerance))
        .collect();
    Ok(CalibrationReport {
        options: o.clone(),
        candidates: o.iterations + 1,
        estimators,
    })
}

/// One estimator's coverage and each rule's picks over every dataset's results.
pub(crate) fn summarize_estimator(
    e: usize,
    name: &'static str,
    results: &[SeedResult],
    tolerance: f64,
) -> EstimatorResult {
    let (mut n, mut covered, mut width, mut err, mut bias) = (0usize, 0usize, 0.0, 0.0, 0.0);
    for r in results {
        for (s, &t) in r.per_estimator[e].iter().zip(&r.truth) {
            n += 1;
            if s.lower <= t && t <= s.upper {
                covered += 1;
            }
            width += s.upper - s.lower;
            err += (s.score - t).abs();
            bias += s.score - t;
        }
    }
    let datasets = results.len().max(1) as f64;
    let rules = RULES
        .iter()
        .map(|&rule| {
            let (mut good, mut regret) = (0usize, 0.0);
            for r in results {
                let est: Vec<(f64, f64, &[f64])> = r.per_estimator[e]
                    .iter()
                    .map(|s| (s.score, s.lower, &s.replicates[..]))
                    .collect();
                let best = r.truth.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                if let Some(i) = pick(rule, &est) {
                    let lost = best - r.truth[i];
                    regret += lost;
                    if lost <= tolerance {
                        good += 1;
                    }
                }
            }
            RuleResult {
                rule,
                good_picks: good,
                good_rate: good as f64 / datasets,
                mean_regret: regret / datasets,
            }
        })
        .collect();
    let per = |x: f64| x / n.max(1) as f64;
    EstimatorResult {
        estimator: name,
        bootstrap: match name {
            "am" | "fqe" => "initial_state_bootstrap",
            "fqe_refit" => "refit_bootstrap",
            _ => "episode_bootstrap",
        },
        intervals: n,
        covered,
        coverage: per(covered as f64),
        mean_width: per(width),
        mean_abs_error: per(err),
        mean_bias: per(bias),
        rules,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> CalibrationOptions {
        CalibrationOptions {
            seeds: 3,
            train_episodes: 150,
            validation_episodes: 150,
            iterations: 3,
            replicates: 40,
            fqe_refits: 10,
            threads: 2,
            ..CalibrationOptions::reference()
        }
    }

    #[test]
    fn counts_add_up_and_the_run_is_seeded() {
        let o = small();
        let r = run(&o).unwrap();
        assert_eq!(r.candidates, 4);
        let names: Vec<_> = r.estimators.iter().map(|e| e.estimator).collect();
        assert_eq!(names, ESTIMATORS);
        for e in &r.estimators {
            assert_eq!(e.intervals, 3 * 4, "{}", e.estimator);
            assert!(e.covered <= e.intervals);
            assert!((e.coverage - e.covered as f64 / 12.0).abs() < 1e-12);
            assert!(e.mean_width >= 0.0 && e.mean_abs_error >= e.mean_bias.abs() - 1e-12);
            assert_eq!(e.rules.len(), 3);
            for rule in &e.rules {
                assert!(rule.good_picks <= 3 && rule.mean_regret >= 0.0, "{rule:?}");
            }
        }
        // Same options, same figures, however many threads.
        let again = run(&CalibrationOptions { threads: 1, ..o }).unwrap();
        assert_eq!(again.estimators, r.estimators);
    }

    #[test]
    fn refits_spread_wider_than_the_initial_state_bootstrap() {
        // Holding the fit fixed ignores the fit's own error: the refit intervals must be the
        // wider ones (the reason the issue expects the initial-state bootstrap to under-cover).
        let r = run(&small()).unwrap();
        let width = |name| {
            r.estimators
                .iter()
                .find(|e| e.estimator == name)
                .unwrap()
                .mean_width
        };
        assert!(width("fqe_refit") > width("fqe"), "{r:?}");
    }

    #[test]
    fn a_resample_repeats_episodes_as_new_ones() {
        let opts = TabularOptions::sepsis(Convention::Native);
        let mdp = SepsisMdp::new();
        let ds = dataset(&mdp, &Behavior::Uniform, 5, 4, Convention::Native).unwrap();
        let rows = sepsis::tabular_rows(&ds, Convention::Native);
        let val = TabularData::new(&rows, &opts).unwrap();
        let lens: Vec<usize> = val.episode_rows().map(|e| e.len()).collect();
        let again = resample_dataset(&ds, &[2.0, 0.0, 1.0, 1.0]);
        let again = sepsis::tabular_rows(&again, Convention::Native);
        let data = TabularData::new(&again, &opts).unwrap();
        assert_eq!(data.n_episodes(), 4);
        assert_eq!(again.len(), 2 * lens[0] + lens[2] + lens[3]);
    }

    #[test]
    fn rules_pick_by_score_lower_bound_and_p_best() {
        let (a, b) = ([0.0, 0.0, 1.0], [0.5, 0.5, 0.5]);
        let est = [(0.6, 0.0, &a[..]), (0.5, 0.4, &b[..])];
        assert_eq!(pick("argmax", &est), Some(0));
        assert_eq!(pick("lower_bound", &est), Some(1));
        assert_eq!(pick("p_best", &est), Some(1));
        assert!(run(&CalibrationOptions {
            level: 1.0,
            ..small()
        })
        .is_err());
        assert!(run(&CalibrationOptions {
            fqe_refits: 1,
            ..small()
        })
        .is_err());
    }
}
