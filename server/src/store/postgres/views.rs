//! Reads for the dashboard: a page of the study list with each study's progress, and the
//! workers seen in a time window with the leases they hold and what their attempts cost.
//! Read pool only; each read is one snapshot.

use std::collections::BTreeMap;
use std::str::FromStr;

use sqlx::{PgPool, Row};

use opesel_protocol::jobs::JobKind;
use opesel_protocol::studies::{StudyList, StudySummary};
use opesel_protocol::views::{RunningJob, WorkerView};
use opesel_protocol::JobId;

use crate::store::codec::{from_json, parse_study_state};
use crate::store::{StoreError, StoreResult};

/// Studies `offset..offset + limit`, newest first, with their job progress and the total.
pub(super) async fn list_studies(
    reader: &PgPool,
    limit: u32,
    offset: u32,
) -> StoreResult<StudyList> {
    let mut tx = super::snapshot(reader).await?;
    // The per-study counts use the jobs_study_state index.
    let rows = sqlx::query(
        "SELECT s.id, s.name, s.state, s.n_candidates, s.created_at, s.chosen,
                (SELECT COUNT(*) FROM jobs j WHERE j.study_id = s.id) AS jobs_total,
                (SELECT COUNT(*) FROM jobs j
                  WHERE j.study_id = s.id AND j.state = 'completed') AS jobs_completed
         FROM studies s ORDER BY s.created_at DESC, s.id LIMIT $1 OFFSET $2",
    )
    .bind(limit as i64)
    .bind(offset as i64)
    .fetch_all(&mut *tx)
    .await?;
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM studies")
        .fetch_one(&mut *tx)
        .await?;
    tx.commit().await?;
    let studies = rows
        .iter()
        .map(|r| {
            let chosen: Option<String> = r.try_get("chosen")?;
            Ok(StudySummary {
                id: r
                    .try_get::<String, _>("id")?
                    .parse()
                    .map_err(|e| StoreError::Corrupt(format!("study id: {e}")))?,
                name: r.try_get("name")?,
                state: parse_study_state(&r.try_get::<String, _>("state")?)?,
                candidates: r.try_get::<i64, _>("n_candidates")? as u32,
                created_at: r.try_get("created_at")?,
                jobs_total: Some(r.try_get::<i64, _>("jobs_total")? as u32),
                jobs_completed: Some(r.try_get::<i64, _>("jobs_completed")? as u32),
                chosen: chosen
                    .as_deref()
                    .map(|c| from_json("chosen", c))
                    .transpose()?,
            })
        })
        .collect::<StoreResult<Vec<_>>>()?;
    Ok(StudyList {
        studies,
        total: Some(total as u32),
    })
}

/// Every worker that holds a lease now or finished an attempt at or after `since`, most
/// recently seen first (claims alone are not stored; the coordinator adds those).
pub(super) async fn workers(reader: &PgPool, since: i64) -> StoreResult<Vec<WorkerView>> {
    let mut tx = super::snapshot(reader).await?;
    // Running jobs are found through the jobs_running_lease partial index.
    let running = sqlx::query(
        "SELECT id, kind, study_id, candidate, attempt, worker_id, claimed_at, updated_at,
                lease_expires_at
         FROM jobs WHERE state = 'running' AND worker_id IS NOT NULL
         ORDER BY id",
    )
    .fetch_all(&mut *tx)
    .await?;
    let finished = sqlx::query(
        "SELECT worker_id, MAX(finished_at) AS last,
                COUNT(*) FILTER (WHERE outcome = 'completed') AS completed,
                COUNT(*) FILTER (WHERE outcome IN ('failed', 'expired')) AS failed,
                COALESCE(SUM(cpu_seconds), 0.0)::double precision AS cpu
         FROM attempts WHERE finished_at >= $1 AND worker_id IS NOT NULL
         GROUP BY worker_id",
    )
    .bind(since)
    .fetch_all(&mut *tx)
    .await?;
    tx.commit().await?;

    let mut by_worker: BTreeMap<String, WorkerView> = BTreeMap::new();
    for r in &running {
        let worker: String = r.try_get("worker_id")?;
        let kind: String = r.try_get("kind")?;
        let study: Option<String> = r.try_get("study_id")?;
        let heartbeat: i64 = r.try_get("updated_at")?;
        let job = RunningJob {
            job_id: JobId(r.try_get("id")?),
            kind: JobKind::from_str(&kind).map_err(StoreError::Corrupt)?,
            study_id: study
                .as_deref()
                .map(|s| {
                    s.parse()
                        .map_err(|e| StoreError::Corrupt(format!("study id: {e}")))
                })
                .transpose()?,
            candidate: r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32),
            attempt: r.try_get::<i64, _>("attempt")? as u32,
            claimed_at: r.try_get("claimed_at")?,
            last_heartbeat_at: heartbeat,
            lease_expires_at: r.try_get("lease_expires_at")?,
        };
        let v = slot(&mut by_worker, worker);
        v.last_seen_at = v.last_seen_at.max(heartbeat);
        v.last_heartbeat_at = Some(v.last_heartbeat_at.map_or(heartbeat, |h| h.max(heartbeat)));
        v.running.push(job);
    }
    for r in &finished {
        let worker: String = r.try_get("worker_id")?;
        let v = slot(&mut by_worker, worker);
        v.last_seen_at = v.last_seen_at.max(r.try_get("last")?);
        v.attempts_completed = r.try_get::<i64, _>("completed")? as u32;
        v.attempts_failed = r.try_get::<i64, _>("failed")? as u32;
        v.cpu_seconds = r.try_get("cpu")?;
    }
    let mut out: Vec<WorkerView> = by_worker.into_values().collect();
    out.sort_by(|a, b| {
        b.last_seen_at
            .cmp(&a.last_seen_at)
            .then(a.worker_id.cmp(&b.worker_id))
    });
    Ok(out)
}

/// The worker's entry, created empty when first met.
fn slot(m: &mut BTreeMap<String, WorkerView>, worker: String) -> &mut WorkerView {
    m.entry(worker.clone()).or_insert_with(|| WorkerView {
        worker_id: worker,
        last_seen_at: i64::MIN,
        last_heartbeat_at: None,
        running: Vec::new(),
        attempts_completed: 0,
        attempts_failed: 0,
        cpu_seconds: 0.0,
    })
}
