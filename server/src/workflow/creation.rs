//! A study planned and stored with its candidates and jobs, and the spec of a job that became
//! ready.
//!
//! References (datasets, uploaded policies) are checked inside the creating transaction, so
//! nothing they name can vanish before commit. A job becomes available, with its spec built by
//! the planner from what its dependencies produced, once every dependency completed.

use std::sync::Arc;

use uuid::Uuid;

use opesel_protocol::datasets::DatasetOrigin;
use opesel_protocol::jobs::{JobKind, JobResult};
use opesel_protocol::studies::{CandidateSource, Stage, StudySpec, StudyState};
use opesel_protocol::{Approximator, ArtifactHash, StudyId};

use super::model::{NewCandidate, NewJob, Rules, SpecCache};
use super::Tx;
use crate::planner::{self, AuxKey, Dep, PlannedJob, PlannedJobRef, SpecInputs};
use crate::store::codec::{from_json, to_json};
use crate::store::{StoreError, StoreResult};

impl SpecCache {
    /// The study's spec, read once per transaction (specs never change after creation).
    pub async fn get<T: Tx>(&mut self, tx: &mut T, study: &str) -> StoreResult<Arc<StudySpec>> {
        if let Some(s) = self.0.get(study) {
            return Ok(s.clone());
        }
        let spec: Arc<StudySpec> = Arc::new(from_json("study spec", &tx.study_spec(study).await?)?);
        self.0.insert(study.to_owned(), spec.clone());
        Ok(spec)
    }
}

/// Validates the spec's references, plans the study and stores it with its jobs, all in the
/// caller's transaction.
pub async fn create_study<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    spec: StudySpec,
    now: i64,
) -> StoreResult<StudyId> {
    let planned = Planned::of(spec)?;
    let id = begin_study(tx, &planned, now).await?;
    let sid = id.to_string();
    let mut at = 0;
    while let Some(next) = plan_step(tx, rules, &sid, &planned, at, None, now).await? {
        at = next;
    }
    Ok(id)
}

/// The first part of creating a study: validates the spec's references and stores the study
/// with its candidates, but none of its jobs; [`plan_step`] from position 0 adds them.
///
/// A store whose writes queue behind one another (SQLite's single writer) runs each step as a
/// transaction of its own, so a study of thousands of jobs never holds the writer for more
/// than a step: heartbeats and claims commit in between. While it is being planned the study
/// is visible with the jobs planned so far; the store keeps the next position with the study,
/// so a coordinator that stopped mid-plan finishes the plan when it starts again.
///
/// It is one write whatever the study's size, so it costs a fixed number of statements: the
/// uploaded policies are checked, and the candidates inserted, each by one request.
pub async fn begin_study<T: Tx>(tx: &mut T, planned: &Planned, now: i64) -> StoreResult<StudyId> {
    let (spec, plan) = (&*planned.spec, &planned.plan);

    let mut origins = Vec::new();
    let mut shapes = Vec::new();
    for (field, id) in [
        ("training_dataset", &spec.training_dataset),
        ("validation_dataset", &spec.validation_dataset),
    ] {
        let ds = tx.dataset(id).await?.ok_or_else(|| {
            StoreError::invalid(
                field,
                format!("no dataset {id}; upload or simulate it first"),
            )
        })?;
        if spec.approximator == Approximator::Tabular && ds.n_states.is_none() {
            return Err(StoreError::invalid(
                field,
                "tabular studies need a dataset with discrete states (n_states)",
            ));
        }
        shapes.push((ds.n_states, ds.n_actions, ds.feature_dim));
        origins.push(ds.origin);
    }
    if spec.approximator == Approximator::Tabular {
        check_tabular_spaces(spec, &shapes)?;
    }
    if spec.ground_truth
        && origins
            .iter()
            .any(|o| !matches!(o, DatasetOrigin::Simulated { .. }))
    {
        return Err(StoreError::invalid(
            "ground_truth",
            "ground truth needs both datasets to come from the simulator",
        ));
    }
    if let CandidateSource::Uploaded { policies } = &spec.candidates {
        let hashes: Vec<&ArtifactHash> = policies.iter().map(|p| &p.policy).collect();
        let missing = tx.missing_artifacts(&hashes).await?;
        if let Some((i, p)) = policies
            .iter()
            .enumerate()
            .find(|(_, p)| missing.contains(&p.policy))
        {
            return Err(StoreError::invalid(
                format!("candidates.policies[{i}].policy"),
                format!("artifact {} was not uploaded", p.policy),
            ));
        }
    }

    let id = StudyId(Uuid::new_v4());
    let sid = id.to_string();
    tx.insert_study(
        &sid,
        spec.name.as_deref(),
        &to_json(spec)?,
        plan.candidates.len() as u32,
        now,
    )
    .await?;
    let candidates = plan
        .candidates
        .iter()
        .map(|c| {
            Ok(NewCandidate {
                idx: c.idx,
                name: &c.name,
                hyper: c.hyper.as_ref().map(to_json).transpose()?,
                train_key: c.train_key.as_deref(),
                policy: c.policy.as_ref(),
            })
        })
        .collect::<StoreResult<Vec<_>>>()?;
    tx.insert_candidates(&sid, &candidates).await?;

    Ok(id)
}

