//! What a dead job takes down, cancellation, and the end of a study that did not complete.
//!
//! A dead job's pending dependents (transitively) can never run: they are cancelled, and every
//! study that needed one of them fails. Ending a study cancels its unfinished jobs, except
//! shared auxiliary fits that a live job of another study still waits for.

use std::collections::BTreeSet;

use opesel_protocol::studies::StudyState;
use opesel_protocol::StudyId;

use super::model::JobRow;
use super::Tx;
use crate::store::StoreResult;

/// A job died: cancel its pending dependents, transitively, and fail every study concerned.
pub async fn job_died<T: Tx>(tx: &mut T, job: &JobRow, message: &str, now: i64) -> StoreResult<()> {
    let mut studies: BTreeSet<String> = job.study_id.iter().cloned().collect();
    let mut queue = vec![job.id];
    while let Some(id) = queue.pop() {
        let reason = format!("dependency {id} is dead");
        for (dependent, study) in tx.cancel_pending_dependents(id, &reason, now).await? {
            queue.push(dependent);
            studies.extend(study);
        }
    }
    let reason = format!("job {} ({}) is dead: {message}", job.id, job.kind);
    for s in studies {
        end_study(tx, &s, StudyState::Failed, Some(&reason), now).await?;
    }
    Ok(())
}

/// Ends a running study that did not complete (failed or cancelled): its unfinished jobs are
/// cancelled (their holders learn it from their next heartbeat). A study that is not running
/// is left as it is.
pub async fn end_study<T: Tx>(
    tx: &mut T,
    study: &str,
    final_state: StudyState,
    error: Option<&str>,
    now: i64,
) -> StoreResult<()> {
    let Some(head) = tx.study_head(study).await? else {
        return Ok(());
    };
    if head.state != StudyState::Running {
        return Ok(());
    }
    tx.cancel_study_jobs(study, error.unwrap_or("study cancelled"), now)
        .await?;
    tx.end_study(study, final_state, None, error, now).await
}

/// Cancels a study; false when there is no such study. Cancelling a finished study changes
/// nothing.
pub async fn cancel_study<T: Tx>(tx: &mut T, id: StudyId, now: i64) -> StoreResult<bool> {
    let sid = id.to_string();
    if !tx.study_exists(&sid).await? {
        return Ok(false);
    }
    end_study(tx, &sid, StudyState::Cancelled, None, now).await?;
    Ok(true)
}
