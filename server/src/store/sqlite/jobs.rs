//! Leases: claim, heartbeat, complete, fail, release and the reaper.
//!
//! Fencing: every statement that changes a leased job repeats
//! `state = 'running' AND attempt = ? AND lease_token = ?` in its WHERE clause. Inside a
//! `BEGIN IMMEDIATE` transaction the preceding read already guarantees it, but keeping the
//! fence in the statement makes each one safe on its own (and on backends where the read
//! does not lock).

use std::collections::HashMap;

use sqlx::{Row, SqliteConnection, SqlitePool};
use uuid::Uuid;

use opesel_protocol::jobs::{
    AttemptInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobKind, JobResult, JobSpec, JobState,
    ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::studies::{Estimator, Stage};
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

/// Most jobs with an unreadable stored spec one claim buries before it gives up (a bound, so
/// a damaged file cannot keep one request looping).
const MAX_UNREADABLE_PER_CLAIM: usize = 8;

/// Claims the next claimable job (alone; the writer runs a batch's claims together through
/// [`claim_batch`], which comes here only to retry after burying a job).
///
/// Needs no savepoint: it fails only when its lease statement failed, which SQLite undid by
/// itself. A job whose stored spec cannot be read
/// (a bug or a damaged file, never input) is not handed out and not left to wedge every later
/// claim: it is buried, dead with the reason and no retries, and the next job is claimed.
pub(super) async fn claim(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    params: ClaimParams,
    now: i64,
) -> StoreResult<Option<ClaimedJob>> {
    let kinds = kinds_filter(&params)?;
    for _ in 0..MAX_UNREADABLE_PER_CLAIM {
        let token = Uuid::new_v4();
        let Some(row) = grant_lease(ctx, conn, &params.worker_id, &kinds, token, now).await? else {
            return Ok(None);
        };
        let id: i64 = row.try_get("id")?;
        match claimed_job(ctx, &row, token, now) {
            Ok(job) => return Ok(Some(job)),
            Err(e) => {
                tracing::error!(job = id, error = %e, "burying a job whose stored spec is unreadable");
                // Should this fail too, the lease stays granted to nobody and the reaper
                // returns it after the lease TTL, as for a worker that died after claiming.
                bury_unreadable(ctx, conn, id, &e.to_string(), now).await?;
            }
        }
    }
    Ok(None)
}

/// The claim statement: leases the first claimable job. Its parameters are plain `?`s, bound
/// in order of appearance by [`bind_claim`], so that several claims can share one
/// multi-statement query ([`claim_batch`]; sqlx binds such a query's arguments to its
/// statements' `?`s in order).
///
/// One statement on the single writer connection, inside the batch's write transaction: the
/// subquery picks the first claimable job and the UPDATE leases it atomically; the claims of
/// one batch run one after the other and each sees the previous one's lease, so two claims can
/// never pick the same row and a (job, attempt) is leased once. No SKIP LOCKED is needed on
/// SQLite (writes are serialized); on PostgreSQL the inner SELECTs gain FOR UPDATE SKIP
/// LOCKED. Available jobs come off the partial index jobs_available in (priority, id) order;
/// retryable jobs qualify once retry_at has passed (partial index jobs_retryable).
const CLAIM_SQL: &str = "UPDATE jobs
         SET state = 'running', attempt = attempt + 1, lease_token = ?, lease_expires_at = ?,
             worker_id = ?, claimed_at = ?, updated_at = ?, retry_at = NULL
         WHERE id = (
             SELECT id FROM (
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'available'
                       AND (? IS NULL OR kind IN (SELECT value FROM json_each(?)))
                     ORDER BY priority, id LIMIT 1)
                 UNION ALL
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'retryable' AND retry_at <= ?
                       AND (? IS NULL OR kind IN (SELECT value FROM json_each(?)))
                     ORDER BY priority, id LIMIT 1)
             ) ORDER BY priority, id LIMIT 1)
         RETURNING id, kind, study_id, attempt, spec, lease_token";

type SqliteQuery<'q> = sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments<'q>>;

