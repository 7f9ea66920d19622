//! Claims: a lease the backend granted becomes a claimed job, unless its stored spec cannot be
//! read (a bug or a damaged file, never input): such a job is not handed out and not left to
//! wedge every later claim; it is buried, dead with the reason and no retries, and the next job
//! is claimed.

use uuid::Uuid;

use opesel_protocol::jobs::{ClaimedJob, JobSpec};
use opesel_protocol::JobId;

use super::leases::{fail_attempt, truncate};
use super::model::{Effects, GrantedLease, Rules};
use super::Tx;
use crate::store::codec::{from_json, parse_study_id};
use crate::store::{ClaimParams, StoreError, StoreResult};

/// Most jobs with an unreadable stored spec one claim buries before it gives up (a bound, so
/// a damaged file cannot keep one request looping).
pub const MAX_UNREADABLE_PER_CLAIM: usize = 8;

/// A retry prefers another worker. A job's failed or expired attempt leaves the job
/// `retryable` with the failing worker recorded on it; from its `retry_at` every other worker
/// may claim it, but that worker only from `retry_at + rules.retry_elsewhere_ms`. So a worker
/// that fails every job (its disk broke) does not take the retries while healthy workers are
/// claiming, and a one-worker fleet still gets its job back a moment later (never starved).
///
/// Returns the cut-off the claim statement compares the job's `retry_at` with when the
/// claimer is the job's last worker: such a job qualifies once `retry_at <= own_retry_due`.
pub fn own_retry_due(rules: &Rules, now: i64) -> i64 {
    own_cutoff(rules.retry_elsewhere_ms, now)
}

/// [`own_retry_due`] for a window of `retry_elsewhere_ms`.
fn own_cutoff(retry_elsewhere_ms: i64, now: i64) -> i64 {
    now.saturating_sub(retry_elsewhere_ms.max(0))
}

/// The retries that came due between a look at `after` and one at `upto` (coordinator clock),
/// as spans `(from, to]` of `retry_at`. A retry comes due twice ([`own_retry_due`]): for the
/// other workers at its `retry_at`, and for its last worker `retry_elsewhere_ms` later. So a
/// long-polling claimer woken for a retry it may not take yet (its own) finds nothing, waits
/// again without claiming (that span has been looked at), and is woken once more when the
/// window has passed, rather than at the end of its long poll. With no window the two
/// coincide and one span is returned.
pub fn retry_due_spans(retry_elsewhere_ms: i64, after: i64, upto: i64) -> Vec<(i64, i64)> {
    let others = (after, upto);
    let own = (
        own_cutoff(retry_elsewhere_ms, after),
        own_cutoff(retry_elsewhere_ms, upto),
    );
    if own == others {
        vec![others]
    } else {
        vec![others, own]
    }
}

/// Leases the next claimable job to the caller, if any.
pub async fn claim<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    params: &ClaimParams,
    now: i64,
) -> StoreResult<Option<ClaimedJob>> {
    for _ in 0..MAX_UNREADABLE_PER_CLAIM {
        let token = Uuid::new_v4();
        let expires = now + rules.lease_ttl_ms;
        let own_due = own_retry_due(rules, now);
        let Some(lease) = tx
            .grant_lease(
                &params.worker_id,
                &params.kinds,
                token,
                expires,
                now,
                own_due,
            )
            .await?
        else {
            return Ok(None);
        };
        if let Some(job) = hand_out(tx, rules, fx, &lease, token, now).await? {
            return Ok(Some(job));
        }
    }
    Ok(None)
}

/// Claims for several claimers at once, as [`claim`] called for each in order would: one
/// step ([`Tx::grant_leases`]) when they accept the same kinds and the backend can answer in
/// one, else one by one. A claimer whose granted job had to be buried claims again.
pub async fn claim_many<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    claimers: &[ClaimParams],
    now: i64,
) -> StoreResult<Vec<Option<ClaimedJob>>> {
    let same_kinds = claimers.windows(2).all(|w| w[0].kinds == w[1].kinds);
    if let (true, Some(first)) = (claimers.len() > 1 && same_kinds, claimers.first()) {
        let tokens: Vec<(&str, Uuid)> = claimers
            .iter()
            .map(|c| (c.worker_id.as_str(), Uuid::new_v4()))
            .collect();
        let expires = now + rules.lease_ttl_ms;
        let own_due = own_retry_due(rules, now);
        if let Some(leases) = tx
            .grant_leases(&tokens, &first.kinds, expires, now, own_due)
            .await?
        {
            let mut out = Vec::with_capacity(claimers.len());
            for (i, params) in claimers.iter().enumerate() {
                let job = match leases.get(i) {
                    Some(Some(lease)) => {
                        match hand_out(tx, rules, fx, lease, tokens[i].1, now).await? {
                            Some(job) => Some(job),
                            None => claim(tx, rules, fx, params, now).await?,
                        }
                    }
                    _ => None,
                };
                out.push(job);
            }
            return Ok(out);
        }
    }
    let mut out = Vec::with_capacity(claimers.len());
    for params in claimers {
        out.push(claim(tx, rules, fx, params, now).await?);
    }
    Ok(out)
}

/// The claimed job of a granted lease, or `None` when its spec could not be read and the job
/// was buried (the caller claims again).
pub async fn hand_out<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    lease: &GrantedLease,
    token: Uuid,
    now: i64,
) -> StoreResult<Option<ClaimedJob>> {
    match claimed_job(rules, lease, token, now) {
        Ok(job) => Ok(Some(job)),
        Err(e) => {
            tracing::error!(job = lease.id, error = %e, "burying a job whose stored spec is unreadable");
            bury_unreadable(tx, rules, fx, lease.id, &e.to_string(), now).await?;
            Ok(None)
        }
    }
}

fn claimed_job(
    rules: &Rules,
    lease: &GrantedLease,
    token: Uuid,
    now: i64,
) -> StoreResult<ClaimedJob> {
    let spec: JobSpec = from_json(
        "job spec",
        lease
            .spec
            .as_deref()
            .ok_or_else(|| StoreError::Corrupt("available job without a spec".into()))?,
    )?;
    Ok(ClaimedJob {
        job_id: JobId(lease.id),
        kind: lease.kind.parse().map_err(StoreError::Corrupt)?,
        study_id: parse_study_id(&lease.study_id)?,
        attempt: lease.attempt,
        lease_token: token,
        lease_expires_at: now + rules.lease_ttl_ms,
        lease_ttl_ms: rules.lease_ttl_ms as u64,
        heartbeat_interval_ms: rules.heartbeat_interval_ms as u64,
        spec,
    })
}

/// Ends the attempt just granted on a job that cannot be handed out: dead, not retryable
/// (every retry would read the same bytes), its dependents cancelled as for any dead job.
async fn bury_unreadable<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    id: i64,
    reason: &str,
    now: i64,
) -> StoreResult<()> {
    let job = tx
        .job(id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("job {id} vanished in its transaction")))?;
    let message = truncate(&format!("the coordinator cannot read this job: {reason}"));
    fail_attempt(tx, rules, fx, &job, &message, false, (None, None), now).await?;
    Ok(())
}
