//! The neural approximator's kinds, on `ope::neural` with the network settings the job spec
//! carries ([`NetworkSettings`], by default the reference study's, spec §3.1 and §4): FQI
//! candidates of the requested architecture; π̂_b, AM's models and FQE's Q̂ of the auxiliary
//! widths (one hidden layer of 1000 units with Adam 1e-3 by default), whatever the candidate.
//!
//! Each job's seed drives its shuffles; the Glorot initialisation uses seed 0 for every fit,
//! as the reference reset its seed before building each network.

use ope::dataset::{Convention, Dataset, DistinctRows, Transitions};
use std::sync::Arc;

use ope::neural::{
    am_values, am_values_sampled, am_values_with, candidate_behaviour_probs, fit_am, fit_behaviour,
    fqe, fqe_of, fqi, initial_state_values, logged_behaviour_probs, wdr, wdr_stochastic, wdr_terms,
    wis, wis_episode_terms, wis_stochastic, AmModels, BehaviourModel, EpisodeSlots, FqeConfig,
    FqeShared, FqiConfig, FqiRun, NetSettings, NeuralError, PolicyRows, Speedups,
    AM_SAMPLED_ROLLOUTS,
};
use ope::nn::{FitConfig, FitReport, Mlp};
use ope::onnx::OnnxPolicy;
use ope::policy::ActionTable;
use ope::undefined::{finite, Undefined};
use opesel_protocol::jobs::{
    AmSpec, CandidatePolicy, CandidateScore, FitModelSpec, FqeRefitSpec, FqeSpec, JobResult,
    TrainCandidatesSpec, TrainedPolicy, UndefinedScore, WdrFqeSpec, WisSpec,
};
use opesel_protocol::networks::NetworkSettings;
use opesel_protocol::{Approximator, ArtifactHash};

use super::common;
use super::uncertainty::Bootstrap;
use crate::artifacts::{decode_neural_am, encode_neural_am, LoggedBehaviorArtifact, Policy};
use crate::runner::{JobInputs, JobOutput, OutputArtifacts};
use crate::{CancelFlag, JobError};

fn convention(c: opesel_protocol::Convention) -> Convention {
    match c {
        opesel_protocol::Convention::Native => Convention::Native,
        opesel_protocol::Convention::TangWiens2021 => Convention::TangWiens2021,
    }
}

/// A kernel error as a job error: a cancelled fit is [`JobError::Cancelled`], anything else
/// is invalid input.
fn invalid(what: &'static str) -> impl Fn(NeuralError) -> JobError {
    move |e| {
        if e.is_cancelled() {
            JobError::Cancelled
        } else {
            JobError::InvalidInput(format!("{what}: {e}"))
        }
    }
}

/// Refuses settings the coordinator would have rejected (a spec that bypassed it).
fn check_networks(n: &NetworkSettings) -> Result<(), JobError> {
    n.validate()
        .map_err(|e| JobError::InvalidInput(format!("networks.{e}")))
}

/// A network with the given hidden widths, learning rate and epochs, and the spec's patience
/// and batch size (the other fit settings are the common Keras ones).
fn net_settings(
    n: &NetworkSettings,
    hidden: Vec<usize>,
    learning_rate: f64,
    max_epochs: u32,
    shuffle_seed: u64,
    cancel: &CancelFlag,
) -> NetSettings {
    NetSettings {
        hidden,
        fit: FitConfig {
            learning_rate,
            max_epochs: max_epochs as usize,
            patience: n.patience as usize,
            batch_size: n.batch_size as usize,
            shuffle_seed,
            cancel: Some(cancel.token()),
            ..FitConfig::default()
        },
        init_seed: 0,
    }
}

/// The auxiliary network (π̂_b, AM's models, FQE's Q̂) of the spec.
fn aux_net(n: &NetworkSettings, seed: u64, cancel: &CancelFlag) -> NetSettings {
    let hidden = n.auxiliary_hidden.iter().map(|&u| u as usize).collect();
    net_settings(
        n,
        hidden,
        n.auxiliary_learning_rate,
        n.auxiliary_max_epochs,
        seed,
        cancel,
    )
}

/// Distinct-row prediction is exact and always on; the approximate speed-ups as asked.
fn speedups(n: &NetworkSettings) -> Speedups {
    Speedups {
        distinct_rows: true,
        merge_rows: n.merge_rows,
        warm_start: n.warm_start,
    }
}

