//! Studies: what a client asks for ([`StudySpec`]), how it is going ([`StudyStatus`]) and what
//! it found ([`StudyReport`]).
//!
//! # The plan a spec expands to
//!
//! - candidates: one `train_candidates` job per FQI configuration (layers × units × learning
//!   rate), each producing one candidate per snapshot; or the uploaded policies as given.
//!   Candidate order (which breaks every tie) is the grid's Cartesian product with layers
//!   slowest and snapshots fastest, or the upload order;
//! - auxiliary models on the validation data, only those needed: `fit_behavior` (WIS, WDR) and
//!   `fit_am_models` (AM), reused across studies for the same (dataset, settings);
//! - stage 1: one `wis` job over all candidates, or one `am` job per candidate;
//! - the two-stage gate: when stage 1 is complete, the `alpha` best candidates by stage-1 score
//!   (ties → lower index) are kept and only they get stage-2 jobs (`fqe`, then `wdr_fqe` when
//!   `stage2 = wdr_fqe`); the decision is recorded in [`GateDecision`];
//! - `extra_estimators` run on every candidate, unaffected by the gate (for comparisons);
//! - `ground_truth`: one job computing every candidate's exact value (simulated data only);
//! - with `uncertainty.fqe_refits = B`: the gate also plans, per kept candidate, B
//!   `fqe_refit` jobs (FQE on each of the first B paired resamples of the validation
//!   episodes), whose spread is the candidate's refit interval of FQE;
//! - the chosen policy: the best stage-2 score among the kept candidates.
//!
//! Under uncertainty (see [`crate::uncertainty`]) every estimator job also runs a paired
//! bootstrap; `selection.gate_rule = overlap` keeps every candidate whose stage-1 upper bound
//! reaches the α-th best lower bound instead of exactly α, and `selection.rule` picks the
//! chosen policy by the best point estimate (`argmax`), the best lower bound (`lower_bound`)
//! or the highest P(best) (`p_best`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::ids::{ArtifactHash, StudyId};
use crate::jobs::{JobKind, JobState};
use crate::networks::NetworkSettings;
use crate::uncertainty::{
    CandidateRanking, GateRule, ScoreUncertainty, SelectionRule, UncertaintySettings,
};
use crate::{Approximator, Convention};

/// An estimator a selection plan can name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// Weighted importance sampling.
    Wis,
    /// Approximate model rollouts.
    Am,
    /// Fitted Q evaluation.
    Fqe,
    /// Weighted doubly robust with FQE's Q̂.
    WdrFqe,
}

impl Estimator {
    /// The job kind that computes this estimator.
    pub fn job_kind(self) -> JobKind {
        match self {
            Estimator::Wis => JobKind::Wis,
            Estimator::Am => JobKind::Am,
            Estimator::Fqe => JobKind::Fqe,
            Estimator::WdrFqe => JobKind::WdrFqe,
        }
    }

    /// The wire name.
    pub fn as_str(self) -> &'static str {
        self.job_kind().as_str()
    }
}

/// The cheap estimator that ranks every candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Stage1 {
    /// WIS (one job for all candidates).
    Wis,
    /// AM (one job per candidate).
    Am,
}

/// The expensive estimator run on the kept candidates only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Stage2 {
    /// FQE.
    Fqe,
    /// FQE followed by WDR-FQE; the WDR score selects.
    WdrFqe,
}

