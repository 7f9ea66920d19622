//! Simulations run as jobs, in PostgreSQL: the primitives [`crate::workflow::simulation`] uses
//! inside the writer's transaction, and the read of one simulation with its job and dataset.

use sqlx::{PgConnection, PgPool, Row};

use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::simulations::{Simulation, SimulationId};
use opesel_protocol::ArtifactHash;

use super::artifacts::read_dataset;
use crate::store::codec::{parse_state, stage_str};
use crate::store::StoreResult;
use crate::workflow::simulation::{view, SimulationRow};

pub(super) async fn simulation_job(
    conn: &mut PgConnection,
    id: &str,
) -> StoreResult<Option<(i64, JobState)>> {
    // SERIALIZABLE: a concurrent change of the job makes this request run again.
    let row = sqlx::query(
        "SELECT j.id, j.state FROM simulations s JOIN jobs j ON j.id = s.job_id WHERE s.id = $1",
    )
    .bind(id)
    .fetch_optional(conn)
    .await?;
    match row {
        None => Ok(None),
        Some(r) => Ok(Some((
            r.try_get("id")?,
            parse_state(&r.try_get::<String, _>("state")?)?,
        ))),
    }
}

pub(super) async fn insert_free_job(
    conn: &mut PgConnection,
    kind: JobKind,
    key: &str,
    spec: &str,
    max_attempts: u32,
    now: i64,
) -> StoreResult<i64> {
    // Available at once (it waits for nothing); `UNIQUE (study_id, job_key)` never applies
    // to a job of no study.
    let id: i64 = sqlx::query(
        "INSERT INTO jobs (study_id, job_key, kind, stage, state, spec, max_attempts,
                           created_at, updated_at)
         VALUES (NULL, $1, $2, $3, 'available', $4, $5, $6, $6)
         RETURNING id",
    )
    .bind(key)
    .bind(kind.as_str())
    .bind(stage_str(opesel_protocol::studies::Stage::Aux))
    .bind(spec)
    .bind(max_attempts as i64)
    .bind(now)
    .fetch_one(conn)
    .await?
    .try_get("id")?;
    Ok(id)
}

pub(super) async fn put_simulation(
    conn: &mut PgConnection,
    id: &str,
    request: &str,
    job: i64,
    now: i64,
) -> StoreResult<()> {
    // One statement: the first request creates the row, a later one (after a
    // failure) points it at its new job.
    sqlx::query(
        "INSERT INTO simulations (id, request, job_id, created_at, updated_at)
         VALUES ($1, $2, $3, $4, $4)
         ON CONFLICT (id) DO UPDATE SET job_id = excluded.job_id, updated_at = excluded.updated_at",
    )
    .bind(id)
    .bind(request)
    .bind(job)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(())
}

pub(super) async fn artifact_size(
    conn: &mut PgConnection,
    hash: &ArtifactHash,
) -> StoreResult<Option<u64>> {
    // Artifacts are immutable and never deleted.
    let row = sqlx::query("SELECT size FROM artifacts WHERE sha256 = $1")
        .bind(hash.as_str())
        .fetch_optional(conn)
        .await?;
    Ok(match row {
        Some(r) => Some(r.try_get::<i64, _>("size")? as u64),
        None => None,
    })
}

pub(super) async fn simulation(
    reader: &PgPool,
    id: &SimulationId,
) -> StoreResult<Option<Simulation>> {
    // One read transaction, so the job's state and the dataset its result names agree.
    let mut conn = super::snapshot(reader).await?;
    let row = sqlx::query(
        "SELECT s.id, s.request, s.created_at, s.job_id, j.state, j.last_error, r.result
         FROM simulations s JOIN jobs j ON j.id = s.job_id
         LEFT JOIN results r ON r.job_id = j.id WHERE s.id = $1",
    )
    .bind(id.to_string())
    .fetch_optional(&mut *conn)
    .await?;
    let Some(r) = row else { return Ok(None) };
    let row = SimulationRow {
        id: r.try_get("id")?,
        request: r.try_get("request")?,
        created_at: r.try_get("created_at")?,
        job_id: r.try_get("job_id")?,
        job_state: parse_state(&r.try_get::<String, _>("state")?)?,
        last_error: r.try_get("last_error")?,
        result: r.try_get("result")?,
    };
    let dataset = match row.dataset()? {
        Some(d) => read_dataset(&mut conn, &d).await?,
        None => None,
    };
    view(row, dataset).map(Some)
}