/// Most weights and biases of one network a job may build: 2^28 f32 parameters are 1 GiB,
/// and Adam keeps two more copies. A bigger network (a huge `n_actions` or `feature_dim` in a
/// dataset, or the widest layers stacked deep) fails its job with this message instead of
/// aborting the worker on an allocation it cannot satisfy.
pub(crate) const MAX_NETWORK_PARAMS: u64 = 1 << 28;
/// Most activations of one minibatch (rows × the sum of the layer widths), 4 GiB of f32.
pub(crate) const MAX_BATCH_ACTIVATIONS: u64 = 1 << 30;

/// Checks, before anything is allocated, that a network with `hidden` layers on this data's
/// features and actions fits the bounds. Inputs and outputs are both taken as
/// `feature_dim + n_actions`, the largest any of the study's networks has (AM's dynamics
/// model reads features and a one-hot action and predicts features).
fn check_size(p: &Prepared, hidden: &[usize], batch_size: u32) -> Result<(), JobError> {
    let io = (p.dataset.feature_dim as u64).saturating_add(p.dataset.n_actions as u64);
    let mut widths = vec![io];
    widths.extend(hidden.iter().map(|&h| h as u64));
    widths.push(io);
    let params = widths
        .windows(2)
        .map(|w| w[0].saturating_mul(w[1]).saturating_add(w[1]))
        .fold(0u64, u64::saturating_add);
    let activations = widths
        .iter()
        .fold(0u64, |a, &w| a.saturating_add(w))
        .saturating_mul(u64::from(batch_size).max(1));
    if params > MAX_NETWORK_PARAMS || activations > MAX_BATCH_ACTIVATIONS {
        return Err(JobError::InvalidInput(format!(
            "a network of hidden widths {hidden:?} on {} features and {} actions needs {params} \
             parameters and {activations} activations per minibatch; the worker builds at most \
             {MAX_NETWORK_PARAMS} and {MAX_BATCH_ACTIVATIONS}",
            p.dataset.feature_dim, p.dataset.n_actions
        )));
    }
    Ok(())
}

/// [`check_size`] for the auxiliary networks of the spec.
fn check_aux_size(p: &Prepared, n: &NetworkSettings) -> Result<(), JobError> {
    let hidden: Vec<usize> = n.auxiliary_hidden.iter().map(|&u| u as usize).collect();
    check_size(p, &hidden, n.batch_size)
}

struct Prepared {
    dataset: Arc<Dataset>,
    tr: Transitions,
    convention: Convention,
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
    let convention = convention(conv);
    let tr = ope::sepsis::nn_transitions(&dataset, convention);
    ope::neural::check_transitions(&tr, dataset.n_actions).map_err(invalid("dataset"))?;
    Ok(Prepared {
        dataset,
        tr,
        convention,
    })
}

/// A neural study's candidate: greedy (a Q network, or an ONNX model giving Q-values or an
/// action), ε-softened in the ratios and bootstrapped; or stochastic (an action table, or an
/// ONNX model giving logits or probabilities), its `π(a|x)` used as given.
enum Candidate {
    Greedy(Greedy),
    Stochastic(Stochastic),
}

/// A deterministic candidate over state features.
enum Greedy {
    Net(Mlp),
    Onnx(Arc<OnnxPolicy>),
}

/// A stochastic candidate.
enum Stochastic {
    /// Probabilities on the dataset's steps only.
    Table(ActionTable),
    /// Probabilities on any state.
    Onnx(Arc<OnnxPolicy>),
}

/// Which rows of the transitions a stochastic candidate is asked about.
#[derive(Clone, Copy)]
enum At {
    /// Each transition's state `x`.
    X,
    /// Each transition's successor `x'`.
    XNext,
    /// Each episode's initial state.
    Init,
}

impl Stochastic {
    /// `π(· | row)` on the rows `at` of `p` (`rows × n_actions`).
    fn probs(&self, p: &Prepared, at: At, candidate: u32) -> Result<Vec<f64>, JobError> {
        match self {
            Stochastic::Table(table) => {
                let steps = p.dataset.transition_step_rows();
                Ok(table.gather(match at {
                    At::X => &steps.x,
                    At::XNext => &steps.x_next,
                    At::Init => &steps.init,
                }))
            }
            Stochastic::Onnx(model) => {
                let x = match at {
                    At::X => &p.tr.x,
                    At::XNext => &p.tr.x_next,
                    At::Init => &p.tr.x_init,
                };
                DistinctFeatures::new(x, p.tr.feature_dim).probs(
                    model,
                    p.dataset.n_actions,
                    candidate,
                )
            }
        }
    }
}

