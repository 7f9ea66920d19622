//! The study planner: pure functions that expand a [`StudySpec`] into candidates and a job DAG,
//! decide the two-stage gate, build each job's spec from its inputs, and pick the winner.
//!
//! Nothing here touches storage: the store calls these functions inside its transactions, so
//! a second backend reuses exactly the same decisions.
//!
//! Job keys name a job within its study: `train:{config}`, `wis`, `am:{k}`, `fqe:{k}`,
//! `wdr_fqe:{k}`, `fqe_refit:{k}:{b}`, `ground_truth`. Auxiliary models are not keyed by study
//! but by [`AuxKey`] (kind, dataset, settings), which is what lets later studies reuse them.

use opesel_protocol::jobs::{
    AmSpec, CandidatePolicy, FitModelSpec, FqeRefitSpec, FqeSpec, GroundTruthSpec, JobKind,
    JobSpec, TrainCandidatesSpec, WdrFqeSpec, WisSpec,
};
use opesel_protocol::studies::{
    BehaviorSource, CandidateSource, Estimator, FqiCandidate, Stage, Stage1, Stage2, StudySpec,
};
use opesel_protocol::uncertainty::{GateRule, ScoreUncertainty, SelectionRule, UncertaintyMethod};
use opesel_protocol::{Approximator, ArtifactHash, Convention};

/// Most candidates one study may have (keeps a single spec from planning millions of jobs).
pub const MAX_CANDIDATES: usize = 10_000;
/// Most jobs one study may plan: those created with it plus the most its stage 2 can add
/// (α candidates, two jobs each for WDR-FQE). Creating a study is one write transaction, and
/// each planned job costs the single writer about a millisecond, so this bounds how long a
/// submission can hold off heartbeats and claims (a few seconds at most).
pub const MAX_PLANNED_JOBS: usize = 5_000;
/// Longest FQI run / horizon accepted.
pub const MAX_ITERATIONS: u32 = 10_000;

/// A spec the planner refuses, naming the field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct PlanError {
    /// Path of the offending field in the study spec.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

fn bad(field: impl Into<String>, message: impl Into<String>) -> PlanError {
    PlanError {
        field: field.into(),
        message: message.into(),
    }
}

/// One candidate policy of a study.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateDef {
    /// Index in candidate order.
    pub idx: u32,
    /// Label.
    pub name: String,
    /// FQI hyperparameters, for trained candidates.
    pub hyper: Option<FqiCandidate>,
    /// Key of the training job that produces it.
    pub train_key: Option<String>,
    /// The policy, for uploaded candidates.
    pub policy: Option<ArtifactHash>,
}

/// One FQI configuration (one `train_candidates` job).
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Hidden layers (0 for tabular).
    pub layers: u32,
    /// Units per layer (0 for tabular).
    pub units: u32,
    /// Learning rate (0 for tabular).
    pub learning_rate: f64,
    /// Candidate indices of its snapshots, in snapshot order.
    pub candidates: Vec<u32>,
}

/// The identity of an auxiliary model: same kind, dataset and settings ⇒ same model.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct AuxKey {
    /// `fit_behavior` or `fit_am_models`.
    pub kind: JobKind,
    /// The dataset it is fitted on.
    pub dataset: ArtifactHash,
    /// Canonical JSON of the settings that change the fit.
    pub settings: String,
}

impl AuxKey {
    /// The model of `kind` a study with this spec needs (fitted on its validation data).
    ///
    /// A neural study's network settings are part of the key, so models of different sizes
    /// are never shared; they are left out when they are the defaults (and for tabular
    /// studies, which ignore them), which keeps the keys of models stored before the settings
    /// existed.
    pub fn new(kind: JobKind, spec: &StudySpec) -> Self {
        let mut settings = serde_json::json!({
            "approximator": spec.approximator,
            "convention": spec.convention,
            "seed": spec.seed,
        });
        if spec.approximator == Approximator::Neural && !spec.networks.is_default() {
            settings["networks"] = serde_json::json!(spec.networks);
        }
        // Only a logged behaviour "model" is keyed by its source, so fitted models keep the
        // keys they were stored under.
        if kind == JobKind::FitBehavior && spec.behavior == BehaviorSource::Logged {
            settings["behavior"] = serde_json::json!(spec.behavior);
            if let Some(t) = &spec.behavior_table {
                settings["behavior_table"] = serde_json::json!(t);
            }
        }
        let settings = settings.to_string();
        AuxKey {
            kind,
            dataset: spec.validation_dataset.clone(),
            settings,
        }
    }

    /// The single string stored in `jobs.dedup_key` (unique among live jobs).
    pub fn dedup_key(&self) -> String {
        format!("{}|{}|{}", self.kind, self.dataset, self.settings)
    }
}

/// What a planned job waits for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dep {
    /// Another job of the same study, by key.
    Job(String),
    /// An auxiliary model (a shared job, or an already stored model).
    Aux(AuxKey),
}

/// A job the planner wants to exist.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedJob {
    /// Key within the study.
    pub key: String,
    /// What it computes.
    pub kind: JobKind,
    /// Its stage, for progress.
    pub stage: Stage,
    /// Its candidate, for per-candidate jobs.
    pub candidate: Option<u32>,
    /// What it waits for.
    pub deps: Vec<Dep>,
}

/// The expansion of a spec.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Candidates in order.
    pub candidates: Vec<CandidateDef>,
    /// Auxiliary models the study needs (created or reused by the store).
    pub aux: Vec<AuxKey>,
    /// The study's own jobs, dependencies before dependents.
    pub jobs: Vec<PlannedJob>,
}

fn finite_in(x: f64, lo: f64, hi: f64) -> bool {
    x.is_finite() && x >= lo && x <= hi
}

/// The FQI configurations of a grid spec, in candidate order (empty for uploaded policies).
pub fn train_configs(spec: &StudySpec) -> Vec<TrainConfig> {
    let CandidateSource::FqiGrid(grid) = &spec.candidates else {
        return Vec::new();
    };
    let per = grid.snapshots.len() as u32;
    let mut out = Vec::new();
    let mut push = |layers, units, learning_rate| {
        let first = out.len() as u32 * per;
        out.push(TrainConfig {
            layers,
            units,
            learning_rate,
            candidates: (first..first + per).collect(),
        });
    };
    match spec.approximator {
        Approximator::Tabular => push(0, 0, 0.0),
        Approximator::Neural => {
            for &l in &grid.layers {
                for &u in &grid.units {
                    for &lr in &grid.learning_rates {
                        push(l, u, lr);
                    }
                }
            }
        }
    }
    out
}