/// The auxiliary fit `aux` as a job of the study that plans it.
fn aux_job(aux: &AuxKey) -> PlannedJob {
    PlannedJob {
        key: aux.kind.as_str().to_owned(),
        kind: aux.kind,
        stage: Stage::Aux,
        candidate: None,
        deps: Vec::new(),
    }
}

/// A study's spec and its plan, computed once for all the steps that store it.
#[derive(Debug)]
pub struct Planned {
    /// The spec.
    pub spec: Arc<StudySpec>,
    /// What [`planner::plan`] makes of it.
    pub plan: planner::Plan,
}

impl Planned {
    /// The position [`plan_step`] ends at: each job is inserted, then wired.
    pub fn positions(&self) -> u64 {
        2 * (self.plan.aux.len() + self.plan.jobs.len()) as u64
    }

    /// Plans `spec` (an error names the field at fault).
    pub fn of(spec: StudySpec) -> StoreResult<Planned> {
        let plan = planner::plan(&spec).map_err(|e| StoreError::invalid(e.field, e.message))?;
        Ok(Planned {
            spec: Arc::new(spec),
            plan,
        })
    }
}

/// One step of planning a study begun with [`begin_study`]: the work from position `at` on
/// until `deadline` passes (at least one item; all of it without a deadline). Returns the
/// position to go on from, or `None` once the study is fully planned.
///
/// With `n` items (the auxiliary fits, then the planned jobs in dependency order), positions
/// `0..n` insert each job as `pending` with no dependency: such a job is inert (no claim, no
/// completion elsewhere and no gate touches it), and once they are all in, the study's job
/// set is whole, so its gate and its end, decided on job counts, are right from then on.
/// Positions `n..2n` wire each job in the same order: its dependencies, then its spec and
/// availability once they are complete, exactly as a study planned in one transaction.
///
/// Every item is idempotent and the position is stored in the same transaction as the work,
/// so a step run again (after a crash) changes nothing twice. A study that ended meanwhile
/// (cancelled, or failed by a dying dependency) is still planned to the end, its new jobs
/// kept from running and cancelled at the end, so that retrying it finds a whole plan.
pub async fn plan_step<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    study: &str,
    planned: &Planned,
    at: u64,
    deadline: Option<std::time::Instant>,
    now: i64,
) -> StoreResult<Option<u64>> {
    let mut cache = SpecCache::default();
    cache.0.insert(study.to_owned(), planned.spec.clone());
    let (spec, plan) = (&planned.spec, &planned.plan);
    let max_attempts = spec
        .max_attempts
        .unwrap_or(rules.default_max_attempts)
        .max(1);
    let running = tx
        .study_head(study)
        .await?
        .is_some_and(|h| h.state == StudyState::Running);
    let aux: Vec<(PlannedJob, &AuxKey)> = plan.aux.iter().map(|a| (aux_job(a), a)).collect();
    let items: Vec<(&PlannedJob, Option<&AuxKey>)> = aux
        .iter()
        .map(|(j, a)| (j, Some(*a)))
        .chain(plan.jobs.iter().map(|j| (j, None)))
        .collect();
    let n = items.len() as u64;
    let mut pos = at;
    while pos < 2 * n {
        let (job, aux) = items[(pos % n) as usize];
        let item_began = std::time::Instant::now();
        if pos < n {
            insert_inert(tx, study, job, aux, max_attempts, now).await?;
        } else if let Some(id) = tx.job_id_by_key(study, &job.key).await? {
            // An auxiliary fit shared with another study, or already stored, has no job here.
            if !wire(tx, &mut cache, study, id, job, running, now).await? {
                let reason = format!(
                    "job {} needs a shared fit that died while the study was being planned",
                    job.key
                );
                super::cascade::end_study(tx, study, StudyState::Failed, Some(&reason), now)
                    .await?;
            }
        } else if aux.is_none() {
            return Err(StoreError::Corrupt(format!(
                "planned job {} of study {study} was not inserted",
                job.key
            )));
        }
        let item_took = item_began.elapsed();
        if item_took >= std::time::Duration::from_millis(20) {
            tracing::debug!(
                study, pos, key = %job.key, wiring = pos >= n,
                ms = item_took.as_secs_f64() * 1e3, "slow plan item"
            );
        }
        pos += 1;
        if deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            break;
        }
    }
    if pos < 2 * n {
        return Ok(Some(pos));
    }
    let ended = !tx
        .study_head(study)
        .await?
        .is_some_and(|h| h.state == StudyState::Running);
    if ended {
        // Jobs inserted after the study ended never ran: cancelled like the rest.
        tx.cancel_study_jobs(study, "study ended while it was being planned", now)
            .await?;
    }
    Ok(None)
}

