//! A study planned in steps, so that a study of thousands of jobs never holds the single
//! writer for long.
//!
//! Creating a study is one write of the study and its candidates, then steps of at most
//! [`PLAN_STEP`] each ([`workflow::creation::plan_step`]), each a write request of its own:
//! heartbeats, claims and completions queued meanwhile commit between two steps. The next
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

/// The longest one planning step holds the writer (it plans at least one job).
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
        let planned = Arc::new(Planned::of(spec.clone())?);
        let id = self
            .write(Atomicity::Savepoint, move |conn, _| {
                Box::pin(async move {
                    let id =
                        workflow::creation::begin_study(&mut SqliteTx(conn), spec, now).await?;
                    set_plan_next(conn, &id.to_string(), Some(0)).await?;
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
            let more = self
                .write(Atomicity::Savepoint, move |conn, ctx| {
                    Box::pin(async move {
                        let Some(at) = plan_next(conn, &s).await? else {
                            return Ok(false);
                        };
                        let deadline = step.map(|d| Instant::now() + d);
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
                        set_plan_next(conn, &s, next).await?;
                        Ok(next.is_some())
                    })
                })
                .await?;
            if !more {
                return Ok(());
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