/// An ONNX evaluation error as the job's invalid input, naming the candidate.
fn onnx_error(candidate: u32) -> impl Fn(ope::onnx::OnnxError) -> JobError {
    move |e| JobError::InvalidInput(format!("candidate {candidate}: ONNX policy: {e}"))
}

fn candidate(
    inputs: &JobInputs,
    candidate: &CandidatePolicy,
    p: &Prepared,
) -> Result<Candidate, JobError> {
    let native = |what: &str| {
        if p.convention != Convention::Native {
            return Err(JobError::InvalidInput(format!(
                "candidate {}: {what} need the native convention",
                candidate.candidate
            )));
        }
        Ok(())
    };
    match common::policy(inputs, candidate, Approximator::Neural, &p.dataset)? {
        Policy::Neural(net) => Ok(Candidate::Greedy(Greedy::Net(net))),
        Policy::Onnx(model) if !model.is_stochastic() => Ok(Candidate::Greedy(Greedy::Onnx(model))),
        Policy::Onnx(model) => {
            native("stochastic ONNX policies (logits, probs)")?;
            Ok(Candidate::Stochastic(Stochastic::Onnx(model)))
        }
        Policy::Table(table) => {
            native("action tables")?;
            Ok(Candidate::Stochastic(Stochastic::Table(table)))
        }
        Policy::Tabular(_) => Err(JobError::Internal(
            "neural policy decoded as tabular".into(),
        )),
    }
}

/// Feature rows deduplicated once, so that a candidate's greedy actions cost one forward pass
/// per distinct row (sepsis: at most 1442 distinct of ~10⁵ rows) instead of one per row; the
/// actions are identical.
struct DistinctFeatures(DistinctRows);

impl DistinctFeatures {
    fn new(x: &[f32], feature_dim: usize) -> Self {
        DistinctFeatures(DistinctRows::from_rows(x, feature_dim))
    }

    /// The greedy action of `policy` on every source row (first maximum for Q-values).
    fn greedy(
        &self,
        policy: &Greedy,
        n_actions: usize,
        candidate: u32,
    ) -> Result<Vec<u32>, JobError> {
        let actions = match policy {
            Greedy::Net(net) => {
                ope::neural::greedy_actions(&net.predict(&self.0.x), net.shape().outputs)
            }
            Greedy::Onnx(model) => model
                .greedy_actions(&self.0.x, n_actions)
                .map_err(onnx_error(candidate))?,
        };
        Ok(self.0.gather(&actions))
    }

    /// `π(· | row)` of an ONNX model on every source row (`rows × n_actions`).
    fn probs(
        &self,
        model: &OnnxPolicy,
        n_actions: usize,
        candidate: u32,
    ) -> Result<Vec<f64>, JobError> {
        let distinct = model
            .probs(&self.0.x, n_actions)
            .map_err(onnx_error(candidate))?;
        let mut out = Vec::with_capacity(self.0.row_index.len() * n_actions);
        for &i in &self.0.row_index {
            let i = i as usize;
            out.extend_from_slice(&distinct[i * n_actions..(i + 1) * n_actions]);
        }
        Ok(out)
    }
}

