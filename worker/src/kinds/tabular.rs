//! The tabular approximator's kinds, on `ope::tabular` (the reference study's appendix
//! pipeline): FQI candidates, π̂_b by counts, WIS, the maximum-likelihood AM, FQE and WDR-FQE.
//!
//! The state space is the dataset's ([`TabularSpace`]): the sepsis layout for the simulator's
//! header, else the dataset's `n_states` plus an absorbing sink; γ is the dataset's. Candidate
//! policies list one action per dataset state.
//!
//! An estimate that is undefined (every importance weight zero) is reported as undefined with
//! its reason ([`ope::undefined`]): the coordinator leaves the candidate out of selection
//! instead of failing the whole study. (Within a defined estimate's bootstrap, a replicate
//! whose weights are all zero is scored `G_min`, the lowest possible return.)

use std::sync::Arc;

use ope::dataset::{Convention, Dataset};
use ope::policy::TabularPolicy;
use ope::tabular::am::ApproximateModel;
use ope::tabular::behavior::{behaviour_policy, softened_policy};
use ope::tabular::fitted::{fqe, fqe_value, fqi, policy_values};
use ope::tabular::importance::{
    candidate_behaviour_probs, outcome, wdr, wdr_terms, wis, wis_terms,
};
use ope::tabular::space::TabularSpace;
use ope::tabular::{TabularData, TabularError, TabularOptions};
use ope::undefined::Estimate;
use opesel_protocol::jobs::{
    AmSpec, CandidatePolicy, CandidateScore, FitModelSpec, FqeRefitSpec, FqeSpec, JobResult,
    TrainCandidatesSpec, TrainedPolicy, UndefinedScore, WdrFqeSpec, WisSpec,
};
use opesel_protocol::{Approximator, ArtifactHash};

use super::common;
use super::uncertainty::Bootstrap;
use crate::artifacts::{
    Policy, TabularAmArtifact, TabularBehaviorArtifact, TabularGreedyPolicy, TabularQArtifact,
};
use crate::runner::{JobInputs, JobOutput, OutputArtifacts};
use crate::{CancelFlag, JobError};

fn convention(c: opesel_protocol::Convention) -> Convention {
    match c {
        opesel_protocol::Convention::Native => Convention::Native,
        opesel_protocol::Convention::TangWiens2021 => Convention::TangWiens2021,
    }
}

fn invalid(what: &str) -> impl Fn(TabularError) -> JobError + '_ {
    move |e| JobError::InvalidInput(format!("{what}: {e}"))
}

/// The dataset, its state space and options and its grouped rows.
struct Prepared {
    space: TabularSpace,
    opts: TabularOptions,
    data: TabularData,
    dataset: Arc<Dataset>,
}

fn prepare(
    inputs: &JobInputs,
    hash: &ArtifactHash,
    conv: opesel_protocol::Convention,
) -> Result<Prepared, JobError> {
    prepare_dataset(common::dataset(inputs, hash)?, conv)
}

fn prepare_dataset(
    dataset: Arc<Dataset>,
    conv: opesel_protocol::Convention,
) -> Result<Prepared, JobError> {
    let space = TabularSpace::of(&dataset, convention(conv)).map_err(invalid("dataset"))?;
    let rows = space.rows(&dataset).map_err(invalid("dataset rows"))?;
    let opts = space.options.clone();
    let data = TabularData::new(&rows, &opts).map_err(invalid("dataset rows"))?;
    Ok(Prepared {
        space,
        opts,
        data,
        dataset,
    })
}

fn candidate_actions(
    inputs: &JobInputs,
    candidate: &CandidatePolicy,
    prepared: &Prepared,
) -> Result<Vec<u32>, JobError> {
    match common::policy(inputs, candidate, Approximator::Tabular, &prepared.dataset)? {
        Policy::Tabular(table) => prepared
            .space
            .pad(&table.greedy_actions())
            .map_err(invalid("candidate policy")),
        Policy::Table(_) => Err(JobError::InvalidInput(
            "the tabular estimators do not take action tables (use the neural approximator)".into(),
        )),
        Policy::Onnx(_) => Err(JobError::InvalidInput(
            "the tabular estimators do not take ONNX models (use the neural approximator)".into(),
        )),
        Policy::Neural(_) => Err(JobError::Internal(
            "tabular policy decoded as neural".into(),
        )),
    }
}

/// A ratio estimate's typed outcome: undefined (no support, not finite) or its value; any
/// other error is invalid input.
fn estimate(
    r: Result<f64, TabularError>,
    estimator: &'static str,
    data: &TabularData,
) -> Result<Estimate, JobError> {
    outcome(r, estimator, data).map_err(|e| JobError::InvalidInput(e.to_string()))
}

fn output(result: JobResult, artifacts: OutputArtifacts) -> Result<JobOutput, JobError> {
    Ok(JobOutput { result, artifacts })
}