/// Inserts a planned job as `pending` with no dependency (skipping a key its study already
/// has, and an auxiliary fit that a live job of any study or a stored model already covers).
async fn insert_inert<T: Tx>(
    tx: &mut T,
    study: &str,
    job: &PlannedJob,
    aux: Option<&AuxKey>,
    max_attempts: u32,
    now: i64,
) -> StoreResult<()> {
    if let Some(a) = aux {
        if tx.live_job_by_dedup_key(&a.dedup_key()).await?.is_some()
            || tx.aux_model(a).await?.is_some()
        {
            return Ok(());
        }
    }
    let new = NewJob {
        study_id: study,
        key: &job.key,
        kind: job.kind,
        stage: job.stage,
        candidate: job.candidate,
        dedup_key: aux.map(|a| a.dedup_key()),
        max_attempts,
    };
    tx.insert_job(new, now).await?;
    Ok(())
}

/// A tabular study's state space is its datasets' (`ope::tabular::space`): both datasets must
/// share their state and action counts (a candidate trained on one lists an action per state
/// of the other), and the reference convention reads the sepsis simulator's layout only.
fn check_tabular_spaces(spec: &StudySpec, shapes: &[(Option<u32>, u32, u32)]) -> StoreResult<()> {
    let [(train_states, train_actions, _), (val_states, val_actions, val_dim)] = shapes else {
        return Ok(());
    };
    if (train_states, train_actions) != (val_states, val_actions) {
        return Err(StoreError::invalid(
            "validation_dataset",
            format!(
                "a tabular study needs one state space: the training dataset has {} states and \
                 {train_actions} actions, the validation dataset {} states and {val_actions} \
                 actions",
                train_states.unwrap_or(0),
                val_states.unwrap_or(0)
            ),
        ));
    }
    let sepsis = ope::tabular::space::is_sepsis_layout(
        val_states.map(|n| n as usize),
        *val_actions as usize,
        *val_dim as usize,
    );
    if !sepsis && spec.convention != opesel_protocol::Convention::Native {
        return Err(StoreError::invalid(
            "convention",
            "the tang-wiens-2021 convention reads the sepsis simulator's layout (1442 states, \
             8 actions, 21 features) only; a tabular study of another state space needs the \
             native convention",
        ));
    }
    Ok(())
}

/// Inserts a planned job (skipping keys its study already has), wires its dependencies, and
/// makes it available with its spec when they are all complete. Returns whether it became
/// available.
pub async fn insert_planned<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    study: &str,
    job: &PlannedJob,
    aux: Option<&AuxKey>,
    max_attempts: u32,
    now: i64,
) -> StoreResult<bool> {
    let Some(dep_ids) = dependency_ids(tx, study, job).await? else {
        return Err(StoreError::Corrupt(format!(
            "job {} needs a fit which neither exists nor is stored",
            job.key
        )));
    };
    let new = NewJob {
        study_id: study,
        key: &job.key,
        kind: job.kind,
        stage: job.stage,
        candidate: job.candidate,
        dedup_key: aux.map(|a| a.dedup_key()),
        max_attempts,
    };
    // A stage-2 job that an extra estimator already planned is not duplicated.
    let Some(id) = tx.insert_job(new, now).await? else {
        return Ok(false);
    };
    depend_and_promote(tx, cache, study, id, job, &dep_ids, true, now).await
}

