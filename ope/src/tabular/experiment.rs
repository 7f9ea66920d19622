//! The reference study's tabular early-stopping experiment as one function: run FQI on the
//! training rows, take the greedy policy of every iterate as a candidate, score every candidate
//! with every estimator on the validation rows, and compare the scores with the true values.

use std::collections::HashMap;

use serde::Serialize;

use super::am::ApproximateModel;
use super::baselines::fqi_value;
use super::behavior::{behaviour_policy, softened_policy};
use super::fitted::{fqe, fqe_value, fqi, policy_values};
use super::importance::{wdr, wis, WisEstimate};
use super::{greedy_policy, Convention, TabularData, TabularError, TabularOptions};
use crate::metrics;
use crate::policy::TabularPolicy;

/// One value per estimator, in the reference's column order; serialised under the
/// reference's names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PerMethod<T> {
    /// The FQI value (FQI's own estimate).
    #[serde(rename = "FQI")]
    pub fqi: T,
    /// Weighted importance sampling.
    #[serde(rename = "WIS")]
    pub wis: T,
    /// The approximate model.
    #[serde(rename = "AM")]
    pub am: T,
    /// WDR with AM's Q̂.
    #[serde(rename = "WDR-AM")]
    pub wdr_am: T,
    /// Fitted Q evaluation.
    #[serde(rename = "FQE")]
    pub fqe: T,
    /// WDR with FQE's Q̂.
    #[serde(rename = "WDR-FQE")]
    pub wdr_fqe: T,
}

impl<T> PerMethod<T> {
    /// The reference's method names, in column order.
    pub const NAMES: [&'static str; 6] = ["FQI", "WIS", "AM", "WDR-AM", "FQE", "WDR-FQE"];

    /// The values in column order.
    pub fn as_array(&self) -> [&T; 6] {
        [
            &self.fqi,
            &self.wis,
            &self.am,
            &self.wdr_am,
            &self.fqe,
            &self.wdr_fqe,
        ]
    }

    fn from_fn(mut f: impl FnMut(usize) -> T) -> Self {
        PerMethod {
            fqi: f(0),
            wis: f(1),
            am: f(2),
            wdr_am: f(3),
            fqe: f(4),
            wdr_fqe: f(5),
        }
    }
}

/// One candidate: an FQI iterate's greedy policy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateResult {
    /// FQI iteration (0 = the initial table).
    pub iteration: usize,
    /// True value J(π).
    pub true_value: f64,
    /// Every estimator's score; `None` where an estimate is undefined (e.g. all importance
    /// weights zero).
    pub scores: PerMethod<Option<f64>>,
    /// WIS diagnostics (effective sample size, non-zero weights), not part of the table.
    #[serde(skip)]
    pub wis: Option<WisEstimate>,
    /// The candidate's action in every state.
    #[serde(skip)]
    pub policy: Vec<u32>,
}

/// Regret@n for the n of the reference's figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RegretAt {
    /// Regret@1 (= regret).
    #[serde(rename = "1")]
    pub at1: Option<f64>,
    /// Regret@5.
    #[serde(rename = "5")]
    pub at5: Option<f64>,
    /// Regret@10.
    #[serde(rename = "10")]
    pub at10: Option<f64>,
}

/// How well one estimator's scores estimate, rank and select.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MethodMetrics {
    /// Mean squared difference to the true values.
    pub mse: Option<f64>,
    /// Spearman ρ between true values and scores.
    pub spearman: Option<f64>,
    /// True value of the selected (highest-scored) candidate.
    pub performance: Option<f64>,
    /// Best true value minus `performance`.
    pub regret: Option<f64>,
    /// Regret@n.
    pub regret_at: RegretAt,
}

/// The experiment's result: every candidate and every estimator's metrics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TabularReport {
    /// Candidates in iteration order.
    pub candidates: Vec<CandidateResult>,
    /// Metrics of each estimator.
    pub methods: PerMethod<MethodMetrics>,
}

/// Scores of one distinct policy (identical iterates share them: same policy, same numbers).
#[derive(Debug, Clone)]
struct PolicyScores {
    true_value: f64,
    wis: Option<WisEstimate>,
    am: f64,
    wdr_am: Option<f64>,
    fqe: f64,
    wdr_fqe: Option<f64>,
}

/// What the experiment needs besides the two row sets.
pub struct ExperimentInputs<'a> {
    /// Estimator options (the convention among them).
    pub options: &'a TabularOptions,
    /// Number of FQI iterations; candidates are iterations `0..=iterations`.
    pub iterations: usize,
    /// The true initial distribution (used by the reference's FQI value).
    pub true_initial: &'a [f64],
    /// The true value of a deterministic policy.
    pub true_value: &'a (dyn Fn(&[u32]) -> Result<f64, TabularError> + Sync),
    /// Worker threads for scoring the distinct candidates (≥ 1).
    pub threads: usize,
}

