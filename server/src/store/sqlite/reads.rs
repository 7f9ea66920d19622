//! Read models: what the API shows of studies and jobs, read on the read-only pool in one
//! snapshot each. No rule lives here; these reads never take the write lock.

use std::collections::BTreeMap;

use sqlx::{Row, SqlitePool};

use opesel_protocol::jobs::{AttemptInfo, JobInfo, JobKind, JobResult, JobState};
use opesel_protocol::studies::{FqiCandidate, Stage, StageProgress, StudyStatus};
use opesel_protocol::uncertainty::ScoreUncertainty;
use opesel_protocol::{JobId, StudyId};

use super::tx::load_job;
use crate::report::{CandidateRow, JobCost, ReportInputs};
use crate::store::codec::{
    from_json, parse_estimator, parse_hash, parse_stage, parse_state, parse_study_id,
    parse_study_state, refit_score,
};
use crate::store::{StoreError, StoreResult};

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
    let mut undefined = Vec::new();
    let mut uncertainty = Vec::new();
    for r in sqlx::query(
        "SELECT candidate, estimator, score, uncertainty, undefined_reason FROM scores
         WHERE study_id = ?1",
    )
    .bind(&sid)
    .fetch_all(&mut *tx)
    .await?
    {
        let c = r.try_get::<i64, _>("candidate")? as u32;
        let e = parse_estimator(&r.try_get::<String, _>("estimator")?)?;
        match r.try_get::<Option<f64>, _>("score")? {
            Some(score) => scores.push((c, e, score)),
            None => {
                let reason: Option<String> = r.try_get("undefined_reason")?;
                undefined.push((c, e, reason.unwrap_or_default()));
            }
        }
        if let Some(u) = r.try_get::<Option<String>, _>("uncertainty")? {
            uncertainty.push((
                c,
                e,
                from_json::<ScoreUncertainty>("score uncertainty", &u)?,
            ));
        }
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
    let mut refits = Vec::new();
    for r in sqlx::query(
        "SELECT j.candidate, r.result FROM results r JOIN jobs j ON j.id = r.job_id
         WHERE j.study_id = ?1 AND j.kind = ?2",
    )
    .bind(&sid)
    .bind(JobKind::FqeRefit.as_str())
    .fetch_all(&mut *tx)
    .await?
    {
        let c = r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32);
        refits.push(refit_score(c, &r.try_get::<String, _>("result")?)?);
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
        undefined,
        uncertainty,
        gate: gate.as_deref().map(|g| from_json("gate", g)).transpose()?,
        chosen: chosen
            .as_deref()
            .map(|c| from_json("chosen", c))
            .transpose()?,
        jobs,
        refits,
        failed_attempt_cpu_seconds: failed,
    }))
}

pub(super) async fn job_info(reader: &SqlitePool, job_id: JobId) -> StoreResult<Option<JobInfo>> {
    // Read pool, one read transaction so the job, its attempts and result agree.
    let mut tx = reader.begin().await?;
    let Some(job) = load_job(&mut tx, job_id.0).await? else {
        return Ok(None);
    };
    let rows = sqlx::query(
        "SELECT attempt, worker_id, outcome, error, claimed_at, finished_at, cpu_seconds,
                wall_seconds
         FROM attempts WHERE job_id = ?1 ORDER BY attempt",
    )
    .bind(job.id)
    .fetch_all(&mut *tx)
    .await?;
    let mut attempts = Vec::with_capacity(rows.len());
    for r in rows {
        attempts.push(AttemptInfo {
            attempt: r.try_get::<i64, _>("attempt")? as u32,
            worker_id: r.try_get("worker_id")?,
            outcome: r.try_get("outcome")?,
            error: r.try_get("error")?,
            claimed_at: r.try_get("claimed_at")?,
            finished_at: r.try_get("finished_at")?,
            cpu_seconds: r.try_get("cpu_seconds")?,
            wall_seconds: r.try_get("wall_seconds")?,
        });
    }
    let result = sqlx::query("SELECT result FROM results WHERE job_id = ?1")
        .bind(job.id)
        .fetch_optional(&mut *tx)
        .await?;
    let result: Option<JobResult> = match result {
        Some(r) => Some(from_json("result", &r.try_get::<String, _>("result")?)?),
        None => None,
    };
    tx.commit().await?;
    Ok(Some(JobInfo {
        job_id,
        study_id: parse_study_id(&job.study_id)?,
        kind: job.kind,
        key: job.key,
        candidate: job.candidate,
        state: job.state,
        attempt: job.attempt,
        max_attempts: job.max_attempts,
        lease_expires_at: if job.state == JobState::Running {
            job.lease_expires_at
        } else {
            None
        },
        retry_at: job.retry_at,
        last_error: job.last_error,
        attempts,
        result,
    }))
}

pub(super) async fn retry_came_due(
    reader: &SqlitePool,
    after: i64,
    upto: i64,
) -> StoreResult<bool> {
    // Read pool; off the partial index jobs_retryable.
    let due: Option<i64> = sqlx::query_scalar(
        "SELECT id FROM jobs WHERE state = 'retryable' AND retry_at > ?1 AND retry_at <= ?2 LIMIT 1",
    )
    .bind(after)
    .bind(upto)
    .fetch_optional(reader)
    .await?
    .flatten();
    Ok(due.is_some())
}

pub(super) async fn job_counts(reader: &SqlitePool) -> StoreResult<Vec<(JobState, u64)>> {
    // Read pool; a snapshot count for the metrics gauge.
    let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state")
        .fetch_all(reader)
        .await?;
    let mut out: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
    for r in rows {
        let s = parse_state(&r.try_get::<String, _>("state")?)?;
        let n: i64 = r.try_get("n")?;
        if let Some(slot) = out.iter_mut().find(|(x, _)| *x == s) {
            slot.1 = n as u64;
        }
    }
    Ok(out)
}