/// `POST /v1/studies`: everything needed to plan a selection study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StudySpec {
    /// Free-form label.
    #[serde(default)]
    pub name: Option<String>,
    /// Dataset the candidates are trained on (FQI grid only).
    pub training_dataset: ArtifactHash,
    /// Dataset every estimator and auxiliary model works on.
    pub validation_dataset: ArtifactHash,
    /// Where the candidate policies come from.
    pub candidates: CandidateSource,
    /// How candidates are scored and selected.
    pub selection: SelectionPlan,
    /// Also compute every candidate's true value (both datasets must be simulated).
    #[serde(default)]
    pub ground_truth: bool,
    /// Data convention for every job.
    #[serde(default)]
    pub convention: Convention,
    /// Tabular or neural models for training and estimation.
    #[serde(default)]
    pub approximator: Approximator,
    /// Sizes and fit settings of the neural networks (default: the reference study's;
    /// ignored by tabular studies).
    #[serde(default)]
    pub networks: NetworkSettings,
    /// Seed of every stochastic step of the study.
    #[serde(default)]
    pub seed: u64,
    /// Attempts per job before it is dead (default: the coordinator's, 3).
    #[serde(default)]
    pub max_attempts: Option<u32>,
    /// The paired bootstrap every estimator job runs for its scores' intervals (default: 200
    /// replicates, 90 % intervals, support threshold 0.01).
    #[serde(default)]
    pub uncertainty: UncertaintySettings,
    /// Where WIS and WDR take the behaviour policy's probabilities from (default `fitted`).
    #[serde(default)]
    pub behavior: BehaviorSource,
    /// With `behavior: logged`: the behaviour policy as a full action-probability table (an
    /// `opesel.action_table.v1` artifact, one row per step of the validation dataset, the
    /// layout of action-table candidates) instead of the dataset's per-step propensities.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub behavior_table: Option<ArtifactHash>,
}

/// Where the behaviour policy's probabilities in the importance ratios come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum BehaviorSource {
    /// A behaviour model π̂_b fitted on the validation data (`fit_behavior`).
    #[default]
    Fitted,
    /// The per-step `propensity` logged in the validation dataset: the probability the
    /// behaviour policy gave the action it took, in (0, 1]. Every step with an action must
    /// have one (checked when the study is created); neural approximator, native convention.
    Logged,
}

/// The set of candidate policies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "type", rename_all = "snake_case")]
#[serde(deny_unknown_fields)]
pub enum CandidateSource {
    /// Train candidates by FQI over a hyperparameter grid.
    FqiGrid(FqiGrid),
    /// Use policies already uploaded as artifacts.
    Uploaded {
        /// The policies, in candidate order.
        policies: Vec<UploadedPolicy>,
    },
}

/// An FQI hyperparameter grid: K = |layers| · |units| · |learning_rates| · |snapshots|
/// candidates (tabular: K = |snapshots|, and layers/units/learning_rates must be empty).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct FqiGrid {
    /// Hidden-layer counts, e.g. `[1, 2]`.
    #[serde(default)]
    pub layers: Vec<u32>,
    /// Units per hidden layer, e.g. `[100, 200, 500, 1000]`.
    #[serde(default)]
    pub units: Vec<u32>,
    /// Adam learning rates, e.g. `[1e-3, 1e-4]`.
    #[serde(default)]
    pub learning_rates: Vec<f64>,
    /// FQI iterations per configuration (≥ the largest snapshot), e.g. 50.
    pub iterations: u32,
    /// Iterations whose policy becomes a candidate, ascending, e.g. `[1, 2, 4, 8, 16, 32]`.
    pub snapshots: Vec<u32>,
}

/// A policy the client uploaded (`PUT /v1/artifacts/{sha256}`) to be a candidate.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct UploadedPolicy {
    /// Label shown in reports.
    pub name: String,
    /// The policy artifact.
    pub policy: ArtifactHash,
}

/// How to score and select.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SelectionPlan {
    /// The cheap first stage.
    pub stage1: Stage1,
    /// The expensive second stage.
    pub stage2: Stage2,
    /// How many candidates (best by stage 1) go to stage 2; 1 ≤ alpha ≤ K.
    pub alpha: u32,
    /// Softening of greedy candidates for the ratio estimators, in `[0, 1]` (default 0.01).
    #[serde(default = "default_epsilon")]
    pub epsilon: f64,
    /// FQE iterations and AM rollout length H, ≥ 1 (default 20).
    #[serde(default = "default_horizon")]
    pub horizon: u32,
    /// Estimators to run on every candidate, besides the two stages (for comparisons).
    #[serde(default)]
    pub extra_estimators: Vec<Estimator>,
    /// How the chosen policy is picked from the kept candidates' stage-2 scores (default
    /// `argmax`).
    #[serde(default)]
    pub rule: SelectionRule,
    /// Which candidates the gate keeps (default `top_alpha`).
    #[serde(default)]
    pub gate_rule: GateRule,
}

fn default_epsilon() -> f64 {
    0.01
}

fn default_horizon() -> u32 {
    20
}

