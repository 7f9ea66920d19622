//! The workflow's primitives ([`Tx`]) in PostgreSQL: SQL and row mapping only.
//!
//! Every statement runs inside the request's SERIALIZABLE transaction (see [`super`]): what a
//! request read stays true until its commit or the commit fails with a serialization error
//! and the request is run again. The fences written into the statements keep each one safe
//! on its own; claims skip rows other claimers hold (`FOR UPDATE SKIP LOCKED`).

use sqlx::{PgConnection, Row};
use uuid::Uuid;

use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::{Estimator, StudyState};
use opesel_protocol::ArtifactHash;

use super::artifacts::read_dataset;
use super::rows::{job_row, JOB_COLUMNS};
use crate::planner::AuxKey;
use crate::store::codec::{
    parse_hash, parse_stage, parse_state, parse_study_state, stage_str, study_state_str,
};
use crate::store::StoreResult;
use crate::workflow::model::{
    AttemptEnd, GrantedLease, JobRow, NewJob, NewResult, PlainScore, ReadyJob, Recorded,
    StoredResult, StudyHead, StudyProgress,
};
use crate::workflow::Tx;

/// A request's view of its transaction.
pub(crate) struct PgTx<'c>(pub &'c mut PgConnection);

/// A job by id, on any connection.
pub(super) async fn load_job(conn: &mut PgConnection, id: i64) -> StoreResult<Option<JobRow>> {
    let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id = $1"))
        .bind(id)
        .fetch_optional(conn)
        .await?;
    row.as_ref().map(job_row).transpose()
}

/// A job and its result: one read, so a completion decides on one snapshot.
static COMPLETION_LOOK: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "SELECT {JOB_COLUMNS}, r.attempt AS r_attempt, r.lease_token AS r_lease_token,
                r.idempotency_key AS r_idempotency_key, r.response AS r_response,
                r.result AS r_result, r.artifacts AS r_artifacts
         FROM jobs j LEFT JOIN results r ON r.job_id = j.id WHERE j.id = $1"
    )
});

/// What a completion leaves to do, with this transaction's completion counted: the study's
/// progress (one row, or NULLs without a study) beside each ready dependent (NULLs when none).
/// `$1` is the completed job's id (the study is the job's). The IN lists (every state but
/// completed; every non-terminal state) let jobs_study_state answer with a few index probes.
const AFTER_COMPLETION: &str = "SELECT p.state AS study_state, p.gate_decided,
            p.stage1_unfinished, p.unfinished,
            r.id, r.study_id, r.job_key, r.kind, r.candidate
     FROM (SELECT 1) one
     LEFT JOIN (
         SELECT s.state, s.gate IS NOT NULL AS gate_decided,
                EXISTS (SELECT 1 FROM jobs o WHERE o.study_id = s.id AND o.stage = 'stage1'
                        AND o.state IN ('pending', 'available', 'running', 'retryable',
                                        'dead', 'cancelled')) AS stage1_unfinished,
                EXISTS (SELECT 1 FROM jobs o WHERE o.study_id = s.id
                        AND o.state IN ('pending', 'available', 'running', 'retryable'))
                    AS unfinished
         FROM studies s WHERE s.id = (SELECT study_id FROM jobs WHERE id = $1)) p ON true
     LEFT JOIN (
         SELECT j.id, j.study_id, j.job_key, j.kind, j.candidate
         FROM job_deps d JOIN jobs j ON j.id = d.job_id
         WHERE d.depends_on = $1 AND j.state = 'pending'
           AND NOT EXISTS (SELECT 1 FROM job_deps d2 JOIN jobs q ON q.id = d2.depends_on
                           WHERE d2.job_id = j.id AND q.state != 'completed')) r ON true";

/// [`AFTER_COMPLETION`] as the tail of the statement that records a score completion: one row
/// per ready dependent (or one with NULLs) for each row of `done` (the completed job `$2`,
/// none when the completion did not match). The statement's snapshot predates its own update,
/// so job `$2` is counted as completed by excluding it from the unfinished jobs and from the
/// dependencies still outstanding; everything earlier in the transaction is seen as usual.
const AFTER_SCORE: &str = "SELECT d.stage AS done_stage, d.study_id AS done_study,
            p.state AS study_state, p.gate_decided, p.stage1_unfinished, p.unfinished,
            r.id, r.study_id, r.job_key, r.kind, r.candidate
     FROM done d
     LEFT JOIN LATERAL (
         SELECT s.state, s.gate IS NOT NULL AS gate_decided,
                EXISTS (SELECT 1 FROM jobs o WHERE o.study_id = s.id AND o.stage = 'stage1'
                        AND o.state IN ('pending', 'available', 'running', 'retryable',
                                        'dead', 'cancelled')
                        AND o.id <> $2) AS stage1_unfinished,
                EXISTS (SELECT 1 FROM jobs o WHERE o.study_id = s.id
                        AND o.state IN ('pending', 'available', 'running', 'retryable')
                        AND o.id <> $2) AS unfinished
         FROM studies s WHERE s.id = d.study_id) p ON true
     LEFT JOIN LATERAL (
         SELECT j.id, j.study_id, j.job_key, j.kind, j.candidate
         FROM job_deps dep JOIN jobs j ON j.id = dep.job_id
         WHERE dep.depends_on = $2 AND j.state = 'pending'
           AND NOT EXISTS (SELECT 1 FROM job_deps d2 JOIN jobs q ON q.id = d2.depends_on
                           WHERE d2.job_id = j.id AND q.state != 'completed'
                             AND q.id <> $2)) r ON true";

