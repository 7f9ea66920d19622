//! Leases: claim, heartbeat, complete, fail, release and the reaper.
//!
//! Fencing: every statement that changes a leased job repeats
//! `state = 'running' AND attempt = ? AND lease_token = ?` in its WHERE clause. Inside a
//! `BEGIN IMMEDIATE` transaction the preceding read already guarantees it, but keeping the
//! fence in the statement makes each one safe on its own (and on backends where the read
//! does not lock).

use sqlx::{Row, SqliteConnection, SqlitePool};
use uuid::Uuid;

use opesel_protocol::jobs::{
    AttemptInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobKind, JobResult, JobSpec, JobState,
    ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::studies::Stage;
use opesel_protocol::{JobId, StudyId};

use super::{from_json, parse_state, studies, to_json, WriteCtx};
use crate::backoff::retry_delay_ms;
use crate::metrics::Metrics;
use crate::store::{ClaimParams, ReapStats, StoreError, StoreResult};

/// Longest failure message kept (longer ones are truncated, not rejected).
const MAX_MESSAGE_CHARS: usize = 4_000;
/// Most expired leases handled per reaper transaction (keeps write transactions short).
const REAP_BATCH: i64 = 500;

/// The columns of a job the state machine needs.
#[derive(Debug, Clone)]
pub(super) struct JobRow {
    pub id: i64,
    pub study_id: Option<String>,
    pub key: String,
    pub kind: JobKind,
    pub stage: Stage,
    pub candidate: Option<u32>,
    pub dedup_key: Option<String>,
    pub state: JobState,
    pub spec: Option<String>,
    pub attempt: u32,
    pub max_attempts: u32,
    pub lease_token: Option<String>,
    pub lease_expires_at: Option<i64>,
    pub worker_id: Option<String>,
    pub claimed_at: Option<i64>,
    pub retry_at: Option<i64>,
    pub last_error: Option<String>,
}

/// The [`JobRow`] columns of `jobs j` (qualified, so they can be joined with other tables).
const JOB_COLUMNS: &str = "j.id AS id, j.study_id AS study_id, j.job_key AS job_key, \
     j.kind AS kind, j.stage AS stage, j.candidate AS candidate, j.dedup_key AS dedup_key, \
     j.state AS state, j.spec AS spec, j.attempt AS attempt, j.max_attempts AS max_attempts, \
     j.lease_token AS lease_token, j.lease_expires_at AS lease_expires_at, \
     j.worker_id AS worker_id, j.claimed_at AS claimed_at, j.retry_at AS retry_at, \
     j.last_error AS last_error";

fn job_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<JobRow> {
    let kind: String = r.try_get("kind")?;
    let stage: String = r.try_get("stage")?;
    let state: String = r.try_get("state")?;
    Ok(JobRow {
        id: r.try_get("id")?,
        study_id: r.try_get("study_id")?,
        key: r.try_get("job_key")?,
        kind: kind.parse().map_err(StoreError::Corrupt)?,
        stage: studies::parse_stage(&stage)?,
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

/// [`load_job`] for a job the request names: a missing one is the caller's 404.
async fn load_existing_job(conn: &mut SqliteConnection, job_id: JobId) -> StoreResult<JobRow> {
    load_job(conn, job_id.0)
        .await?
        .ok_or_else(|| StoreError::NotFound {
            what: "job",
            id: job_id.to_string(),
        })
}

pub(super) async fn load_job(conn: &mut SqliteConnection, id: i64) -> StoreResult<Option<JobRow>> {
    // Callers that act on the row run on the writer inside BEGIN IMMEDIATE, so it stays
    // current until commit.
    let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id = ?1"))
        .bind(id)
        .fetch_optional(conn)
        .await?;
    row.as_ref().map(job_row).transpose()
}

fn parse_study_id(s: &Option<String>) -> StoreResult<Option<StudyId>> {
    s.as_deref()
        .map(|s| {
            s.parse()
                .map_err(|e| StoreError::Corrupt(format!("study id: {e}")))
        })
        .transpose()
}

pub(super) async fn claim(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    params: ClaimParams,
    now: i64,
) -> StoreResult<Option<ClaimedJob>> {
    let ttl = ctx.settings.lease_ttl_ms;
    let token = Uuid::new_v4();
    let kinds = if params.kinds.is_empty() {
        None
    } else {
        Some(to_json(
            &params.kinds.iter().map(|k| k.as_str()).collect::<Vec<_>>(),
        )?)
    };
    // One statement on the single writer connection, inside the batch's write transaction:
    // the subquery picks the first claimable job and the UPDATE leases it atomically; the
    // claims of one batch run one after the other and each sees the previous one's lease, so
    // two claims can never pick the same row and a (job, attempt) is leased once. No SKIP LOCKED is needed on SQLite
    // (writes are serialized); on PostgreSQL the inner SELECTs gain FOR UPDATE SKIP LOCKED.
    // Available jobs come off the partial index jobs_available in (priority, id) order;
    // retryable jobs qualify once retry_at has passed (partial index jobs_retryable).
    let row = sqlx::query(
        "UPDATE jobs
         SET state = 'running', attempt = attempt + 1, lease_token = ?1, lease_expires_at = ?2,
             worker_id = ?3, claimed_at = ?4, updated_at = ?4, retry_at = NULL
         WHERE id = (
             SELECT id FROM (
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'available'
                       AND (?5 IS NULL OR kind IN (SELECT value FROM json_each(?5)))
                     ORDER BY priority, id LIMIT 1)
                 UNION ALL
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'retryable' AND retry_at <= ?4
                       AND (?5 IS NULL OR kind IN (SELECT value FROM json_each(?5)))
                     ORDER BY priority, id LIMIT 1)
             ) ORDER BY priority, id LIMIT 1)
         RETURNING id, kind, study_id, attempt, spec",
    )
    .bind(token.to_string())
    .bind(now + ttl)
    .bind(&params.worker_id)
    .bind(now)
    .bind(kinds)
    .fetch_optional(&mut *conn)
    .await?;
    let Some(r) = row else { return Ok(None) };
    let kind: String = r.try_get("kind")?;
    let spec: Option<String> = r.try_get("spec")?;
    let spec: JobSpec = from_json(
        "job spec",
        spec.as_deref()
            .ok_or_else(|| StoreError::Corrupt("available job without a spec".into()))?,
    )?;
    Ok(Some(ClaimedJob {
        job_id: JobId(r.try_get("id")?),
        kind: kind.parse().map_err(StoreError::Corrupt)?,
        study_id: parse_study_id(&r.try_get("study_id")?)?,
        attempt: r.try_get::<i64, _>("attempt")? as u32,
        lease_token: token,
        lease_expires_at: now + ttl,
        lease_ttl_ms: ttl as u64,
        heartbeat_interval_ms: ctx.settings.heartbeat_interval_ms as u64,
        spec,
    }))
}

/// Why a fenced write was refused, counting it.
fn fence_error(ctx: &WriteCtx, job: &JobRow, attempt: u32, token: &Uuid) -> StoreError {
    Metrics::add(&ctx.metrics.fenced_writes, 1);
    let same_lease =
        job.attempt == attempt && job.lease_token.as_deref() == Some(token.to_string().as_str());
    if same_lease && job.state == JobState::Cancelled {
        return StoreError::JobCancelled(job.id);
    }
    if same_lease {
        StoreError::StaleLease(format!(
            "job {} is {} and no longer leased to attempt {attempt}",
            job.id, job.state
        ))
    } else {
        StoreError::StaleLease(format!(
            "attempt {attempt} of job {} is not its current lease (current attempt {}, {})",
            job.id, job.attempt, job.state
        ))
    }
}

fn holds_lease(job: &JobRow, attempt: u32, token: &Uuid) -> bool {
    job.state == JobState::Running
        && job.attempt == attempt
        && job.lease_token.as_deref() == Some(token.to_string().as_str())
}

pub(super) async fn heartbeat(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job: JobId,
    req: HeartbeatRequest,
    now: i64,
) -> StoreResult<HeartbeatResponse> {
    let expires = now + ctx.settings.lease_ttl_ms;
    // On the writer, fenced on (state, attempt, token): only the current holder extends the
    // lease. An expired but not yet reaped lease may still be extended: nobody else can hold
    // the job until the reaper (serialized on the same writer) has moved it.
    let r = sqlx::query(
        "UPDATE jobs SET lease_expires_at = ?1, updated_at = ?2
         WHERE id = ?3 AND state = 'running' AND attempt = ?4 AND lease_token = ?5
         RETURNING lease_expires_at",
    )
    .bind(expires)
    .bind(now)
    .bind(job.0)
    .bind(req.attempt as i64)
    .bind(req.lease_token.to_string())
    .fetch_optional(&mut *conn)
    .await?;
    if r.is_some() {
        return Ok(HeartbeatResponse {
            lease_expires_at: expires,
            cancelled: false,
        });
    }
    // Not extended: find out why, on the writer so the answer reflects the latest write.
    let row = load_job(conn, job.0)
        .await?
        .ok_or_else(|| StoreError::NotFound {
            what: "job",
            id: job.to_string(),
        })?;
    match fence_error(ctx, &row, req.attempt, &req.lease_token) {
        // The holder of a cancelled job learns it from its heartbeat (200, cancelled = true).
        StoreError::JobCancelled(_) => {
            // Not a fenced write from the worker's point of view: undo the count.
            ctx.metrics
                .fenced_writes
                .fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
            Ok(HeartbeatResponse {
                lease_expires_at: row.lease_expires_at.unwrap_or(now),
                cancelled: true,
            })
        }
        e => Err(e),
    }
}

fn check_seconds(field: &str, v: f64) -> StoreResult<()> {
    if v.is_finite() && (0.0..1e12).contains(&v) {
        Ok(())
    } else {
        Err(StoreError::invalid(field, "must be a finite number ≥ 0"))
    }
}

/// Records a completion. Returns the response and whether it was recorded now (false for the
/// replay of an identical earlier completion).
pub(super) async fn complete(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: CompleteRequest,
    now: i64,
) -> StoreResult<(CompleteResponse, bool)> {
    let token = req.lease_token.to_string();
    // One read of the job and of a result it may already have. On the writer under
    // BEGIN IMMEDIATE: no other completion can come between this read and our decision; the
    // results primary key is the final guard against a second row.
    let row = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS}, r.attempt AS r_attempt, r.lease_token AS r_lease_token,
                r.idempotency_key AS r_idempotency_key, r.response AS r_response
         FROM jobs j LEFT JOIN results r ON r.job_id = j.id WHERE j.id = ?1"
    ))
    .bind(job_id.0)
    .fetch_optional(&mut *conn)
    .await?
    .ok_or_else(|| StoreError::NotFound {
        what: "job",
        id: job_id.to_string(),
    })?;
    let job = job_row(&row)?;

    if let Some(prior_attempt) = row.try_get::<Option<i64>, _>("r_attempt")? {
        let same_lease = prior_attempt as u32 == req.attempt
            && row
                .try_get::<Option<String>, _>("r_lease_token")?
                .as_deref()
                == Some(&token);
        if same_lease
            && row
                .try_get::<Option<String>, _>("r_idempotency_key")?
                .as_deref()
                == Some(req.idempotency_key.as_str())
        {
            let resp: String = row
                .try_get::<Option<String>, _>("r_response")?
                .unwrap_or_default();
            return Ok((from_json("stored completion", &resp)?, false));
        }
        if same_lease {
            return Err(StoreError::Conflict(format!(
                "job {} was already completed by this lease with another idempotency key",
                job.id
            )));
        }
        return Err(fence_error(ctx, &job, req.attempt, &req.lease_token));
    }
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return Err(fence_error(ctx, &job, req.attempt, &req.lease_token));
    }

    let key_len = req.idempotency_key.chars().count();
    if key_len == 0 || key_len > 128 {
        return Err(StoreError::invalid(
            "idempotency_key",
            "must have 1 to 128 characters",
        ));
    }
    check_seconds("cpu_seconds", req.cpu_seconds)?;
    check_seconds("wall_seconds", req.wall_seconds)?;
    if req.result.kind() != job.kind {
        return Err(StoreError::invalid(
            "result.kind",
            format!(
                "job {} is a {} job, not {}",
                job.id,
                job.kind,
                req.result.kind()
            ),
        ));
    }
    for (i, h) in req.artifacts.iter().enumerate() {
        // Same transaction; artifacts are immutable, existence is all that matters.
        let found = sqlx::query("SELECT 1 FROM artifacts WHERE sha256 = ?1")
            .bind(h.as_str())
            .fetch_optional(&mut *conn)
            .await?;
        if found.is_none() {
            return Err(StoreError::invalid(
                format!("artifacts[{i}]"),
                format!("artifact {h} was not uploaded"),
            ));
        }
    }

    // Fenced transition running → completed (see the module docs).
    let r = sqlx::query(
        "UPDATE jobs SET state = 'completed', finished_at = ?1, updated_at = ?1,
                         lease_expires_at = NULL
         WHERE id = ?2 AND state = 'running' AND attempt = ?3 AND lease_token = ?4",
    )
    .bind(now)
    .bind(job.id)
    .bind(req.attempt as i64)
    .bind(&token)
    .execute(&mut *conn)
    .await?;
    if r.rows_affected() != 1 {
        return Err(fence_error(ctx, &job, req.attempt, &req.lease_token));
    }
    insert_attempt(
        conn,
        &job,
        now,
        "completed",
        None,
        None,
        Some(req.cpu_seconds),
        Some(req.wall_seconds),
    )
    .await?;

    // The result row first (dependents' specs read it, e.g. wdr_fqe needs fqe's Q̂); the
    // primary key on job_id makes a second result row impossible.
    sqlx::query(
        "INSERT INTO results (job_id, attempt, lease_token, idempotency_key, result, artifacts,
                              response, cpu_seconds, wall_seconds, created_at)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, '', ?7, ?8, ?9)",
    )
    .bind(job.id)
    .bind(req.attempt as i64)
    .bind(&token)
    .bind(&req.idempotency_key)
    .bind(to_json(&req.result)?)
    .bind(to_json(&req.artifacts)?)
    .bind(req.cpu_seconds)
    .bind(req.wall_seconds)
    .bind(now)
    .execute(&mut *conn)
    .await?;

    // Domain effects, promotion, the gate and the study's completion: same transaction.
    let promoted = studies::apply_result(ctx, conn, &job, &req.result, now).await?;

    let response = CompleteResponse {
        job_id,
        attempt: req.attempt,
        state: JobState::Completed,
        promoted,
    };
    // Same transaction: the response replayed to identical re-posts.
    sqlx::query("UPDATE results SET response = ?1 WHERE job_id = ?2")
        .bind(to_json(&response)?)
        .bind(job.id)
        .execute(&mut *conn)
        .await?;
    Ok((response, true))
}