/// The ids of the jobs `job` waits for: its study's jobs by key, and the live job of each
/// auxiliary fit it needs that is not stored yet. `None` when a fit it needs is neither.
async fn dependency_ids<T: Tx>(
    tx: &mut T,
    study: &str,
    job: &PlannedJob,
) -> StoreResult<Option<Vec<i64>>> {
    let mut dep_ids = Vec::new();
    for d in &job.deps {
        match d {
            Dep::Job(key) => {
                let id = tx.job_id_by_key(study, key).await?.ok_or_else(|| {
                    StoreError::Corrupt(format!("job {} depends on unknown {key}", job.key))
                })?;
                dep_ids.push(id);
            }
            Dep::Aux(a) => {
                if let Some(id) = tx.live_job_by_dedup_key(&a.dedup_key()).await? {
                    dep_ids.push(id);
                } else if tx.aux_model(a).await?.is_none() {
                    return Ok(None);
                }
            }
        }
    }
    Ok(Some(dep_ids))
}

/// Wires an inserted job: its dependencies, then (when `promote` and they are all
/// complete) its spec and availability. False when a fit it needs neither exists nor is
/// stored (it died).
async fn wire<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    study: &str,
    id: i64,
    job: &PlannedJob,
    promote: bool,
    now: i64,
) -> StoreResult<bool> {
    let Some(dep_ids) = dependency_ids(tx, study, job).await? else {
        return Ok(false);
    };
    depend_and_promote(tx, cache, study, id, job, &dep_ids, promote, now).await?;
    Ok(true)
}

/// Records `id`'s dependencies and, when `promote` and they are all complete, makes it
/// available. Returns whether it became available.
#[allow(clippy::too_many_arguments)]
async fn depend_and_promote<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    study: &str,
    id: i64,
    job: &PlannedJob,
    dep_ids: &[i64],
    promote: bool,
    now: i64,
) -> StoreResult<bool> {
    let mut waiting = 0;
    for dep in dep_ids {
        if !tx.add_dependency(id, *dep).await? {
            waiting += 1;
        }
    }
    if waiting > 0 || !promote {
        return Ok(false);
    }
    let r = PlannedJobRef {
        key: &job.key,
        kind: job.kind,
        candidate: job.candidate,
    };
    make_available(tx, cache, study, id, r, now).await?;
    Ok(true)
}

/// Builds a ready job's spec from its inputs and makes it claimable.
pub async fn make_available<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    study: &str,
    id: i64,
    job: PlannedJobRef<'_>,
    now: i64,
) -> StoreResult<()> {
    let spec = cache.get(tx, study).await?;
    let inputs = load_inputs(tx, study, &spec, job).await?;
    let js = planner::build_spec(&spec, &job, &inputs)
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    tx.set_available(id, &to_json(&js)?, now).await
}

/// What a job's spec is built from: the candidates' policies, the auxiliary models, and for
/// WDR-FQE the candidate's FQE Q̂ (its result is committed before its dependents are
/// promoted).
async fn load_inputs<T: Tx>(
    tx: &mut T,
    study: &str,
    spec: &StudySpec,
    job: PlannedJobRef<'_>,
) -> StoreResult<SpecInputs> {
    let mut inputs = SpecInputs::default();
    let per_candidate = matches!(
        job.kind,
        JobKind::Am | JobKind::Fqe | JobKind::WdrFqe | JobKind::FqeRefit
    );
    let all = matches!(job.kind, JobKind::Wis | JobKind::GroundTruth);
    if per_candidate || all {
        let only = if per_candidate { job.candidate } else { None };
        let policies = tx.candidate_policies(study, only).await?;
        let n = tx.n_candidates(study).await?;
        inputs.policies = vec![None; n as usize];
        for (idx, p) in policies {
            if let (Some(slot), Some(p)) = (inputs.policies.get_mut(idx as usize), p) {
                *slot = Some(p);
            }
        }
    }
    if matches!(job.kind, JobKind::Wis | JobKind::WdrFqe) {
        inputs.behavior_model = tx
            .aux_model(&AuxKey::new(JobKind::FitBehavior, spec))
            .await?;
    }
    if job.kind == JobKind::Am {
        inputs.am_model = tx
            .aux_model(&AuxKey::new(JobKind::FitAmModels, spec))
            .await?;
    }
    if job.kind == JobKind::WdrFqe {
        let k = job.candidate.unwrap_or(0);
        if let Some(r) = tx.result_by_key(study, &format!("fqe:{k}")).await? {
            if let JobResult::Fqe { q_model, .. } = from_json("fqe result", &r)? {
                inputs.q_model = Some(q_model);
            }
        }
    }
    Ok(inputs)
}
