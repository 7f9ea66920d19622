//! Studies: creation with their job DAG, promotion of dependents, the two-stage gate, the
//! study's completion or failure, cancellation, and the read models (status, report).
//!
//! Every function taking a `&mut SqliteConnection` runs inside the caller's `BEGIN IMMEDIATE`
//! transaction: the reads it makes stay true until the caller commits, which is what makes
//! "complete + promote + gate + finish" one atomic step.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

use sqlx::{Row, SqliteConnection, SqlitePool};
use uuid::Uuid;

use opesel_protocol::datasets::DatasetOrigin;
use opesel_protocol::jobs::{JobKind, JobResult, JobSpec, JobState};
use opesel_protocol::studies::{
    CandidateSource, ChosenPolicy, Estimator, FqiCandidate, GateDecision, Stage, StageProgress,
    StudySpec, StudyState, StudyStatus,
};
use opesel_protocol::{Approximator, ArtifactHash, StudyId};

use super::artifacts::read_dataset;
use super::jobs::JobRow;
use super::{from_json, parse_hash, parse_state, to_json, WriteCtx};
use crate::metrics::Metrics;
use crate::planner::{self, AuxKey, Dep, PlannedJob, PlannedJobRef, SpecInputs};
use crate::report::{CandidateRow, JobCost, ReportInputs};
use crate::store::{StoreError, StoreResult};

pub(super) fn stage_str(s: Stage) -> &'static str {
    match s {
        Stage::Train => "train",
        Stage::Aux => "aux",
        Stage::Stage1 => "stage1",
        Stage::Stage2 => "stage2",
        Stage::Extra => "extra",
        Stage::Truth => "truth",
    }
}

pub(super) fn parse_stage(s: &str) -> StoreResult<Stage> {
    Ok(match s {
        "train" => Stage::Train,
        "aux" => Stage::Aux,
        "stage1" => Stage::Stage1,
        "stage2" => Stage::Stage2,
        "extra" => Stage::Extra,
        "truth" => Stage::Truth,
        other => return Err(StoreError::Corrupt(format!("unknown stage {other:?}"))),
    })
}

fn parse_estimator(s: &str) -> StoreResult<Estimator> {
    Ok(match s {
        "wis" => Estimator::Wis,
        "am" => Estimator::Am,
        "fqe" => Estimator::Fqe,
        "wdr_fqe" => Estimator::WdrFqe,
        other => return Err(StoreError::Corrupt(format!("unknown estimator {other:?}"))),
    })
}

fn study_state_str(s: StudyState) -> &'static str {
    match s {
        StudyState::Running => "running",
        StudyState::Completed => "completed",
        StudyState::Failed => "failed",
        StudyState::Cancelled => "cancelled",
    }
}

pub(super) fn parse_study_state(s: &str) -> StoreResult<StudyState> {
    Ok(match s {
        "running" => StudyState::Running,
        "completed" => StudyState::Completed,
        "failed" => StudyState::Failed,
        "cancelled" => StudyState::Cancelled,
        other => {
            return Err(StoreError::Corrupt(format!(
                "unknown study state {other:?}"
            )))
        }
    })
}

/// Study specs parsed once per transaction.
#[derive(Default)]
pub(super) struct SpecCache(HashMap<String, Arc<StudySpec>>);

impl SpecCache {
    async fn get(&mut self, tx: &mut SqliteConnection, study: &str) -> StoreResult<Arc<StudySpec>> {
        if let Some(s) = self.0.get(study) {
            return Ok(s.clone());
        }
        // Inside the caller's transaction; specs never change after creation.
        let row = sqlx::query("SELECT spec FROM studies WHERE id = ?1")
            .bind(study)
            .fetch_one(&mut *tx)
            .await?;
        let spec: Arc<StudySpec> =
            Arc::new(from_json("study spec", &row.try_get::<String, _>("spec")?)?);
        self.0.insert(study.to_owned(), spec.clone());
        Ok(spec)
    }
}

// ---------------------------------------------------------------------------------------------
// Creation

