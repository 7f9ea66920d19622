//! Completion: a worker's result checked against its job and lease, recorded with its domain
//! effects (scores, policies, auxiliary models, true values), its dependents promoted, then
//! whatever the study owes after it: the two-stage gate once stage 1 is done, the study's end
//! once nothing is left.
//!
//! Idempotent: re-posting the same completion (same lease, key, result and artifacts) returns
//! the first response and writes nothing; the same key with another body is a conflict; a
//! completion by any other lease is fenced.

use std::collections::BTreeSet;

use opesel_protocol::jobs::{
    CompleteRequest, CompleteResponse, JobResult, JobSpec, JobState, UndefinedEstimate,
};
use opesel_protocol::studies::Estimator;
use opesel_protocol::uncertainty::ScoreUncertainty;
use opesel_protocol::{ArtifactHash, JobId};

use super::gate::{finish_if_done, run_gate};
use super::leases::{check_seconds, fence_error, holds_lease};
use super::model::{
    Effects, JobRow, NewResult, PlainScore, ReadyJob, Recorded, Rules, SpecCache, StoredResult,
    StudyProgress,
};
use super::Tx;
use crate::planner::PlannedJobRef;
use crate::store::codec::{from_json, to_json};
use crate::store::{StoreError, StoreResult};

/// Records a completion. Returns the response and whether it was recorded now (false for the
/// replay of an identical earlier completion).
///
/// A score completion that passes the request's own checks is first tried in one step
/// ([`Tx::record_score_completion`]), which writes only when the database agrees too; the
/// study's follow-up is then decided here as for any completion. Anything else, and every
/// completion that will be refused or replayed, takes the general path.
pub async fn complete<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job_id: JobId,
    req: &CompleteRequest,
    now: i64,
) -> StoreResult<(CompleteResponse, bool)> {
    if rules.one_step_scores {
        if let Some(done) = complete_score(tx, rules, fx, job_id, req, now).await? {
            return Ok((done, true));
        }
    }
    complete_general(tx, rules, fx, job_id, req, now).await
}

/// A plain score completion in one step, or `None` when it is not one (nothing written).
async fn complete_score<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    job_id: JobId,
    req: &CompleteRequest,
    now: i64,
) -> StoreResult<Option<CompleteResponse>> {
    let Some(single) = single_score(&req.result) else {
        return Ok(None);
    };
    // An undefined estimate (or a result with neither or both) takes the general path.
    let (Some(score), None) = (single.score, single.undefined) else {
        return Ok(None);
    };
    let key_len = req.idempotency_key.chars().count();
    if !(1..=128).contains(&key_len)
        || check_seconds("cpu_seconds", req.cpu_seconds).is_err()
        || check_seconds("wall_seconds", req.wall_seconds).is_err()
        || !score.is_finite()
        || check_uncertainty("result.uncertainty", single.uncertainty).is_err()
    {
        return Ok(None);
    }
    let mut artifacts: Vec<&str> = req.artifacts.iter().map(|h| h.as_str()).collect();
    artifacts.extend(single.model.map(|h| h.as_str()));
    artifacts.sort_unstable();
    artifacts.dedup();
    let plain = PlainScore {
        kind: req.result.kind(),
        estimator: single.estimator,
        score,
        uncertainty: single.uncertainty.map(to_json).transpose()?,
        artifacts,
    };
    let token = req.lease_token.to_string();
    let (result, listed) = (to_json(&req.result)?, to_json(&req.artifacts)?);
    let row = NewResult {
        job_id: job_id.0,
        attempt: req.attempt,
        lease_token: &token,
        idempotency_key: &req.idempotency_key,
        result: &result,
        artifacts: &listed,
        cpu_seconds: req.cpu_seconds,
        wall_seconds: req.wall_seconds,
    };
    let mut response = CompleteResponse {
        job_id,
        attempt: req.attempt,
        state: JobState::Completed,
        promoted: 0,
    };
    let Some((at, ready, progress)) = tx
        .record_score_completion(row, plain, &to_json(&response)?, now)
        .await?
    else {
        return Ok(None);
    };
    response.promoted = follow_up(tx, rules, fx, &at, ready, progress, now).await?;
    if response.promoted > 0 {
        tx.set_result_response(job_id.0, &to_json(&response)?)
            .await?;
    }
    Ok(Some(response))
}

