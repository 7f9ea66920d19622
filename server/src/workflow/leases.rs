//! Leases: heartbeat, fail, release and the reaper.
//!
//! Fencing: a write to a leased job happens only for the holder of its current lease,
//! `(attempt, lease_token)` of a running job. The check is made here on the job as read in the
//! transaction, and repeated by each fenced primitive of [`Tx`] in its own statement, so it is
//! safe on backends where the read does not lock. A refused write says why
//! ([`fence_error`]). A failed attempt is retried with backoff while attempts remain, else the
//! job is dead and [`super::cascade::job_died`] takes its dependents down.

use opesel_protocol::jobs::{
    FailRequest, FailResponse, HeartbeatRequest, HeartbeatResponse, JobState, ReleaseRequest,
    ReleaseResponse,
};
use opesel_protocol::JobId;
use uuid::Uuid;

use super::model::{AttemptEnd, Effects, JobRow, Rules};
use super::{cascade, Tx};
use crate::backoff::retry_delay_ms;
use crate::store::{ReapStats, StoreError, StoreResult};

/// Longest failure message kept (longer ones are truncated, not rejected).
pub const MAX_MESSAGE_CHARS: usize = 4_000;
/// Most expired leases handled per reaper transaction (keeps write transactions short).
pub const REAP_BATCH: i64 = 500;

/// A job the request names: a missing one is the caller's 404.
pub async fn existing_job<T: Tx>(tx: &mut T, id: JobId) -> StoreResult<JobRow> {
    tx.job(id.0).await?.ok_or_else(|| StoreError::NotFound {
        what: "job",
        id: id.to_string(),
    })
}

/// Whether `(attempt, token)` is the current lease of a running job.
pub fn holds_lease(job: &JobRow, attempt: u32, token: &Uuid) -> bool {
    job.state == JobState::Running
        && job.attempt == attempt
        && job.lease_token.as_deref() == Some(token.to_string().as_str())
}

/// Why a write by `(attempt, token)` was refused.
pub fn fence_error(job: &JobRow, attempt: u32, token: &Uuid) -> StoreError {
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

/// A failure message as stored: at most [`MAX_MESSAGE_CHARS`] characters.
pub fn truncate(s: &str) -> String {
    if s.chars().count() <= MAX_MESSAGE_CHARS {
        s.to_owned()
    } else {
        let mut t: String = s.chars().take(MAX_MESSAGE_CHARS).collect();
        t.push('…');
        t
    }
}

/// A CPU or wall time reported by a worker: finite, in `[0, 10^12)` (the bound
/// `/openapi.json` documents).
pub fn check_seconds(field: &str, v: f64) -> StoreResult<()> {
    if v.is_finite() && (0.0..1e12).contains(&v) {
        Ok(())
    } else {
        Err(StoreError::invalid(
            field,
            "must be a finite number in [0, 1e12)",
        ))
    }
}

/// Extends a lease. An expired but not yet reaped lease may still be extended: nobody else can
/// hold the job until the reaper has moved it. The holder of a cancelled job learns it here
/// (`cancelled = true`).
pub async fn heartbeat<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    job: JobId,
    req: &HeartbeatRequest,
    now: i64,
) -> StoreResult<HeartbeatResponse> {
    let expires = now + rules.lease_ttl_ms;
    let token = req.lease_token.to_string();
    if tx
        .extend_lease(job.0, req.attempt, &token, expires, now)
        .await?
    {
        return Ok(HeartbeatResponse {
            lease_expires_at: expires,
            cancelled: false,
        });
    }
    // Not extended: find out why, in the same transaction.
    let row = existing_job(tx, job).await?;
    match fence_error(&row, req.attempt, &req.lease_token) {
        StoreError::JobCancelled(_) => Ok(HeartbeatResponse {
            lease_expires_at: row.lease_expires_at.unwrap_or(now),
            cancelled: true,
        }),
        e => Err(e),
    }
}

/// Ends a running attempt as failed: retryable with backoff while attempts remain, else dead
/// (cascading to dependents).
pub async fn end_attempt_failed<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job: &JobRow,
    message: &str,
    retryable: bool,
    now: i64,
) -> StoreResult<(JobState, Option<i64>)> {
    let dead = !retryable || job.attempt >= job.max_attempts;
    let retry_at = (!dead).then(|| now + retry_delay_ms(&rules.backoff, job.id, job.attempt));
    if !tx
        .set_failed(job.id, job.attempt, dead, retry_at, message, now)
        .await?
    {
        return Err(StoreError::Corrupt(format!(
            "job {} changed inside its transaction",
            job.id
        )));
    }
    if dead {
        fx.dead_jobs += 1;
        cascade::job_died(tx, job, message, now).await?;
        Ok((JobState::Dead, None))
    } else {
        fx.retries += 1;
        Ok((JobState::Retryable, retry_at))
    }
}

