//! Row codecs: how a job's columns map to [`JobRow`].

use sqlx::Row;

use crate::store::codec::{parse_stage, parse_state};
use crate::store::{StoreError, StoreResult};
use crate::workflow::model::JobRow;

/// The [`JobRow`] columns of `jobs j` (qualified, so they can be joined with other tables).
pub(super) const JOB_COLUMNS: &str = "j.id AS id, j.study_id AS study_id, j.job_key AS job_key, \
     j.kind AS kind, j.stage AS stage, j.candidate AS candidate, j.dedup_key AS dedup_key, \
     j.state AS state, j.spec AS spec, j.attempt AS attempt, j.max_attempts AS max_attempts, \
     j.lease_token AS lease_token, j.lease_expires_at AS lease_expires_at, \
     j.worker_id AS worker_id, j.claimed_at AS claimed_at, j.retry_at AS retry_at, \
     j.last_error AS last_error";

pub(super) fn job_row(r: &sqlx::postgres::PgRow) -> StoreResult<JobRow> {
    let kind: String = r.try_get("kind")?;
    let stage: String = r.try_get("stage")?;
    let state: String = r.try_get("state")?;
    Ok(JobRow {
        id: r.try_get("id")?,
        study_id: r.try_get("study_id")?,
        key: r.try_get("job_key")?,
        kind: kind.parse().map_err(StoreError::Corrupt)?,
        stage: parse_stage(&stage)?,
        candidate: r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32),
        dedup_key: r.try_get("dedup_key")?,
        state: parse_state(&state)?,
        spec: r.try_get("spec")?,
        attempt: r.try_get::<i64, _>("attempt")? as u32,
        max_attempts: r.try_get::<i64, _>("max_attempts")? as u32,
        lease_token: r.try_get("lease_token")?,
        lease_expires_at: r.try_get("lease_expires_at")?,
        worker_id: r.try_get("worker_id")?,
        claimed_at: r.try_get("claimed_at")?,
        retry_at: r.try_get("retry_at")?,
        last_error: r.try_get("last_error")?,
    })
}