/// Checks a spec on its own (references to stored datasets and artifacts are the store's
/// job) and expands it into candidates and jobs.
pub fn plan(spec: &StudySpec) -> Result<Plan, PlanError> {
    if let Some(name) = &spec.name {
        if name.chars().count() > 200 {
            return Err(bad("name", "at most 200 characters"));
        }
    }
    if let Some(m) = spec.max_attempts {
        if !(1..=100).contains(&m) {
            return Err(bad("max_attempts", "must be in 1..=100"));
        }
    }
    let sel = &spec.selection;
    if !finite_in(sel.epsilon, 0.0, 1.0) {
        return Err(bad("selection.epsilon", "must be a number in [0, 1]"));
    }
    if sel.horizon == 0 || sel.horizon > MAX_ITERATIONS {
        return Err(bad(
            "selection.horizon",
            format!("must be in 1..={MAX_ITERATIONS}"),
        ));
    }
    spec.networks
        .validate()
        .map_err(|e| bad(format!("networks.{}", e.field), e.message))?;
    spec.uncertainty
        .validate()
        .map_err(|e| bad(format!("uncertainty.{}", e.field), e.message))?;
    if spec.behavior_table.is_some() && spec.behavior != BehaviorSource::Logged {
        return Err(bad(
            "behavior_table",
            "a behaviour table is the logged behaviour policy: it needs behavior: logged",
        ));
    }
    if spec.behavior == BehaviorSource::Logged {
        if spec.approximator != Approximator::Neural {
            return Err(bad(
                "behavior",
                "logged propensities are used by the neural estimators only; the tabular ones \
                 estimate π_b by counts (use behavior: fitted)",
            ));
        }
        if spec.convention != Convention::Native {
            return Err(bad(
                "behavior",
                "logged propensities need the native convention (tang-wiens-2021 replicates \
                 terminal rows that have no logged action)",
            ));
        }
    }

    let mut candidates = Vec::new();
    let configs = train_configs(spec);
    match &spec.candidates {
        CandidateSource::FqiGrid(grid) => {
            if grid.snapshots.is_empty() {
                return Err(bad("candidates.snapshots", "must not be empty"));
            }
            if grid.iterations == 0 || grid.iterations > MAX_ITERATIONS {
                return Err(bad(
                    "candidates.iterations",
                    format!("must be in 1..={MAX_ITERATIONS}"),
                ));
            }
            for (i, w) in grid.snapshots.windows(2).enumerate() {
                if w[1] <= w[0] {
                    return Err(bad(
                        format!("candidates.snapshots[{}]", i + 1),
                        "snapshots must be strictly ascending",
                    ));
                }
            }
            if let Some(&last) = grid.snapshots.last() {
                if last > grid.iterations {
                    return Err(bad(
                        format!("candidates.snapshots[{}]", grid.snapshots.len() - 1),
                        "a snapshot cannot exceed the number of iterations",
                    ));
                }
            }
            match spec.approximator {
                Approximator::Tabular => {
                    for (f, empty) in [
                        ("candidates.layers", grid.layers.is_empty()),
                        ("candidates.units", grid.units.is_empty()),
                        ("candidates.learning_rates", grid.learning_rates.is_empty()),
                    ] {
                        if !empty {
                            return Err(bad(f, "must be empty for tabular FQI"));
                        }
                    }
                }
                Approximator::Neural => {
                    for (f, len) in [
                        ("candidates.layers", grid.layers.len()),
                        ("candidates.units", grid.units.len()),
                        ("candidates.learning_rates", grid.learning_rates.len()),
                    ] {
                        if len == 0 {
                            return Err(bad(f, "must not be empty for neural FQI"));
                        }
                    }
                    for (i, &l) in grid.layers.iter().enumerate() {
                        if !(1..=16).contains(&l) {
                            return Err(bad(
                                format!("candidates.layers[{i}]"),
                                "must be in 1..=16",
                            ));
                        }
                    }
                    for (i, &u) in grid.units.iter().enumerate() {
                        if !(1..=16_384).contains(&u) {
                            return Err(bad(
                                format!("candidates.units[{i}]"),
                                "must be in 1..=16384",
                            ));
                        }
                    }
                    for (i, &lr) in grid.learning_rates.iter().enumerate() {
                        if !(lr.is_finite() && lr > 0.0 && lr <= 10.0) {
                            return Err(bad(
                                format!("candidates.learning_rates[{i}]"),
                                "must be a number in (0, 10]",
                            ));
                        }
                    }
                }
            }
            let k = configs.len().saturating_mul(grid.snapshots.len());
            if k > MAX_CANDIDATES {
                return Err(bad(
                    "candidates",
                    format!("the grid has {k} candidates; at most {MAX_CANDIDATES}"),
                ));
            }
            for (ci, c) in configs.iter().enumerate() {
                for (&idx, &it) in c.candidates.iter().zip(&grid.snapshots) {
                    let name = match spec.approximator {
                        Approximator::Tabular => format!("fqi-tabular-k{it}"),
                        Approximator::Neural => {
                            format!("fqi-{}x{}-lr{}-k{it}", c.layers, c.units, c.learning_rate)
                        }
                    };
                    candidates.push(CandidateDef {
                        idx,
                        name,
                        hyper: Some(FqiCandidate {
                            layers: c.layers,
                            units: c.units,
                            learning_rate: c.learning_rate,
                            iteration: it,
                        }),
                        train_key: Some(format!("train:{ci}")),
                        policy: None,
                    });
                }
            }
        }
        CandidateSource::Uploaded { policies } => {
            if policies.is_empty() {
                return Err(bad("candidates.policies", "must not be empty"));
            }
            if policies.len() > MAX_CANDIDATES {
                return Err(bad(
                    "candidates.policies",
                    format!("at most {MAX_CANDIDATES} policies"),
                ));
            }
            for (i, p) in policies.iter().enumerate() {
                let n = p.name.chars().count();
                if n == 0 || n > 200 {
                    return Err(bad(
                        format!("candidates.policies[{i}].name"),
                        "must have 1 to 200 characters",
                    ));
                }
                candidates.push(CandidateDef {
                    idx: i as u32,
                    name: p.name.clone(),
                    hyper: None,
                    train_key: None,
                    policy: Some(p.policy.clone()),
                });
            }
        }
    }
    let k = candidates.len() as u32;
    if sel.alpha == 0 || sel.alpha > k {
        return Err(bad(
            "selection.alpha",
            format!("must be in 1..={k} (the number of candidates)"),
        ));
    }

    let needs = |e: Estimator| sel.extra_estimators.contains(&e);
    let wdr_everywhere = needs(Estimator::WdrFqe);
    let fqe_everywhere = needs(Estimator::Fqe) || wdr_everywhere;
    let need_behavior = sel.stage1 == Stage1::Wis
        || sel.stage2 == Stage2::WdrFqe
        || needs(Estimator::Wis)
        || wdr_everywhere;
    let need_am = sel.stage1 == Stage1::Am || needs(Estimator::Am);

    let behavior = AuxKey::new(JobKind::FitBehavior, spec);
    let am_models = AuxKey::new(JobKind::FitAmModels, spec);
    let mut aux = Vec::new();
    if need_behavior {
        aux.push(behavior.clone());
    }
    if need_am {
        aux.push(am_models.clone());
    }

    let mut jobs = Vec::new();
    for ci in 0..configs.len() {
        jobs.push(PlannedJob {
            key: format!("train:{ci}"),
            kind: JobKind::TrainCandidates,
            stage: Stage::Train,
            candidate: None,
            deps: Vec::new(),
        });
    }
    let train_dep = |c: &CandidateDef| c.train_key.clone().map(Dep::Job);
    let all_train: Vec<Dep> = (0..configs.len())
        .map(|ci| Dep::Job(format!("train:{ci}")))
        .collect();

    let wis_job = |stage| PlannedJob {
        key: "wis".into(),
        kind: JobKind::Wis,
        stage,
        candidate: None,
        deps: all_train
            .iter()
            .cloned()
            .chain([Dep::Aux(behavior.clone())])
            .collect(),
    };
    let am_jobs = |stage, jobs: &mut Vec<PlannedJob>| {
        for c in &candidates {
            jobs.push(PlannedJob {
                key: format!("am:{}", c.idx),
                kind: JobKind::Am,
                stage,
                candidate: Some(c.idx),
                deps: train_dep(c)
                    .into_iter()
                    .chain([Dep::Aux(am_models.clone())])
                    .collect(),
            });
        }
    };
    match sel.stage1 {
        Stage1::Wis => jobs.push(wis_job(Stage::Stage1)),
        Stage1::Am => am_jobs(Stage::Stage1, &mut jobs),
    }
    if needs(Estimator::Wis) && sel.stage1 != Stage1::Wis {
        jobs.push(wis_job(Stage::Extra));
    }
    if needs(Estimator::Am) && sel.stage1 != Stage1::Am {
        am_jobs(Stage::Extra, &mut jobs);
    }
    if fqe_everywhere {
        let all: Vec<u32> = candidates.iter().map(|c| c.idx).collect();
        let with_wdr = wdr_everywhere;
        jobs.extend(stage2_jobs_for(
            spec,
            &candidates,
            &all,
            Stage::Extra,
            with_wdr,
        ));
    }
    if spec.ground_truth {
        jobs.push(PlannedJob {
            key: "ground_truth".into(),
            kind: JobKind::GroundTruth,
            stage: Stage::Truth,
            candidate: None,
            deps: all_train.clone(),
        });
    }
    let stage2_most = sel.alpha as usize
        * match sel.stage2 {
            Stage2::Fqe => 1,
            Stage2::WdrFqe => 2,
        };
    let planned = jobs.len() + aux.len() + stage2_most;
    // The refits the gate may plan: B per kept candidate, at most α of them under top_alpha
    // and up to every candidate under overlap.
    let refits = spec.uncertainty.fqe_refits as usize;
    if refits > 0 {
        let most_kept = match sel.gate_rule {
            GateRule::TopAlpha => sel.alpha as usize,
            GateRule::Overlap => k as usize,
        };
        let with_refits = planned + most_kept * refits;
        if with_refits > MAX_PLANNED_JOBS {
            return Err(bad(
                "uncertainty.fqe_refits",
                format!(
                    "{refits} refits for up to {most_kept} kept candidates would make the study \
                     plan {with_refits} jobs; at most {MAX_PLANNED_JOBS} per study: fewer \
                     refits, a smaller alpha{}",
                    if sel.gate_rule == GateRule::Overlap {
                        " or gate_rule top_alpha (overlap may keep every candidate)"
                    } else {
                        ""
                    }
                ),
            ));
        }
    }
    if planned > MAX_PLANNED_JOBS {
        let field = if sel.extra_estimators.is_empty() {
            "candidates"
        } else {
            "selection.extra_estimators"
        };
        return Err(bad(
            field,
            format!(
                "the study would plan {planned} jobs ({k} candidates); at most \
                 {MAX_PLANNED_JOBS} per study: fewer candidates or extra estimators, or \
                 several studies"
            ),
        ));
    }
    Ok(Plan {
        candidates,
        aux,
        jobs,
    })
}

