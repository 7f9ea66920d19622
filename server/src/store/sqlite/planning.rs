//! A study planned in steps, so that a study of thousands of jobs never holds the single
//! writer for long.
//!
//! Creating a study is one write of the study and its candidates, then steps of at most
//! [`PLAN_STEP`] each ([`workflow::creation::plan_step`]), each a background write request of
//! its own: heartbeats, claims and completions queued meanwhile commit, in a batch without it,
//! before the next step runs. The next
//! position is kept in `studies.plan_next` by the same transaction as the step's work (NULL
//! once the study is fully planned), so a coordinator stopped mid-plan finishes the plan when
//! it opens the file again ([`SqliteStore::resume_planning`]).

use std::sync::Arc;
use std::time::{Duration, Instant};

use sqlx::{Row, SqliteConnection};

use opesel_protocol::studies::StudySpec;
use opesel_protocol::StudyId;

use super::tx::SqliteTx;
use super::writer::Atomicity;
use super::SqliteStore;
use crate::store::codec::from_json;
use crate::store::{StoreError, StoreResult};
use crate::workflow;
use crate::workflow::creation::Planned;

/// The longest one planning step holds the writer (it plans at least one job). A step is a
/// background write ([`SqliteStore::write_background`]): it runs alone, after the requests
/// queued before it, and commits without waiting for the fsync; the write that ends the plan
/// waits for it, which makes every step durable before the study's creation is answered.
pub(crate) const PLAN_STEP: Duration = Duration::from_millis(10);

/// Where a study's planning goes on from; `None` once it is fully planned.
async fn plan_next(conn: &mut SqliteConnection, study: &str) -> StoreResult<Option<u64>> {
    let row = sqlx::query("SELECT plan_next FROM studies WHERE id = ?1")
        .bind(study)
        .fetch_optional(&mut *conn)
        .await?;
    let next: Option<i64> = match row {
        Some(r) => r.try_get("plan_next")?,
        None => None,
    };
    Ok(next.map(|n| n as u64))
}