pub(super) async fn create_study(
    ctx: &WriteCtx,
    tx: &mut SqliteConnection,
    spec: StudySpec,
    now: i64,
) -> StoreResult<StudyId> {
    let plan = planner::plan(&spec).map_err(|e| StoreError::invalid(e.field, e.message))?;
    let max_attempts = spec
        .max_attempts
        .unwrap_or(ctx.settings.default_max_attempts)
        .max(1);

    // References are checked under the write lock, so nothing they name can vanish before
    // commit (nothing is ever deleted anyway).
    let mut origins = Vec::new();
    for (field, id) in [
        ("training_dataset", &spec.training_dataset),
        ("validation_dataset", &spec.validation_dataset),
    ] {
        let ds = read_dataset(&mut *tx, id).await?.ok_or_else(|| {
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
        origins.push(ds.origin);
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
            if !artifact_exists(&mut *tx, &p.policy).await? {
                return Err(StoreError::invalid(
                    format!("candidates.policies[{i}].policy"),
                    format!("artifact {} was not uploaded", p.policy),
                ));
            }
        }
    }

    let id = StudyId(Uuid::new_v4());
    let sid = id.to_string();
    // Same transaction: the study, its candidates and its jobs commit together.
    sqlx::query(
        "INSERT INTO studies (id, name, spec, state, n_candidates, created_at)
         VALUES (?1, ?2, ?3, 'running', ?4, ?5)",
    )
    .bind(&sid)
    .bind(&spec.name)
    .bind(to_json(&spec)?)
    .bind(plan.candidates.len() as i64)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    for c in &plan.candidates {
        // Same transaction; (study_id, idx) is the candidate order.
        sqlx::query(
            "INSERT INTO candidates (study_id, idx, name, hyper, train_key, policy)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
        )
        .bind(&sid)
        .bind(c.idx as i64)
        .bind(&c.name)
        .bind(c.hyper.as_ref().map(to_json).transpose()?)
        .bind(&c.train_key)
        .bind(c.policy.as_ref().map(|p| p.as_str().to_owned()))
        .execute(&mut *tx)
        .await?;
    }

    let mut cache = SpecCache::default();
    cache.0.insert(sid.clone(), Arc::new(spec.clone()));
    for aux in &plan.aux {
        if resolve_aux(&mut *tx, aux).await?.is_none() && !aux_stored(&mut *tx, aux).await? {
            let job = PlannedJob {
                key: aux.kind.as_str().to_owned(),
                kind: aux.kind,
                stage: Stage::Aux,
                candidate: None,
                deps: Vec::new(),
            };
            insert_planned(
                &mut *tx,
                &mut cache,
                &sid,
                &job,
                Some(aux),
                max_attempts,
                now,
            )
            .await?;
        }
    }
    for job in &plan.jobs {
        insert_planned(&mut *tx, &mut cache, &sid, job, None, max_attempts, now).await?;
    }
    Ok(id)
}

async fn artifact_exists(tx: &mut SqliteConnection, h: &ArtifactHash) -> StoreResult<bool> {
    // Artifacts are immutable and never deleted: existence, once seen, stays true.
    Ok(sqlx::query("SELECT 1 FROM artifacts WHERE sha256 = ?1")
        .bind(h.as_str())
        .fetch_optional(tx)
        .await?
        .is_some())
}

async fn aux_stored(tx: &mut SqliteConnection, aux: &AuxKey) -> StoreResult<bool> {
    Ok(aux_artifact(tx, aux).await?.is_some())
}

async fn aux_artifact(
    tx: &mut SqliteConnection,
    aux: &AuxKey,
) -> StoreResult<Option<ArtifactHash>> {
    // aux_models rows are written once (by the completing fit) and never change.
    let row = sqlx::query(
        "SELECT artifact FROM aux_models WHERE kind = ?1 AND dataset = ?2 AND settings = ?3",
    )
    .bind(aux.kind.as_str())
    .bind(aux.dataset.as_str())
    .bind(&aux.settings)
    .fetch_optional(tx)
    .await?;
    row.map(|r| parse_hash(&r.try_get::<String, _>("artifact")?))
        .transpose()
}

/// The live (not dead/cancelled, not yet stored) job fitting this auxiliary model, if any.
async fn resolve_aux(tx: &mut SqliteConnection, aux: &AuxKey) -> StoreResult<Option<i64>> {
    // The partial unique index jobs_dedup_live guarantees at most one such row; under the
    // write lock it cannot appear or finish before the caller commits.
    let row = sqlx::query(
        "SELECT id FROM jobs WHERE dedup_key = ?1 AND state NOT IN ('dead', 'cancelled', 'completed')",
    )
    .bind(aux.dedup_key())
    .fetch_optional(tx)
    .await?;
    Ok(row.map(|r| r.try_get("id")).transpose()?)
}

/// Inserts a planned job (skipping keys its study already has), wires its dependencies, and
/// makes it available with its spec when they are all complete. Returns whether it became
/// available.
#[allow(clippy::too_many_arguments)]
async fn insert_planned(
    tx: &mut SqliteConnection,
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
                // Same transaction; keys are unique per study.
                let row = sqlx::query("SELECT id FROM jobs WHERE study_id = ?1 AND job_key = ?2")
                    .bind(study)
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
                let row = row.ok_or_else(|| {
                    StoreError::Corrupt(format!("job {} depends on unknown {key}", job.key))
                })?;
                dep_ids.push(row.try_get::<i64, _>("id")?);
            }
            Dep::Aux(a) => {
                if let Some(id) = resolve_aux(tx, a).await? {
                    dep_ids.push(id);
                } else if !aux_stored(tx, a).await? {
                    return Err(StoreError::Corrupt(format!(
                        "job {} needs {} which neither exists nor is stored",
                        job.key, a.kind
                    )));
                }
            }
        }
    }
    // ON CONFLICT: a stage-2 job that an extra estimator already planned is not duplicated.
    let row = sqlx::query(
        "INSERT INTO jobs (study_id, job_key, kind, stage, candidate, dedup_key, state,
                           max_attempts, created_at, updated_at)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'pending', ?7, ?8, ?8)
         ON CONFLICT (study_id, job_key) DO NOTHING
         RETURNING id",
    )
    .bind(study)
    .bind(&job.key)
    .bind(job.kind.as_str())
    .bind(stage_str(job.stage))
    .bind(job.candidate.map(|c| c as i64))
    .bind(aux.map(|a| a.dedup_key()))
    .bind(max_attempts as i64)
    .bind(now)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(row) = row else { return Ok(false) };
    let id: i64 = row.try_get("id")?;
    let mut waiting = 0;
    for dep in &dep_ids {
        // Same transaction; the edge and the dependency's state are read under one lock.
        sqlx::query(
            "INSERT INTO job_deps (job_id, depends_on) VALUES (?1, ?2) ON CONFLICT DO NOTHING",
        )
        .bind(id)
        .bind(dep)
        .execute(&mut *tx)
        .await?;
        let st: String = sqlx::query("SELECT state FROM jobs WHERE id = ?1")
            .bind(dep)
            .fetch_one(&mut *tx)
            .await?
            .try_get("state")?;
        if parse_state(&st)? != JobState::Completed {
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
async fn make_available(
    tx: &mut SqliteConnection,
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
    // Only a pending job is promoted; the state check makes a double promotion a no-op.
    sqlx::query(
        "UPDATE jobs SET state = 'available', spec = ?1, updated_at = ?2
         WHERE id = ?3 AND state = 'pending'",
    )
    .bind(to_json(&js)?)
    .bind(now)
    .bind(id)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

async fn load_inputs(
    tx: &mut SqliteConnection,
    study: &str,
    spec: &StudySpec,
    job: PlannedJobRef<'_>,
) -> StoreResult<SpecInputs> {
    let mut inputs = SpecInputs::default();
    let per_candidate = matches!(job.kind, JobKind::Am | JobKind::Fqe | JobKind::WdrFqe);
    let all = matches!(job.kind, JobKind::Wis | JobKind::GroundTruth);
    if per_candidate || all {
        // Policies are written once, by the completing train job, before any dependent runs.
        let rows = sqlx::query(
            "SELECT idx, policy FROM candidates
             WHERE study_id = ?1 AND (?2 IS NULL OR idx = ?2) ORDER BY idx",
        )
        .bind(study)
        .bind(if per_candidate {
            job.candidate.map(|c| c as i64)
        } else {
            None
        })
        .fetch_all(&mut *tx)
        .await?;
        let n: i64 = sqlx::query("SELECT n_candidates FROM studies WHERE id = ?1")
            .bind(study)
            .fetch_one(&mut *tx)
            .await?
            .try_get("n_candidates")?;
        inputs.policies = vec![None; n as usize];
        for r in rows {
            let idx: i64 = r.try_get("idx")?;
            let p: Option<String> = r.try_get("policy")?;
            if let (Some(slot), Some(p)) = (inputs.policies.get_mut(idx as usize), p) {
                *slot = Some(parse_hash(&p)?);
            }
        }
    }
    if matches!(job.kind, JobKind::Wis | JobKind::WdrFqe) {
        inputs.behavior_model = aux_artifact(tx, &aux_key(JobKind::FitBehavior, spec)).await?;
    }
    if job.kind == JobKind::Am {
        inputs.am_model = aux_artifact(tx, &aux_key(JobKind::FitAmModels, spec)).await?;
    }
    if job.kind == JobKind::WdrFqe {
        let k = job.candidate.unwrap_or(0);
        // The fqe job's result is committed before its dependents are promoted.
        let row = sqlx::query(
            "SELECT r.result FROM results r JOIN jobs j ON j.id = r.job_id
             WHERE j.study_id = ?1 AND j.job_key = ?2",
        )
        .bind(study)
        .bind(format!("fqe:{k}"))
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(r) = row {
            if let JobResult::Fqe { q_model, .. } =
                from_json("fqe result", &r.try_get::<String, _>("result")?)?
            {
                inputs.q_model = Some(q_model);
            }
        }
    }
    Ok(inputs)
}

fn aux_key(kind: JobKind, spec: &StudySpec) -> AuxKey {
    AuxKey::new(kind, spec)
}

// ---------------------------------------------------------------------------------------------
// Results, promotion, gate, completion

/// Records what a completed job produced, promotes its dependents, runs the gate when stage 1
/// is done, and finishes the study when nothing is left. Returns how many jobs became
/// available.
pub(super) async fn apply_result(
    ctx: &WriteCtx,
    tx: &mut SqliteConnection,
    job: &JobRow,
    result: &JobResult,
    now: i64,
) -> StoreResult<u32> {
    record_result(tx, job, result, now).await?;
    let mut cache = SpecCache::default();
    let mut promoted = promote_dependents(tx, &mut cache, job.id, now).await?;
    let Some(study) = &job.study_id else {
        return Ok(promoted);
    };
    // One look at the study decides whether the gate or the study's completion is due; the
    // common completion (more work left) costs this single statement.
    let due = study_progress(tx, study).await?.follow_up(job.stage);
    if due.gate {
        promoted += run_gate(ctx, tx, &mut cache, study, now).await?;
    }
    if due.finish {
        maybe_finish_study(tx, &mut cache, study, now).await?;
    }
    Ok(promoted)
}

/// What [`apply_result`] needs to know about a study after recording a completion.
pub(super) struct StudyProgress {
    pub state: StudyState,
    pub gate_decided: bool,
    /// Some stage-1 job is not completed.
    pub stage1_unfinished: bool,
    /// Some job is not in a terminal state.
    pub unfinished: bool,
}

/// The study-level work a completion triggers.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(super) struct FollowUp {
    /// The two-stage gate: the last stage-1 job just completed.
    pub gate: bool,
    /// The study may be finished: nothing is left to run.
    pub finish: bool,
}

impl StudyProgress {
    /// What is due after a job of `stage` completed, given the study as it is with that
    /// completion (one rule, shared by both completion paths).
    pub(super) fn follow_up(&self, stage: Stage) -> FollowUp {
        if self.state != StudyState::Running {
            return FollowUp::default();
        }
        let gate = stage == Stage::Stage1 && !self.gate_decided && !self.stage1_unfinished;
        FollowUp {
            gate,
            finish: gate || (self.gate_decided && !self.unfinished),
        }
    }
}

async fn study_progress(tx: &mut SqliteConnection, study: &str) -> StoreResult<StudyProgress> {
    // Same transaction, so the job just completed counts as completed. The IN lists (every
    // state but completed; every non-terminal state) let jobs_study_state answer with a few
    // index probes instead of a scan of the study's jobs.
    let r = sqlx::query(
        "SELECT state, gate IS NOT NULL AS gate_decided,
                EXISTS (SELECT 1 FROM jobs WHERE study_id = ?1 AND stage = 'stage1'
                        AND state IN ('pending', 'available', 'running', 'retryable', 'dead',
                                      'cancelled')) AS stage1_unfinished,
                EXISTS (SELECT 1 FROM jobs WHERE study_id = ?1
                        AND state IN ('pending', 'available', 'running', 'retryable'))
                    AS unfinished
         FROM studies WHERE id = ?1",
    )
    .bind(study)
    .fetch_one(tx)
    .await?;
    Ok(StudyProgress {
        state: parse_study_state(&r.try_get::<String, _>("state")?)?,
        gate_decided: r.try_get("gate_decided")?,
        stage1_unfinished: r.try_get("stage1_unfinished")?,
        unfinished: r.try_get("unfinished")?,
    })
}

fn spec_of<T>(job: &JobRow, pick: impl Fn(JobSpec) -> Option<T>) -> StoreResult<T> {
    let s = job
        .spec
        .as_deref()
        .ok_or_else(|| StoreError::Corrupt(format!("job {} has no spec", job.id)))?;
    pick(from_json("job spec", s)?)
        .ok_or_else(|| StoreError::Corrupt(format!("job {} spec kind", job.id)))
}

fn finite(field: &str, x: f64) -> StoreResult<()> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(StoreError::invalid(field, "must be a finite number"))
    }
}