/// The general completion path: replays, refusals, and every completion with more to record
/// than a score.
async fn complete_general<T: Tx>(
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

    // The result row with the transition (dependents' specs read it, e.g. wdr_fqe needs
    // fqe's Q̂); a job has at most one.
    let token = req.lease_token.to_string();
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
    if !tx.record_completion(row, now).await? {
        return Err(fence_error(&job, req.attempt, &req.lease_token));
    }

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
    // One read gives the dependents now ready and the study's progress: the common
    // completion (nothing to promote, more work left) costs this single look.
    let (ready, progress) = tx.after_completion(job.id).await?;
    let at = Recorded {
        stage: job.stage,
        study_id: job.study_id.clone(),
    };
    follow_up(tx, rules, fx, &at, ready, progress, now).await
}

/// What every recorded completion owes, on either path: its ready dependents promoted, the
/// gate once the last stage-1 job completed, the study's end once nothing is left. Returns how
/// many jobs became available.
async fn follow_up<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    at: &Recorded,
    ready: Vec<ReadyJob>,
    progress: Option<StudyProgress>,
    now: i64,
) -> StoreResult<u32> {
    let mut cache = SpecCache::default();
    let mut promoted = promote(tx, &mut cache, ready, now).await?;
    let (Some(study), Some(progress)) = (&at.study_id, progress) else {
        return Ok(promoted);
    };
    let due = progress.follow_up(at.stage);
    if due.gate {
        promoted += run_gate(tx, rules, fx, &mut cache, study, now).await?;
    }
    if due.finish {
        finish_if_done(tx, &mut cache, study, now).await?;
    }
    Ok(promoted)
}

/// Makes available the dependents whose dependencies are now all complete (this
/// transaction's completion counted).
async fn promote<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    ready: Vec<ReadyJob>,
    now: i64,
) -> StoreResult<u32> {
    let mut n = 0;
    for r in ready {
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

/// A result that scores one candidate (AM, FQE, WDR-FQE), as both completion paths read it.
struct SingleScore<'a> {
    estimator: Estimator,
    score: Option<f64>,
    /// Why there is no score, for an undefined estimate.
    undefined: Option<&'a UndefinedEstimate>,
    /// The model the result names (FQE's Q̂).
    model: Option<&'a ArtifactHash>,
    uncertainty: Option<&'a ScoreUncertainty>,
}

fn single_score(result: &JobResult) -> Option<SingleScore<'_>> {
    let (estimator, score, model, uncertainty, undefined) = match result {
        JobResult::Am {
            score,
            uncertainty,
            undefined,
        } => (Estimator::Am, *score, None, uncertainty, undefined),
        JobResult::Fqe {
            score,
            q_model,
            uncertainty,
            undefined,
        } => (
            Estimator::Fqe,
            *score,
            Some(q_model),
            uncertainty,
            undefined,
        ),
        JobResult::WdrFqe {
            score,
            uncertainty,
            undefined,
        } => (Estimator::WdrFqe, *score, None, uncertainty, undefined),
        _ => return None,
    };
    Some(SingleScore {
        estimator,
        score,
        undefined: undefined.as_ref(),
        model,
        uncertainty: uncertainty.as_ref(),
    })
}

/// Checks an undefined estimate's reason (`field` names it).
fn check_reason(field: &str, u: &UndefinedEstimate) -> StoreResult<()> {
    let n = u.reason.chars().count();
    if n == 0 || n > UndefinedEstimate::MAX_REASON_CHARS {
        return Err(StoreError::invalid(
            field,
            format!(
                "must say in 1 to {} characters why the estimate is undefined",
                UndefinedEstimate::MAX_REASON_CHARS
            ),
        ));
    }
    Ok(())
}

/// Checks a score's uncertainty (finite numbers, an ordered interval), naming the field under
/// `field` (e.g. `result.scores[3].uncertainty`).
fn check_uncertainty(field: &str, u: Option<&ScoreUncertainty>) -> StoreResult<()> {
    match u.map(|u| u.validate(None)) {
        Some(Err(e)) => Err(StoreError::invalid(
            format!("{field}.{}", e.field),
            e.message,
        )),
        _ => Ok(()),
    }
}