/// Runs FQI on `train` and scores every iterate's greedy policy on `validation`.
pub fn run(
    train: &TabularData,
    validation: &TabularData,
    inputs: &ExperimentInputs<'_>,
) -> Result<TabularReport, TabularError> {
    let opts = inputs.options;
    if inputs.true_initial.len() != opts.n_states {
        return Err(TabularError::PolicyShape {
            expected: opts.n_states,
            got: inputs.true_initial.len(),
        });
    }
    let tables = fqi(train, opts, inputs.iterations);
    let policies: Vec<Vec<u32>> = tables.iter().map(|q| greedy_policy(q, opts)).collect();
    // Convention switch 3: the FQI value's initial distribution.
    let fqi_mu = match opts.convention {
        Convention::TangWiens2021 => inputs.true_initial.to_vec(),
        Convention::Native => validation.initial_distribution(opts.n_states),
    };
    let fqi_scores: Vec<f64> = tables
        .iter()
        .map(|q| fqi_value(q, &fqi_mu, opts))
        .collect::<Result<_, _>>()?;

    let pi_b = behaviour_policy(validation, opts)?;
    let am = ApproximateModel::fit(validation, opts)?;

    let mut distinct: Vec<&Vec<u32>> = Vec::new();
    let mut index_of: HashMap<&Vec<u32>, usize> = HashMap::new();
    for p in &policies {
        if !index_of.contains_key(p) {
            index_of.insert(p, distinct.len());
            distinct.push(p);
        }
    }
    let scored = score_all(&distinct, validation, &pi_b, &am, inputs)?;

    let candidates: Vec<CandidateResult> = policies
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let s = &scored[index_of[p]];
            CandidateResult {
                iteration: k,
                true_value: s.true_value,
                scores: PerMethod {
                    fqi: Some(fqi_scores[k]),
                    wis: s.wis.map(|w| w.value),
                    am: Some(s.am),
                    wdr_am: s.wdr_am,
                    fqe: Some(s.fqe),
                    wdr_fqe: s.wdr_fqe,
                },
                wis: s.wis,
                policy: p.clone(),
            }
        })
        .collect();
    let truth: Vec<f64> = candidates.iter().map(|c| c.true_value).collect();
    let methods = PerMethod::from_fn(|m| {
        let scores: Option<Vec<f64>> = candidates.iter().map(|c| *c.scores.as_array()[m]).collect();
        method_metrics(&truth, scores.as_deref())
    });
    Ok(TabularReport {
        candidates,
        methods,
    })
}

fn score_all(
    distinct: &[&Vec<u32>],
    validation: &TabularData,
    pi_b: &TabularPolicy,
    am: &ApproximateModel,
    inputs: &ExperimentInputs<'_>,
) -> Result<Vec<PolicyScores>, TabularError> {
    let threads = inputs.threads.max(1).min(distinct.len().max(1));
    let chunk = distinct.len().div_ceil(threads).max(1);
    let results: Vec<Result<Vec<PolicyScores>, TabularError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = distinct
            .chunks(chunk)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(|p| score_policy(p, validation, pi_b, am, inputs))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("scoring thread panicked"))
            .collect()
    });
    let mut out = Vec::with_capacity(distinct.len());
    for r in results {
        out.extend(r?);
    }
    Ok(out)
}

/// Turns an undefined-estimate error into `None`, passes other errors on.
fn undefined_as_none<T>(r: Result<T, TabularError>) -> Result<Option<T>, TabularError> {
    match r {
        Ok(v) => Ok(Some(v)),
        Err(TabularError::ZeroWeights) => Ok(None),
        Err(e) => Err(e),
    }
}

fn score_policy(
    actions: &[u32],
    validation: &TabularData,
    pi_b: &TabularPolicy,
    am: &ApproximateModel,
    inputs: &ExperimentInputs<'_>,
) -> Result<PolicyScores, TabularError> {
    let opts = inputs.options;
    let na = opts.n_actions;
    let pi_e = softened_policy(actions, opts)?;
    let wis_estimate = undefined_as_none(wis(validation, pi_b, &pi_e, opts))?;

    let v_am = am.values(actions, opts.gamma)?;
    let am_value = am.initial.iter().zip(&v_am).map(|(m, v)| m * v).sum();
    let q_am = am.model.q_values(&v_am, opts.gamma);
    let wdr_am = undefined_as_none(wdr(validation, pi_b, &pi_e, &q_am, &v_am, opts))?;

    let q_fqe = fqe(validation, opts, actions)?;
    let v_fqe = policy_values(&q_fqe, actions, na);
    let fqe_score = fqe_value(&q_fqe, actions, &am.initial, na);
    let wdr_fqe = undefined_as_none(wdr(validation, pi_b, &pi_e, &q_fqe, &v_fqe, opts))?;

    Ok(PolicyScores {
        true_value: (inputs.true_value)(actions)?,
        wis: wis_estimate,
        am: am_value,
        wdr_am,
        fqe: fqe_score,
        wdr_fqe,
    })
}

/// The reference's per-method table row: undefined (all `None`) when any score is missing.
pub fn method_metrics(truth: &[f64], scores: Option<&[f64]>) -> MethodMetrics {
    let none = MethodMetrics {
        mse: None,
        spearman: None,
        performance: None,
        regret: None,
        regret_at: RegretAt {
            at1: None,
            at5: None,
            at10: None,
        },
    };
    let Some(scores) = scores else {
        return none;
    };
    let Ok(best) = metrics::argmax(scores) else {
        return none;
    };
    let at = |n: usize| metrics::regret_at(truth, scores, n).ok();
    MethodMetrics {
        mse: metrics::mse(truth, scores).ok(),
        spearman: metrics::spearman(truth, scores).ok(),
        performance: truth.get(best).copied(),
        regret: metrics::regret(truth, scores).ok(),
        regret_at: RegretAt {
            at1: at(1),
            at5: at(5),
            at10: at(10),
        },
    }
}