/// π_b's probabilities (`rows × n_actions`) on the rows of `p`: the dataset's logged
/// propensities when the behaviour artifact says so, else the fitted model's softmax.
fn behaviour_probs(
    inputs: &JobInputs,
    hash: &ArtifactHash,
    p: &Prepared,
) -> Result<Vec<f64>, JobError> {
    let bytes = inputs.bytes(hash)?;
    if let Some(table) = ActionTable::decode(bytes) {
        // A logged behaviour table: its rows at each transition's state.
        let table = table.map_err(|m| JobError::InvalidInput(format!("behaviour table: {m}")))?;
        if p.convention != Convention::Native || table.n_rows != p.dataset.n_steps() {
            return Err(JobError::InvalidInput(
                "the behaviour table does not fit the dataset (native convention, one row per step)"
                    .into(),
            ));
        }
        return Ok(table.gather(&p.dataset.transition_step_rows().x));
    }
    if LoggedBehaviorArtifact::decode(bytes).is_some() {
        if p.convention != Convention::Native {
            return Err(JobError::InvalidInput(
                "logged propensities need the native convention".into(),
            ));
        }
        let logged = p.dataset.transition_propensities().map_err(|e| {
            JobError::InvalidInput(format!("dataset: {}: {e}", e.field().unwrap_or_default()))
        })?;
        return Ok(logged_behaviour_probs(
            &p.tr.actions,
            &logged,
            p.dataset.n_actions,
        ));
    }
    Ok(behaviour(inputs, hash, p)?.probs(&p.tr.x))
}

fn behaviour(
    inputs: &JobInputs,
    hash: &ArtifactHash,
    p: &Prepared,
) -> Result<BehaviourModel, JobError> {
    let net = Mlp::from_bytes(inputs.bytes(hash)?)
        .map_err(|e| JobError::InvalidInput(format!("behaviour model: {e}")))?;
    if net.shape().inputs != p.dataset.feature_dim || net.shape().outputs != p.dataset.n_actions {
        return Err(JobError::InvalidInput(
            "behaviour model does not fit the data's features and actions".into(),
        ));
    }
    Ok(BehaviourModel {
        net,
        // The report of the fit is not part of the artifact; only the network is used here.
        report: FitReport {
            epochs: 0,
            train_loss: Vec::new(),
            val_loss: Vec::new(),
            best_epoch: None,
            stopped_early: false,
            restored: false,
        },
    })
}

/// `train_candidates`: one FQI run of the requested architecture, a Q network per snapshot.
pub(crate) fn train_candidates(
    spec: &TrainCandidatesSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    let dataset = common::dataset(inputs, &spec.dataset)?;
    let run = fqi_run(spec, dataset, cancel)?;
    let max = spec.networks.fqi_max_epochs as usize;
    let stopped = run.epochs.iter().filter(|&&e| e < max).count();
    tracing::info!(
        layers = spec.layers,
        units = spec.units,
        learning_rate = spec.learning_rate,
        fits = run.epochs.len(),
        stopped_early = stopped,
        epochs = run.epochs.iter().sum::<usize>(),
        "FQI trained"
    );
    let mut artifacts = OutputArtifacts::new();
    let mut policies = Vec::with_capacity(spec.snapshots.len());
    for (&k, &candidate) in spec.snapshots.iter().zip(&spec.candidates) {
        let net = run
            .snapshots
            .iter()
            .find(|(it, _)| *it == k as usize)
            .map(|(_, net)| net)
            .ok_or_else(|| JobError::Internal(format!("FQI kept no snapshot {k}")))?;
        let policy = artifacts.add(net.to_bytes());
        policies.push(TrainedPolicy { candidate, policy });
    }
    Ok(JobOutput {
        result: JobResult::TrainCandidates { policies },
        artifacts,
    })
}

/// The FQI run of a neural `train_candidates` job on its (decoded) training dataset, with the
/// epochs every fit ran: what the job trains, for tools and tests that need more than the
/// kept networks (a fit that ran fewer than `networks.fqi_max_epochs` epochs was ended by
/// early stopping).
pub fn fqi_run(
    spec: &TrainCandidatesSpec,
    dataset: impl Into<Arc<Dataset>>,
    cancel: &CancelFlag,
) -> Result<FqiRun, JobError> {
    common::check_snapshots(&spec.snapshots, &spec.candidates, spec.iterations)?;
    if spec.layers == 0 || spec.units == 0 {
        return Err(JobError::InvalidInput(
            "a neural candidate needs layers and units ≥ 1".into(),
        ));
    }
    if !(spec.learning_rate.is_finite() && spec.learning_rate > 0.0) {
        return Err(JobError::InvalidInput(format!(
            "learning rate {} must be positive",
            spec.learning_rate
        )));
    }
    check_networks(&spec.networks)?;
    let p = prepare_dataset(dataset.into(), spec.convention)?;
    check_size(
        &p,
        &vec![spec.units as usize; spec.layers as usize],
        spec.networks.batch_size,
    )?;
    cancel.check()?;
    let mut cfg = FqiConfig::paper(
        vec![spec.units as usize; spec.layers as usize],
        spec.learning_rate,
        p.convention,
    );
    cfg.net = net_settings(
        &spec.networks,
        vec![spec.units as usize; spec.layers as usize],
        spec.learning_rate,
        spec.networks.fqi_max_epochs,
        0,
        cancel,
    );
    cfg.speedups = speedups(&spec.networks);
    cfg.iterations = spec.iterations as usize;
    cfg.snapshots = spec.snapshots.iter().map(|&k| k as usize).collect();
    cfg.gamma = p.dataset.gamma;
    cfg.n_actions = p.dataset.n_actions;
    cfg.seed = spec.seed;
    fqi(&p.tr, &cfg).map_err(invalid("FQI"))
}