#[allow(clippy::too_many_arguments)]
async fn insert_attempt(
    tx: &mut SqliteConnection,
    job: &JobRow,
    now: i64,
    outcome: &str,
    error: Option<&str>,
    retryable: Option<bool>,
    cpu: Option<f64>,
    wall: Option<f64>,
) -> StoreResult<()> {
    // Inside the caller's BEGIN IMMEDIATE transaction, which just ended this attempt; the
    // (job_id, attempt) key records each lease's end once.
    sqlx::query(
        "INSERT INTO attempts (job_id, attempt, worker_id, lease_token, claimed_at, finished_at,
                               outcome, error, retryable, cpu_seconds, wall_seconds)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)
         ON CONFLICT (job_id, attempt) DO NOTHING",
    )
    .bind(job.id)
    .bind(job.attempt as i64)
    .bind(&job.worker_id)
    .bind(&job.lease_token)
    .bind(job.claimed_at)
    .bind(now)
    .bind(outcome)
    .bind(error)
    .bind(retryable)
    .bind(cpu)
    .bind(wall)
    .execute(tx)
    .await?;
    Ok(())
}

fn truncate(s: &str) -> String {
    if s.chars().count() <= MAX_MESSAGE_CHARS {
        s.to_owned()
    } else {
        let mut t: String = s.chars().take(MAX_MESSAGE_CHARS).collect();
        t.push('…');
        t
    }
}

