//! Completion: a worker's result checked against its job and lease, recorded with its domain
//! effects (scores, policies, auxiliary models, true values), its dependents promoted, then
//! whatever the study owes after it: the two-stage gate once stage 1 is done, the study's end
//! once nothing is left.
//!
//! Idempotent: re-posting the same completion (same lease, key, result and artifacts) returns
//! the first response and writes nothing; the same key with another body is a conflict; a
//! completion by any other lease is fenced.

use std::collections::BTreeSet;

use opesel_protocol::jobs::{CompleteRequest, CompleteResponse, JobResult, JobSpec, JobState};
use opesel_protocol::studies::Estimator;
use opesel_protocol::{ArtifactHash, JobId};

use super::gate::{finish_if_done, run_gate};
use super::leases::{check_seconds, fence_error, holds_lease};
use super::model::{AttemptEnd, Effects, JobRow, NewResult, Rules, SpecCache, StoredResult};
use super::Tx;
use crate::planner::PlannedJobRef;
use crate::store::codec::{from_json, to_json};
use crate::store::{StoreError, StoreResult};

/// Records a completion. Returns the response and whether it was recorded now (false for the
/// replay of an identical earlier completion).
pub async fn complete<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job_id: JobId,
    req: &CompleteRequest,
    now: i64,
) -> StoreResult<(CompleteResponse, bool)> {
    let (job, prior) = tx
        .job_with_result(job_id.0)
        .await?
        .ok_or_else(|| StoreError::NotFound {
            what: "job",
            id: job_id.to_string(),
        })?;
    if let Some(prior) = prior {
        return replay(&job, &prior, req).map(|r| (r, false));
    }
    if !holds_lease(&job, req.attempt, &req.lease_token) {
        return Err(fence_error(&job, req.attempt, &req.lease_token));
    }
    check_request(tx, &job, req).await?;

    let token = req.lease_token.to_string();
    if !tx.set_completed(job.id, req.attempt, &token, now).await? {
        return Err(fence_error(&job, req.attempt, &req.lease_token));
    }
    let end = AttemptEnd {
        outcome: "completed",
        error: None,
        retryable: None,
        cpu_seconds: Some(req.cpu_seconds),
        wall_seconds: Some(req.wall_seconds),
    };
    tx.record_attempt(&job, end, now).await?;
    // The result row first (dependents' specs read it, e.g. wdr_fqe needs fqe's Q̂); a job has
    // at most one.
    let (result, artifacts) = (to_json(&req.result)?, to_json(&req.artifacts)?);
    let row = NewResult {
        job_id: job.id,
        attempt: req.attempt,
        lease_token: &token,
        idempotency_key: &req.idempotency_key,
        result: &result,
        artifacts: &artifacts,
        cpu_seconds: req.cpu_seconds,
        wall_seconds: req.wall_seconds,
    };
    tx.insert_result(row, now).await?;

    let promoted = apply_result(tx, rules, fx, &job, &req.result, now).await?;
    let response = CompleteResponse {
        job_id,
        attempt: req.attempt,
        state: JobState::Completed,
        promoted,
    };
    tx.set_result_response(job.id, &to_json(&response)?).await?;
    Ok((response, true))
}

/// A completion posted again for a job that has its result.
fn replay(
    job: &JobRow,
    prior: &StoredResult,
    req: &CompleteRequest,
) -> StoreResult<CompleteResponse> {
    let same_lease =
        prior.attempt == req.attempt && prior.lease_token == req.lease_token.to_string();
    if same_lease && prior.idempotency_key == req.idempotency_key {
        // A replay must repeat the request, not only its key: the same key with another
        // result is a client bug that the first response would hide.
        let same_body =
            prior.result == to_json(&req.result)? && prior.artifacts == to_json(&req.artifacts)?;
        if !same_body {
            return Err(StoreError::Conflict(format!(
                "job {} was already completed with this idempotency key and another result \
                 or artifacts",
                job.id
            )));
        }
        return from_json("stored completion", &prior.response);
    }
    if same_lease {
        return Err(StoreError::Conflict(format!(
            "job {} was already completed by this lease with another idempotency key",
            job.id
        )));
    }
    Err(fence_error(job, req.attempt, &req.lease_token))
}

/// The request's own rules and the artifacts it names.
async fn check_request<T: Tx>(tx: &mut T, job: &JobRow, req: &CompleteRequest) -> StoreResult<()> {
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
        require_artifact(tx, &format!("artifacts[{i}]"), h).await?;
    }
    Ok(())
}

/// Records what a completed job produced, promotes its dependents, runs the gate when stage 1
/// is done, and finishes the study when nothing is left. Returns how many jobs became
/// available.
async fn apply_result<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job: &JobRow,
    result: &JobResult,
    now: i64,
) -> StoreResult<u32> {
    record_result(tx, job, result, now).await?;
    let mut cache = SpecCache::default();
    let mut promoted = promote_dependents(tx, &mut cache, job.id, now).await?;
    let Some(study) = &job.study_id else {
        return Ok(promoted);
    };
    // One look at the study decides whether the gate or the study's completion is due; the
    // common completion (more work left) costs this single read.
    let due = tx.study_progress(study).await?.follow_up(job.stage);
    if due.gate {
        promoted += run_gate(tx, rules, fx, &mut cache, study, now).await?;
    }
    if due.finish {
        finish_if_done(tx, &mut cache, study, now).await?;
    }
    Ok(promoted)
}