/// `train_candidates`: tabular FQI, one greedy policy per requested snapshot.
pub(crate) fn train_candidates(
    spec: &TrainCandidatesSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    common::check_snapshots(&spec.snapshots, &spec.candidates, spec.iterations)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    cancel.check()?;
    let tables = fqi(&p.data, &p.opts, spec.iterations as usize);
    let mut artifacts = OutputArtifacts::new();
    let mut policies = Vec::with_capacity(spec.snapshots.len());
    for (&k, &candidate) in spec.snapshots.iter().zip(&spec.candidates) {
        let table = tables
            .get(k as usize)
            .ok_or_else(|| JobError::Internal(format!("FQI returned no table {k}")))?;
        let actions = p.space.greedy(table);
        let policy = artifacts.add(TabularGreedyPolicy::new(actions, p.opts.n_actions).to_bytes());
        policies.push(TrainedPolicy { candidate, policy });
    }
    output(JobResult::TrainCandidates { policies }, artifacts)
}

/// `fit_behavior`: π̂_b by counts.
pub(crate) fn fit_behavior(spec: &FitModelSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let pi_b = behaviour_policy(&p.data, &p.opts).map_err(invalid("behaviour policy"))?;
    let mut artifacts = OutputArtifacts::new();
    let model = artifacts.add_json(&TabularBehaviorArtifact::new(&pi_b))?;
    output(JobResult::FitBehavior { model }, artifacts)
}

fn behaviour(
    inputs: &JobInputs,
    hash: &ArtifactHash,
    opts: &TabularOptions,
) -> Result<TabularPolicy, JobError> {
    let pi_b = TabularBehaviorArtifact::decode(inputs.bytes(hash)?)?;
    if pi_b.n_states() != opts.n_states || pi_b.n_actions() != opts.n_actions {
        return Err(JobError::InvalidInput(format!(
            "behaviour model is {} × {}, the data {} × {}",
            pi_b.n_states(),
            pi_b.n_actions(),
            opts.n_states,
            opts.n_actions
        )));
    }
    Ok(pi_b)
}

/// `wis`: every candidate against one π̂_b.
pub(crate) fn wis_all(
    spec: &WisSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    let mut p = prepare(inputs, &spec.dataset, spec.convention)?;
    common::check_epsilon(spec.epsilon)?;
    p.opts.epsilon = spec.epsilon;
    let pi_b = behaviour(inputs, &spec.behavior_model, &p.opts)?;
    let boot = Bootstrap::new(spec.uncertainty.as_ref(), p.data.n_episodes())?;
    let mut scores = Vec::with_capacity(spec.candidates.len());
    let mut undefined = Vec::new();
    for c in &spec.candidates {
        cancel.check()?;
        let actions = candidate_actions(inputs, c, &p)?;
        let pi_e = softened_policy(&actions, &p.opts).map_err(invalid("evaluation policy"))?;
        let value = wis(&p.data, &pi_b, &pi_e, &p.opts).map(|w| w.value);
        let score = match estimate(value, "WIS", &p.data)? {
            Ok(score) => score,
            Err(u) => {
                undefined.push(UndefinedScore {
                    candidate: c.candidate,
                    undefined: common::undefined(&u),
                });
                continue;
            }
        };
        let uncertainty = match &boot {
            None => None,
            Some(b) => {
                let (weights, returns) =
                    wis_terms(&p.data, &pi_b, &pi_e, &p.opts).map_err(invalid("WIS"))?;
                let probs = candidate_behaviour_probs(&p.data, &pi_b, &actions);
                Some(b.wis(&weights, &returns, probs, p.opts.g_min)?)
            }
        };
        scores.push(CandidateScore {
            candidate: c.candidate,
            score,
            uncertainty,
        });
    }
    output(JobResult::Wis { scores, undefined }, OutputArtifacts::new())
}

/// `fit_am_models`: the maximum-likelihood MDP of the data.
pub(crate) fn fit_am_models(
    spec: &FitModelSpec,
    inputs: &JobInputs,
) -> Result<JobOutput, JobError> {
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let am = ApproximateModel::fit(&p.data, &p.opts).map_err(invalid("approximate model"))?;
    let mut artifacts = OutputArtifacts::new();
    let model = artifacts.add_json(&TabularAmArtifact::new(&am))?;
    output(JobResult::FitAmModels { model }, artifacts)
}

/// `am`: the candidate's exact value in the fitted MDP (infinite horizon: the tabular AM is
/// solved exactly, so the spec's rollout horizon does not apply).
pub(crate) fn am(spec: &AmSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let model = TabularAmArtifact::decode(inputs.bytes(&spec.am_model)?)?;
    if model.model.n_states() != p.opts.n_states || model.model.n_actions() != p.opts.n_actions {
        return Err(JobError::InvalidInput(
            "AM model does not fit the data".into(),
        ));
    }
    let actions = candidate_actions(inputs, &spec.candidate, &p)?;
    let score = model
        .value(&actions, p.opts.gamma)
        .map_err(invalid("AM value"))?;
    let uncertainty = match Bootstrap::new(spec.uncertainty.as_ref(), p.data.n_episodes())? {
        None => None,
        Some(b) => {
            let v = model
                .values(&actions, p.opts.gamma)
                .map_err(invalid("AM value"))?;
            Some(b.initial_states(&at_initial_states(&p.data, &v))?)
        }
    };
    output(
        JobResult::Am {
            score: Some(score),
            uncertainty,
            undefined: None,
        },
        OutputArtifacts::new(),
    )
}