/// Records the running attempt's failure in its history and ends it (see
/// [`end_attempt_failed`]); `cost` is its (CPU, wall) seconds when known.
#[allow(clippy::too_many_arguments)]
pub async fn fail_attempt<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job: &JobRow,
    message: &str,
    retryable: bool,
    cost: (Option<f64>, Option<f64>),
    now: i64,
) -> StoreResult<(JobState, Option<i64>)> {
    let end = AttemptEnd {
        outcome: "failed",
        error: Some(message),
        retryable: Some(retryable),
        cpu_seconds: cost.0,
        wall_seconds: cost.1,
    };
    tx.record_attempt(job, end, now).await?;
    end_attempt_failed(tx, rules, fx, job, message, retryable, now).await
}

/// A worker reports its attempt failed.
pub async fn fail<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job_id: JobId,
    req: &FailRequest,
    now: i64,
) -> StoreResult<FailResponse> {
    if let Some(c) = req.cpu_seconds {
        check_seconds("cpu_seconds", c)?;
    }
    if let Some(w) = req.wall_seconds {
        check_seconds("wall_seconds", w)?;
    }
    let job = existing_job(tx, job_id).await?;
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return Err(fence_error(&job, req.attempt, &req.lease_token));
    }
    let message = truncate(&req.message);
    let cost = (req.cpu_seconds, req.wall_seconds);
    let (state, retry_at) =
        fail_attempt(tx, rules, fx, &job, &message, req.retryable, cost, now).await?;
    Ok(FailResponse {
        job_id,
        attempt: req.attempt,
        state,
        retry_at,
    })
}

/// A worker gives its job back without using up an attempt (the released attempt is refunded,
/// so a graceful shutdown never uses up a job's retries, while attempt numbers stay unique).
pub async fn release<T: Tx>(
    tx: &mut T,
    job_id: JobId,
    req: &ReleaseRequest,
    now: i64,
) -> StoreResult<ReleaseResponse> {
    let job = existing_job(tx, job_id).await?;
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return match fence_error(&job, req.attempt, &req.lease_token) {
            StoreError::JobCancelled(_) => Ok(ReleaseResponse {
                job_id,
                state: JobState::Cancelled,
            }),
            e => Err(e),
        };
    }
    let end = AttemptEnd {
        outcome: "released",
        error: None,
        retryable: None,
        cpu_seconds: None,
        wall_seconds: None,
    };
    tx.record_attempt(&job, end, now).await?;
    let token = req.lease_token.to_string();
    if !tx.set_released(job.id, req.attempt, &token, now).await? {
        return Err(fence_error(&job, req.attempt, &req.lease_token));
    }
    Ok(ReleaseResponse {
        job_id,
        state: JobState::Available,
    })
}

/// Returns up to [`REAP_BATCH`] expired leases to `retryable` or `dead`; the flag says whether
/// more may be left. Only leases that expired before `now` are taken: a heartbeat that extended
/// a lease first moved it out of the range.
///
/// An expired lease says the worker died, not that the job is bad: it does not use up one of
/// the job's attempts (which are for failures) but draws on a separate, larger budget,
/// [`Rules::max_lease_expiries`]; the expiry that exceeds it kills the job.
pub async fn reap_batch<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    now: i64,
) -> StoreResult<(ReapStats, bool)> {
    let mut stats = ReapStats::default();
    let jobs = tx.expired_leases(now, REAP_BATCH).await?;
    let n = jobs.len() as i64;
    for job in &jobs {
        // This expiry included (the history row is written below).
        let expiries = tx.lease_expiries(job.id).await?.saturating_add(1);
        let within_budget = expiries <= rules.max_lease_expiries;
        let mut message = format!(
            "lease of attempt {} expired (worker {} stopped heartbeating)",
            job.attempt,
            job.worker_id.as_deref().unwrap_or("?")
        );
        if !within_budget {
            message = format!(
                "{message}; its leases expired {expiries} times, more than the {} allowed",
                rules.max_lease_expiries
            );
        }
        let end = AttemptEnd {
            outcome: "expired",
            error: Some(&message),
            retryable: Some(within_budget),
            cpu_seconds: None,
            wall_seconds: None,
        };
        tx.record_attempt(job, end, now).await?;
        let mut job = job.clone();
        if within_budget {
            tx.refund_attempt(job.id).await?;
            job.max_attempts += 1;
        }
        let (state, _) =
            end_attempt_failed(tx, rules, fx, &job, &message, within_budget, now).await?;
        fx.lease_expiries += 1;
        match state {
            JobState::Dead => stats.dead += 1,
            _ => stats.retried += 1,
        }
    }
    Ok((stats, n == REAP_BATCH))
}