/// Checks that a result covers exactly the spec's candidates.
fn same_candidates(field: &str, got: &[u32], want: &[u32]) -> StoreResult<()> {
    let g: BTreeSet<u32> = got.iter().copied().collect();
    let w: BTreeSet<u32> = want.iter().copied().collect();
    if g.len() != got.len() || g != w {
        return Err(StoreError::invalid(
            field,
            format!(
                "must list each of the job's {} candidates exactly once",
                want.len()
            ),
        ));
    }
    Ok(())
}

async fn require_artifact(
    tx: &mut SqliteConnection,
    field: &str,
    h: &ArtifactHash,
) -> StoreResult<()> {
    if artifact_exists(tx, h).await? {
        Ok(())
    } else {
        Err(StoreError::invalid(
            field,
            format!("artifact {h} was not uploaded"),
        ))
    }
}

async fn insert_score(
    tx: &mut SqliteConnection,
    study: &str,
    candidate: u32,
    est: Estimator,
    score: f64,
    job: i64,
) -> StoreResult<()> {
    // Same transaction as the completion; one score per (study, candidate, estimator). An
    // extra and a stage-2 job never share a key, so a conflict would be a planner bug.
    sqlx::query(
        "INSERT INTO scores (study_id, candidate, estimator, score, job_id) VALUES (?1, ?2, ?3, ?4, ?5)
         ON CONFLICT (study_id, candidate, estimator) DO UPDATE SET score = excluded.score,
                                                                    job_id = excluded.job_id",
    )
    .bind(study)
    .bind(candidate as i64)
    .bind(est.as_str())
    .bind(score)
    .bind(job)
    .execute(tx)
    .await?;
    Ok(())
}