/// `fit_behavior`: the softmax classifier π̂_b.
pub(crate) fn fit_behavior(
    spec: &FitModelSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    check_networks(&spec.networks)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    check_aux_size(&p, &spec.networks)?;
    let model = fit_behaviour(
        &p.tr,
        p.dataset.n_actions,
        &aux_net(&spec.networks, spec.seed, cancel),
    )
    .map_err(invalid("behaviour model"))?;
    let mut artifacts = OutputArtifacts::new();
    let model = artifacts.add(model.net.to_bytes());
    Ok(JobOutput {
        result: JobResult::FitBehavior { model },
        artifacts,
    })
}

/// `wis`: every candidate against one π̂_b.
pub(crate) fn wis_all(
    spec: &WisSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    common::check_epsilon(spec.epsilon)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let probs = behaviour_probs(inputs, &spec.behavior_model, &p)?;
    let slots = EpisodeSlots::new(&p.tr, p.convention);
    let rows = DistinctFeatures::new(&p.tr.x, p.tr.feature_dim);
    let boot = Bootstrap::new(spec.uncertainty.as_ref(), slots.episodes.len())?;
    let (gamma, n_actions) = (p.dataset.gamma, p.dataset.n_actions);
    let mut scores = Vec::with_capacity(spec.candidates.len());
    let mut undefined = Vec::new();
    for c in &spec.candidates {
        cancel.check()?;
        let (estimate, greedy) = match candidate(inputs, c, &p)? {
            Candidate::Greedy(policy) => {
                let actions = rows.greedy(&policy, n_actions, c.candidate)?;
                let w = wis(
                    &p.tr,
                    &slots,
                    &probs,
                    &actions,
                    spec.epsilon,
                    gamma,
                    n_actions,
                );
                (w, Some(actions))
            }
            Candidate::Stochastic(policy) => (
                wis_stochastic(
                    &p.tr,
                    &slots,
                    &probs,
                    &policy.probs(&p, At::X, c.candidate)?,
                    gamma,
                    n_actions,
                ),
                None,
            ),
        };
        let estimate = estimate.map_err(invalid("WIS"))?;
        // No supported episode (the reference's 0) or a non-finite value: undefined.
        let score = match estimate.outcome(slots.episodes.len()) {
            Ok(score) => score,
            Err(u) => {
                undefined.push(UndefinedScore {
                    candidate: c.candidate,
                    undefined: common::undefined(&u),
                });
                continue;
            }
        };
        // The bootstrap covers greedy candidates; stochastic ones are scored without it.
        let uncertainty = match (&boot, greedy) {
            (None, _) | (_, None) => None,
            (Some(b), Some(actions)) => {
                let (weights, returns) = wis_episode_terms(
                    &p.tr,
                    &slots,
                    &probs,
                    &actions,
                    spec.epsilon,
                    gamma,
                    n_actions,
                )
                .map_err(invalid("WIS"))?;
                let support = candidate_behaviour_probs(&slots, &probs, &actions, n_actions);
                // An undefined replicate is 0, as the point estimate would be.
                Some(b.wis(&weights, &returns, support, 0.0)?)
            }
        };
        scores.push(CandidateScore {
            candidate: c.candidate,
            score,
            uncertainty,
        });
    }
    Ok(JobOutput {
        result: JobResult::Wis { scores, undefined },
        artifacts: OutputArtifacts::new(),
    })
}