/// Binds one [`CLAIM_SQL`]'s parameters, in their order of appearance.
fn bind_claim<'q>(
    q: SqliteQuery<'q>,
    ctx: &WriteCtx,
    worker_id: &str,
    kinds: &Option<String>,
    token: Uuid,
    now: i64,
) -> SqliteQuery<'q> {
    q.bind(token.to_string())
        .bind(now + ctx.settings.lease_ttl_ms)
        .bind(worker_id.to_owned())
        .bind(now)
        .bind(now)
        .bind(kinds.clone())
        .bind(kinds.clone())
        .bind(now)
        .bind(kinds.clone())
        .bind(kinds.clone())
}

/// Leases the first claimable job to `worker_id`: one statement.
async fn grant_lease(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    worker_id: &str,
    kinds: &Option<String>,
    token: Uuid,
    now: i64,
) -> StoreResult<Option<sqlx::sqlite::SqliteRow>> {
    Ok(
        bind_claim(sqlx::query(CLAIM_SQL), ctx, worker_id, kinds, token, now)
            .fetch_optional(&mut *conn)
            .await?,
    )
}

/// The kinds filter of a claim as the statement takes it (a JSON array, or NULL for all).
fn kinds_filter(params: &ClaimParams) -> StoreResult<Option<String>> {
    if params.kinds.is_empty() {
        return Ok(None);
    }
    Ok(Some(to_json(
        &params.kinds.iter().map(|k| k.as_str()).collect::<Vec<_>>(),
    )?))
}

/// Runs the claims of one write batch in a single round trip to the connection's thread:
/// `prefix` (the batch's `BEGIN IMMEDIATE`), then one [`CLAIM_SQL`] per claim, in order, as
/// one multi-statement query. Each granted row is matched to its claim by its fresh lease
/// token. A claim whose job cannot be handed out (unreadable spec) is then retried alone by
/// [`claim`], which buries such jobs.
///
/// An `Err` means the query failed (the batch cannot commit); otherwise each claim has its
/// own outcome, in the order of `claims`.
pub(super) async fn claim_batch(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    prefix: &str,
    claims: &[(&ClaimParams, i64)],
) -> StoreResult<Vec<StoreResult<Option<ClaimedJob>>>> {
    let mut sql = String::from(prefix);
    let mut args = Vec::with_capacity(claims.len());
    for (params, _) in claims {
        args.push((kinds_filter(params), Uuid::new_v4()));
        if !sql.is_empty() {
            sql.push_str(";\n");
        }
        sql.push_str(CLAIM_SQL);
    }
    let mut q = sqlx::query(&sql);
    for ((params, now), (kinds, token)) in claims.iter().zip(&args) {
        // A kinds filter that cannot be encoded matches nothing here; its claim reports the
        // error below.
        let kinds = kinds.as_ref().ok().cloned().flatten();
        q = bind_claim(q, ctx, &params.worker_id, &kinds, *token, *now);
    }
    let rows = q.fetch_all(&mut *conn).await?;
    let mut granted: HashMap<String, sqlx::sqlite::SqliteRow> = HashMap::new();
    for row in rows {
        granted.insert(row.try_get("lease_token")?, row);
    }
    let mut out = Vec::with_capacity(claims.len());
    for ((params, now), (kinds, token)) in claims.iter().zip(args) {
        if let Err(e) = kinds {
            out.push(Err(e));
            continue;
        }
        let Some(row) = granted.remove(&token.to_string()) else {
            out.push(Ok(None));
            continue;
        };
        match claimed_job(ctx, &row, token, *now) {
            Ok(job) => out.push(Ok(Some(job))),
            Err(e) => {
                let id: i64 = row.try_get("id")?;
                tracing::error!(job = id, error = %e, "burying a job whose stored spec is unreadable");
                bury_unreadable(ctx, conn, id, &e.to_string(), *now).await?;
                out.push(claim(ctx, conn, (*params).clone(), *now).await);
            }
        }
    }
    Ok(out)
}

