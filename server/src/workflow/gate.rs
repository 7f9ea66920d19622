//! The two-stage gate and the study's final choice.
//!
//! Once every stage-1 job completed, the gate ranks the candidates by their stage-1 score and
//! keeps the top α (ties by candidate order, see [`planner::gate`]); only the kept candidates
//! get stage-2 jobs, and the jobs not planned are counted; with intervals the study's gate rule
//! may keep more (overlap). Once nothing is left to run, the study chooses among the kept
//! candidates by its selection rule (best score, best lower bound, P(best)); with FQE refits,
//! FQE's intervals and paired replicates are the refits'.

use std::collections::BTreeMap;

use opesel_protocol::jobs::JobKind;
use opesel_protocol::studies::{ChosenPolicy, Estimator, GateDecision, StudySpec, StudyState};
use opesel_protocol::uncertainty::{ScoreUncertainty, SelectionRule};

use super::creation::insert_planned;
use super::model::{Effects, Rules, SpecCache};
use super::Tx;
use crate::planner;
use crate::store::codec::{from_json, refit_score, to_json};
use crate::store::{StoreError, StoreResult};

/// Every `(candidate, score, uncertainty)` of one estimator in the study.
async fn decoded_scores<T: Tx>(
    tx: &mut T,
    study: &str,
    est: opesel_protocol::studies::Estimator,
) -> StoreResult<Vec<(u32, f64, Option<ScoreUncertainty>)>> {
    let mut out = Vec::new();
    for (c, score, u) in tx.scores(study, est).await? {
        let u = u
            .as_deref()
            .map(|u| from_json("score uncertainty", u))
            .transpose()?;
        out.push((c, score, u));
    }
    Ok(out)
}

/// FQE's refit interval of every candidate whose refits are all recorded.
pub async fn refit_intervals<T: Tx>(
    tx: &mut T,
    spec: &StudySpec,
    study: &str,
) -> StoreResult<BTreeMap<u32, ScoreUncertainty>> {
    let mut refits = Vec::new();
    for (c, result) in tx.results_of_kind(study, JobKind::FqeRefit).await? {
        refits.push(refit_score(c, &result)?);
    }
    Ok(planner::refit_intervals(spec, &refits))
}

/// Runs the gate (the caller checked, in this transaction, that the study is running,
/// undecided and its stage 1 complete). Returns how many stage-2 jobs became available.
pub async fn run_gate<T: Tx>(
    tx: &mut T,
    rules: &Rules,
    fx: &mut Effects,
    cache: &mut SpecCache,
    study: &str,
    now: i64,
) -> StoreResult<u32> {
    let spec = cache.get(tx, study).await?;
    let plan = planner::plan(&spec).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let k = plan.candidates.len();
    let est = planner::stage1_estimator(spec.selection.stage1);
    let mut scores = vec![None; k];
    let mut intervals = vec![None; k];
    for (c, score, u) in decoded_scores(tx, study, est).await? {
        if let Some(slot) = scores.get_mut(c as usize) {
            *slot = Some(score);
            intervals[c as usize] = u.map(|u| (u.lower, u.upper));
        }
    }
    let mut undefined = Vec::new();
    for (c, _) in tx.undefined_scores(study, est).await? {
        if (c as usize) < k && scores[c as usize].is_none() {
            undefined.push(c);
        }
    }
    if scores.iter().filter(|s| s.is_some()).count() + undefined.len() != k {
        return Err(StoreError::Corrupt(
            "stage 1 finished without scoring every candidate".into(),
        ));
    }
    // The gate ranks the candidates whose stage-1 estimate is defined (fewer than α: all of
    // them); an undefined one is neither kept nor pruned.
    let defined: Vec<u32> = (0..k as u32)
        .filter(|&c| scores[c as usize].is_some())
        .collect();
    let defined_scores: Vec<f64> = defined.iter().filter_map(|&c| scores[c as usize]).collect();
    let defined_intervals: Vec<Option<(f64, f64)>> =
        defined.iter().map(|&c| intervals[c as usize]).collect();
    let sel = &spec.selection;
    let mut outcome = planner::gate_by(
        sel.gate_rule,
        &defined_scores,
        &defined_intervals,
        sel.alpha,
        spec.uncertainty.level,
    );
    if !undefined.is_empty() {
        outcome.reason.push_str(&format!(
            "; {} candidates left out: their stage-1 estimate is undefined",
            undefined.len()
        ));
    }
    let to_candidates =
        |v: Vec<u32>| -> Vec<u32> { v.into_iter().map(|i| defined[i as usize]).collect() };
    let (kept, pruned) = (to_candidates(outcome.kept), to_candidates(outcome.pruned));
    tx.set_kept(study, &kept).await?;
    let max_attempts = match spec.max_attempts {
        Some(m) => m,
        None => tx
            .study_max_attempts(study)
            .await?
            .unwrap_or(rules.default_max_attempts),
    };
    let mut promoted = 0;
    for job in planner::stage2_jobs(&spec, &plan.candidates, &kept) {
        if insert_planned(tx, cache, study, &job, None, max_attempts, now).await? {
            promoted += 1;
        }
    }
    // Jobs not planned: each pruned candidate's stage-2 kinds an extra estimator did not
    // plan anyway, and its refits (only the gate plans refits, for kept candidates).
    for &p in &pruned {
        for kind in planner::stage2_kinds(spec.selection.stage2) {
            let key = format!("{}:{p}", kind.as_str());
            if tx.job_id_by_key(study, &key).await?.is_none() {
                fx.stage2_jobs_avoided += 1;
            }
        }
        fx.stage2_jobs_avoided += u64::from(spec.uncertainty.fqe_refits);
    }
    let with_intervals = undefined.is_empty() && intervals.iter().all(Option::is_some);
    let bound = |f: fn((f64, f64)) -> f64| -> Vec<f64> {
        if with_intervals {
            intervals.iter().flatten().map(|&i| f(i)).collect()
        } else {
            Vec::new()
        }
    };
    let decision = GateDecision {
        stage1: spec.selection.stage1,
        alpha: spec.selection.alpha,
        kept,
        pruned,
        scores,
        decided_at: now,
        rule: spec.selection.gate_rule,
        lower: bound(|i| i.0),
        upper: bound(|i| i.1),
        threshold: outcome.threshold,
        reason: Some(outcome.reason),
        undefined,
    };
    tx.record_gate(study, &to_json(&decision)?).await?;
    Ok(promoted)
}