/// The lifecycle of a study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StudyState {
    /// Jobs are still to run.
    Running,
    /// Every job finished and a policy was chosen.
    Completed,
    /// A job it needs is dead; see `error`.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

/// The stage a job belongs to, for progress reporting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Training candidates.
    Train,
    /// Auxiliary models (behaviour, AM models).
    Aux,
    /// The first-stage estimator.
    Stage1,
    /// The second-stage estimator (kept candidates only).
    Stage2,
    /// Extra estimators on every candidate.
    Extra,
    /// Ground-truth values.
    Truth,
}

/// Job counts of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StageProgress {
    /// The stage.
    pub stage: Stage,
    /// Jobs of the stage planned so far (stage 2 is planned by the gate).
    pub total: u32,
    /// Count per state (states with no job omitted).
    pub by_state: BTreeMap<JobState, u32>,
}

/// `GET /v1/studies/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StudyStatus {
    /// The study.
    pub id: StudyId,
    /// Its label.
    pub name: Option<String>,
    /// Lifecycle state.
    pub state: StudyState,
    /// Number of candidates K.
    pub candidates: u32,
    /// Job counts per state over the whole study.
    pub jobs_by_state: BTreeMap<JobState, u32>,
    /// Job counts per stage.
    pub stages: Vec<StageProgress>,
    /// The gate's decision, once stage 1 is complete.
    pub gate: Option<GateDecision>,
    /// The chosen policy, once the study is complete.
    pub chosen: Option<ChosenPolicy>,
    /// Why the study failed.
    pub error: Option<String>,
    /// Creation time (Unix ms).
    pub created_at: i64,
    /// Completion, failure or cancellation time (Unix ms).
    pub finished_at: Option<i64>,
    /// The spec as submitted.
    pub spec: StudySpec,
}

/// `GET /v1/studies`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StudyList {
    /// Studies, newest first.
    pub studies: Vec<StudySummary>,
    /// How many studies there are in all (for paging with `?offset=`).
    #[serde(default)]
    pub total: Option<u32>,
}

/// One line of the study list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StudySummary {
    /// The study.
    pub id: StudyId,
    /// Its label.
    pub name: Option<String>,
    /// Lifecycle state.
    pub state: StudyState,
    /// Number of candidates K.
    pub candidates: u32,
    /// Creation time (Unix ms).
    pub created_at: i64,
    /// Jobs planned so far (stage 2 is planned by the gate).
    #[serde(default)]
    pub jobs_total: Option<u32>,
    /// Jobs completed so far.
    #[serde(default)]
    pub jobs_completed: Option<u32>,
    /// The chosen policy, once the study is complete.
    #[serde(default)]
    pub chosen: Option<ChosenPolicy>,
}

/// The two-stage gate's recorded decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GateDecision {
    /// The stage-1 estimator whose scores ranked the candidates.
    pub stage1: Stage1,
    /// How many were to be kept.
    pub alpha: u32,
    /// Kept candidate indices, best first.
    pub kept: Vec<u32>,
    /// Pruned candidate indices, best first.
    pub pruned: Vec<u32>,
    /// Stage-1 score of every candidate, in candidate order (`null` where it is undefined).
    pub scores: Vec<Option<f64>>,
    /// When the gate ran (Unix ms).
    pub decided_at: i64,
    /// The rule that decided (absent in decisions recorded before rules existed: `top_alpha`).
    #[serde(default)]
    pub rule: GateRule,
    /// Stage-1 interval lower ends, in candidate order (empty without intervals, or when some
    /// candidate's stage-1 estimate is undefined).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lower: Vec<f64>,
    /// Stage-1 interval upper ends, in candidate order (empty as `lower` is).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub upper: Vec<f64>,
    /// `overlap`: the α-th best lower bound that a kept candidate's upper bound reaches.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
    /// Why these candidates were kept, in words.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Candidates whose stage-1 estimate is undefined, by index: neither kept nor ranked
    /// (the gate keeps up to α of the others; the report says why each is undefined).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub undefined: Vec<u32>,
}

