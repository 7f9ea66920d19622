//! Maintenance writes (PostgreSQL): bounded storage (pruning the bulky data of old terminal
//! jobs), and the advisory locks that let one replica at a time run a maintenance pass.

use sqlx::{PgConnection, Row};

use crate::store::StoreResult;

/// The advisory lock of the reaper's passes (any constant no other user of the database
/// takes; "opes" then 1).
pub(super) const REAPER_LOCK: i64 = 0x6f70_6573_0000_0001;
/// The advisory lock of pruning passes.
pub(super) const PRUNE_LOCK: i64 = 0x6f70_6573_0000_0002;

/// Takes the advisory lock `key` until the end of this transaction, unless another session
/// holds it (then false, at once).
pub(super) async fn try_lock(conn: &mut PgConnection, key: i64) -> StoreResult<bool> {
    Ok(
        sqlx::query("SELECT pg_try_advisory_xact_lock($1) AS locked")
            .bind(key)
            .fetch_one(conn)
            .await?
            .try_get("locked")?,
    )
}

/// Most jobs pruned per write request (keeps write transactions short).
const PRUNE_BATCH: i64 = 1_000;

/// Prunes up to [`PRUNE_BATCH`] jobs (see [`crate::store::Store::prune_terminal`]); the flag
/// says whether more may be left.
pub(super) async fn prune_terminal_batch(
    conn: &mut PgConnection,
    finished_before: i64,
    now: i64,
) -> StoreResult<(u64, bool)> {
    // SERIALIZABLE, under PRUNE_LOCK. Terminal states never change again (no claim,
    // heartbeat or completion touches a completed, dead or cancelled job), a spec is only
    // read while a job is available or running, and a study that is not running plans no
    // more work, so nothing can need what is dropped here. `spec IS NOT NULL` makes each job
    // pruned once. The per-attempt error texts go with it; each job keeps its last error.
    const PRUNABLE: &str = "SELECT j.id FROM jobs j LEFT JOIN studies s ON s.id = j.study_id
         WHERE j.state IN ('completed', 'dead', 'cancelled') AND j.finished_at < $1
           AND j.spec IS NOT NULL AND (s.id IS NULL OR s.state != 'running')
         ORDER BY j.id LIMIT $2";
    sqlx::query(&format!(
        "UPDATE attempts SET error = NULL WHERE error IS NOT NULL AND job_id IN ({PRUNABLE})"
    ))
    .bind(finished_before)
    .bind(PRUNE_BATCH)
    .execute(&mut *conn)
    .await?;
    let n = sqlx::query(&format!(
        "UPDATE jobs SET spec = NULL, updated_at = $3 WHERE id IN ({PRUNABLE})"
    ))
    .bind(finished_before)
    .bind(PRUNE_BATCH)
    .bind(now)
    .execute(&mut *conn)
    .await?
    .rows_affected();
    Ok((n, n == PRUNE_BATCH as u64))
}