/// Finishes the study if it is running, gated and has nothing left to run: completed with the
/// kept candidate of the best stage-2 score, or failed when no kept candidate has one.
pub async fn finish_if_done<T: Tx>(
    tx: &mut T,
    cache: &mut SpecCache,
    study: &str,
    now: i64,
) -> StoreResult<()> {
    let Some(head) = tx.study_head(study).await? else {
        return Ok(());
    };
    let Some(gate) = head.gate else {
        return Ok(());
    };
    if head.state != StudyState::Running || tx.study_unfinished(study).await? {
        return Ok(());
    }
    let gate: GateDecision = from_json("gate", &gate)?;
    let spec = cache.get(tx, study).await?;
    let est = planner::stage2_estimator(spec.selection.stage2);
    let mut rows: Vec<_> = decoded_scores(tx, study, est)
        .await?
        .into_iter()
        .filter(|(c, _, _)| gate.kept.contains(c))
        .collect();
    // With refits, FQE's interval and paired replicates are the refits' (a kept candidate
    // whose refits are not all in keeps its initial-state bootstrap).
    let refits = spec.uncertainty.fqe_refits;
    let mut refitted = 0;
    if refits > 0 && est == Estimator::Fqe {
        let intervals = refit_intervals(tx, &spec, study).await?;
        for (c, _, u) in &mut rows {
            if let Some(r) = intervals.get(c) {
                *u = Some(r.clone());
                refitted += 1;
            }
        }
    }
    let entries: Vec<planner::Stage2Entry<'_>> = rows
        .iter()
        .map(|(c, score, u)| planner::Stage2Entry {
            candidate: *c,
            score: *score,
            interval: u.as_ref().map(|u| (u.lower, u.upper)),
            replicates: u.as_ref().map_or(&[][..], |u| &u.replicates[..]),
        })
        .collect();
    // Kept candidates whose stage-2 estimate is undefined are not chosen among.
    let undefined = tx
        .undefined_scores(study, est)
        .await?
        .into_iter()
        .filter(|(c, _)| gate.kept.contains(c))
        .count();
    let Some(mut choice) = planner::choose_by(spec.selection.rule, &entries) else {
        let error = if gate.kept.is_empty() && !gate.undefined.is_empty() {
            "every candidate's stage-1 estimate is undefined (see the report)".to_string()
        } else if undefined > 0 {
            format!(
                "no stage-2 score was recorded for any kept candidate ({undefined} undefined, \
                 see the report)"
            )
        } else {
            "no stage-2 score was recorded for any kept candidate".to_string()
        };
        return tx
            .end_study(study, StudyState::Failed, None, Some(&error), now)
            .await;
    };
    if undefined > 0 {
        choice.reason.push_str(&format!(
            "; {undefined} kept candidates left out: their stage-2 estimate is undefined"
        ));
    }
    if refitted > 0 && choice.rule != SelectionRule::Argmax {
        choice.reason.push_str(&format!(
            "; FQE intervals of {refitted} of them from {refits} refits on bootstrap resamples"
        ));
    }
    let (c, score) = (choice.candidate, choice.score);
    let (name, policy) = tx.candidate(study, c).await?;
    let chosen = ChosenPolicy {
        candidate: c,
        name,
        policy,
        stage2_score: score,
        rule: choice.rule,
        reason: Some(choice.reason),
    };
    tx.end_study(
        study,
        StudyState::Completed,
        Some(&to_json(&chosen)?),
        None,
        now,
    )
    .await
}