/// `fit_am_models`: AM's dynamics and reward networks.
pub(crate) fn fit_am_models(
    spec: &FitModelSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    check_networks(&spec.networks)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    check_aux_size(&p, &spec.networks)?;
    let models = fit_am(
        &p.tr,
        p.dataset.n_actions,
        p.convention,
        &aux_net(&spec.networks, spec.seed, cancel),
    )
    .map_err(invalid("AM models"))?;
    let mut artifacts = OutputArtifacts::new();
    let model = artifacts.add(encode_neural_am(&models));
    Ok(JobOutput {
        result: JobResult::FitAmModels { model },
        artifacts,
    })
}

/// `am`: `horizon`-step rollouts of the candidate in the fitted models.
pub(crate) fn am(spec: &AmSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let models = decode_neural_am(inputs.bytes(&spec.am_model)?)?;
    let d = p.dataset.feature_dim;
    if models.dynamics.shape().inputs != d || models.reward.shape().inputs != d {
        return Err(JobError::InvalidInput(
            "AM models do not fit the data's features".into(),
        ));
    }
    let c = spec.candidate.candidate;
    let (horizon, gamma) = (spec.horizon as usize, p.dataset.gamma);
    check_am_actions(&models, p.dataset.n_actions)?;
    let n_actions = p.dataset.n_actions;
    let values = match candidate(inputs, &spec.candidate, &p)? {
        Candidate::Greedy(Greedy::Net(net)) => {
            Ok(am_values(&models, &net, &p.tr.x_init, horizon, gamma))
        }
        Candidate::Greedy(Greedy::Onnx(model)) => {
            am_values_with(&models, &p.tr.x_init, horizon, gamma, |x| {
                model
                    .greedy_actions(x, n_actions)
                    .map_err(|e| e.to_string())
            })
        }
        Candidate::Stochastic(Stochastic::Onnx(model)) => am_values_sampled(
            &models,
            &p.tr.x_init,
            horizon,
            gamma,
            AM_SAMPLED_ROLLOUTS,
            AM_SAMPLING_SEED,
            |x| model.probs(x, n_actions).map_err(|e| e.to_string()),
        ),
        Candidate::Stochastic(Stochastic::Table(_)) => {
            return Err(JobError::InvalidInput(format!(
                "candidate {c}: AM rolls a policy out in its fitted model, reaching states an \
                 action table does not cover"
            )))
        }
    }
    .map_err(|e| JobError::InvalidInput(format!("candidate {c}: AM rollout: {e}")))?;
    let score = if values.is_empty() {
        0.0
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    };
    am_output(spec, &p, score, values)
}

/// The seed of AM's action draws for a stochastic candidate (fixed: the same job gives the
/// same score).
const AM_SAMPLING_SEED: u64 = 0;

/// AM's models must predict the data's actions (a rollout indexes them by action).
fn check_am_actions(models: &AmModels, n_actions: usize) -> Result<(), JobError> {
    let d = models.dynamics.shape().inputs.max(1);
    if models.dynamics.shape().outputs != n_actions * d {
        return Err(JobError::InvalidInput(
            "AM models do not fit the data's actions".into(),
        ));
    }
    Ok(())
}

/// The `am` result from the mean rollout value and, when asked, its bootstrap over the
/// initial states' `values`.
fn am_output(
    spec: &AmSpec,
    p: &Prepared,
    score: f64,
    values: Vec<f64>,
) -> Result<JobOutput, JobError> {
    if let Err(u) = finite("AM", score, Some("the model rollouts diverged")) {
        return Ok(JobOutput {
            result: JobResult::Am {
                score: None,
                uncertainty: None,
                undefined: Some(common::undefined(&u)),
            },
            artifacts: OutputArtifacts::new(),
        });
    }
    let uncertainty = match Bootstrap::new(spec.uncertainty.as_ref(), p.tr.n_episodes())? {
        None => None,
        Some(b) => Some(b.initial_states(&values)?),
    };
    Ok(JobOutput {
        result: JobResult::Am {
            score: Some(score),
            uncertainty,
            undefined: None,
        },
        artifacts: OutputArtifacts::new(),
    })
}

