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
use opesel_protocol::studies::{CandidateSource, Stage, StudySpec};
use opesel_protocol::{Approximator, StudyId};

use super::model::{NewJob, Rules, SpecCache};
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

/// Validates the spec's references, plans the study and stores it with its jobs.
pub async fn create_study<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    spec: StudySpec,
    now: i64,
) -> StoreResult<StudyId> {
    let plan = planner::plan(&spec).map_err(|e| StoreError::invalid(e.field, e.message))?;
    let max_attempts = spec
        .max_attempts
        .unwrap_or(rules.default_max_attempts)
        .max(1);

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
        check_tabular_spaces(&spec, &shapes)?;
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
        for (i, p) in policies.iter().enumerate() {
            if !tx.artifact_exists(&p.policy).await? {
                return Err(StoreError::invalid(
                    format!("candidates.policies[{i}].policy"),
                    format!("artifact {} was not uploaded", p.policy),
                ));
            }
        }
    }

    let id = StudyId(Uuid::new_v4());
    let sid = id.to_string();
    tx.insert_study(
        &sid,
        spec.name.as_deref(),
        &to_json(&spec)?,
        plan.candidates.len() as u32,
        now,
    )
    .await?;
    for c in &plan.candidates {
        let hyper = c.hyper.as_ref().map(to_json).transpose()?;
        tx.insert_candidate(
            &sid,
            c.idx,
            &c.name,
            hyper.as_deref(),
            c.train_key.as_deref(),
            c.policy.as_ref(),
        )
        .await?;
    }

    let mut cache = SpecCache::default();
    cache.0.insert(sid.clone(), Arc::new(spec.clone()));
    for aux in &plan.aux {
        let live = tx.live_job_by_dedup_key(&aux.dedup_key()).await?;
        if live.is_none() && tx.aux_model(aux).await?.is_none() {
            let job = PlannedJob {
                key: aux.kind.as_str().to_owned(),
                kind: aux.kind,
                stage: Stage::Aux,
                candidate: None,
                deps: Vec::new(),
            };
            insert_planned(tx, &mut cache, &sid, &job, Some(aux), max_attempts, now).await?;
        }
    }
    for job in &plan.jobs {
        insert_planned(tx, &mut cache, &sid, job, None, max_attempts, now).await?;
    }
    Ok(id)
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
                    return Err(StoreError::Corrupt(format!(
                        "job {} needs {} which neither exists nor is stored",
                        job.key, a.kind
                    )));
                }
            }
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
    // A stage-2 job that an extra estimator already planned is not duplicated.
    let Some(id) = tx.insert_job(new, now).await? else {
        return Ok(false);
    };
    let mut waiting = 0;
    for dep in &dep_ids {
        if !tx.add_dependency(id, *dep).await? {
            waiting += 1;
        }
    }
    if waiting > 0 {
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