async fn set_plan_next(
    conn: &mut SqliteConnection,
    study: &str,
    next: Option<u64>,
) -> StoreResult<()> {
    sqlx::query("UPDATE studies SET plan_next = ?1 WHERE id = ?2")
        .bind(next.map(|n| n as i64))
        .bind(study)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// Whether the study is still being planned (its jobs are not all wired yet).
pub(super) async fn is_planning(conn: &mut SqliteConnection, study: &str) -> StoreResult<bool> {
    Ok(plan_next(conn, study).await?.is_some())
}

impl SqliteStore {
    /// Stores the study and its candidates (one write), then plans its jobs in steps.
    pub(super) async fn create_study_in_steps(
        &self,
        spec: StudySpec,
        now: i64,
    ) -> StoreResult<StudyId> {
        let planned = Arc::new(Planned::of(spec)?);
        let p = planned.clone();
        let id = self
            .write(Atomicity::Savepoint, move |conn, _| {
                Box::pin(async move {
                    let began = Instant::now();
                    let id = workflow::creation::begin_study(&mut SqliteTx(conn), &p, now).await?;
                    set_plan_next(conn, &id.to_string(), Some(0)).await?;
                    tracing::debug!(
                        study = %id, ms = began.elapsed().as_secs_f64() * 1e3,
                        "study begun"
                    );
                    Ok(id)
                })
            })
            .await?;
        self.finish_planning(&id.to_string(), planned, Some(PLAN_STEP), now)
            .await?;
        Ok(id)
    }

    /// Runs a study's remaining planning steps, each a write of its own of at most `step`
    /// (without a bound, the rest of the plan in one write).
    async fn finish_planning(
        &self,
        study: &str,
        planned: Arc<Planned>,
        step: Option<Duration>,
        now: i64,
    ) -> StoreResult<()> {
        loop {
            let s = study.to_owned();
            let planned = planned.clone();
            // Background work: requests queued meanwhile commit before the next step.
            let more = self
                .write_background(Atomicity::Savepoint, move |conn, ctx| {
                    Box::pin(async move {
                        let Some(at) = plan_next(conn, &s).await? else {
                            return Ok(false);
                        };
                        let began = Instant::now();
                        let deadline = step.map(|d| began + d);
                        let next = workflow::creation::plan_step(
                            &mut SqliteTx(conn),
                            &ctx.rules,
                            &s,
                            &planned,
                            at,
                            deadline,
                            now,
                        )
                        .await?;
                        // The step that completes the plan leaves the end position: the plan
                        // is whole, and the synced write below marks it so (making every step
                        // durable, as they commit without waiting for the fsync).
                        set_plan_next(conn, &s, Some(next.unwrap_or(planned.positions()))).await?;
                        tracing::debug!(
                            study = %s, from = at, to = ?next,
                            ms = began.elapsed().as_secs_f64() * 1e3,
                            "plan step"
                        );
                        Ok(next.is_some())
                    })
                })
                .await?;
            if !more {
                let s = study.to_owned();
                return self
                    .write(Atomicity::NothingOnError, move |conn, _| {
                        Box::pin(async move { set_plan_next(conn, &s, None).await })
                    })
                    .await;
            }
        }
    }

    /// Finishes planning every study a previous run left half planned (it stopped between
    /// two steps); returns how many there were.
    pub(super) async fn resume_planning_now(&self, now: i64) -> StoreResult<u64> {
        let rows = sqlx::query(
            "SELECT id, spec FROM studies WHERE plan_next IS NOT NULL ORDER BY created_at",
        )
        .fetch_all(&self.reader)
        .await?;
        for r in &rows {
            let id: String = r.try_get("id")?;
            let spec: StudySpec = from_json("study spec", &r.try_get::<String, _>("spec")?)?;
            tracing::info!(study = %id, "finishing the plan of a study left half planned");
            let planned = Planned::of(spec).map_err(|e| StoreError::Corrupt(e.to_string()))?;
            // Before the coordinator listens nothing waits for the writer: one write.
            self.finish_planning(&id, Arc::new(planned), None, now)
                .await?;
        }
        Ok(rows.len() as u64)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use sqlx::Row;

    use super::super::tx::LIVE_JOB_BY_DEDUP_KEY;
    use super::super::{SqliteStore, StoreSettings};
    use crate::config::Backoff;
    use crate::metrics::Metrics;

    /// Planning looks up the live job of each shared fit a planned job needs, by its sharing
    /// key: a query the partial index cannot serve scans every job of the database, once per
    /// planned job (the third 5,000-job study planned 5 times slower than the first).
    #[tokio::test]
    async fn the_live_job_of_a_sharing_key_is_found_by_its_index() {
        let dir = tempfile::tempdir().unwrap();
        let settings = StoreSettings {
            lease_ttl_ms: 60_000,
            heartbeat_interval_ms: 10_000,
            default_max_attempts: 3,
            max_lease_expiries: 10,
            backoff: Backoff::default(),
            retry_elsewhere_ms: 2_000,
            max_write_batch: 64,
            wal_size_limit_bytes: 1 << 20,
            max_db_pages: None,
            skip_quick_check: false,
            one_step_scores: true,
        };
        let s = SqliteStore::open(
            &dir.path().join("s.db"),
            settings,
            Arc::new(Metrics::default()),
        )
        .await
        .unwrap();
        let plan: Vec<String> = sqlx::query(&format!("EXPLAIN QUERY PLAN {LIVE_JOB_BY_DEDUP_KEY}"))
            .bind("fit_behavior:x")
            .fetch_all(&s.reader)
            .await
            .unwrap()
            .iter()
            .map(|r| r.get::<String, _>("detail"))
            .collect();
        assert!(
            plan.iter()
                .any(|d| d.contains("USING INDEX jobs_dedup_live")),
            "{plan:?}"
        );
        s.close().await;
    }
}