fn stage2_jobs_for(
    spec: &StudySpec,
    candidates: &[CandidateDef],
    which: &[u32],
    stage: Stage,
    with_wdr: bool,
) -> Vec<PlannedJob> {
    let behavior = AuxKey::new(JobKind::FitBehavior, spec);
    let mut out = Vec::new();
    for &k in which {
        let train = candidates
            .get(k as usize)
            .and_then(|c| c.train_key.clone())
            .map(Dep::Job);
        out.push(PlannedJob {
            key: format!("fqe:{k}"),
            kind: JobKind::Fqe,
            stage,
            candidate: Some(k),
            deps: train.into_iter().collect(),
        });
        if with_wdr {
            out.push(PlannedJob {
                key: format!("wdr_fqe:{k}"),
                kind: JobKind::WdrFqe,
                stage,
                candidate: Some(k),
                deps: vec![Dep::Job(format!("fqe:{k}")), Dep::Aux(behavior.clone())],
            });
        }
    }
    out
}

/// The stage-2 jobs of the kept candidates (the store skips keys that already exist because
/// an extra estimator planned them for every candidate), then, with `uncertainty.fqe_refits
/// = B`, the B refit jobs of each kept candidate ([`refit_key`]), which need only its policy.
pub fn stage2_jobs(spec: &StudySpec, candidates: &[CandidateDef], kept: &[u32]) -> Vec<PlannedJob> {
    let with_wdr = spec.selection.stage2 == Stage2::WdrFqe;
    let mut jobs = stage2_jobs_for(spec, candidates, kept, Stage::Stage2, with_wdr);
    for &k in kept {
        let train = candidates
            .get(k as usize)
            .and_then(|c| c.train_key.clone())
            .map(Dep::Job);
        for b in 0..spec.uncertainty.fqe_refits {
            jobs.push(PlannedJob {
                key: refit_key(k, b),
                kind: JobKind::FqeRefit,
                stage: Stage::Stage2,
                candidate: Some(k),
                deps: train.iter().cloned().collect(),
            });
        }
    }
    jobs
}