/// Ends a running attempt as failed: retryable with backoff while attempts remain, else
/// dead (cascading to dependents). Runs inside the caller's transaction.
async fn end_attempt_failed(
    ctx: &WriteCtx,
    tx: &mut SqliteConnection,
    job: &JobRow,
    message: &str,
    retryable: bool,
    now: i64,
) -> StoreResult<(JobState, Option<i64>)> {
    let dead = !retryable || job.attempt >= job.max_attempts;
    let retry_at =
        (!dead).then(|| now + retry_delay_ms(&ctx.settings.backoff, job.id, job.attempt));
    let state = if dead {
        JobState::Dead
    } else {
        JobState::Retryable
    };
    // Fenced on (state, attempt): the caller checked the lease under the same write lock.
    let r = sqlx::query(
        "UPDATE jobs SET state = ?1, retry_at = ?2, last_error = ?3, updated_at = ?4,
                         lease_expires_at = NULL,
                         finished_at = CASE WHEN ?1 = 'dead' THEN ?4 ELSE NULL END
         WHERE id = ?5 AND state = 'running' AND attempt = ?6",
    )
    .bind(state.as_str())
    .bind(retry_at)
    .bind(message)
    .bind(now)
    .bind(job.id)
    .bind(job.attempt as i64)
    .execute(&mut *tx)
    .await?;
    if r.rows_affected() != 1 {
        return Err(StoreError::Corrupt(format!(
            "job {} changed under the write lock",
            job.id
        )));
    }
    if dead {
        Metrics::add(&ctx.metrics.dead_jobs, 1);
        studies::on_job_dead(tx, job, message, now).await?;
    } else {
        Metrics::add(&ctx.metrics.retries, 1);
    }
    Ok((state, retry_at))
}