/// `fqe`: `horizon` FQE iterations; Q̂ is kept for WDR.
pub(crate) fn fqe_one(
    spec: &FqeSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    if spec.horizon == 0 {
        return Err(JobError::InvalidInput(
            "FQE needs a horizon of at least 1".into(),
        ));
    }
    check_networks(&spec.networks)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    check_aux_size(&p, &spec.networks)?;
    let cand = candidate(inputs, &spec.candidate, &p)?;
    let cfg = fqe_config(&p, &spec.networks, spec.horizon, spec.seed, cancel);
    let shared = FqeShared::new(&p.tr, &cfg).map_err(invalid("FQE"))?;
    cancel.check()?;
    let (c, n_actions) = (spec.candidate.candidate, p.dataset.n_actions);
    let (result, init_actions) = match cand {
        Candidate::Greedy(policy) => {
            let next_actions = DistinctFeatures::new(&p.tr.x_next, p.tr.feature_dim)
                .greedy(&policy, n_actions, c)?;
            let init_actions = DistinctFeatures::new(&p.tr.x_init, p.tr.feature_dim)
                .greedy(&policy, n_actions, c)?;
            let r = fqe(&p.tr, &shared, &next_actions, &init_actions, &cfg);
            (r, Some(init_actions))
        }
        Candidate::Stochastic(policy) => {
            // π at x': a table's row of the successor step, or the model on x'.
            let next = policy.probs(&p, At::XNext, c)?;
            let init = policy.probs(&p, At::Init, c)?;
            let r = fqe_of(
                &p.tr,
                &shared,
                PolicyRows::Probs(&next),
                PolicyRows::Probs(&init),
                &cfg,
            );
            (r, None)
        }
    };
    let result = result.map_err(invalid("FQE"))?;
    let mut artifacts = OutputArtifacts::new();
    // The Q̂ is kept either way: the candidate's WDR job reads it (and finds it undefined too).
    let q_model = artifacts.add(result.q.to_bytes());
    if let Err(u) = finite("FQE", result.score, Some("the Q-network diverged")) {
        return Ok(JobOutput {
            result: JobResult::Fqe {
                score: None,
                q_model,
                uncertainty: None,
                undefined: Some(common::undefined(&u)),
            },
            artifacts,
        });
    }
    let uncertainty = match (
        Bootstrap::new(spec.uncertainty.as_ref(), p.tr.n_episodes())?,
        init_actions,
    ) {
        (Some(b), Some(init_actions)) => {
            let values = initial_state_values(&result.q, &p.tr.x_init, &init_actions, p.convention);
            Some(b.initial_states(&values)?)
        }
        _ => None,
    };
    Ok(JobOutput {
        result: JobResult::Fqe {
            score: Some(result.score),
            q_model,
            uncertainty,
            undefined: None,
        },
        artifacts,
    })
}

/// FQE's settings for a job on prepared data.
fn fqe_config(
    p: &Prepared,
    networks: &NetworkSettings,
    horizon: u32,
    seed: u64,
    cancel: &CancelFlag,
) -> FqeConfig {
    let mut cfg = FqeConfig::paper(p.convention);
    cfg.net = aux_net(networks, 0, cancel);
    cfg.speedups = speedups(networks);
    cfg.iterations = horizon as usize;
    cfg.gamma = p.dataset.gamma;
    cfg.n_actions = p.dataset.n_actions;
    cfg.seed = seed;
    cfg
}

/// `fqe_refit`: FQE of the candidate on the spec's resample of the validation episodes, with
/// the settings of its `fqe` job.
pub(crate) fn fqe_refit(
    spec: &FqeRefitSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    if spec.horizon == 0 {
        return Err(JobError::InvalidInput(
            "FQE needs a horizon of at least 1".into(),
        ));
    }
    check_networks(&spec.networks)?;
    let p = prepare_dataset(
        Arc::new(common::refit_dataset(inputs, spec)?),
        spec.convention,
    )?;
    check_aux_size(&p, &spec.networks)?;
    let Candidate::Greedy(policy) = candidate(inputs, &spec.candidate, &p)? else {
        return Err(JobError::InvalidInput(format!(
            "candidate {}: FQE refits need a greedy candidate, a Q network or a `q` or `action` \
             ONNX model (an action table is aligned with the validation steps, not with a \
             resample's, and stochastic candidates are scored without the bootstrap)",
            spec.candidate.candidate
        )));
    };
    let cfg = fqe_config(&p, &spec.networks, spec.horizon, spec.seed, cancel);
    let shared = FqeShared::new(&p.tr, &cfg).map_err(invalid("FQE"))?;
    cancel.check()?;
    let (c, n_actions) = (spec.candidate.candidate, p.dataset.n_actions);
    let next_actions =
        DistinctFeatures::new(&p.tr.x_next, p.tr.feature_dim).greedy(&policy, n_actions, c)?;
    let init_actions =
        DistinctFeatures::new(&p.tr.x_init, p.tr.feature_dim).greedy(&policy, n_actions, c)?;
    let r = fqe(&p.tr, &shared, &next_actions, &init_actions, &cfg).map_err(invalid("FQE"))?;
    Ok(JobOutput {
        result: JobResult::FqeRefit {
            replicate: spec.replicate,
            score: r.score,
        },
        artifacts: OutputArtifacts::new(),
    })
}