/// The claimed job of a granted lease's row.
fn claimed_job(
    ctx: &WriteCtx,
    r: &sqlx::sqlite::SqliteRow,
    token: Uuid,
    now: i64,
) -> StoreResult<ClaimedJob> {
    let ttl = ctx.settings.lease_ttl_ms;
    let kind: String = r.try_get("kind")?;
    let spec: Option<String> = r.try_get("spec")?;
    let spec: JobSpec = from_json(
        "job spec",
        spec.as_deref()
            .ok_or_else(|| StoreError::Corrupt("available job without a spec".into()))?,
    )?;
    Ok(ClaimedJob {
        job_id: JobId(r.try_get("id")?),
        kind: kind.parse().map_err(StoreError::Corrupt)?,
        study_id: parse_study_id(&r.try_get("study_id")?)?,
        attempt: r.try_get::<i64, _>("attempt")? as u32,
        lease_token: token,
        lease_expires_at: now + ttl,
        lease_ttl_ms: ttl as u64,
        heartbeat_interval_ms: ctx.settings.heartbeat_interval_ms as u64,
        spec,
    })
}

/// Ends the attempt just granted on a job that cannot be handed out: dead, not retryable
/// (every retry would read the same bytes), its dependents cancelled as for any dead job.
async fn bury_unreadable(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    id: i64,
    reason: &str,
    now: i64,
) -> StoreResult<()> {
    let job = load_job(conn, id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("job {id} vanished under the write lock")))?;
    let message = truncate(&format!("the coordinator cannot read this job: {reason}"));
    fail_attempt(ctx, conn, &job, &message, false, (None, None), now).await?;
    Ok(())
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

/// The general completion path's first read: the job and a result it may already have. On the
/// writer under BEGIN IMMEDIATE: no other write can come between this read and the decision;
/// the results primary key is the final guard against a second row.
static COMPLETION_LOOK: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "SELECT {JOB_COLUMNS}, r.attempt AS r_attempt, r.lease_token AS r_lease_token,
                r.idempotency_key AS r_idempotency_key, r.response AS r_response,
                r.result AS r_result, r.artifacts AS r_artifacts
         FROM jobs j LEFT JOIN results r ON r.job_id = j.id WHERE j.id = ?1"
    )
});

/// Records a completion. Returns the response and whether it was recorded now (false for the
/// replay of an identical earlier completion).
///
/// Runs without the writer's savepoint (`Atomicity::NothingOnError`): the common completion
/// (a single score, nothing promoted, the study not due for its gate or its end) is one
/// guarded multi-statement write, [`record_plain_score`], which writes all or nothing. Every
/// other completion, and every one that will be refused, takes the general path inside a
/// savepoint of its own, so each error has one source and a failure leaves nothing behind.
pub(super) async fn complete(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: CompleteRequest,
    now: i64,
) -> StoreResult<(CompleteResponse, bool)> {
    if let Some(recorded) = record_plain_score(conn, job_id, &req, now).await? {
        return Ok((recorded, true));
    }
    sqlx::query("SAVEPOINT completion")
        .execute(&mut *conn)
        .await?;
    let outcome = complete_general(ctx, conn, job_id, req, now).await;
    let end = if outcome.is_ok() {
        "RELEASE completion"
    } else {
        "ROLLBACK TO completion; RELEASE completion"
    };
    let ended = sqlx::query(end).execute(&mut *conn).await;
    match (outcome, ended) {
        (Err(e), _) => Err(e),
        (Ok(_), Err(e)) => Err(e.into()),
        (Ok(v), Ok(_)) => Ok(v),
    }
}