/// `fqe`: tabular FQE with `horizon` iterations; Q̂ is kept for WDR.
pub(crate) fn fqe_one(spec: &FqeSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let (p, actions, q, score) = fqe_fit(p, spec.horizon, inputs, &spec.candidate)?;
    let uncertainty = match Bootstrap::new(spec.uncertainty.as_ref(), p.data.n_episodes())? {
        None => None,
        Some(b) => {
            let v = policy_values(&q, &actions, p.opts.n_actions);
            Some(b.initial_states(&at_initial_states(&p.data, &v))?)
        }
    };
    let mut artifacts = OutputArtifacts::new();
    let q_model =
        artifacts.add_json(&TabularQArtifact::new(q, p.opts.n_states, p.opts.n_actions))?;
    output(
        JobResult::Fqe {
            score: Some(score),
            q_model,
            uncertainty,
            undefined: None,
        },
        artifacts,
    )
}

/// FQE of a candidate on prepared data: the data with its FQE iterations set, the candidate's
/// actions, Q̂ and the estimate.
fn fqe_fit(
    mut p: Prepared,
    horizon: u32,
    inputs: &JobInputs,
    candidate: &CandidatePolicy,
) -> Result<(Prepared, Vec<u32>, Vec<f64>, f64), JobError> {
    if horizon == 0 {
        return Err(JobError::InvalidInput(
            "FQE needs a horizon of at least 1".into(),
        ));
    }
    p.opts.fqe_iterations = horizon as usize;
    let actions = candidate_actions(inputs, candidate, &p)?;
    let q = fqe(&p.data, &p.opts, &actions).map_err(invalid("FQE"))?;
    let mu_hat = p.data.initial_distribution(p.opts.n_states);
    let score = fqe_value(&q, &actions, &mu_hat, p.opts.n_actions);
    Ok((p, actions, q, score))
}

/// `fqe_refit`: FQE of the candidate on the spec's resample of the validation episodes.
pub(crate) fn fqe_refit(spec: &FqeRefitSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let p = prepare_dataset(
        Arc::new(common::refit_dataset(inputs, spec)?),
        spec.convention,
    )?;
    let (_, _, _, score) = fqe_fit(p, spec.horizon, inputs, &spec.candidate)?;
    output(
        JobResult::FqeRefit {
            replicate: spec.replicate,
            score,
        },
        OutputArtifacts::new(),
    )
}

/// `wdr_fqe`: WDR with the candidate's FQE Q̂ and `V̂ = Q̂(s, π(s))`.
pub(crate) fn wdr_fqe(spec: &WdrFqeSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let mut p = prepare(inputs, &spec.dataset, spec.convention)?;
    common::check_epsilon(spec.epsilon)?;
    p.opts.epsilon = spec.epsilon;
    let pi_b = behaviour(inputs, &spec.behavior_model, &p.opts)?;
    let q = TabularQArtifact::decode(
        inputs.bytes(&spec.q_model)?,
        p.opts.n_states,
        p.opts.n_actions,
    )?;
    let actions = candidate_actions(inputs, &spec.candidate, &p)?;
    let pi_e = softened_policy(&actions, &p.opts).map_err(invalid("evaluation policy"))?;
    let v = policy_values(&q, &actions, p.opts.n_actions);
    let point = wdr(&p.data, &pi_b, &pi_e, &q, &v, &p.opts);
    let score = match estimate(point, "WDR-FQE", &p.data)? {
        Ok(score) => score,
        Err(u) => {
            let result = JobResult::WdrFqe {
                score: None,
                uncertainty: None,
                undefined: Some(common::undefined(&u)),
            };
            return output(result, OutputArtifacts::new());
        }
    };
    let uncertainty = match Bootstrap::new(spec.uncertainty.as_ref(), p.data.n_episodes())? {
        None => None,
        Some(b) => {
            let terms =
                wdr_terms(&p.data, &pi_b, &pi_e, &q, &v, &p.opts).map_err(invalid("WDR"))?;
            let probs = candidate_behaviour_probs(&p.data, &pi_b, &actions);
            Some(b.wdr(&terms, probs)?)
        }
    };
    output(
        JobResult::WdrFqe {
            score: Some(score),
            uncertainty,
            undefined: None,
        },
        OutputArtifacts::new(),
    )
}

/// Per-state values read at each episode's initial state (what FQE's and AM's bootstrap over
/// initial states resamples).
fn at_initial_states(data: &TabularData, values: &[f64]) -> Vec<f64> {
    data.initial_states()
        .iter()
        .map(|&s| values[s as usize])
        .collect()
}