/// The study's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChosenPolicy {
    /// Candidate index.
    pub candidate: u32,
    /// Its label.
    pub name: String,
    /// Its policy artifact.
    pub policy: Option<ArtifactHash>,
    /// The stage-2 score that chose it.
    pub stage2_score: f64,
    /// The rule that chose it (absent in choices recorded before rules existed: `argmax`).
    #[serde(default)]
    pub rule: SelectionRule,
    /// Why it was chosen, in words.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// FQI hyperparameters of a trained candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FqiCandidate {
    /// Hidden layers (0 for tabular).
    pub layers: u32,
    /// Units per layer (0 for tabular).
    pub units: u32,
    /// Learning rate (0 for tabular).
    pub learning_rate: f64,
    /// FQI iteration of the snapshot.
    pub iteration: u32,
}

/// One candidate in the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CandidateReport {
    /// Candidate index.
    pub candidate: u32,
    /// Label.
    pub name: String,
    /// FQI hyperparameters (trained candidates only).
    pub hyperparameters: Option<FqiCandidate>,
    /// Policy artifact, once trained.
    pub policy: Option<ArtifactHash>,
    /// Every estimate computed for it.
    pub scores: BTreeMap<Estimator, f64>,
    /// Its rank (1 = best, ties by index) under each estimator that scored every candidate.
    pub ranks: BTreeMap<Estimator, u32>,
    /// Whether the gate kept it (None before the gate).
    pub kept: Option<bool>,
    /// Exact value, when ground truth was computed.
    pub true_value: Option<f64>,
    /// Rank by true value (1 = best).
    pub true_rank: Option<u32>,
    /// The interval, standard error and diagnostics of each estimate (replicates omitted).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub uncertainty: BTreeMap<Estimator, ScoreUncertainty>,
    /// P(best) and the rank interval under each estimator with paired replicates, among the
    /// candidates it scored. With `uncertainty.fqe_refits`, once every kept candidate's
    /// refits completed, FQE's are from the refits instead, among the kept candidates (the
    /// replicates the `p_best` rule chooses by; `method` says which).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub ranking: BTreeMap<Estimator, CandidateRanking>,
    /// FQE's interval from its refits on bootstrap resamples (`uncertainty.fqe_refits`; method
    /// `refit_bootstrap`, replicates omitted), once every refit of the candidate completed.
    /// `uncertainty.fqe` stays the initial-state bootstrap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fqe_refit: Option<ScoreUncertainty>,
    /// Where ε-softening (`selection.epsilon`) was applied to this candidate; absent while
    /// its policy artifact is not there to read.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub softening: Option<Softening>,
}

/// Where a candidate's policy was ε-softened. A deterministic candidate (a trained policy, a
/// Q network, an ONNX `q` or `action` model) is scored by the ratio estimators as π̃(a|x):
/// 1 − ε on its action, ε/(A − 1) on each other; FQE, AM and the ground truth evaluate the
/// policy itself. A stochastic candidate (an action table, an ONNX `logits` or `probs`
/// model) is used as given everywhere.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Softening {
    /// Whether the candidate is deterministic (and so softened in the ratio estimators).
    pub deterministic: bool,
    /// The ε applied: the study's `selection.epsilon`, 0 for a stochastic candidate.
    pub epsilon: f64,
    /// The candidate's estimates that scored π̃ rather than the policy itself (those of WIS
    /// and WDR-FQE that scored it); empty for a stochastic candidate and when ε = 0.
    pub estimators: Vec<Estimator>,
}

/// How well one estimator ranked the candidates (needs ground truth).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EstimatorMetrics {
    /// The estimator.
    pub estimator: Estimator,
    /// Candidates it scored.
    pub scored: u32,
    /// Spearman ρ between its scores and the true values (over the candidates it scored).
    pub spearman: Option<f64>,
    /// Regret of picking its argmax: best true value − true value of its pick.
    pub regret: Option<f64>,
    /// Regret@n for n = 1, 5, 10 (keys are n as strings).
    pub regret_at: BTreeMap<String, f64>,
}