/// The general completion path: replays, refusals, and every completion with more to do than
/// recording a score.
async fn complete_general(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: CompleteRequest,
    now: i64,
) -> StoreResult<(CompleteResponse, bool)> {
    let token = req.lease_token.to_string();
    let row = sqlx::query(COMPLETION_LOOK.as_str())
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
            // A replay must repeat the request, not only its key: the same key with another
            // result is a client bug that the first response would hide.
            let same_body = row.try_get::<Option<String>, _>("r_result")?.as_deref()
                == Some(to_json(&req.result)?.as_str())
                && row.try_get::<Option<String>, _>("r_artifacts")?.as_deref()
                    == Some(to_json(&req.artifacts)?.as_str());
            if !same_body {
                return Err(StoreError::Conflict(format!(
                    "job {} was already completed with this idempotency key and another \
                     result or artifacts",
                    job.id
                )));
            }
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

/// Records a plain score completion in one round trip to the connection's thread, or writes
/// nothing and returns `None` (the general path then decides, and gives any error).
///
/// Plain means: an AM, FQE or WDR-FQE score whose request passes every check of the general
/// path, for the current lease of a job without a result yet, with no pending dependent (no
/// promotion), the artifacts it names uploaded, and its study not due for the gate or its end
/// once this job is completed. Those conditions guard the UPDATE; each INSERT after it runs
/// only when the statement before it changed one row (`changes() = 1`), so the write is all
/// or nothing, and its own savepoint undoes it should a statement fail.
async fn record_plain_score(
    conn: &mut SqliteConnection,
    job_id: JobId,
    req: &CompleteRequest,
    now: i64,
) -> StoreResult<Option<CompleteResponse>> {
    let (estimator, score, q_model) = match &req.result {
        JobResult::Am { score } => (Estimator::Am, *score, None),
        JobResult::Fqe { score, q_model } => (Estimator::Fqe, *score, Some(q_model)),
        JobResult::WdrFqe { score } => (Estimator::WdrFqe, *score, None),
        _ => return Ok(None),
    };
    let key_len = req.idempotency_key.chars().count();
    if !(1..=128).contains(&key_len)
        || check_seconds("cpu_seconds", req.cpu_seconds).is_err()
        || check_seconds("wall_seconds", req.wall_seconds).is_err()
        || !score.is_finite()
    {
        return Ok(None);
    }
    let mut referenced: Vec<&str> = req.artifacts.iter().map(|h| h.as_str()).collect();
    referenced.extend(q_model.map(|h| h.as_str()));
    referenced.sort_unstable();
    referenced.dedup();
    let response = CompleteResponse {
        job_id,
        attempt: req.attempt,
        state: JobState::Completed,
        promoted: 0,
    };
    // The UPDATE is fenced like every lease write. Its last condition is
    // `StudyProgress::follow_up` (studies.rs) written in SQL, for the study as it will be with
    // this job completed (the other jobs, `o.id != jobs.id`): no gate due, no end due, or the
    // study not running. The two must stay the same rule; a test runs a study through both
    // paths and compares every table.
    // sqlx binds the arguments of a multi-statement query to its statements' `?`s in order
    // (numbered `?N` would not work here: sqlx stops binding at gaps in a statement's
    // numbers), so values used twice are bound twice, in the order they appear.
    let sql = "SAVEPOINT plain_score;
         UPDATE jobs SET state = 'completed', finished_at = ?, updated_at = ?,
                         lease_expires_at = NULL
         WHERE id = ? AND state = 'running' AND attempt = ? AND lease_token = ?
           AND kind = ? AND candidate IS NOT NULL
           AND NOT EXISTS (SELECT 1 FROM results r WHERE r.job_id = jobs.id)
           AND NOT EXISTS (SELECT 1 FROM job_deps d JOIN jobs dj ON dj.id = d.job_id
                           WHERE d.depends_on = jobs.id AND dj.state = 'pending')
           AND (SELECT COUNT(*) FROM artifacts
                WHERE sha256 IN (SELECT value FROM json_each(?))) = ?
           AND EXISTS (
               SELECT 1 FROM studies s WHERE s.id = jobs.study_id AND (s.state != 'running' OR (
                   NOT (jobs.stage = 'stage1' AND s.gate IS NULL AND NOT EXISTS (
                       SELECT 1 FROM jobs o WHERE o.study_id = jobs.study_id AND o.id != jobs.id
                         AND o.stage = 'stage1'
                         AND o.state IN ('pending', 'available', 'running', 'retryable', 'dead',
                                         'cancelled')))
                   AND NOT (s.gate IS NOT NULL AND NOT EXISTS (
                       SELECT 1 FROM jobs o WHERE o.study_id = jobs.study_id AND o.id != jobs.id
                         AND o.state IN ('pending', 'available', 'running', 'retryable'))))))
         RETURNING id;
         INSERT INTO attempts (job_id, attempt, worker_id, lease_token, claimed_at, finished_at,
                               outcome, cpu_seconds, wall_seconds)
         SELECT id, attempt, worker_id, lease_token, claimed_at, finished_at, 'completed', ?, ?
         FROM jobs WHERE id = ? AND changes() = 1;
         INSERT INTO results (job_id, attempt, lease_token, idempotency_key, result, artifacts,
                              response, cpu_seconds, wall_seconds, created_at)
         SELECT id, attempt, lease_token, ?, ?, ?, ?, ?, ?, finished_at
         FROM jobs WHERE id = ? AND changes() = 1;
         INSERT INTO scores (study_id, candidate, estimator, score, job_id)
         SELECT study_id, candidate, ?, ?, id FROM jobs WHERE id = ? AND changes() = 1
         ON CONFLICT (study_id, candidate, estimator) DO UPDATE SET score = excluded.score,
                                                                    job_id = excluded.job_id;
         RELEASE plain_score";
    let (result, artifacts, response_json) = (
        to_json(&req.result)?,
        to_json(&req.artifacts)?,
        to_json(&response)?,
    );
    let written = sqlx::query(sql)
        // UPDATE
        .bind(now)
        .bind(now)
        .bind(job_id.0)
        .bind(req.attempt as i64)
        .bind(req.lease_token.to_string())
        .bind(req.result.kind().as_str())
        .bind(to_json(&referenced)?)
        .bind(referenced.len() as i64)
        // attempts
        .bind(req.cpu_seconds)
        .bind(req.wall_seconds)
        .bind(job_id.0)
        // results
        .bind(&req.idempotency_key)
        .bind(result)
        .bind(artifacts)
        .bind(response_json)
        .bind(req.cpu_seconds)
        .bind(req.wall_seconds)
        .bind(job_id.0)
        // scores
        .bind(estimator.as_str())
        .bind(score)
        .bind(job_id.0)
        .fetch_all(&mut *conn)
        .await;
    match written {
        Ok(rows) if rows.len() == 1 => Ok(Some(response)),
        Ok(_) => Ok(None),
        Err(e) => {
            // Undo whatever ran before the failing statement; the error stands.
            let _ = sqlx::query("ROLLBACK TO plain_score; RELEASE plain_score")
                .execute(&mut *conn)
                .await;
            Err(e.into())
        }
    }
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

/// Records the running attempt's failure in its history and ends it (retryable or dead, see
/// [`end_attempt_failed`]); `cost` is its (CPU, wall) seconds when known.
async fn fail_attempt(
    ctx: &WriteCtx,
    conn: &mut SqliteConnection,
    job: &JobRow,
    message: &str,
    retryable: bool,
    cost: (Option<f64>, Option<f64>),
    now: i64,
) -> StoreResult<(JobState, Option<i64>)> {
    insert_attempt(
        conn,
        job,
        now,
        "failed",
        Some(message),
        Some(retryable),
        cost.0,
        cost.1,
    )
    .await?;
    end_attempt_failed(ctx, conn, job, message, retryable, now).await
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
    let (state, retry_at) = fail_attempt(
        ctx,
        conn,
        &job,
        &message,
        req.retryable,
        (req.cpu_seconds, req.wall_seconds),
        now,
    )
    .await?;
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

#[cfg(test)]
mod tests {
    //! The two completion paths must leave the database in the same state: the same study
    //! is run on two stores, its plain score completions recorded by the fast path in one and
    //! by the general path in the other, and every table is compared.

    use std::sync::Arc;

    use opesel_protocol::jobs::{ClaimedJob, CompleteRequest, JobKind, JobResult, JobSpec};
    use opesel_protocol::studies::{
        CandidateSource, SelectionPlan, Stage1, Stage2, StudySpec, UploadedPolicy,
    };
    use opesel_protocol::{Approximator, Convention, JobId};

    use super::super::writer::Atomicity;
    use super::super::{SqliteStore, StoreSettings};
    use super::*;
    use crate::config::Backoff;
    use crate::coordinator::sha256_hex;
    use crate::store::{ClaimParams, NewDataset, Store};

    const NOW: i64 = 1_000_000;

    async fn store(dir: &std::path::Path) -> SqliteStore {
        let settings = StoreSettings {
            lease_ttl_ms: 60_000,
            heartbeat_interval_ms: 10_000,
            default_max_attempts: 3,
            backoff: Backoff::default(),
            max_write_batch: 64,
            wal_size_limit_bytes: 1 << 20,
            max_db_pages: None,
            skip_quick_check: false,
        };
        SqliteStore::open(&dir.join("s.db"), settings, Arc::new(Metrics::default()))
            .await
            .unwrap()
    }

    /// A study of three uploaded policies scored by AM, the top two kept for FQE.
    async fn study(s: &SqliteStore) {
        let ds = ope::sepsis::convert::generate(
            &ope::sepsis::SepsisMdp::new(),
            &ope::sepsis::convert::GenerateOptions {
                behavior: ope::sepsis::Behavior::Uniform,
                episodes: 5,
                seed: 3,
                skip: 0,
                convention: ope::dataset::Convention::Native,
            },
        )
        .unwrap();
        let dataset = NewDataset::of(
            &ds,
            ds.to_json_vec(),
            opesel_protocol::datasets::DatasetOrigin::Uploaded,
        );
        let id = dataset.info.id.clone();
        s.put_dataset(dataset, NOW).await.unwrap();
        let mut policies = Vec::new();
        for name in ["p0", "p1", "p2", "model", "q"] {
            let h = sha256_hex(name.as_bytes());
            s.put_artifact(h.clone(), name.as_bytes().to_vec(), NOW)
                .await
                .unwrap();
            if name.starts_with('p') {
                policies.push(UploadedPolicy {
                    name: name.into(),
                    policy: h,
                });
            }
        }
        let spec = StudySpec {
            name: Some("paths".into()),
            training_dataset: id.clone(),
            validation_dataset: id,
            candidates: CandidateSource::Uploaded { policies },
            selection: SelectionPlan {
                stage1: Stage1::Am,
                stage2: Stage2::Fqe,
                alpha: 2,
                epsilon: 0.01,
                horizon: 20,
                extra_estimators: vec![],
            },
            ground_truth: false,
            convention: Convention::Native,
            approximator: Approximator::Neural,
            networks: Default::default(),
            seed: 0,
            max_attempts: None,
            behavior: Default::default(),
            behavior_table: None,
        };
        s.create_study(spec, NOW).await.unwrap();
    }

    async fn claim(s: &SqliteStore, now: i64) -> ClaimedJob {
        s.claim(
            ClaimParams {
                worker_id: "w".into(),
                kinds: vec![],
            },
            now,
        )
        .await
        .unwrap()
        .expect("a claimable job")
    }

    fn result_for(job: &ClaimedJob) -> JobResult {
        match &job.spec {
            JobSpec::FitAmModels(_) => JobResult::FitAmModels {
                model: sha256_hex(b"model"),
            },
            // Distinct scores, so the gate's ranking is fixed: candidate 2, then 1.
            JobSpec::Am(a) => JobResult::Am {
                score: a.candidate.candidate as f64 * 0.25,
            },
            JobSpec::Fqe(f) => JobResult::Fqe {
                score: f.candidate.candidate as f64 * 0.5,
                q_model: sha256_hex(b"q"),
            },
            other => panic!("unexpected job {:?}", other.kind()),
        }
    }

    fn request(job: &ClaimedJob) -> CompleteRequest {
        CompleteRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            idempotency_key: format!("key-{}", job.job_id.0),
            result: result_for(job),
            artifacts: vec![],
            cpu_seconds: 0.5,
            wall_seconds: 0.75,
        }
    }

    /// How a test completion is recorded.
    #[derive(Clone, Copy, Debug)]
    enum Path {
        /// By the one-round-trip write, which must apply.
        Plain,
        /// By the general path directly.
        General,
        /// The one-round-trip write must refuse (and write nothing); then the general path.
        NotPlain,
        /// As the store chooses.
        Auto,
    }

    async fn finish(s: &SqliteStore, job: &ClaimedJob, path: Path, now: i64) {
        let (id, req) = (JobId(job.job_id.0), request(job));
        if let Path::Auto = path {
            s.complete(id, req, now).await.unwrap();
            return;
        }
        s.writer
            .write(Atomicity::Savepoint, move |conn, ctx| {
                Box::pin(async move {
                    if let Path::Plain | Path::NotPlain = path {
                        let plain = record_plain_score(conn, id, &req, now).await?;
                        assert_eq!(
                            plain.is_some(),
                            matches!(path, Path::Plain),
                            "{path:?} {id}"
                        );
                        if let Some(response) = plain {
                            return Ok((response, true));
                        }
                    }
                    complete_general(ctx, conn, id, req, now).await
                })
            })
            .await
            .unwrap();
    }

    /// Every row of every table, with the values that differ by construction (random study
    /// ids and lease tokens) replaced by stable names.
    async fn dump(s: &SqliteStore) -> Vec<String> {
        let mut conn = s.reader.acquire().await.unwrap();
        let tables: Vec<String> = sqlx::query_scalar(
            "SELECT name FROM sqlite_schema WHERE type = 'table' AND name NOT LIKE '\\_%' ESCAPE '\\'
             AND name NOT LIKE 'sqlite%' ORDER BY name",
        )
        .fetch_all(&mut *conn)
        .await
        .unwrap();
        let mut names: Vec<(String, String)> = Vec::new();
        let mut out = Vec::new();
        for t in tables {
            let cols: Vec<String> =
                sqlx::query_scalar("SELECT name FROM pragma_table_info(?1) ORDER BY cid")
                    .bind(&t)
                    .fetch_all(&mut *conn)
                    .await
                    .unwrap();
            let expr = cols
                .iter()
                .map(|c| format!("quote(\"{c}\")"))
                .collect::<Vec<_>>()
                .join(" || '|' || ");
            let rows: Vec<String> = sqlx::query_scalar(&format!(
                "SELECT {expr} FROM \"{t}\" ORDER BY {}",
                cols.iter()
                    .map(|c| format!("\"{c}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
            .fetch_all(&mut *conn)
            .await
            .unwrap();
            for r in rows {
                out.push(format!("{t}: {r}"));
            }
        }
        // Study ids and lease tokens are UUIDs: rename each by first appearance.
        let uuid = regex_lite_uuid;
        let mut renamed = Vec::new();
        for line in out {
            let mut l = line.clone();
            for u in uuid(&line) {
                let n = match names.iter().find(|(k, _)| *k == u) {
                    Some((_, v)) => v.clone(),
                    None => {
                        let v = format!("<uuid{}>", names.len());
                        names.push((u.clone(), v.clone()));
                        v
                    }
                };
                l = l.replace(&u, &n);
            }
            renamed.push(l);
        }
        renamed
    }

    /// The hyphenated UUIDs in `s`.
    fn regex_lite_uuid(s: &str) -> Vec<String> {
        let b = s.as_bytes();
        let mut found = Vec::new();
        let mut i = 0;
        while i + 36 <= b.len() {
            let cand = &s[i..i + 36];
            if Uuid::try_parse(cand).is_ok() && cand.as_bytes()[8] == b'-' {
                found.push(cand.to_owned());
                i += 36;
            } else {
                i += 1;
            }
        }
        found
    }

    #[tokio::test]
    async fn fast_and_general_completions_store_the_same_rows() {
        let (da, db) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let (a, b) = (store(da.path()).await, store(db.path()).await);
        for s in [&a, &b] {
            study(s).await;
        }
        let mut now = NOW;
        // The AM fit promotes the three AM jobs: general path in both.
        now += 10;
        for s in [&a, &b] {
            let fit = claim(s, now).await;
            finish(s, &fit, Path::Auto, now + 1).await;
        }
        // AM jobs 0 and 1 take the path under test; job 2's completion runs the gate, so the
        // one-round-trip write must refuse it; the gate keeps candidates 2 and 1 for FQE.
        use Path::*;
        for (in_a, in_b) in [(Plain, General), (Plain, General), (NotPlain, Auto)] {
            now += 10;
            for (s, path) in [(&a, in_a), (&b, in_b)] {
                let job = claim(s, now).await;
                assert!(matches!(job.spec, JobSpec::Am(_)), "{:?}", job.spec.kind());
                finish(s, &job, path, now + 1).await;
            }
        }
        // The first FQE completion has a sibling left; the last one ends the study.
        for (in_a, in_b) in [(Plain, General), (NotPlain, Auto)] {
            now += 10;
            for (s, path) in [(&a, in_a), (&b, in_b)] {
                let job = claim(s, now).await;
                assert!(matches!(job.spec, JobSpec::Fqe(_)), "{:?}", job.spec.kind());
                finish(s, &job, path, now + 1).await;
            }
        }
        let (rows_a, rows_b) = (dump(&a).await, dump(&b).await);
        assert!(rows_a.iter().any(|r| r.starts_with("scores: ")));
        assert!(rows_a.iter().any(|r| r.starts_with("results: ")));
        assert_eq!(rows_a, rows_b);
        let state: String = sqlx::query_scalar("SELECT state FROM studies")
            .fetch_one(&a.reader)
            .await
            .unwrap();
        assert_eq!(state, "completed");
    }

    /// The claims of one batch: each gets its own job or none, by its own kinds filter, in
    /// the order they were queued.
    #[tokio::test]
    async fn batched_claims_each_get_their_own_job() {
        let dir = tempfile::tempdir().unwrap();
        let s = store(dir.path()).await;
        study(&s).await;
        let fit = claim(&s, NOW + 10).await;
        finish(&s, &fit, Path::Auto, NOW + 11).await;
        // Three AM jobs are available; five claims ask, one of them for FQE jobs only.
        let params = |kinds: Vec<JobKind>, w: &str| ClaimParams {
            worker_id: w.into(),
            kinds,
        };
        let claims = [
            (params(vec![JobKind::Fqe], "fqe-only"), NOW + 20),
            (params(vec![], "a"), NOW + 20),
            (params(vec![JobKind::Am], "b"), NOW + 20),
            (params(vec![], "c"), NOW + 20),
            (params(vec![], "d"), NOW + 20),
        ];
        let out = s
            .writer
            .write(Atomicity::Savepoint, move |conn, ctx| {
                Box::pin(async move {
                    let claims: Vec<(&ClaimParams, i64)> =
                        claims.iter().map(|(p, now)| (p, *now)).collect();
                    claim_batch(ctx, conn, "", &claims).await
                })
            })
            .await
            .unwrap();
        let got: Vec<Option<ClaimedJob>> = out.into_iter().map(|r| r.unwrap()).collect();
        assert!(got[0].is_none(), "no FQE job yet");
        assert!(got[4].is_none(), "three jobs for four AM claims");
        let ids: Vec<i64> = got[1..4]
            .iter()
            .map(|j| j.as_ref().expect("a job").job_id.0)
            .collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "queue order: {ids:?}");
        for j in got[1..4].iter().flatten() {
            assert_eq!(j.kind, JobKind::Am);
            assert_eq!(j.attempt, 1);
            assert_eq!(j.lease_expires_at, NOW + 20 + 60_000);
        }
        // Each lease is the one stored, under its own worker.
        let leases: Vec<(i64, String, String)> = sqlx::query_as(
            "SELECT id, worker_id, lease_token FROM jobs WHERE state = 'running' ORDER BY id",
        )
        .fetch_all(&s.reader)
        .await
        .unwrap();
        let expected: Vec<(i64, String, String)> = got[1..4]
            .iter()
            .flatten()
            .zip(["a", "b", "c"])
            .map(|(j, w)| (j.job_id.0, w.to_owned(), j.lease_token.to_string()))
            .collect();
        assert_eq!(leases, expected);
    }
}