/// The rows of [`AFTER_COMPLETION`].
/// A job made ready, from a row with its `study_id`, `job_key`, `kind` and `candidate`.
fn ready_job(r: &sqlx::postgres::PgRow, id: i64) -> StoreResult<ReadyJob> {
    Ok(ReadyJob {
        id,
        study_id: r.try_get("study_id")?,
        key: r.try_get("job_key")?,
        kind: r
            .try_get::<String, _>("kind")?
            .parse()
            .map_err(crate::store::StoreError::Corrupt)?,
        candidate: r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32),
    })
}

fn after_completion_rows(
    rows: &[sqlx::postgres::PgRow],
) -> StoreResult<(Vec<ReadyJob>, Option<StudyProgress>)> {
    let mut ready = Vec::new();
    let mut progress = None;
    for r in rows {
        if progress.is_none() {
            if let Some(state) = r.try_get::<Option<String>, _>("study_state")? {
                progress = Some(StudyProgress {
                    state: parse_study_state(&state)?,
                    gate_decided: r.try_get("gate_decided")?,
                    stage1_unfinished: r.try_get("stage1_unfinished")?,
                    unfinished: r.try_get("unfinished")?,
                });
            }
        }
        let Some(id) = r.try_get::<Option<i64>, _>("id")? else {
            continue;
        };
        ready.push(ready_job(r, id)?);
    }
    Ok((ready, progress))
}

/// The fenced `running → completed` transition of a completion, as the first data-modifying
/// CTE `done` of a statement; every later CTE inserts only when it returned the job's row.
const COMPLETE_JOB: &str = "UPDATE jobs SET state = 'completed', finished_at = $1,
                            updated_at = $1, lease_expires_at = NULL
     WHERE id = $2 AND state = 'running' AND attempt = $3 AND lease_token = $4";

/// The completed lease's history row, from `done`; `$5`, `$6` are its costs.
const COMPLETED_ATTEMPT: &str = "INSERT INTO attempts (job_id, attempt, worker_id, lease_token,
                          claimed_at, finished_at, outcome, cpu_seconds, wall_seconds)
     SELECT id, attempt, worker_id, lease_token, claimed_at, finished_at, 'completed', $5, $6
     FROM done";