/// Compute spent, and what two-stage selection saved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ComputeReport {
    /// CPU-seconds of every completed job of the study (reused models count zero).
    pub cpu_seconds_total: f64,
    /// CPU-seconds by job kind.
    pub cpu_seconds_by_kind: BTreeMap<JobKind, f64>,
    /// CPU-seconds of failed attempts (retries are a real cost).
    pub cpu_seconds_failed_attempts: f64,
    /// Candidates that went through stage 2.
    pub stage2_candidates: u32,
    /// Stage-2 jobs the gate did not enqueue: for each pruned candidate, each stage-2 kind
    /// (`fqe`, and `wdr_fqe` with `stage2 = wdr_fqe`) that no extra estimator ran anyway, and
    /// its `uncertainty.fqe_refits` refit jobs.
    pub stage2_jobs_avoided: u32,
    /// Measured mean CPU-seconds of stage 2 per candidate: the CPU-seconds of one candidate's
    /// stage-2 kinds and refit jobs summed, averaged over the candidates whose every one of
    /// them completed.
    pub stage2_mean_cpu_seconds_per_candidate: Option<f64>,
    /// CPU-seconds reported by the completed stage-2 jobs of the kept candidates: their
    /// stage-2 kinds (`fqe`, and `wdr_fqe` with `stage2 = wdr_fqe`) and their `fqe_refit`
    /// jobs. Failed attempts (in `cpu_seconds_failed_attempts`) and the same kinds run on
    /// pruned candidates as extra estimators are not counted; before the gate, every
    /// completed job of the stage-2 kinds is.
    pub stage2_cpu_seconds: f64,
    /// Estimated CPU-seconds of running stage 2 on all K candidates (K × the mean).
    pub stage2_all_k_estimated_cpu_seconds: Option<f64>,
    /// Estimated saving: all-K estimate − spent.
    pub estimated_cpu_seconds_saved: Option<f64>,
}

/// `GET /v1/studies/{id}/report`: per-candidate scores and ranks, true values where known,
/// ranking metrics, the selection and its cost. Available at any time; fields fill in as
/// jobs complete.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StudyReport {
    /// The study.
    pub study_id: StudyId,
    /// Lifecycle state.
    pub state: StudyState,
    /// Every candidate, in candidate order.
    pub candidates: Vec<CandidateReport>,
    /// The gate's decision.
    pub gate: Option<GateDecision>,
    /// The chosen policy.
    pub chosen: Option<ChosenPolicy>,
    /// Regret of the chosen policy (needs ground truth).
    pub chosen_regret: Option<f64>,
    /// Ranking quality of each estimator that ran (needs ground truth).
    pub estimators: Vec<EstimatorMetrics>,
    /// Compute spent and saved.
    pub compute: ComputeReport,
    /// Where an estimate rests on little, in words (e.g. "WIS of candidate 12 rests on 3
    /// episodes; ESS 2.1").
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// Which behaviour policy the ratio estimators used (the spec's `behavior`).
    #[serde(default)]
    pub behavior: BehaviorSource,
    /// The behaviour policy's own value, estimated on-policy: the mean discounted return of
    /// the validation episodes, to read beside the candidates' scores.
    #[serde(default)]
    pub behavior_value: Option<f64>,
    /// Every estimate that could not be computed, with the reason: its candidate is left out
    /// of the gate (stage 1) or of the choice (stage 2), and the study goes on without it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub undefined: Vec<UndefinedCandidate>,
}

/// A candidate whose estimate by one estimator is undefined, in the report.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct UndefinedCandidate {
    /// Candidate index.
    pub candidate: u32,
    /// Its label.
    pub name: String,
    /// The estimator that could not score it.
    pub estimator: Estimator,
    /// Why, in one sentence.
    pub reason: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_defaults_fill_in() {
        let h = "1".repeat(64);
        let json = format!(
            r#"{{"training_dataset":"{h}","validation_dataset":"{h}",
            "candidates":{{"type":"fqi_grid","layers":[1],"units":[10],"learning_rates":[0.001],
                           "iterations":4,"snapshots":[1,2,4]}},
            "selection":{{"stage1":"wis","stage2":"fqe","alpha":2}}}}"#
        );
        let spec: StudySpec = serde_json::from_str(&json).unwrap();
        assert_eq!(spec.selection.epsilon, 0.01);
        assert_eq!(spec.selection.horizon, 20);
        assert_eq!(spec.convention, Convention::Native);
        assert!(!spec.ground_truth);
        assert!(spec.networks.is_default());
        let tw: Convention = serde_json::from_str("\"tang-wiens-2021\"").unwrap();
        assert_eq!(tw, Convention::TangWiens2021);
    }
}