/// The key of candidate `k`'s refit on resample `b`: `fqe_refit:{k}:{b}`.
pub fn refit_key(k: u32, b: u32) -> String {
    format!("fqe_refit:{k}:{b}")
}

/// The resample index of a refit job's key.
fn refit_replicate(key: &str) -> Option<u32> {
    key.strip_prefix("fqe_refit:")?
        .split_once(':')?
        .1
        .parse()
        .ok()
}

/// FQE's refit interval of every candidate whose refits are all recorded: from the
/// `(candidate, replicate, score)` of the study's completed refit jobs, the candidates with a
/// score for each replicate `0..B` get the percentile interval at the study's level, with the
/// replicates in replicate order (paired across candidates: refit `b` of every candidate fits
/// the same resample). Candidates with missing refits get none.
pub fn refit_intervals(
    spec: &StudySpec,
    refits: &[(u32, u32, f64)],
) -> std::collections::BTreeMap<u32, ScoreUncertainty> {
    let b = spec.uncertainty.fqe_refits as usize;
    let mut by_candidate: std::collections::BTreeMap<u32, Vec<Option<f64>>> = Default::default();
    for &(c, r, score) in refits {
        if let Some(slot) = by_candidate
            .entry(c)
            .or_insert_with(|| vec![None; b])
            .get_mut(r as usize)
        {
            *slot = Some(score);
        }
    }
    let level = spec.uncertainty.level;
    by_candidate
        .into_iter()
        .filter_map(|(c, reps)| {
            let reps: Vec<f64> = reps.into_iter().collect::<Option<_>>()?;
            let i = ope::uncertainty::summarize(&reps, level)?;
            Some((
                c,
                ScoreUncertainty {
                    method: UncertaintyMethod::RefitBootstrap,
                    level,
                    lower: i.lower,
                    upper: i.upper,
                    se: i.se,
                    replicates: reps,
                    diagnostics: None,
                },
            ))
        })
        .collect()
}

/// The estimator whose scores the gate ranks.
pub fn stage1_estimator(s: Stage1) -> Estimator {
    match s {
        Stage1::Wis => Estimator::Wis,
        Stage1::Am => Estimator::Am,
    }
}

/// The estimator whose scores choose the policy.
pub fn stage2_estimator(s: Stage2) -> Estimator {
    match s {
        Stage2::Fqe => Estimator::Fqe,
        Stage2::WdrFqe => Estimator::WdrFqe,
    }
}

/// The job kinds stage 2 runs per kept candidate.
pub fn stage2_kinds(s: Stage2) -> &'static [JobKind] {
    match s {
        Stage2::Fqe => &[JobKind::Fqe],
        Stage2::WdrFqe => &[JobKind::Fqe, JobKind::WdrFqe],
    }
}

/// Candidate indices ordered best first by score, ties to the lower index.
pub fn rank_desc(scores: &[f64]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..scores.len() as u32).collect();
    order.sort_by(|&a, &b| {
        scores[b as usize]
            .total_cmp(&scores[a as usize])
            .then(a.cmp(&b))
    });
    order
}

/// The two-stage gate: (kept, pruned), each best first.
pub fn gate(stage1_scores: &[f64], alpha: u32) -> (Vec<u32>, Vec<u32>) {
    let order = rank_desc(stage1_scores);
    let a = (alpha as usize).min(order.len());
    (order[..a].to_vec(), order[a..].to_vec())
}

/// The chosen candidate: the best stage-2 score among `(candidate, score)` pairs, ties to the
/// lower index. `None` when there is no score.
pub fn choose(stage2: &[(u32, f64)]) -> Option<(u32, f64)> {
    stage2
        .iter()
        .copied()
        .reduce(|best, c| match c.1.total_cmp(&best.1) {
            std::cmp::Ordering::Greater => c,
            std::cmp::Ordering::Equal if c.0 < best.0 => c,
            _ => best,
        })
}

/// What a gate rule decided: the kept and pruned candidates (each best first by stage-1
/// score), the threshold it applied and why, in words.
#[derive(Debug, Clone, PartialEq)]
pub struct GateOutcome {
    /// Kept candidates, best first.
    pub kept: Vec<u32>,
    /// Pruned candidates, best first.
    pub pruned: Vec<u32>,
    /// `overlap`: the α-th best lower bound.
    pub threshold: Option<f64>,
    /// The decision in words.
    pub reason: String,
}

/// The gate under `rule`. `intervals[k]` is candidate `k`'s stage-1 interval (`None`: a
/// score without one, which `overlap` treats as the point `[score, score]`).
///
/// - `top_alpha`: the α best stage-1 scores ([`gate`]).
/// - `overlap`: every candidate whose upper bound reaches the α-th best lower bound, so at
///   least the α best lower bounds, and more the less stage 1 can tell them apart.
pub fn gate_by(
    rule: GateRule,
    scores: &[f64],
    intervals: &[Option<(f64, f64)>],
    alpha: u32,
    level: f64,
) -> GateOutcome {
    match rule {
        GateRule::TopAlpha => {
            let (kept, pruned) = gate(scores, alpha);
            GateOutcome {
                reason: format!(
                    "top_alpha: kept the {} best of {} stage-1 scores",
                    kept.len(),
                    scores.len()
                ),
                kept,
                pruned,
                threshold: None,
            }
        }
        GateRule::Overlap => {
            let k = scores.len();
            let bound = |i: usize| {
                intervals
                    .get(i)
                    .copied()
                    .flatten()
                    .unwrap_or((scores[i], scores[i]))
            };
            let points = (0..k).filter(|&i| intervals.get(i).copied().flatten().is_none());
            let points = points.count();
            let mut lowers: Vec<f64> = (0..k).map(|i| bound(i).0).collect();
            lowers.sort_by(|a, b| b.total_cmp(a));
            let a = (alpha as usize).clamp(1, k.max(1));
            let Some(&threshold) = lowers.get(a - 1) else {
                return GateOutcome {
                    kept: Vec::new(),
                    pruned: Vec::new(),
                    threshold: None,
                    reason: "overlap: no candidates".into(),
                };
            };
            let (kept, pruned): (Vec<u32>, Vec<u32>) = rank_desc(scores)
                .into_iter()
                .partition(|&c| bound(c as usize).1 >= threshold);
            let mut reason = format!(
                "overlap: kept the {} of {k} candidates whose {}% upper bound reaches {threshold:.4}, \
                 the {a}-th best lower bound",
                kept.len(),
                percent(level)
            );
            if points > 0 {
                reason.push_str(&format!(
                    "; {points} scores without an interval counted as points"
                ));
            }
            GateOutcome {
                kept,
                pruned,
                threshold: Some(threshold),
                reason,
            }
        }
    }
}