pub(super) async fn fail(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: FailRequest,
    now: i64,
) -> StoreResult<FailResponse> {
    if let Some(c) = req.cpu_seconds {
        check_seconds("cpu_seconds", c)?;
    }
    if let Some(w) = req.wall_seconds {
        check_seconds("wall_seconds", w)?;
    }
    let job = load_existing_job(conn, job_id).await?;
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return Err(fence_error(ctx, &job, req.attempt, &req.lease_token));
    }
    let message = truncate(&req.message);
    insert_attempt(
        conn,
        &job,
        now,
        "failed",
        Some(&message),
        Some(req.retryable),
        req.cpu_seconds,
        req.wall_seconds,
    )
    .await?;
    let (state, retry_at) =
        end_attempt_failed(ctx, conn, &job, &message, req.retryable, now).await?;
    Ok(FailResponse {
        job_id,
        attempt: req.attempt,
        state,
        retry_at,
    })
}

pub(super) async fn release(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: ReleaseRequest,
    now: i64,
) -> StoreResult<ReleaseResponse> {
    let job = load_existing_job(conn, job_id).await?;
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return match fence_error(ctx, &job, req.attempt, &req.lease_token) {
            StoreError::JobCancelled(_) => Ok(ReleaseResponse {
                job_id,
                state: JobState::Cancelled,
            }),
            e => Err(e),
        };
    }
    insert_attempt(conn, &job, now, "released", None, None, None, None).await?;
    // Fenced; the released attempt is refunded (max_attempts + 1) so a graceful shutdown
    // never uses up a job's retries, while attempt numbers stay unique.
    sqlx::query(
        "UPDATE jobs SET state = 'available', max_attempts = max_attempts + 1,
                         lease_expires_at = NULL, updated_at = ?1
         WHERE id = ?2 AND state = 'running' AND attempt = ?3 AND lease_token = ?4",
    )
    .bind(now)
    .bind(job.id)
    .bind(req.attempt as i64)
    .bind(req.lease_token.to_string())
    .execute(&mut *conn)
    .await?;
    Ok(ReleaseResponse {
        job_id,
        state: JobState::Available,
    })
}