/// Makes available every pending dependent of `job_id` whose dependencies are now all
/// complete (this transaction's completion counted).
async fn promote_dependents<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    job_id: i64,
    now: i64,
) -> StoreResult<u32> {
    let mut n = 0;
    for r in tx.ready_dependents(job_id).await? {
        let Some(study) = r.study_id.as_deref() else {
            continue;
        };
        let job = PlannedJobRef {
            key: &r.key,
            kind: r.kind,
            candidate: r.candidate,
        };
        super::creation::make_available(tx, cache, study, r.id, job, now).await?;
        n += 1;
    }
    Ok(n)
}

fn spec_of<T>(job: &JobRow, pick: impl Fn(JobSpec) -> Option<T>) -> StoreResult<T> {
    let s = job
        .spec
        .as_deref()
        .ok_or_else(|| StoreError::Corrupt(format!("job {} has no spec", job.id)))?;
    pick(from_json("job spec", s)?)
        .ok_or_else(|| StoreError::Corrupt(format!("job {} spec kind", job.id)))
}

fn finite(field: &str, x: f64) -> StoreResult<()> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(StoreError::invalid(field, "must be a finite number"))
    }
}

/// Checks that a result covers exactly the spec's candidates.
fn same_candidates(field: &str, got: &[u32], want: &[u32]) -> StoreResult<()> {
    let g: BTreeSet<u32> = got.iter().copied().collect();
    let w: BTreeSet<u32> = want.iter().copied().collect();
    if g.len() != got.len() || g != w {
        return Err(StoreError::invalid(
            field,
            format!(
                "must list each of the job's {} candidates exactly once",
                want.len()
            ),
        ));
    }
    Ok(())
}

async fn require_artifact<T: Tx>(tx: &mut T, field: &str, h: &ArtifactHash) -> StoreResult<()> {
    if tx.artifact_exists(h).await? {
        Ok(())
    } else {
        Err(StoreError::invalid(
            field,
            format!("artifact {h} was not uploaded"),
        ))
    }
}

/// The domain effects of a result, after checking it against the job's spec.
async fn record_result<T: Tx>(
    tx: &mut T,
    job: &JobRow,
    result: &JobResult,
    now: i64,
) -> StoreResult<()> {
    let study = job.study_id.clone().unwrap_or_default();
    let cand = || {
        job.candidate
            .ok_or_else(|| StoreError::Corrupt(format!("job {} has no candidate", job.id)))
    };
    match result {
        JobResult::GenerateDataset { dataset } => {
            require_artifact(tx, "result.dataset", dataset).await?;
        }
        JobResult::TrainCandidates { policies } => {
            let want = spec_of(job, |s| match s {
                JobSpec::TrainCandidates(t) => Some(t.candidates),
                _ => None,
            })?;
            let got: Vec<u32> = policies.iter().map(|p| p.candidate).collect();
            same_candidates("result.policies", &got, &want)?;
            for (i, p) in policies.iter().enumerate() {
                require_artifact(tx, &format!("result.policies[{i}].policy"), &p.policy).await?;
                // The policy becomes visible to dependents' specs only with this completion.
                tx.set_candidate_policy(&study, p.candidate, &p.policy)
                    .await?;
            }
        }
        JobResult::FitBehavior { model } | JobResult::FitAmModels { model } => {
            require_artifact(tx, "result.model", model).await?;
            let key = job
                .dedup_key
                .as_deref()
                .ok_or_else(|| StoreError::Corrupt(format!("aux job {} without key", job.id)))?;
            let mut parts = key.splitn(3, '|');
            let aux = (
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
            );
            // The first fit of a (kind, dataset, settings) is kept for good.
            tx.put_aux_model(aux, model, job.id, now).await?;
        }
        JobResult::Wis { scores } => {
            let want = spec_of(job, |s| match s {
                JobSpec::Wis(w) => {
                    Some(w.candidates.iter().map(|c| c.candidate).collect::<Vec<_>>())
                }
                _ => None,
            })?;
            let got: Vec<u32> = scores.iter().map(|s| s.candidate).collect();
            same_candidates("result.scores", &got, &want)?;
            for (i, s) in scores.iter().enumerate() {
                finite(&format!("result.scores[{i}].score"), s.score)?;
            }
            for s in scores {
                tx.upsert_score(&study, s.candidate, Estimator::Wis, s.score, job.id)
                    .await?;
            }
        }
        JobResult::Am { score } => {
            finite("result.score", *score)?;
            tx.upsert_score(&study, cand()?, Estimator::Am, *score, job.id)
                .await?;
        }
        JobResult::Fqe { score, q_model } => {
            finite("result.score", *score)?;
            require_artifact(tx, "result.q_model", q_model).await?;
            tx.upsert_score(&study, cand()?, Estimator::Fqe, *score, job.id)
                .await?;
        }
        JobResult::WdrFqe { score } => {
            finite("result.score", *score)?;
            tx.upsert_score(&study, cand()?, Estimator::WdrFqe, *score, job.id)
                .await?;
        }
        JobResult::GroundTruth { values } => {
            let want = spec_of(job, |s| match s {
                JobSpec::GroundTruth(g) => {
                    Some(g.candidates.iter().map(|c| c.candidate).collect::<Vec<_>>())
                }
                _ => None,
            })?;
            let got: Vec<u32> = values.iter().map(|s| s.candidate).collect();
            same_candidates("result.values", &got, &want)?;
            for (i, v) in values.iter().enumerate() {
                finite(&format!("result.values[{i}].score"), v.score)?;
            }
            for v in values {
                tx.set_true_value(&study, v.candidate, v.score).await?;
            }
        }
    }
    Ok(())
}