/// A level as a percentage for messages (`0.9` → `90`).
pub fn percent(level: f64) -> String {
    let p = level * 100.0;
    if (p - p.round()).abs() < 1e-9 {
        format!("{}", p.round())
    } else {
        format!("{p}")
    }
}

/// One kept candidate's stage-2 estimate as the selection rules see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage2Entry<'a> {
    /// Candidate index.
    pub candidate: u32,
    /// Point estimate.
    pub score: f64,
    /// Its interval, if the job computed one.
    pub interval: Option<(f64, f64)>,
    /// Its paired replicates (empty if none).
    pub replicates: &'a [f64],
}

/// What a selection rule chose and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    /// The chosen candidate.
    pub candidate: u32,
    /// Its stage-2 score.
    pub score: f64,
    /// The rule that actually decided (`argmax` when the asked rule lacked its inputs).
    pub rule: SelectionRule,
    /// Why, in words.
    pub reason: String,
}

/// The best entry by `key` (higher first), ties to the higher score, then the lower index.
fn best_by(entries: &[Stage2Entry<'_>], key: impl Fn(usize) -> f64) -> Option<usize> {
    (0..entries.len()).reduce(|b, i| {
        let ord = key(i)
            .total_cmp(&key(b))
            .then(entries[i].score.total_cmp(&entries[b].score))
            .then(entries[b].candidate.cmp(&entries[i].candidate));
        if ord.is_gt() {
            i
        } else {
            b
        }
    })
}

/// The chosen candidate under `rule` among the kept candidates' stage-2 estimates; `None`
/// when there is none.
///
/// - `argmax`: the best score ([`choose`]).
/// - `lower_bound`: the best interval lower end (needs every entry's interval).
/// - `p_best`: the highest P(best) over the paired replicates (needs every entry's
///   replicates, equally many).
///
/// A rule whose inputs are missing falls back to `argmax` and says so.
pub fn choose_by(rule: SelectionRule, entries: &[Stage2Entry<'_>]) -> Option<Choice> {
    let pairs: Vec<(u32, f64)> = entries.iter().map(|e| (e.candidate, e.score)).collect();
    let (c, score) = choose(&pairs)?;
    let argmax = |why: String| Choice {
        candidate: c,
        score,
        rule: SelectionRule::Argmax,
        reason: why,
    };
    match rule {
        SelectionRule::Argmax => Some(argmax(format!(
            "argmax: the best stage-2 score of {} kept candidates",
            entries.len()
        ))),
        SelectionRule::LowerBound => {
            let lowers: Option<Vec<f64>> =
                entries.iter().map(|e| e.interval.map(|i| i.0)).collect();
            let Some(lowers) = lowers else {
                return Some(argmax(
                    "argmax: lower_bound was asked for but a kept candidate has no interval".into(),
                ));
            };
            let i = best_by(entries, |i| lowers[i])?;
            Some(Choice {
                candidate: entries[i].candidate,
                score: entries[i].score,
                rule,
                reason: format!(
                    "lower_bound: the best stage-2 lower bound ({:.4}) of {} kept candidates",
                    lowers[i],
                    entries.len()
                ),
            })
        }
        SelectionRule::PBest => {
            let b = entries.first().map_or(0, |e| e.replicates.len());
            if b == 0 || entries.iter().any(|e| e.replicates.len() != b) {
                return Some(argmax(
                    "argmax: p_best was asked for but the kept candidates have no paired \
                     replicates"
                        .into(),
                ));
            }
            let reps: Vec<&[f64]> = entries.iter().map(|e| e.replicates).collect();
            let p = ope::uncertainty::p_best(&reps);
            let i = best_by(entries, |i| p[i])?;
            Some(Choice {
                candidate: entries[i].candidate,
                score: entries[i].score,
                rule,
                reason: format!(
                    "p_best: the highest P(best) ({:.3}) over {b} paired replicates of {} kept \
                     candidates",
                    p[i],
                    entries.len()
                ),
            })
        }
    }
}

/// Inputs a job's spec is built from, gathered by the store once its dependencies are done.
#[derive(Debug, Clone, Default)]
pub struct SpecInputs {
    /// The candidates' policies in candidate order (`None` while untrained).
    pub policies: Vec<Option<ArtifactHash>>,
    /// The fitted π̂_b, when the study needs it.
    pub behavior_model: Option<ArtifactHash>,
    /// The fitted AM models, when the study needs them.
    pub am_model: Option<ArtifactHash>,
    /// The candidate's FQE Q̂ (for `wdr_fqe`).
    pub q_model: Option<ArtifactHash>,
}

/// Why a spec could not be built: an input the DAG should have provided is missing (a bug or
/// a corrupt database, never the client's fault).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cannot build the spec of job {key}: {missing} is missing")]
pub struct MissingInput {
    /// The job.
    pub key: String,
    /// What was missing.
    pub missing: String,
}

/// Builds the spec of a study job from its key and inputs.
pub fn build_spec(
    spec: &StudySpec,
    job: &PlannedJobRef<'_>,
    inputs: &SpecInputs,
) -> Result<JobSpec, MissingInput> {
    let miss = |what: &str| MissingInput {
        key: job.key.to_owned(),
        missing: what.to_owned(),
    };
    let sel = &spec.selection;
    let policy_of = |k: u32| -> Result<CandidatePolicy, MissingInput> {
        inputs
            .policies
            .get(k as usize)
            .cloned()
            .flatten()
            .map(|policy| CandidatePolicy {
                candidate: k,
                policy,
            })
            .ok_or_else(|| miss(&format!("the policy of candidate {k}")))
    };
    let all_policies = || -> Result<Vec<CandidatePolicy>, MissingInput> {
        (0..inputs.policies.len() as u32).map(policy_of).collect()
    };
    let candidate = || job.candidate.ok_or_else(|| miss("the candidate index"));
    // The same seed for every estimator job of the study: their replicates pair up.
    let bootstrap = || spec.uncertainty.bootstrap(spec.seed);
    let dataset = spec.validation_dataset.clone();
    Ok(match job.kind {
        JobKind::TrainCandidates => {
            let ci: usize = job
                .key
                .strip_prefix("train:")
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| miss("the configuration index"))?;
            let configs = train_configs(spec);
            let c = configs.get(ci).ok_or_else(|| miss("the configuration"))?;
            let CandidateSource::FqiGrid(grid) = &spec.candidates else {
                return Err(miss("the FQI grid"));
            };
            JobSpec::TrainCandidates(TrainCandidatesSpec {
                dataset: spec.training_dataset.clone(),
                convention: spec.convention,
                approximator: spec.approximator,
                layers: c.layers,
                units: c.units,
                learning_rate: c.learning_rate,
                iterations: grid.iterations,
                snapshots: grid.snapshots.clone(),
                candidates: c.candidates.clone(),
                seed: spec.seed,
                networks: spec.networks.clone(),
            })
        }
        JobKind::FitBehavior | JobKind::FitAmModels => {
            let m = FitModelSpec {
                dataset,
                convention: spec.convention,
                approximator: spec.approximator,
                seed: spec.seed,
                networks: spec.networks.clone(),
                behavior: if job.kind == JobKind::FitBehavior {
                    spec.behavior
                } else {
                    BehaviorSource::Fitted
                },
                behavior_table: if job.kind == JobKind::FitBehavior {
                    spec.behavior_table.clone()
                } else {
                    None
                },
            };
            if job.kind == JobKind::FitBehavior {
                JobSpec::FitBehavior(m)
            } else {
                JobSpec::FitAmModels(m)
            }
        }
        JobKind::Wis => JobSpec::Wis(WisSpec {
            dataset,
            convention: spec.convention,
            approximator: Some(spec.approximator),
            behavior_model: inputs
                .behavior_model
                .clone()
                .ok_or_else(|| miss("the behaviour model"))?,
            epsilon: sel.epsilon,
            candidates: all_policies()?,
            uncertainty: Some(bootstrap()),
        }),
        JobKind::Am => JobSpec::Am(AmSpec {
            dataset,
            convention: spec.convention,
            approximator: spec.approximator,
            am_model: inputs
                .am_model
                .clone()
                .ok_or_else(|| miss("the AM models"))?,
            horizon: sel.horizon,
            candidate: policy_of(candidate()?)?,
            uncertainty: Some(bootstrap()),
        }),
        JobKind::Fqe => JobSpec::Fqe(FqeSpec {
            dataset,
            convention: spec.convention,
            approximator: spec.approximator,
            horizon: sel.horizon,
            seed: spec.seed,
            candidate: policy_of(candidate()?)?,
            networks: spec.networks.clone(),
            uncertainty: Some(bootstrap()),
        }),
        JobKind::WdrFqe => JobSpec::WdrFqe(WdrFqeSpec {
            dataset,
            convention: spec.convention,
            approximator: spec.approximator,
            behavior_model: inputs
                .behavior_model
                .clone()
                .ok_or_else(|| miss("the behaviour model"))?,
            q_model: inputs
                .q_model
                .clone()
                .ok_or_else(|| miss("the FQE model"))?,
            epsilon: sel.epsilon,
            candidate: policy_of(candidate()?)?,
            uncertainty: Some(bootstrap()),
        }),
        JobKind::FqeRefit => JobSpec::FqeRefit(FqeRefitSpec {
            dataset,
            convention: spec.convention,
            approximator: spec.approximator,
            horizon: sel.horizon,
            seed: spec.seed,
            replicate: refit_replicate(job.key).ok_or_else(|| miss("the resample index"))?,
            candidate: policy_of(candidate()?)?,
            networks: spec.networks.clone(),
        }),
        JobKind::GroundTruth => JobSpec::GroundTruth(GroundTruthSpec {
            dataset,
            approximator: spec.approximator,
            candidates: all_policies()?,
        }),
        // Simulations are planned outside studies (crate::workflow::simulation).
        JobKind::GenerateDataset => return Err(miss("a study job of kind generate_dataset")),
    })
}

/// The fields of a job row that [`build_spec`] needs.
#[derive(Debug, Clone, Copy)]
pub struct PlannedJobRef<'a> {
    /// Job key.
    pub key: &'a str,
    /// Kind.
    pub kind: JobKind,
    /// Candidate, for per-candidate jobs.
    pub candidate: Option<u32>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use opesel_protocol::studies::{FqiGrid, SelectionPlan};
    use opesel_protocol::Convention;

    fn h(c: char) -> ArtifactHash {
        ArtifactHash::parse(&c.to_string().repeat(64)).unwrap()
    }

    fn paper_spec() -> StudySpec {
        StudySpec {
            name: None,
            training_dataset: h('a'),
            validation_dataset: h('b'),
            candidates: CandidateSource::FqiGrid(FqiGrid {
                layers: vec![1, 2],
                units: vec![100, 200, 500, 1000],
                learning_rates: vec![1e-3, 1e-4],
                iterations: 50,
                snapshots: vec![1, 2, 4, 8, 16, 32],
            }),
            selection: SelectionPlan {
                stage1: Stage1::Wis,
                stage2: Stage2::Fqe,
                alpha: 24,
                epsilon: 0.01,
                horizon: 20,
                extra_estimators: vec![],
                rule: Default::default(),
                gate_rule: Default::default(),
            },
            ground_truth: true,
            convention: Convention::Native,
            approximator: Approximator::Neural,
            networks: Default::default(),
            seed: 0,
            max_attempts: None,
            uncertainty: Default::default(),
            behavior: Default::default(),
            behavior_table: None,
        }
    }

    #[test]
    fn paper_grid_expands_in_canonical_order() {
        let p = plan(&paper_spec()).unwrap();
        assert_eq!(p.candidates.len(), 96);
        // index = ((layer_i·4 + units_i)·2 + lr_i)·6 + k_i
        let c = &p.candidates[((4 + 2) * 2 + 1) * 6 + 3];
        let hy = c.hyper.as_ref().unwrap();
        assert_eq!(
            (hy.layers, hy.units, hy.learning_rate, hy.iteration),
            (2, 500, 1e-4, 8)
        );
        let trains = p
            .jobs
            .iter()
            .filter(|j| j.kind == JobKind::TrainCandidates)
            .count();
        assert_eq!(trains, 16);
        assert_eq!(p.aux.len(), 1);
        let wis = p.jobs.iter().find(|j| j.key == "wis").unwrap();
        assert_eq!(wis.deps.len(), 17);
        assert!(p.jobs.iter().all(|j| j.kind != JobKind::Fqe));
        assert!(p.jobs.iter().any(|j| j.kind == JobKind::GroundTruth));
    }

    #[test]
    fn gate_keeps_alpha_best_with_ties_by_index() {
        let (kept, pruned) = gate(&[0.1, 0.5, 0.5, 0.9, 0.5], 3);
        assert_eq!(kept, vec![3, 1, 2]);
        assert_eq!(pruned, vec![4, 0]);
        assert_eq!(choose(&[(4, 1.0), (2, 1.0), (7, 0.5)]), Some((2, 1.0)));
        assert_eq!(choose(&[]), None);
    }

    #[test]
    fn invalid_specs_name_their_field() {
        let mut s = paper_spec();
        s.selection.alpha = 97;
        assert_eq!(plan(&s).unwrap_err().field, "selection.alpha");
        let mut s = paper_spec();
        s.selection.epsilon = f64::NAN;
        assert_eq!(plan(&s).unwrap_err().field, "selection.epsilon");
        let mut s = paper_spec();
        if let CandidateSource::FqiGrid(g) = &mut s.candidates {
            g.snapshots = vec![1, 4, 2];
        }
        assert_eq!(plan(&s).unwrap_err().field, "candidates.snapshots[2]");
        let mut s = paper_spec();
        if let CandidateSource::FqiGrid(g) = &mut s.candidates {
            g.learning_rates = vec![1e-3, -1.0];
        }
        assert_eq!(plan(&s).unwrap_err().field, "candidates.learning_rates[1]");
    }

    #[test]
    fn network_settings_reach_every_fitting_job_and_the_aux_key() {
        use opesel_protocol::networks::NetworkSettings;
        let mut s = paper_spec();
        let default_key = AuxKey::new(JobKind::FitBehavior, &s);
        // Default settings keep the key models stored before the settings existed had.
        assert_eq!(
            default_key.settings,
            r#"{"approximator":"neural","convention":"native","seed":0}"#
        );
        s.networks = NetworkSettings {
            auxiliary_hidden: vec![32, 16],
            auxiliary_learning_rate: 3e-3,
            fqi_max_epochs: 7,
            auxiliary_max_epochs: 5,
            patience: 2,
            batch_size: 128,
            merge_rows: true,
            warm_start: false,
        };
        let small_key = AuxKey::new(JobKind::FitBehavior, &s);
        assert_ne!(
            small_key, default_key,
            "models of other sizes are not shared"
        );
        assert!(small_key.settings.contains("\"auxiliary_hidden\":[32,16]"));

        let p = plan(&s).unwrap();
        let h = ArtifactHash::parse(&"c".repeat(64)).unwrap();
        let inputs = SpecInputs {
            policies: vec![Some(h.clone()); p.candidates.len()],
            behavior_model: Some(h.clone()),
            am_model: Some(h.clone()),
            q_model: Some(h),
        };
        let build = |key: &str, kind, candidate| {
            build_spec(
                &s,
                &PlannedJobRef {
                    key,
                    kind,
                    candidate,
                },
                &inputs,
            )
            .unwrap()
        };
        match build("train:3", JobKind::TrainCandidates, None) {
            JobSpec::TrainCandidates(t) => assert_eq!(t.networks, s.networks),
            other => panic!("{other:?}"),
        }
        for kind in [JobKind::FitBehavior, JobKind::FitAmModels] {
            match build("aux", kind, None) {
                JobSpec::FitBehavior(m) | JobSpec::FitAmModels(m) => {
                    assert_eq!(m.networks, s.networks)
                }
                other => panic!("{other:?}"),
            }
        }
        match build("fqe:5", JobKind::Fqe, Some(5)) {
            JobSpec::Fqe(f) => assert_eq!(f.networks, s.networks),
            other => panic!("{other:?}"),
        }
        match build("wis", JobKind::Wis, None) {
            JobSpec::Wis(w) => assert_eq!(w.approximator, Some(Approximator::Neural)),
            other => panic!("{other:?}"),
        }

        s.networks.auxiliary_hidden = vec![0];
        assert_eq!(plan(&s).unwrap_err().field, "networks.auxiliary_hidden[0]");
        s.networks = NetworkSettings {
            patience: 0,
            ..NetworkSettings::default()
        };
        assert_eq!(plan(&s).unwrap_err().field, "networks.patience");
    }

    #[test]
    fn extras_plan_fqe_for_everyone_and_stage2_reuses_it() {
        let mut s = paper_spec();
        s.selection.extra_estimators = vec![Estimator::WdrFqe];
        let p = plan(&s).unwrap();
        assert_eq!(p.jobs.iter().filter(|j| j.kind == JobKind::Fqe).count(), 96);
        assert_eq!(
            p.jobs.iter().filter(|j| j.kind == JobKind::WdrFqe).count(),
            96
        );
        let s2 = stage2_jobs(&s, &p.candidates, &[5, 7]);
        assert_eq!(s2.len(), 2);
        assert!(s2.iter().all(|j| p.jobs.iter().any(|x| x.key == j.key)));
    }

    #[test]
    fn overlap_keeps_what_stage1_cannot_tell_apart_from_its_alpha_best() {
        let scores = [0.50, 0.40, 0.30, 0.20, 0.10];
        // α = 2: the 2nd best lower bound is 0.35; candidates 2 and 3 reach it, 4 does not.
        let iv = [
            Some((0.45, 0.55)),
            Some((0.35, 0.45)),
            Some((0.20, 0.36)),
            Some((0.05, 0.35)),
            Some((0.00, 0.20)),
        ];
        let g = gate_by(GateRule::Overlap, &scores, &iv, 2, 0.9);
        assert_eq!(g.kept, vec![0, 1, 2, 3]);
        assert_eq!(g.pruned, vec![4]);
        assert_eq!(g.threshold, Some(0.35));
        assert!(g.reason.contains("90% upper bound"), "{}", g.reason);
        // Tight intervals: overlap keeps exactly the α best, like top_alpha.
        let tight: Vec<_> = scores.iter().map(|&x| Some((x - 0.01, x + 0.01))).collect();
        let g = gate_by(GateRule::Overlap, &scores, &tight, 2, 0.9);
        assert_eq!(g.kept, gate(&scores, 2).0);
        // top_alpha ignores the intervals.
        assert_eq!(
            gate_by(GateRule::TopAlpha, &scores, &iv, 2, 0.9).kept,
            vec![0, 1]
        );
        // Without intervals the scores are points: ties at the threshold are kept.
        let g = gate_by(GateRule::Overlap, &[0.3, 0.5, 0.3, 0.1], &[None; 4], 2, 0.9);
        assert_eq!(g.kept, vec![1, 0, 2]);
        assert!(g.reason.contains("4 scores without an interval"));
    }

    #[test]
    fn selection_rules_pick_by_score_lower_bound_or_p_best() {
        // Candidate 1 has the best score but a wide interval; candidate 2 is surely good;
        // replicates: 2 beats 1 in 3 of 4 paired replicates.
        let r0 = [0.1, 0.1, 0.1, 0.1];
        let r1 = [0.9, 0.2, 0.2, 0.2];
        let r2 = [0.3, 0.3, 0.3, 0.3];
        let entries = [
            Stage2Entry {
                candidate: 0,
                score: 0.1,
                interval: Some((0.05, 0.15)),
                replicates: &r0,
            },
            Stage2Entry {
                candidate: 1,
                score: 0.5,
                interval: Some((0.0, 1.0)),
                replicates: &r1,
            },
            Stage2Entry {
                candidate: 2,
                score: 0.3,
                interval: Some((0.25, 0.35)),
                replicates: &r2,
            },
        ];
        let c = choose_by(SelectionRule::Argmax, &entries).unwrap();
        assert_eq!((c.candidate, c.rule), (1, SelectionRule::Argmax));
        let c = choose_by(SelectionRule::LowerBound, &entries).unwrap();
        assert_eq!((c.candidate, c.rule), (2, SelectionRule::LowerBound));
        let c = choose_by(SelectionRule::PBest, &entries).unwrap();
        assert_eq!((c.candidate, c.rule), (2, SelectionRule::PBest));
        assert!(c.reason.contains("0.750"), "{}", c.reason);
        // Missing inputs: argmax, and the reason says so.
        let mut bare = entries;
        bare[0].interval = None;
        bare[0].replicates = &[];
        for rule in [SelectionRule::LowerBound, SelectionRule::PBest] {
            let c = choose_by(rule, &bare).unwrap();
            assert_eq!((c.candidate, c.rule), (1, SelectionRule::Argmax));
            assert!(c.reason.contains("was asked for"), "{}", c.reason);
        }
        assert_eq!(choose_by(SelectionRule::PBest, &[]), None);
    }

    #[test]
    fn uncertainty_settings_are_validated_and_reach_every_estimator_job() {
        for (f, set) in [
            ("uncertainty.level", (200, 1.0, 0.01)),
            ("uncertainty.replicates", (5, 0.9, 0.01)),
            ("uncertainty.replicates", (1_000_000, 0.9, 0.01)),
            ("uncertainty.tau", (200, 0.9, 2.0)),
        ] {
            let mut s = paper_spec();
            s.uncertainty.replicates = set.0;
            s.uncertainty.level = set.1;
            s.uncertainty.tau = set.2;
            assert_eq!(plan(&s).unwrap_err().field, f);
        }
        let mut s = paper_spec();
        s.seed = 7;
        s.uncertainty.replicates = 50;
        let h = ArtifactHash::parse(&"c".repeat(64)).unwrap();
        let inputs = SpecInputs {
            policies: vec![Some(h.clone()); 96],
            behavior_model: Some(h.clone()),
            am_model: Some(h.clone()),
            q_model: Some(h),
        };
        for (key, kind, c) in [
            ("wis", JobKind::Wis, None),
            ("am:3", JobKind::Am, Some(3)),
            ("fqe:3", JobKind::Fqe, Some(3)),
            ("wdr_fqe:3", JobKind::WdrFqe, Some(3)),
        ] {
            let job = PlannedJobRef {
                key,
                kind,
                candidate: c,
            };
            let b = match build_spec(&s, &job, &inputs).unwrap() {
                JobSpec::Wis(w) => w.uncertainty,
                JobSpec::Am(a) => a.uncertainty,
                JobSpec::Fqe(f) => f.uncertainty,
                JobSpec::WdrFqe(w) => w.uncertainty,
                other => panic!("{other:?}"),
            }
            .unwrap();
            assert_eq!((b.replicates, b.seed), (50, 7), "{key}");
        }
    }

    #[test]
    fn refits_are_keyed_by_resample_and_read_back_only_when_complete() {
        let mut s = paper_spec();
        s.uncertainty.fqe_refits = 10;
        let plan = plan(&s).unwrap();
        let jobs = stage2_jobs(&s, &plan.candidates, &[4, 9]);
        let refits: Vec<&PlannedJob> = jobs
            .iter()
            .filter(|j| j.kind == JobKind::FqeRefit)
            .collect();
        assert_eq!(refits.len(), 20, "B per kept candidate");
        assert_eq!(refits[0].key, "fqe_refit:4:0");
        assert_eq!(refit_replicate("fqe_refit:9:7"), Some(7));
        let r = PlannedJobRef {
            key: "fqe_refit:9:7",
            kind: JobKind::FqeRefit,
            candidate: Some(9),
        };
        let inputs = SpecInputs {
            policies: vec![Some(h('c')); 96],
            ..SpecInputs::default()
        };
        match build_spec(&s, &r, &inputs).unwrap() {
            JobSpec::FqeRefit(f) => {
                assert_eq!((f.replicate, f.seed, f.candidate.candidate), (7, s.seed, 9))
            }
            other => panic!("{other:?}"),
        }
        // Candidate 4 has every refit (given out of order), 9 misses replicate 3.
        let mut rows: Vec<(u32, u32, f64)> = (0..10).rev().map(|b| (4, b, f64::from(b))).collect();
        rows.extend((0..10).filter(|&b| b != 3).map(|b| (9, b, 1.0)));
        let got = refit_intervals(&s, &rows);
        assert_eq!(got.keys().copied().collect::<Vec<_>>(), [4]);
        let u = &got[&4];
        assert_eq!(u.method, UncertaintyMethod::RefitBootstrap);
        assert_eq!(u.replicates, (0..10).map(f64::from).collect::<Vec<_>>());
        assert!(
            (u.lower - 0.45).abs() < 1e-12 && (u.upper - 8.55).abs() < 1e-12,
            "{u:?}"
        );
    }
}