/// Returns up to [`REAP_BATCH`] expired leases to `retryable` or `dead`; the flag says
/// whether more may be left.
pub(super) async fn reap_expired_batch(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    now: i64,
) -> StoreResult<(ReapStats, bool)> {
    let mut stats = ReapStats::default();
    // On the writer under BEGIN IMMEDIATE: only leases that have expired
    // (lease_expires_at < now) are taken; a heartbeat that extended a lease before this
    // request ran has moved it out of the range, and none can interleave before commit.
    let rows = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM jobs j
         WHERE j.state = 'running' AND j.lease_expires_at < ?1
         ORDER BY j.lease_expires_at LIMIT ?2"
    ))
    .bind(now)
    .bind(REAP_BATCH)
    .fetch_all(&mut *conn)
    .await?;
    let n = rows.len() as i64;
    for r in &rows {
        let job = job_row(r)?;
        let message = format!(
            "lease of attempt {} expired (worker {} stopped heartbeating)",
            job.attempt,
            job.worker_id.as_deref().unwrap_or("?")
        );
        insert_attempt(
            conn,
            &job,
            now,
            "expired",
            Some(&message),
            Some(true),
            None,
            None,
        )
        .await?;
        let (state, _) = end_attempt_failed(ctx, conn, &job, &message, true, now).await?;
        Metrics::add(&ctx.metrics.lease_expiries, 1);
        match state {
            JobState::Dead => stats.dead += 1,
            _ => stats.retried += 1,
        }
    }
    Ok((stats, n == REAP_BATCH))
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

