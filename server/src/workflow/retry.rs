//! Retrying a failed study: what did not complete runs again, what completed is kept.
//!
//! A study fails when one of its jobs dies: its attempts used up by failures, or a failure a
//! retry could not fix with the worker build of the time. Once the cause is dealt with (a
//! fixed worker, a machine repaired), the user should not have to resubmit and recompute the
//! whole study. Retrying revives every job of the study that is dead or was cancelled by the
//! failure, each with the study's attempt budget again on top of the attempts it used (attempt
//! numbers stay unique, so a late report of an old lease is still refused), makes those whose
//! inputs are all complete available and leaves the rest pending, and sets the study running.
//! Completed results, the gate decision and stored artifacts are kept.
//!
//! Refused (409) when the study is not failed, when nothing is left to run, or when a job it
//! needs belongs to another study and is dead too (retry that study first), or when a shared
//! auxiliary fit of the study is being refitted by another study's live job.

use opesel_protocol::studies::StudyState;
use opesel_protocol::StudyId;

use super::creation::make_available;
use super::model::{Rules, SpecCache};
use super::Tx;
use crate::planner::PlannedJobRef;
use crate::store::codec::study_state_str;
use crate::store::{StoreError, StoreResult};

/// Retries a failed study; `None` when there is no such study, else the number of jobs that
/// run again.
pub async fn retry_study<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    id: StudyId,
    now: i64,
) -> StoreResult<Option<u64>> {
    let sid = id.to_string();
    let Some(head) = tx.study_head(&sid).await? else {
        return Ok(None);
    };
    if head.state != StudyState::Failed {
        return Err(StoreError::Conflict(format!(
            "study {id} is {}: only a failed study can be retried",
            study_state_str(head.state)
        )));
    }
    let foreign = tx.dead_foreign_dependencies(&sid).await?;
    if let Some((job, study)) = foreign.first() {
        return Err(StoreError::Conflict(match study {
            Some(s) => format!(
                "study {id} needs job {job} of study {s}, which is dead too: retry study {s} first"
            ),
            None => format!("study {id} needs job {job}, which is dead and belongs to no study"),
        }));
    }
    if let Some(job) = tx.aux_refitted_elsewhere(&sid).await?.first() {
        return Err(StoreError::Conflict(format!(
            "the shared fit job {job} of study {id} is being refitted by another study: retry \
             once that fit has finished"
        )));
    }
    let mut cache = SpecCache::default();
    let spec = cache.get(tx, &sid).await?;
    let budget = spec
        .max_attempts
        .unwrap_or(rules.default_max_attempts)
        .max(1);
    let revived = tx.revive_study_jobs(&sid, budget, now).await?;
    if revived == 0 {
        return Err(StoreError::Conflict(format!(
            "study {id} has no dead or cancelled job to run again"
        )));
    }
    tx.reopen_study(&sid).await?;
    for job in tx.ready_pending_jobs(&sid).await? {
        let r = PlannedJobRef {
            key: &job.key,
            kind: job.kind,
            candidate: job.candidate,
        };
        make_available(tx, &mut cache, &sid, job.id, r, now).await?;
    }
    Ok(Some(revived))
}