/// `wdr_fqe`: WDR with the candidate's FQE network as the model.
pub(crate) fn wdr_fqe(spec: &WdrFqeSpec, inputs: &JobInputs) -> Result<JobOutput, JobError> {
    common::check_epsilon(spec.epsilon)?;
    let p = prepare(inputs, &spec.dataset, spec.convention)?;
    let probs = behaviour_probs(inputs, &spec.behavior_model, &p)?;
    let q = match Mlp::from_bytes(inputs.bytes(&spec.q_model)?) {
        Ok(q) => q,
        // The candidate's FQE diverged: its Q̂, and so WDR, is undefined.
        Err(ope::nn::ModelBytesError::NonFinite(_)) => {
            let u = Undefined::non_finite(
                "WDR-FQE",
                f64::NAN,
                Some("the candidate's FQE Q-network diverged".into()),
            );
            return Ok(wdr_undefined(&u));
        }
        Err(e) => return Err(JobError::InvalidInput(format!("Q model: {e}"))),
    };
    if q.shape().inputs != p.dataset.feature_dim || q.shape().outputs != p.dataset.n_actions {
        return Err(JobError::InvalidInput(
            "Q model does not fit the data".into(),
        ));
    }
    let slots = EpisodeSlots::new(&p.tr, p.convention);
    let c = spec.candidate.candidate;
    let (score, greedy) = match candidate(inputs, &spec.candidate, &p)? {
        Candidate::Greedy(policy) => {
            let actions = DistinctFeatures::new(&p.tr.x, p.tr.feature_dim).greedy(
                &policy,
                p.dataset.n_actions,
                c,
            )?;
            let w = wdr(
                &q,
                &p.tr,
                &slots,
                &probs,
                &actions,
                spec.epsilon,
                p.dataset.gamma,
                p.convention,
            );
            (w, Some(actions))
        }
        Candidate::Stochastic(policy) => {
            let target = policy.probs(&p, At::X, c)?;
            let w = wdr_stochastic(&q, &p.tr, &slots, &probs, &target, p.dataset.gamma);
            (w, None)
        }
    };
    let score = score.map_err(invalid("WDR"))?;
    let detail = "the mean importance weight is zero at some step, or the weights overflowed";
    if let Err(u) = finite("WDR-FQE", score, Some(detail)) {
        return Ok(wdr_undefined(&u));
    }
    // The bootstrap covers greedy candidates; stochastic ones are scored without it.
    let uncertainty = match (
        Bootstrap::new(spec.uncertainty.as_ref(), slots.episodes.len())?,
        greedy,
    ) {
        (None, _) | (_, None) => None,
        (Some(b), Some(actions)) => {
            let terms = wdr_terms(
                &q,
                &p.tr,
                &slots,
                &probs,
                &actions,
                spec.epsilon,
                p.dataset.gamma,
                p.convention,
            )
            .map_err(invalid("WDR"))?;
            let support = candidate_behaviour_probs(&slots, &probs, &actions, p.dataset.n_actions);
            Some(b.wdr(&terms, support)?)
        }
    };
    Ok(JobOutput {
        result: JobResult::WdrFqe {
            score: Some(score),
            uncertainty,
            undefined: None,
        },
        artifacts: OutputArtifacts::new(),
    })
}

/// The `wdr_fqe` result of an undefined estimate.
fn wdr_undefined(u: &Undefined) -> JobOutput {
    JobOutput {
        result: JobResult::WdrFqe {
            score: None,
            uncertainty: None,
            undefined: Some(common::undefined(u)),
        },
        artifacts: OutputArtifacts::new(),
    }
}