/// Most jobs pruned per write request (keeps write transactions short).
const PRUNE_BATCH: i64 = 1_000;

/// Prunes up to [`PRUNE_BATCH`] jobs (see [`crate::store::Store::prune_terminal`]); the flag
/// says whether more may be left.
pub(super) async fn prune_terminal_batch(
    conn: &mut SqliteConnection,
    finished_before: i64,
    now: i64,
) -> StoreResult<(u64, bool)> {
    // On the writer under BEGIN IMMEDIATE. Terminal states never change again (no claim,
    // heartbeat or completion touches a completed, dead or cancelled job), a spec is only
    // read while a job is available or running, and a study that is not running plans no
    // more work, so nothing can need what is dropped here. `spec IS NOT NULL` makes each job
    // pruned once. The per-attempt error texts go with it; each job keeps its last error.
    const PRUNABLE: &str = "SELECT j.id FROM jobs j LEFT JOIN studies s ON s.id = j.study_id
         WHERE j.state IN ('completed', 'dead', 'cancelled') AND j.finished_at < ?1
           AND j.spec IS NOT NULL AND (s.id IS NULL OR s.state != 'running')
         ORDER BY j.id LIMIT ?2";
    sqlx::query(&format!(
        "UPDATE attempts SET error = NULL WHERE error IS NOT NULL AND job_id IN ({PRUNABLE})"
    ))
    .bind(finished_before)
    .bind(PRUNE_BATCH)
    .execute(&mut *conn)
    .await?;
    let n = sqlx::query(&format!(
        "UPDATE jobs SET spec = NULL, updated_at = ?3 WHERE id IN ({PRUNABLE})"
    ))
    .bind(finished_before)
    .bind(PRUNE_BATCH)
    .bind(now)
    .execute(&mut *conn)
    .await?
    .rows_affected();
    Ok((n, n == PRUNE_BATCH as u64))
}