/// Records a score with its uncertainty.
async fn score<T: Tx>(
    tx: &mut T,
    study: &str,
    candidate: u32,
    estimator: Estimator,
    score: f64,
    uncertainty: Option<&ScoreUncertainty>,
    job: i64,
) -> StoreResult<()> {
    let u = uncertainty.map(to_json).transpose()?;
    tx.upsert_score(study, candidate, estimator, score, u.as_deref(), job)
        .await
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
        JobResult::GenerateDataset { dataset, summary } => {
            super::simulation::record_dataset(tx, job, dataset, summary.as_ref(), now).await?;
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
        JobResult::Wis { scores, undefined } => {
            let want = spec_of(job, |s| match s {
                JobSpec::Wis(w) => {
                    Some(w.candidates.iter().map(|c| c.candidate).collect::<Vec<_>>())
                }
                _ => None,
            })?;
            // Each candidate is scored or undefined, exactly once between the two lists.
            let got: Vec<u32> = scores
                .iter()
                .map(|s| s.candidate)
                .chain(undefined.iter().map(|u| u.candidate))
                .collect();
            let field = if undefined.is_empty() {
                "result.scores"
            } else {
                "result.scores and result.undefined"
            };
            same_candidates(field, &got, &want)?;
            for (i, u) in undefined.iter().enumerate() {
                check_reason(
                    &format!("result.undefined[{i}].undefined.reason"),
                    &u.undefined,
                )?;
            }
            for (i, s) in scores.iter().enumerate() {
                finite(&format!("result.scores[{i}].score"), s.score)?;
                check_uncertainty(
                    &format!("result.scores[{i}].uncertainty"),
                    s.uncertainty.as_ref(),
                )?;
            }
            for s in scores {
                let u = s.uncertainty.as_ref();
                score(tx, &study, s.candidate, Estimator::Wis, s.score, u, job.id).await?;
            }
            for u in undefined {
                let reason = &u.undefined.reason;
                tx.upsert_undefined(&study, u.candidate, Estimator::Wis, reason, job.id)
                    .await?;
            }
        }
        JobResult::Am { .. } | JobResult::Fqe { .. } | JobResult::WdrFqe { .. } => {
            if let Some(single) = single_score(result) {
                match (single.score, single.undefined) {
                    (Some(x), None) => finite("result.score", x)?,
                    (None, Some(u)) => {
                        check_reason("result.undefined.reason", u)?;
                        if single.uncertainty.is_some() {
                            return Err(StoreError::invalid(
                                "result.uncertainty",
                                "must be absent when the estimate is undefined",
                            ));
                        }
                    }
                    (Some(_), Some(_)) => {
                        return Err(StoreError::invalid(
                            "result.undefined",
                            "must be absent when result.score is given",
                        ))
                    }
                    (None, None) => {
                        return Err(StoreError::invalid(
                            "result.score",
                            "is required unless result.undefined says why there is none",
                        ))
                    }
                }
                check_uncertainty("result.uncertainty", single.uncertainty)?;
                if let Some(model) = single.model {
                    require_artifact(tx, "result.q_model", model).await?;
                }
                let (e, u) = (single.estimator, single.uncertainty);
                match (single.score, single.undefined) {
                    (Some(x), _) => score(tx, &study, cand()?, e, x, u, job.id).await?,
                    (None, Some(undefined)) => {
                        let reason = &undefined.reason;
                        tx.upsert_undefined(&study, cand()?, e, reason, job.id)
                            .await?
                    }
                    (None, None) => {}
                }
            }
        }
        JobResult::FqeRefit { replicate, score } => {
            // The result row is the record: the study's choice and report read the refits
            // of a candidate together once they are all in.
            let want = spec_of(job, |s| match s {
                JobSpec::FqeRefit(r) => Some(r.replicate),
                _ => None,
            })?;
            if *replicate != want {
                return Err(StoreError::invalid(
                    "result.replicate",
                    format!("must be the job's replicate {want}"),
                ));
            }
            finite("result.score", *score)?;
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