impl Tx for PgTx<'_> {
    async fn job(&mut self, id: i64) -> StoreResult<Option<JobRow>> {
        load_job(self.0, id).await
    }

    async fn job_with_result(
        &mut self,
        id: i64,
    ) -> StoreResult<Option<(JobRow, Option<StoredResult>)>> {
        let Some(row) = sqlx::query(COMPLETION_LOOK.as_str())
            .bind(id)
            .fetch_optional(&mut *self.0)
            .await?
        else {
            return Ok(None);
        };
        let job = job_row(&row)?;
        let prior = match row.try_get::<Option<i64>, _>("r_attempt")? {
            None => None,
            Some(attempt) => Some(StoredResult {
                attempt: attempt as u32,
                lease_token: row.try_get("r_lease_token")?,
                idempotency_key: row.try_get("r_idempotency_key")?,
                response: row.try_get("r_response")?,
                result: row.try_get("r_result")?,
                artifacts: row.try_get("r_artifacts")?,
            }),
        };
        Ok(Some((job, prior)))
    }

    async fn job_id_by_key(&mut self, study: &str, key: &str) -> StoreResult<Option<i64>> {
        // Keys are unique per study.
        let row = sqlx::query("SELECT id FROM jobs WHERE study_id = $1 AND job_key = $2")
            .bind(study)
            .bind(key)
            .fetch_optional(&mut *self.0)
            .await?;
        Ok(row.map(|r| r.try_get("id")).transpose()?)
    }

    async fn study_max_attempts(&mut self, study: &str) -> StoreResult<Option<u32>> {
        let m: Option<i64> =
            sqlx::query("SELECT MAX(max_attempts) AS m FROM jobs WHERE study_id = $1")
                .bind(study)
                .fetch_one(&mut *self.0)
                .await?
                .try_get("m")?;
        Ok(m.map(|m| m as u32))
    }

    async fn live_job_by_dedup_key(&mut self, dedup_key: &str) -> StoreResult<Option<i64>> {
        // The partial unique index jobs_dedup_live guarantees at most one such row.
        let row = sqlx::query(
            "SELECT id FROM jobs WHERE dedup_key = $1
             AND state NOT IN ('dead', 'cancelled', 'completed')",
        )
        .bind(dedup_key)
        .fetch_optional(&mut *self.0)
        .await?;
        Ok(row.map(|r| r.try_get("id")).transpose()?)
    }

    async fn expired_leases(&mut self, now: i64, limit: i64) -> StoreResult<Vec<JobRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs j
             WHERE j.state = 'running' AND j.lease_expires_at < $1
             ORDER BY j.lease_expires_at LIMIT $2"
        ))
        .bind(now)
        .bind(limit)
        .fetch_all(&mut *self.0)
        .await?;
        rows.iter().map(job_row).collect()
    }

    async fn grant_lease(
        &mut self,
        worker_id: &str,
        kinds: &[JobKind],
        token: Uuid,
        expires_at: i64,
        now: i64,
        own_retry_due: i64,
    ) -> StoreResult<Option<GrantedLease>> {
        // The first claimable row nobody else is claiming: SKIP LOCKED passes over rows
        // another claim has locked, so concurrent claims (on any replica) never wait for each
        // other nor take the same job.
        let kinds: Option<Vec<String>> =
            (!kinds.is_empty()).then(|| kinds.iter().map(|k| k.as_str().to_owned()).collect());
        // Both kinds of claimable row (each off its partial index) are locked, skipping rows
        // other claims hold; the first of the two in (priority, id) order is leased. The other
        // stays locked only until this short transaction ends.
        let row = sqlx::query(
            "WITH avail AS (
                 SELECT id, priority FROM jobs
                 WHERE state = 'available' AND ($5::text[] IS NULL OR kind = ANY($5))
                 ORDER BY priority, id LIMIT 1
                 FOR UPDATE SKIP LOCKED),
             retry AS (
                 SELECT id, priority FROM jobs
                 WHERE state = 'retryable' AND retry_at <= $4
                   AND ($5::text[] IS NULL OR kind = ANY($5))
                   AND (worker_id IS DISTINCT FROM $3 OR retry_at <= $6)
                 ORDER BY priority, id LIMIT 1
                 FOR UPDATE SKIP LOCKED),
             pick AS (
                 SELECT id FROM (SELECT id, priority FROM avail
                                 UNION ALL SELECT id, priority FROM retry) c
                 ORDER BY priority, id LIMIT 1)
             UPDATE jobs
             SET state = 'running', attempt = attempt + 1, lease_token = $1,
                 lease_expires_at = $2, worker_id = $3, claimed_at = $4, updated_at = $4,
                 retry_at = NULL
             FROM pick WHERE jobs.id = pick.id
             RETURNING jobs.id, jobs.kind, jobs.study_id, jobs.attempt, jobs.spec",
        )
        .bind(token.to_string())
        .bind(expires_at)
        .bind(worker_id)
        .bind(now)
        .bind(kinds)
        .bind(own_retry_due)
        .fetch_optional(&mut *self.0)
        .await?;
        row.map(|r| -> StoreResult<GrantedLease> {
            Ok(GrantedLease {
                id: r.try_get("id")?,
                kind: r.try_get("kind")?,
                study_id: r.try_get("study_id")?,
                attempt: r.try_get::<i64, _>("attempt")? as u32,
                spec: r.try_get("spec")?,
            })
        })
        .transpose()
    }

    async fn grant_leases(
        &mut self,
        claimers: &[(&str, Uuid)],
        kinds: &[JobKind],
        expires_at: i64,
        now: i64,
        own_retry_due: i64,
    ) -> StoreResult<Option<Vec<Option<GrantedLease>>>> {
        let kinds: Option<Vec<String>> =
            (!kinds.is_empty()).then(|| kinds.iter().map(|k| k.as_str().to_owned()).collect());
        let workers: Vec<&str> = claimers.iter().map(|(w, _)| *w).collect();
        let tokens: Vec<String> = claimers.iter().map(|(_, t)| t.to_string()).collect();
        // One statement for every claimer. It answers only when each claimable row qualifies
        // for every claimer (available, or a retry due for all of them), so that the k-th
        // claimer gets the k-th row in (priority, id) order, as one claim after the other
        // would give it. A retry that is due for other workers but still held back from its
        // last worker, one of these claimers, makes it decline (`partial`): nothing is
        // written and the claims run one by one.
        let rows = sqlx::query(
            "WITH claimers AS (
                 SELECT w, t, n FROM unnest($1::text[], $2::text[]) WITH ORDINALITY AS c(w, t, n)),
             partial AS (
                 SELECT 1 FROM jobs
                 WHERE state = 'retryable' AND retry_at <= $4 AND retry_at > $6
                   AND worker_id = ANY($1) AND ($5::text[] IS NULL OR kind = ANY($5))
                 LIMIT 1),
             avail AS (
                 SELECT id, priority FROM jobs
                 WHERE state = 'available' AND ($5::text[] IS NULL OR kind = ANY($5))
                   AND NOT EXISTS (SELECT 1 FROM partial)
                 ORDER BY priority, id LIMIT $7
                 FOR UPDATE SKIP LOCKED),
             retry AS (
                 SELECT id, priority FROM jobs
                 WHERE state = 'retryable' AND retry_at <= $4
                   AND ($5::text[] IS NULL OR kind = ANY($5))
                   AND (worker_id IS NULL OR NOT (worker_id = ANY($1)) OR retry_at <= $6)
                   AND NOT EXISTS (SELECT 1 FROM partial)
                 ORDER BY priority, id LIMIT $7
                 FOR UPDATE SKIP LOCKED),
             pick AS (
                 SELECT id, row_number() OVER (ORDER BY priority, id) AS n
                 FROM (SELECT id, priority FROM avail UNION ALL SELECT id, priority FROM retry) c
                 ORDER BY priority, id LIMIT $7),
             leased AS (
                 UPDATE jobs
                 SET state = 'running', attempt = attempt + 1, lease_token = c.t,
                     lease_expires_at = $3, worker_id = c.w, claimed_at = $4, updated_at = $4,
                     retry_at = NULL
                 FROM pick p JOIN claimers c ON c.n = p.n
                 WHERE jobs.id = p.id
                 RETURNING c.n, jobs.id, jobs.kind, jobs.study_id, jobs.attempt, jobs.spec)
             SELECT EXISTS (SELECT 1 FROM partial) AS declined,
                    l.n, l.id, l.kind, l.study_id, l.attempt, l.spec
             FROM (SELECT 1) one LEFT JOIN leased l ON true
             ORDER BY l.n",
        )
        .bind(&workers)
        .bind(&tokens)
        .bind(expires_at)
        .bind(now)
        .bind(kinds)
        .bind(own_retry_due)
        .bind(claimers.len() as i64)
        .fetch_all(&mut *self.0)
        .await?;
        if rows
            .first()
            .map(|r| r.try_get::<bool, _>("declined"))
            .transpose()?
            != Some(false)
        {
            return Ok(None);
        }
        let mut leases = vec![None; claimers.len()];
        for r in &rows {
            let Some(n) = r.try_get::<Option<i64>, _>("n")? else {
                continue;
            };
            let slot = usize::try_from(n - 1)
                .ok()
                .and_then(|i| leases.get_mut(i))
                .ok_or_else(|| crate::store::StoreError::Corrupt(format!("claimer {n}")))?;
            *slot = Some(GrantedLease {
                id: r.try_get("id")?,
                kind: r.try_get("kind")?,
                study_id: r.try_get("study_id")?,
                attempt: r.try_get::<i64, _>("attempt")? as u32,
                spec: r.try_get("spec")?,
            });
        }
        Ok(Some(leases))
    }

    async fn extend_lease(
        &mut self,
        id: i64,
        attempt: u32,
        token: &str,
        expires_at: i64,
        now: i64,
    ) -> StoreResult<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET lease_expires_at = $1, updated_at = $2
             WHERE id = $3 AND state = 'running' AND attempt = $4 AND lease_token = $5",
        )
        .bind(expires_at)
        .bind(now)
        .bind(id)
        .bind(attempt as i64)
        .bind(token)
        .execute(&mut *self.0)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    async fn record_completion(&mut self, r: NewResult<'_>, now: i64) -> StoreResult<bool> {
        // One statement: the fenced transition, then the history and result rows from the
        // row it returned, so the write is all or nothing.
        let rows = sqlx::query(&format!(
            "WITH done AS ({COMPLETE_JOB}
                 RETURNING id, attempt, worker_id, lease_token, claimed_at, finished_at),
             hist AS ({COMPLETED_ATTEMPT}),
             res AS (
                 INSERT INTO results (job_id, attempt, lease_token, idempotency_key, result,
                                      artifacts, response, cpu_seconds, wall_seconds,
                                      created_at)
                 SELECT id, attempt, lease_token, $7, $8, $9, '', $5, $6, finished_at FROM done)
             SELECT id FROM done"
        ))
        .bind(now)
        .bind(r.job_id)
        .bind(r.attempt as i64)
        .bind(r.lease_token)
        .bind(r.cpu_seconds)
        .bind(r.wall_seconds)
        .bind(r.idempotency_key)
        .bind(r.result)
        .bind(r.artifacts)
        .fetch_all(&mut *self.0)
        .await?;
        Ok(rows.len() == 1)
    }

    async fn record_score_completion(
        &mut self,
        r: NewResult<'_>,
        score: PlainScore<'_>,
        response: &str,
        now: i64,
    ) -> StoreResult<Option<(Recorded, Vec<ReadyJob>, Option<StudyProgress>)>> {
        // One statement, one round trip: the guarded transition and the history, result and
        // score rows (all from the row it returned, so all or nothing), then the read of
        // `after_completion` ([`AFTER_SCORE`], which counts this job as completed since the
        // statement's snapshot does not see its own update), only when it matched.
        let guarded = format!(
            "{COMPLETE_JOB}
               AND kind = $10 AND candidate IS NOT NULL
               AND NOT EXISTS (SELECT 1 FROM results r WHERE r.job_id = jobs.id)
               AND (SELECT COUNT(*) FROM artifacts WHERE sha256 = ANY($11::text[])) = $12"
        );
        let rows = sqlx::query(&format!(
            "WITH done AS ({guarded}
                 RETURNING id, stage, study_id, candidate, attempt, worker_id, lease_token,
                           claimed_at, finished_at),
             hist AS ({COMPLETED_ATTEMPT}),
             res AS (
                 INSERT INTO results (job_id, attempt, lease_token, idempotency_key, result,
                                      artifacts, response, cpu_seconds, wall_seconds,
                                      created_at)
                 SELECT id, attempt, lease_token, $7, $8, $9, $13, $5, $6, finished_at FROM done),
             sc AS (
                 INSERT INTO scores (study_id, candidate, estimator, score, uncertainty, job_id)
                 SELECT study_id, candidate, $14, $15, $16, id FROM done
                 ON CONFLICT (study_id, candidate, estimator) DO UPDATE
                     SET score = excluded.score, uncertainty = excluded.uncertainty,
                         job_id = excluded.job_id, undefined_reason = NULL)
             {AFTER_SCORE}"
        ))
        .bind(now)
        .bind(r.job_id)
        .bind(r.attempt as i64)
        .bind(r.lease_token)
        .bind(r.cpu_seconds)
        .bind(r.wall_seconds)
        .bind(r.idempotency_key)
        .bind(r.result)
        .bind(r.artifacts)
        .bind(score.kind.as_str())
        .bind(&score.artifacts)
        .bind(score.artifacts.len() as i64)
        .bind(response)
        .bind(score.estimator.as_str())
        .bind(score.score)
        .bind(score.uncertainty.as_deref())
        .fetch_all(&mut *self.0)
        .await?;
        let Some(head) = rows.first() else {
            return Ok(None);
        };
        let at = Recorded {
            stage: parse_stage(&head.try_get::<String, _>("done_stage")?)?,
            study_id: head.try_get("done_study")?,
        };
        let (ready, progress) = after_completion_rows(&rows)?;
        Ok(Some((at, ready, progress)))
    }

    async fn after_completion(
        &mut self,
        job: i64,
    ) -> StoreResult<(Vec<ReadyJob>, Option<StudyProgress>)> {
        let rows = sqlx::query(AFTER_COMPLETION)
            .bind(job)
            .fetch_all(&mut *self.0)
            .await?;
        after_completion_rows(&rows)
    }

    async fn set_failed(
        &mut self,
        id: i64,
        attempt: u32,
        dead: bool,
        retry_at: Option<i64>,
        message: &str,
        now: i64,
    ) -> StoreResult<bool> {
        // Fenced on (state, attempt): the caller checked the lease in this transaction.
        let r = sqlx::query(
            "UPDATE jobs SET state = $1, retry_at = $2, last_error = $3, updated_at = $4,
                             lease_expires_at = NULL,
                             finished_at = CASE WHEN $1::text = 'dead' THEN $4::bigint ELSE NULL END
             WHERE id = $5 AND state = 'running' AND attempt = $6",
        )
        .bind(if dead { "dead" } else { "retryable" })
        .bind(retry_at)
        .bind(message)
        .bind(now)
        .bind(id)
        .bind(attempt as i64)
        .execute(&mut *self.0)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    async fn set_released(
        &mut self,
        id: i64,
        attempt: u32,
        token: &str,
        now: i64,
    ) -> StoreResult<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET state = 'available', max_attempts = max_attempts + 1,
                             lease_expires_at = NULL, updated_at = $1
             WHERE id = $2 AND state = 'running' AND attempt = $3 AND lease_token = $4",
        )
        .bind(now)
        .bind(id)
        .bind(attempt as i64)
        .bind(token)
        .execute(&mut *self.0)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    async fn refund_attempt(&mut self, id: i64) -> StoreResult<()> {
        sqlx::query("UPDATE jobs SET max_attempts = max_attempts + 1 WHERE id = $1")
            .bind(id)
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn lease_expiries(&mut self, id: i64) -> StoreResult<u32> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM attempts WHERE job_id = $1 AND outcome = 'expired'",
        )
        .bind(id)
        .fetch_one(&mut *self.0)
        .await?;
        Ok(u32::try_from(n).unwrap_or(u32::MAX))
    }

    async fn record_attempt(
        &mut self,
        job: &JobRow,
        end: AttemptEnd<'_>,
        now: i64,
    ) -> StoreResult<()> {
        // The (job_id, attempt) key records each lease's end once.
        sqlx::query(
            "INSERT INTO attempts (job_id, attempt, worker_id, lease_token, claimed_at,
                                   finished_at, outcome, error, retryable, cpu_seconds,
                                   wall_seconds)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)
             ON CONFLICT (job_id, attempt) DO NOTHING",
        )
        .bind(job.id)
        .bind(job.attempt as i64)
        .bind(&job.worker_id)
        .bind(&job.lease_token)
        .bind(job.claimed_at)
        .bind(now)
        .bind(end.outcome)
        .bind(end.error)
        .bind(end.retryable)
        .bind(end.cpu_seconds)
        .bind(end.wall_seconds)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn insert_job(&mut self, job: NewJob<'_>, now: i64) -> StoreResult<Option<i64>> {
        let row = sqlx::query(
            "INSERT INTO jobs (study_id, job_key, kind, stage, candidate, dedup_key, state,
                               max_attempts, created_at, updated_at)
             VALUES ($1, $2, $3, $4, $5, $6, 'pending', $7, $8, $8)
             ON CONFLICT (study_id, job_key) DO NOTHING
             RETURNING id",
        )
        .bind(job.study_id)
        .bind(job.key)
        .bind(job.kind.as_str())
        .bind(stage_str(job.stage))
        .bind(job.candidate.map(|c| c as i64))
        .bind(job.dedup_key)
        .bind(job.max_attempts as i64)
        .bind(now)
        .fetch_optional(&mut *self.0)
        .await?;
        Ok(row.map(|r| r.try_get("id")).transpose()?)
    }

    async fn add_dependency(&mut self, job: i64, depends_on: i64) -> StoreResult<bool> {
        sqlx::query(
            "INSERT INTO job_deps (job_id, depends_on) VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(job)
        .bind(depends_on)
        .execute(&mut *self.0)
        .await?;
        let st: String = sqlx::query("SELECT state FROM jobs WHERE id = $1")
            .bind(depends_on)
            .fetch_one(&mut *self.0)
            .await?
            .try_get("state")?;
        Ok(parse_state(&st)? == opesel_protocol::jobs::JobState::Completed)
    }

    async fn set_available(&mut self, id: i64, spec: &str, now: i64) -> StoreResult<()> {
        // Only a pending job is promoted; a double promotion is a no-op.
        sqlx::query(
            "UPDATE jobs SET state = 'available', spec = $1, updated_at = $2
             WHERE id = $3 AND state = 'pending'",
        )
        .bind(spec)
        .bind(now)
        .bind(id)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn cancel_pending_dependents(
        &mut self,
        job: i64,
        reason: &str,
        now: i64,
    ) -> StoreResult<Vec<(i64, Option<String>)>> {
        let rows = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', last_error = $1, updated_at = $2,
                             finished_at = $2
             WHERE state = 'pending'
               AND id IN (SELECT job_id FROM job_deps WHERE depends_on = $3)
             RETURNING id, study_id",
        )
        .bind(reason)
        .bind(now)
        .bind(job)
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push((r.try_get("id")?, r.try_get("study_id")?));
        }
        Ok(out)
    }

    async fn cancel_study_jobs(&mut self, study: &str, reason: &str, now: i64) -> StoreResult<()> {
        const SPARE_SHARED: &str = "NOT (dedup_key IS NOT NULL AND EXISTS (
                 SELECT 1 FROM job_deps d JOIN jobs o ON o.id = d.job_id
                 WHERE d.depends_on = jobs.id AND o.study_id IS DISTINCT FROM $1
                   AND o.state NOT IN ('completed', 'dead', 'cancelled')))";
        // Close the history of leases about to be cancelled; lease_token is kept so their
        // holders can be told apart.
        sqlx::query(&format!(
            "INSERT INTO attempts (job_id, attempt, worker_id, lease_token, claimed_at,
                                   finished_at, outcome, error)
             SELECT id, attempt, worker_id, lease_token, claimed_at, $2::bigint, 'cancelled', $3::text
             FROM jobs WHERE study_id = $1 AND state = 'running' AND {SPARE_SHARED}
             ON CONFLICT (job_id, attempt) DO NOTHING"
        ))
        .bind(study)
        .bind(now)
        .bind(reason)
        .execute(&mut *self.0)
        .await?;
        sqlx::query(&format!(
            "UPDATE jobs SET state = 'cancelled', updated_at = $2, finished_at = $2,
                             last_error = COALESCE(last_error, $3)
             WHERE study_id = $1 AND state IN ('pending', 'available', 'running', 'retryable')
               AND {SPARE_SHARED}"
        ))
        .bind(study)
        .bind(now)
        .bind(reason)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn artifact_exists(&mut self, hash: &ArtifactHash) -> StoreResult<bool> {
        // Artifacts are immutable and never deleted.
        Ok(sqlx::query("SELECT 1 FROM artifacts WHERE sha256 = $1")
            .bind(hash.as_str())
            .fetch_optional(&mut *self.0)
            .await?
            .is_some())
    }

    async fn set_result_response(&mut self, job: i64, response: &str) -> StoreResult<()> {
        sqlx::query("UPDATE results SET response = $1 WHERE job_id = $2")
            .bind(response)
            .bind(job)
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn result_by_key(&mut self, study: &str, key: &str) -> StoreResult<Option<String>> {
        let row = sqlx::query(
            "SELECT r.result FROM results r JOIN jobs j ON j.id = r.job_id
             WHERE j.study_id = $1 AND j.job_key = $2",
        )
        .bind(study)
        .bind(key)
        .fetch_optional(&mut *self.0)
        .await?;
        Ok(row.map(|r| r.try_get("result")).transpose()?)
    }

    async fn results_of_kind(
        &mut self,
        study: &str,
        kind: JobKind,
    ) -> StoreResult<Vec<(Option<u32>, String)>> {
        let rows = sqlx::query(
            "SELECT j.candidate, r.result FROM results r JOIN jobs j ON j.id = r.job_id
             WHERE j.study_id = $1 AND j.kind = $2 ORDER BY j.id",
        )
        .bind(study)
        .bind(kind.as_str())
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push((
                r.try_get::<Option<i64>, _>("candidate")?.map(|c| c as u32),
                r.try_get("result")?,
            ));
        }
        Ok(out)
    }

    async fn put_aux_model(
        &mut self,
        aux: (&str, &str, &str),
        artifact: &ArtifactHash,
        job: i64,
        now: i64,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO aux_models (kind, dataset, settings, artifact, job_id, created_at)
             VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT DO NOTHING",
        )
        .bind(aux.0)
        .bind(aux.1)
        .bind(aux.2)
        .bind(artifact.as_str())
        .bind(job)
        .bind(now)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn aux_model(&mut self, aux: &AuxKey) -> StoreResult<Option<ArtifactHash>> {
        // aux_models rows are written once (by the completing fit) and never change.
        let row = sqlx::query(
            "SELECT artifact FROM aux_models WHERE kind = $1 AND dataset = $2 AND settings = $3",
        )
        .bind(aux.kind.as_str())
        .bind(aux.dataset.as_str())
        .bind(&aux.settings)
        .fetch_optional(&mut *self.0)
        .await?;
        row.map(|r| parse_hash(&r.try_get::<String, _>("artifact")?))
            .transpose()
    }

    async fn dataset(&mut self, id: &ArtifactHash) -> StoreResult<Option<DatasetInfo>> {
        read_dataset(&mut *self.0, id).await
    }

    async fn insert_study(
        &mut self,
        id: &str,
        name: Option<&str>,
        spec: &str,
        n_candidates: u32,
        now: i64,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO studies (id, name, spec, state, n_candidates, created_at)
             VALUES ($1, $2, $3, 'running', $4, $5)",
        )
        .bind(id)
        .bind(name)
        .bind(spec)
        .bind(n_candidates as i64)
        .bind(now)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn insert_candidate(
        &mut self,
        study: &str,
        idx: u32,
        name: &str,
        hyper: Option<&str>,
        train_key: Option<&str>,
        policy: Option<&ArtifactHash>,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO candidates (study_id, idx, name, hyper, train_key, policy)
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(study)
        .bind(idx as i64)
        .bind(name)
        .bind(hyper)
        .bind(train_key)
        .bind(policy.map(|p| p.as_str().to_owned()))
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn study_spec(&mut self, study: &str) -> StoreResult<String> {
        Ok(sqlx::query("SELECT spec FROM studies WHERE id = $1")
            .bind(study)
            .fetch_one(&mut *self.0)
            .await?
            .try_get("spec")?)
    }

    async fn study_head(&mut self, study: &str) -> StoreResult<Option<StudyHead>> {
        let Some(r) = sqlx::query("SELECT state, gate FROM studies WHERE id = $1")
            .bind(study)
            .fetch_optional(&mut *self.0)
            .await?
        else {
            return Ok(None);
        };
        Ok(Some(StudyHead {
            state: parse_study_state(&r.try_get::<String, _>("state")?)?,
            gate: r.try_get("gate")?,
        }))
    }

    async fn study_unfinished(&mut self, study: &str) -> StoreResult<bool> {
        Ok(sqlx::query(
            "SELECT 1 FROM jobs WHERE study_id = $1
             AND state IN ('pending', 'available', 'running', 'retryable') LIMIT 1",
        )
        .bind(study)
        .fetch_optional(&mut *self.0)
        .await?
        .is_some())
    }

    async fn n_candidates(&mut self, study: &str) -> StoreResult<u32> {
        let n: i64 = sqlx::query("SELECT n_candidates FROM studies WHERE id = $1")
            .bind(study)
            .fetch_one(&mut *self.0)
            .await?
            .try_get("n_candidates")?;
        Ok(n as u32)
    }

    async fn candidate_policies(
        &mut self,
        study: &str,
        only: Option<u32>,
    ) -> StoreResult<Vec<(u32, Option<ArtifactHash>)>> {
        // Policies are written once, by the completing train job, before any dependent runs.
        let rows = sqlx::query(
            "SELECT idx, policy FROM candidates
             WHERE study_id = $1 AND ($2::bigint IS NULL OR idx = $2) ORDER BY idx",
        )
        .bind(study)
        .bind(only.map(|c| c as i64))
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            let p: Option<String> = r.try_get("policy")?;
            out.push((
                r.try_get::<i64, _>("idx")? as u32,
                p.as_deref().map(parse_hash).transpose()?,
            ));
        }
        Ok(out)
    }

    async fn candidate(
        &mut self,
        study: &str,
        idx: u32,
    ) -> StoreResult<(String, Option<ArtifactHash>)> {
        let r = sqlx::query("SELECT name, policy FROM candidates WHERE study_id = $1 AND idx = $2")
            .bind(study)
            .bind(idx as i64)
            .fetch_one(&mut *self.0)
            .await?;
        let p: Option<String> = r.try_get("policy")?;
        Ok((
            r.try_get("name")?,
            p.as_deref().map(parse_hash).transpose()?,
        ))
    }

    async fn set_candidate_policy(
        &mut self,
        study: &str,
        idx: u32,
        policy: &ArtifactHash,
    ) -> StoreResult<()> {
        sqlx::query("UPDATE candidates SET policy = $1 WHERE study_id = $2 AND idx = $3")
            .bind(policy.as_str())
            .bind(study)
            .bind(idx as i64)
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn set_true_value(&mut self, study: &str, idx: u32, value: f64) -> StoreResult<()> {
        sqlx::query("UPDATE candidates SET true_value = $1 WHERE study_id = $2 AND idx = $3")
            .bind(value)
            .bind(study)
            .bind(idx as i64)
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn upsert_score(
        &mut self,
        study: &str,
        candidate: u32,
        estimator: Estimator,
        score: f64,
        uncertainty: Option<&str>,
        job: i64,
    ) -> StoreResult<()> {
        // One score per (study, candidate, estimator). An extra and a stage-2 job never share
        // a key, so a conflict would be a planner bug.
        sqlx::query(
            "INSERT INTO scores (study_id, candidate, estimator, score, uncertainty, job_id)
             VALUES ($1, $2, $3, $4, $5, $6)
             ON CONFLICT (study_id, candidate, estimator) DO UPDATE SET score = excluded.score,
                 uncertainty = excluded.uncertainty, job_id = excluded.job_id,
                 undefined_reason = NULL",
        )
        .bind(study)
        .bind(candidate as i64)
        .bind(estimator.as_str())
        .bind(score)
        .bind(uncertainty)
        .bind(job)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn upsert_undefined(
        &mut self,
        study: &str,
        candidate: u32,
        estimator: Estimator,
        reason: &str,
        job: i64,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO scores (study_id, candidate, estimator, score, uncertainty, job_id,
                                 undefined_reason)
             VALUES ($1, $2, $3, NULL, NULL, $4, $5)
             ON CONFLICT (study_id, candidate, estimator) DO UPDATE SET score = NULL,
                 uncertainty = NULL, job_id = excluded.job_id,
                 undefined_reason = excluded.undefined_reason",
        )
        .bind(study)
        .bind(candidate as i64)
        .bind(estimator.as_str())
        .bind(job)
        .bind(reason)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn undefined_scores(
        &mut self,
        study: &str,
        estimator: Estimator,
    ) -> StoreResult<Vec<(u32, String)>> {
        let rows = sqlx::query(
            "SELECT candidate, undefined_reason FROM scores
             WHERE study_id = $1 AND estimator = $2 AND undefined_reason IS NOT NULL
             ORDER BY candidate",
        )
        .bind(study)
        .bind(estimator.as_str())
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push((
                r.try_get::<i64, _>("candidate")? as u32,
                r.try_get("undefined_reason")?,
            ));
        }
        Ok(out)
    }

    async fn scores(
        &mut self,
        study: &str,
        estimator: Estimator,
    ) -> StoreResult<Vec<(u32, f64, Option<String>)>> {
        let rows = sqlx::query(
            "SELECT candidate, score, uncertainty FROM scores
             WHERE study_id = $1 AND estimator = $2 AND score IS NOT NULL
             ORDER BY candidate",
        )
        .bind(study)
        .bind(estimator.as_str())
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push((
                r.try_get::<i64, _>("candidate")? as u32,
                r.try_get::<f64, _>("score")?,
                r.try_get("uncertainty")?,
            ));
        }
        Ok(out)
    }

    async fn set_kept(&mut self, study: &str, kept: &[u32]) -> StoreResult<()> {
        sqlx::query("UPDATE candidates SET kept = (idx = ANY($2)) WHERE study_id = $1")
            .bind(study)
            .bind(kept.iter().map(|&k| k as i64).collect::<Vec<i64>>())
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn record_gate(&mut self, study: &str, decision: &str) -> StoreResult<()> {
        // `gate IS NULL`: the decision is made once.
        sqlx::query("UPDATE studies SET gate = $1 WHERE id = $2 AND gate IS NULL")
            .bind(decision)
            .bind(study)
            .execute(&mut *self.0)
            .await?;
        Ok(())
    }

    async fn end_study(
        &mut self,
        study: &str,
        state: StudyState,
        chosen: Option<&str>,
        error: Option<&str>,
        now: i64,
    ) -> StoreResult<()> {
        // `state = 'running'`: a study ends once.
        sqlx::query(
            "UPDATE studies SET state = $1, chosen = $2, error = $3, finished_at = $4
             WHERE id = $5 AND state = 'running'",
        )
        .bind(study_state_str(state))
        .bind(chosen)
        .bind(error)
        .bind(now)
        .bind(study)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn study_exists(&mut self, study: &str) -> StoreResult<bool> {
        Ok(sqlx::query("SELECT 1 FROM studies WHERE id = $1")
            .bind(study)
            .fetch_optional(&mut *self.0)
            .await?
            .is_some())
    }

    async fn dead_foreign_dependencies(
        &mut self,
        study: &str,
    ) -> StoreResult<Vec<(i64, Option<String>)>> {
        let rows = sqlx::query(
            "SELECT DISTINCT o.id AS id, o.study_id AS study_id
             FROM jobs j JOIN job_deps d ON d.job_id = j.id JOIN jobs o ON o.id = d.depends_on
             WHERE j.study_id = $1 AND j.state IN ('dead', 'cancelled')
               AND o.state IN ('dead', 'cancelled') AND o.study_id IS DISTINCT FROM $1
             ORDER BY o.id",
        )
        .bind(study)
        .fetch_all(&mut *self.0)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push((r.try_get("id")?, r.try_get("study_id")?));
        }
        Ok(out)
    }

    async fn aux_refitted_elsewhere(&mut self, study: &str) -> StoreResult<Vec<i64>> {
        Ok(sqlx::query_scalar(
            "SELECT j.id FROM jobs j
             WHERE j.study_id = $1 AND j.state IN ('dead', 'cancelled')
               AND j.dedup_key IS NOT NULL
               AND EXISTS (SELECT 1 FROM jobs o WHERE o.dedup_key = j.dedup_key AND o.id <> j.id
                             AND o.state NOT IN ('dead', 'cancelled'))
             ORDER BY j.id",
        )
        .bind(study)
        .fetch_all(&mut *self.0)
        .await?)
    }

    async fn revive_study_jobs(
        &mut self,
        study: &str,
        extra_attempts: u32,
        now: i64,
    ) -> StoreResult<u64> {
        let r = sqlx::query(
            "UPDATE jobs SET state = 'pending', max_attempts = attempt + $2, retry_at = NULL,
                             lease_token = NULL, lease_expires_at = NULL, finished_at = NULL,
                             updated_at = $3
             WHERE study_id = $1 AND state IN ('dead', 'cancelled')",
        )
        .bind(study)
        .bind(i64::from(extra_attempts))
        .bind(now)
        .execute(&mut *self.0)
        .await?;
        Ok(r.rows_affected())
    }

    async fn ready_pending_jobs(&mut self, study: &str) -> StoreResult<Vec<ReadyJob>> {
        let rows = sqlx::query(
            "SELECT id, study_id, job_key, kind, candidate FROM jobs j
             WHERE study_id = $1 AND state = 'pending'
               AND NOT EXISTS (SELECT 1 FROM job_deps d JOIN jobs o ON o.id = d.depends_on
                               WHERE d.job_id = j.id AND o.state <> 'completed')
             ORDER BY id",
        )
        .bind(study)
        .fetch_all(&mut *self.0)
        .await?;
        let mut ready = Vec::with_capacity(rows.len());
        for r in &rows {
            ready.push(ready_job(r, r.try_get("id")?)?);
        }
        Ok(ready)
    }

    async fn reopen_study(&mut self, study: &str) -> StoreResult<()> {
        sqlx::query(
            "UPDATE studies SET state = 'running', error = NULL, finished_at = NULL
             WHERE id = $1 AND state = 'failed'",
        )
        .bind(study)
        .execute(&mut *self.0)
        .await?;
        Ok(())
    }

    async fn simulation_job(&mut self, id: &str) -> StoreResult<Option<(i64, JobState)>> {
        super::simulations::simulation_job(self.0, id).await
    }

    async fn insert_free_job(
        &mut self,
        kind: JobKind,
        key: &str,
        spec: &str,
        max_attempts: u32,
        now: i64,
    ) -> StoreResult<i64> {
        super::simulations::insert_free_job(self.0, kind, key, spec, max_attempts, now).await
    }

    async fn put_simulation(
        &mut self,
        id: &str,
        request: &str,
        job: i64,
        now: i64,
    ) -> StoreResult<()> {
        super::simulations::put_simulation(self.0, id, request, job, now).await
    }

    async fn artifact_size(&mut self, hash: &ArtifactHash) -> StoreResult<Option<u64>> {
        super::simulations::artifact_size(self.0, hash).await
    }

    async fn insert_dataset(&mut self, info: &DatasetInfo, now: i64) -> StoreResult<bool> {
        super::artifacts::insert_dataset(self.0, info, now).await
    }
}