async fn record_result(
    tx: &mut SqliteConnection,
    job: &JobRow,
    result: &JobResult,
    now: i64,
) -> StoreResult<()> {
    let study = job.study_id.clone().unwrap_or_default();
    let cand = || {
        job.candidate
            .ok_or_else(|| StoreError::Corrupt(format!("job {} has no candidate", job.id)))
    };
    match result {
        JobResult::GenerateDataset { dataset } => {
            require_artifact(tx, "result.dataset", dataset).await?;
        }
        JobResult::TrainCandidates { policies } => {
            let want = spec_of(job, |s| match s {
                JobSpec::TrainCandidates(t) => Some(t.candidates),
                _ => None,
            })?;
            let got: Vec<u32> = policies.iter().map(|p| p.candidate).collect();
            same_candidates("result.policies", &got, &want)?;
            for (i, p) in policies.iter().enumerate() {
                require_artifact(tx, &format!("result.policies[{i}].policy"), &p.policy).await?;
                // Same transaction; the policy becomes visible to dependents' specs only
                // together with this completion.
                sqlx::query("UPDATE candidates SET policy = ?1 WHERE study_id = ?2 AND idx = ?3")
                    .bind(p.policy.as_str())
                    .bind(&study)
                    .bind(p.candidate as i64)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        JobResult::FitBehavior { model } | JobResult::FitAmModels { model } => {
            require_artifact(tx, "result.model", model).await?;
            let key = job
                .dedup_key
                .as_deref()
                .ok_or_else(|| StoreError::Corrupt(format!("aux job {} without key", job.id)))?;
            let mut parts = key.splitn(3, '|');
            let (kind, dataset, settings) = (
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
            );
            // Same transaction; the first fit of a (kind, dataset, settings) is kept for good.
            sqlx::query(
                "INSERT INTO aux_models (kind, dataset, settings, artifact, job_id, created_at)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6) ON CONFLICT DO NOTHING",
            )
            .bind(kind)
            .bind(dataset)
            .bind(settings)
            .bind(model.as_str())
            .bind(job.id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        JobResult::Wis { scores } => {
            let want = spec_of(job, |s| match s {
                JobSpec::Wis(w) => {
                    Some(w.candidates.iter().map(|c| c.candidate).collect::<Vec<_>>())
                }
                _ => None,
            })?;
            let got: Vec<u32> = scores.iter().map(|s| s.candidate).collect();
            same_candidates("result.scores", &got, &want)?;
            for (i, s) in scores.iter().enumerate() {
                finite(&format!("result.scores[{i}].score"), s.score)?;
            }
            for s in scores {
                insert_score(tx, &study, s.candidate, Estimator::Wis, s.score, job.id).await?;
            }
        }
        JobResult::Am { score } => {
            finite("result.score", *score)?;
            insert_score(tx, &study, cand()?, Estimator::Am, *score, job.id).await?;
        }
        JobResult::Fqe { score, q_model } => {
            finite("result.score", *score)?;
            require_artifact(tx, "result.q_model", q_model).await?;
            insert_score(tx, &study, cand()?, Estimator::Fqe, *score, job.id).await?;
        }
        JobResult::WdrFqe { score } => {
            finite("result.score", *score)?;
            insert_score(tx, &study, cand()?, Estimator::WdrFqe, *score, job.id).await?;
        }
        JobResult::GroundTruth { values } => {
            let want = spec_of(job, |s| match s {
                JobSpec::GroundTruth(g) => {
                    Some(g.candidates.iter().map(|c| c.candidate).collect::<Vec<_>>())
                }
                _ => None,
            })?;
            let got: Vec<u32> = values.iter().map(|s| s.candidate).collect();
            same_candidates("result.values", &got, &want)?;
            for (i, v) in values.iter().enumerate() {
                finite(&format!("result.values[{i}].score"), v.score)?;
            }
            for v in values {
                // Same transaction; true values are written once.
                sqlx::query(
                    "UPDATE candidates SET true_value = ?1 WHERE study_id = ?2 AND idx = ?3",
                )
                .bind(v.score)
                .bind(&study)
                .bind(v.candidate as i64)
                .execute(&mut *tx)
                .await?;
            }
        }
    }
    Ok(())
}

/// Makes available every pending dependent of `job_id` whose dependencies are now all
/// complete.
async fn promote_dependents(
    tx: &mut SqliteConnection,
    cache: &mut SpecCache,
    job_id: i64,
    now: i64,
) -> StoreResult<u32> {
    // Under the caller's write lock: the completion of job_id is already written in this
    // transaction, so "all dependencies completed" is evaluated on the state we commit.
    let rows = sqlx::query(
        "SELECT j.id, j.study_id, j.job_key, j.kind, j.candidate
         FROM job_deps d JOIN jobs j ON j.id = d.job_id
         WHERE d.depends_on = ?1 AND j.state = 'pending'
           AND NOT EXISTS (SELECT 1 FROM job_deps d2 JOIN jobs p ON p.id = d2.depends_on
                           WHERE d2.job_id = j.id AND p.state != 'completed')",
    )
    .bind(job_id)
    .fetch_all(&mut *tx)
    .await?;
    let mut n = 0;
    for r in rows {
        let id: i64 = r.try_get("id")?;
        let study: Option<String> = r.try_get("study_id")?;
        let key: String = r.try_get("job_key")?;
        let kind: JobKind = r
            .try_get::<String, _>("kind")?
            .parse()
            .map_err(StoreError::Corrupt)?;
        let candidate = r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32);
        let Some(study) = study else { continue };
        let job = PlannedJobRef {
            key: &key,
            kind,
            candidate,
        };
        make_available(tx, cache, &study, id, job, now).await?;
        n += 1;
    }
    Ok(n)
}

async fn study_row(
    tx: &mut SqliteConnection,
    study: &str,
) -> StoreResult<(StudyState, Option<String>)> {
    let r = sqlx::query("SELECT state, gate FROM studies WHERE id = ?1")
        .bind(study)
        .fetch_one(tx)
        .await?;
    Ok((
        parse_study_state(&r.try_get::<String, _>("state")?)?,
        r.try_get("gate")?,
    ))
}

/// The two-stage gate, once every stage-1 job has completed (the caller checked, in this
/// transaction, that the study is running, undecided and its stage 1 complete).
async fn run_gate(
    ctx: &WriteCtx,
    tx: &mut SqliteConnection,
    cache: &mut SpecCache,
    study: &str,
    now: i64,
) -> StoreResult<u32> {
    let spec = cache.get(tx, study).await?;
    let plan = planner::plan(&spec).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let k = plan.candidates.len();
    let est = planner::stage1_estimator(spec.selection.stage1);
    let rows =
        sqlx::query("SELECT candidate, score FROM scores WHERE study_id = ?1 AND estimator = ?2")
            .bind(study)
            .bind(est.as_str())
            .fetch_all(&mut *tx)
            .await?;
    let mut scores = vec![None; k];
    for r in rows {
        let c: i64 = r.try_get("candidate")?;
        if let Some(slot) = scores.get_mut(c as usize) {
            *slot = Some(r.try_get::<f64, _>("score")?);
        }
    }
    let scores: Vec<f64> = scores.into_iter().collect::<Option<_>>().ok_or_else(|| {
        StoreError::Corrupt("stage 1 finished without scoring every candidate".into())
    })?;
    let (kept, pruned) = planner::gate(&scores, spec.selection.alpha);
    // Same transaction: the decision, the kept flags and the stage-2 jobs commit together.
    sqlx::query(
        "UPDATE candidates SET kept = (idx IN (SELECT value FROM json_each(?2))) WHERE study_id = ?1",
    )
    .bind(study)
    .bind(to_json(&kept)?)
    .execute(&mut *tx)
    .await?;
    let max_attempts: i64 =
        sqlx::query("SELECT MAX(max_attempts) AS m FROM jobs WHERE study_id = ?1")
            .bind(study)
            .fetch_one(&mut *tx)
            .await?
            .try_get::<Option<i64>, _>("m")?
            .unwrap_or(ctx.settings.default_max_attempts as i64);
    let max_attempts = spec.max_attempts.unwrap_or(max_attempts as u32);
    let mut promoted = 0;
    for job in planner::stage2_jobs(&spec, &plan.candidates, &kept) {
        if insert_planned(tx, cache, study, &job, None, max_attempts, now).await? {
            promoted += 1;
        }
    }
    let kinds = planner::stage2_kinds(spec.selection.stage2);
    let mut avoided = 0u32;
    for &p in &pruned {
        for kind in kinds {
            let key = format!("{}:{p}", kind.as_str());
            let exists = sqlx::query("SELECT 1 FROM jobs WHERE study_id = ?1 AND job_key = ?2")
                .bind(study)
                .bind(&key)
                .fetch_optional(&mut *tx)
                .await?
                .is_some();
            if !exists {
                avoided += 1;
            }
        }
    }
    Metrics::add(&ctx.metrics.stage2_jobs_avoided, avoided as u64);
    let decision = GateDecision {
        stage1: spec.selection.stage1,
        alpha: spec.selection.alpha,
        kept,
        pruned,
        scores,
        decided_at: now,
    };
    // `gate IS NULL`: the decision is made once.
    sqlx::query("UPDATE studies SET gate = ?1 WHERE id = ?2 AND gate IS NULL")
        .bind(to_json(&decision)?)
        .bind(study)
        .execute(&mut *tx)
        .await?;
    Ok(promoted)
}

async fn maybe_finish_study(
    tx: &mut SqliteConnection,
    cache: &mut SpecCache,
    study: &str,
    now: i64,
) -> StoreResult<()> {
    let (state, gate) = study_row(tx, study).await?;
    let Some(gate) = gate else { return Ok(()) };
    if state != StudyState::Running {
        return Ok(());
    }
    // Same transaction; index probes on jobs_study_state for any non-terminal job.
    let unfinished = sqlx::query(
        "SELECT 1 FROM jobs WHERE study_id = ?1
         AND state IN ('pending', 'available', 'running', 'retryable') LIMIT 1",
    )
    .bind(study)
    .fetch_optional(&mut *tx)
    .await?;
    if unfinished.is_some() {
        return Ok(());
    }
    let gate: GateDecision = from_json("gate", &gate)?;
    let spec = cache.get(tx, study).await?;
    let est = planner::stage2_estimator(spec.selection.stage2);
    let rows =
        sqlx::query("SELECT candidate, score FROM scores WHERE study_id = ?1 AND estimator = ?2")
            .bind(study)
            .bind(est.as_str())
            .fetch_all(&mut *tx)
            .await?;
    let mut pairs = Vec::new();
    for r in rows {
        let c = r.try_get::<i64, _>("candidate")? as u32;
        if gate.kept.contains(&c) {
            pairs.push((c, r.try_get::<f64, _>("score")?));
        }
    }
    let Some((c, score)) = planner::choose(&pairs) else {
        sqlx::query(
            "UPDATE studies SET state = 'failed', error = ?1, finished_at = ?2 WHERE id = ?3 AND state = 'running'",
        )
        .bind("no stage-2 score was recorded for any kept candidate")
        .bind(now)
        .bind(study)
        .execute(&mut *tx)
        .await?;
        return Ok(());
    };
    let r = sqlx::query("SELECT name, policy FROM candidates WHERE study_id = ?1 AND idx = ?2")
        .bind(study)
        .bind(c as i64)
        .fetch_one(&mut *tx)
        .await?;
    let chosen = ChosenPolicy {
        candidate: c,
        name: r.try_get("name")?,
        policy: r
            .try_get::<Option<String>, _>("policy")?
            .map(|p| parse_hash(&p))
            .transpose()?,
        stage2_score: score,
    };
    // `state = 'running'`: a study finishes once.
    sqlx::query(
        "UPDATE studies SET state = 'completed', chosen = ?1, finished_at = ?2 WHERE id = ?3 AND state = 'running'",
    )
    .bind(to_json(&chosen)?)
    .bind(now)
    .bind(study)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Dead jobs and cancellation

/// A job died: its pending dependents (transitively) can never run, so they are cancelled,
/// and every study that needed it fails.
pub(super) async fn on_job_dead(
    tx: &mut SqliteConnection,
    job: &JobRow,
    message: &str,
    now: i64,
) -> StoreResult<()> {
    let mut studies: BTreeSet<String> = job.study_id.iter().cloned().collect();
    let mut queue = vec![job.id];
    while let Some(id) = queue.pop() {
        // Under the write lock; pending dependents cannot be claimed concurrently.
        let rows = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', last_error = ?1, updated_at = ?2, finished_at = ?2
             WHERE state = 'pending' AND id IN (SELECT job_id FROM job_deps WHERE depends_on = ?3)
             RETURNING id, study_id",
        )
        .bind(format!("dependency {id} is dead"))
        .bind(now)
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        for r in rows {
            queue.push(r.try_get("id")?);
            if let Some(s) = r.try_get::<Option<String>, _>("study_id")? {
                studies.insert(s);
            }
        }
    }
    let reason = format!("job {} ({}) is dead: {message}", job.id, job.kind);
    for s in studies {
        end_study(tx, &s, StudyState::Failed, Some(&reason), now).await?;
    }
    Ok(())
}

/// Cancels a running study's unfinished jobs and sets its final state. Shared auxiliary jobs
/// that a live job of another study still waits for are left alone.
async fn end_study(
    tx: &mut SqliteConnection,
    study: &str,
    final_state: StudyState,
    error: Option<&str>,
    now: i64,
) -> StoreResult<()> {
    let (state, _) = study_row(tx, study).await?;
    if state != StudyState::Running {
        return Ok(());
    }
    let reason = error.unwrap_or("study cancelled");
    const SPARE_SHARED: &str = "NOT (dedup_key IS NOT NULL AND EXISTS (
             SELECT 1 FROM job_deps d JOIN jobs o ON o.id = d.job_id
             WHERE d.depends_on = jobs.id AND o.study_id IS NOT ?1
               AND o.state NOT IN ('completed', 'dead', 'cancelled')))";
    // Same transaction: close the history of leases about to be cancelled. Their holders learn
    // it from their next heartbeat; lease_token is kept so they can be told apart.
    sqlx::query(&format!(
        "INSERT INTO attempts (job_id, attempt, worker_id, lease_token, claimed_at, finished_at,
                               outcome, error)
         SELECT id, attempt, worker_id, lease_token, claimed_at, ?2, 'cancelled', ?3
         FROM jobs WHERE study_id = ?1 AND state = 'running' AND {SPARE_SHARED}
         ON CONFLICT (job_id, attempt) DO NOTHING"
    ))
    .bind(study)
    .bind(now)
    .bind(reason)
    .execute(&mut *tx)
    .await?;
    sqlx::query(&format!(
        "UPDATE jobs SET state = 'cancelled', updated_at = ?2, finished_at = ?2,
                         last_error = COALESCE(last_error, ?3)
         WHERE study_id = ?1 AND state IN ('pending', 'available', 'running', 'retryable')
           AND {SPARE_SHARED}"
    ))
    .bind(study)
    .bind(now)
    .bind(reason)
    .execute(&mut *tx)
    .await?;
    sqlx::query("UPDATE studies SET state = ?1, error = ?2, finished_at = ?3 WHERE id = ?4 AND state = 'running'")
        .bind(study_state_str(final_state))
        .bind(error)
        .bind(now)
        .bind(study)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

pub(super) async fn cancel_study(
    tx: &mut SqliteConnection,
    id: StudyId,
    now: i64,
) -> StoreResult<bool> {
    let sid = id.to_string();
    let exists = sqlx::query("SELECT 1 FROM studies WHERE id = ?1")
        .bind(&sid)
        .fetch_optional(&mut *tx)
        .await?
        .is_some();
    if !exists {
        return Ok(false);
    }
    end_study(tx, &sid, StudyState::Cancelled, None, now).await?;
    Ok(true)
}

// ---------------------------------------------------------------------------------------------
// Read models

pub(super) async fn study_status(
    reader: &SqlitePool,
    id: StudyId,
) -> StoreResult<Option<StudyStatus>> {
    // Read pool, one read transaction: the study row and the job counts are one snapshot.
    let mut tx = reader.begin().await?;
    let sid = id.to_string();
    let Some(r) = sqlx::query(
        "SELECT name, spec, state, n_candidates, gate, chosen, error, created_at, finished_at
         FROM studies WHERE id = ?1",
    )
    .bind(&sid)
    .fetch_optional(&mut *tx)
    .await?
    else {
        return Ok(None);
    };
    let counts = sqlx::query(
        "SELECT stage, state, COUNT(*) AS n FROM jobs WHERE study_id = ?1 GROUP BY stage, state",
    )
    .bind(&sid)
    .fetch_all(&mut *tx)
    .await?;
    tx.commit().await?;
    let mut jobs_by_state: BTreeMap<JobState, u32> = BTreeMap::new();
    let mut stages: BTreeMap<Stage, StageProgress> = BTreeMap::new();
    for c in counts {
        let stage = parse_stage(&c.try_get::<String, _>("stage")?)?;
        let state = parse_state(&c.try_get::<String, _>("state")?)?;
        let n = c.try_get::<i64, _>("n")? as u32;
        *jobs_by_state.entry(state).or_default() += n;
        let e = stages.entry(stage).or_insert_with(|| StageProgress {
            stage,
            total: 0,
            by_state: BTreeMap::new(),
        });
        e.total += n;
        *e.by_state.entry(state).or_default() += n;
    }
    let gate: Option<String> = r.try_get("gate")?;
    let chosen: Option<String> = r.try_get("chosen")?;
    Ok(Some(StudyStatus {
        id,
        name: r.try_get("name")?,
        state: parse_study_state(&r.try_get::<String, _>("state")?)?,
        candidates: r.try_get::<i64, _>("n_candidates")? as u32,
        jobs_by_state,
        stages: stages.into_values().collect(),
        gate: gate.as_deref().map(|g| from_json("gate", g)).transpose()?,
        chosen: chosen
            .as_deref()
            .map(|c| from_json("chosen", c))
            .transpose()?,
        error: r.try_get("error")?,
        created_at: r.try_get("created_at")?,
        finished_at: r.try_get("finished_at")?,
        spec: from_json("study spec", &r.try_get::<String, _>("spec")?)?,
    }))
}

pub(super) async fn report_inputs(
    reader: &SqlitePool,
    id: StudyId,
) -> StoreResult<Option<ReportInputs>> {
    // Read pool, one read transaction for a consistent report.
    let mut tx = reader.begin().await?;
    let sid = id.to_string();
    let Some(s) = sqlx::query("SELECT spec, state, gate, chosen FROM studies WHERE id = ?1")
        .bind(&sid)
        .fetch_optional(&mut *tx)
        .await?
    else {
        return Ok(None);
    };
    let cands = sqlx::query(
        "SELECT idx, name, hyper, policy, true_value, kept FROM candidates WHERE study_id = ?1 ORDER BY idx",
    )
    .bind(&sid)
    .fetch_all(&mut *tx)
    .await?;
    let mut candidates = Vec::with_capacity(cands.len());
    for c in cands {
        let hyper: Option<String> = c.try_get("hyper")?;
        candidates.push(CandidateRow {
            idx: c.try_get::<i64, _>("idx")? as u32,
            name: c.try_get("name")?,
            hyper: hyper
                .as_deref()
                .map(|h| from_json::<FqiCandidate>("hyper", h))
                .transpose()?,
            policy: c
                .try_get::<Option<String>, _>("policy")?
                .map(|p| parse_hash(&p))
                .transpose()?,
            true_value: c.try_get("true_value")?,
            kept: c.try_get::<Option<i64>, _>("kept")?.map(|k| k != 0),
        });
    }
    let mut scores = Vec::new();
    for r in sqlx::query("SELECT candidate, estimator, score FROM scores WHERE study_id = ?1")
        .bind(&sid)
        .fetch_all(&mut *tx)
        .await?
    {
        scores.push((
            r.try_get::<i64, _>("candidate")? as u32,
            parse_estimator(&r.try_get::<String, _>("estimator")?)?,
            r.try_get::<f64, _>("score")?,
        ));
    }
    let mut jobs = Vec::new();
    for r in sqlx::query(
        "SELECT j.kind, j.stage, j.candidate, j.state, r.cpu_seconds
         FROM jobs j LEFT JOIN results r ON r.job_id = j.id WHERE j.study_id = ?1",
    )
    .bind(&sid)
    .fetch_all(&mut *tx)
    .await?
    {
        jobs.push(JobCost {
            kind: r
                .try_get::<String, _>("kind")?
                .parse()
                .map_err(StoreError::Corrupt)?,
            stage: parse_stage(&r.try_get::<String, _>("stage")?)?,
            candidate: r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32),
            state: parse_state(&r.try_get::<String, _>("state")?)?,
            cpu_seconds: r.try_get("cpu_seconds")?,
        });
    }
    let failed: f64 = sqlx::query(
        "SELECT COALESCE(SUM(a.cpu_seconds), 0.0) AS c FROM attempts a JOIN jobs j ON j.id = a.job_id
         WHERE j.study_id = ?1 AND a.outcome != 'completed'",
    )
    .bind(&sid)
    .fetch_one(&mut *tx)
    .await?
    .try_get("c")?;
    tx.commit().await?;
    let gate: Option<String> = s.try_get("gate")?;
    let chosen: Option<String> = s.try_get("chosen")?;
    Ok(Some(ReportInputs {
        study_id: id,
        state: parse_study_state(&s.try_get::<String, _>("state")?)?,
        spec: from_json("study spec", &s.try_get::<String, _>("spec")?)?,
        candidates,
        scores,
        gate: gate.as_deref().map(|g| from_json("gate", g)).transpose()?,
        chosen: chosen
            .as_deref()
            .map(|c| from_json("chosen", c))
            .transpose()?,
        jobs,
        failed_attempt_cpu_seconds: failed,
    }))
}
