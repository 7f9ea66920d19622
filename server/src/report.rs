//! The study report: a pure function of what the store recorded. Ranking metrics come from
//! `ope::metrics` so the service and the experiments compute Spearman and regret identically.

use std::collections::BTreeMap;

use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::{
    CandidateReport, ChosenPolicy, ComputeReport, Estimator, EstimatorMetrics, FqiCandidate,
    GateDecision, Softening, Stage, StudyReport, StudySpec, StudyState, UndefinedCandidate,
};
use opesel_protocol::uncertainty::{CandidateRanking, ScoreUncertainty};
use opesel_protocol::{ArtifactHash, StudyId};

use crate::planner;

/// One candidate as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateRow {
    /// Index.
    pub idx: u32,
    /// Label.
    pub name: String,
    /// FQI hyperparameters.
    pub hyper: Option<FqiCandidate>,
    /// Policy artifact.
    pub policy: Option<ArtifactHash>,
    /// Exact value.
    pub true_value: Option<f64>,
    /// Gate decision.
    pub kept: Option<bool>,
}

/// One job of the study with its cost.
#[derive(Debug, Clone, PartialEq)]
pub struct JobCost {
    /// Kind.
    pub kind: JobKind,
    /// Stage.
    pub stage: Stage,
    /// Candidate, for per-candidate jobs.
    pub candidate: Option<u32>,
    /// State.
    pub state: JobState,
    /// CPU-seconds of its result, when completed.
    pub cpu_seconds: Option<f64>,
}

/// Everything the report is computed from.
#[derive(Debug, Clone)]
pub struct ReportInputs {
    /// The study.
    pub study_id: StudyId,
    /// Its state.
    pub state: StudyState,
    /// Its spec.
    pub spec: StudySpec,
    /// Candidates in order.
    pub candidates: Vec<CandidateRow>,
    /// (candidate, estimator, score) for every recorded estimate.
    pub scores: Vec<(u32, Estimator, f64)>,
    /// (candidate, estimator, reason) for every estimate recorded as undefined.
    pub undefined: Vec<(u32, Estimator, String)>,
    /// (candidate, estimator, uncertainty) for every estimate recorded with one.
    pub uncertainty: Vec<(u32, Estimator, ScoreUncertainty)>,
    /// The gate decision.
    pub gate: Option<GateDecision>,
    /// The chosen policy.
    pub chosen: Option<ChosenPolicy>,
    /// Every job of the study.
    pub jobs: Vec<JobCost>,
    /// `(candidate, replicate, score)` of every completed FQE refit.
    pub refits: Vec<(u32, u32, f64)>,
    /// CPU-seconds reported by failed attempts.
    pub failed_attempt_cpu_seconds: f64,
}

const REGRET_AT: [usize; 3] = [1, 5, 10];

/// Builds the report.
pub fn build(inp: &ReportInputs) -> StudyReport {
    let k = inp.candidates.len();
    let mut by_est: BTreeMap<Estimator, Vec<Option<f64>>> = BTreeMap::new();
    for &(c, e, s) in &inp.scores {
        let v = by_est.entry(e).or_insert_with(|| vec![None; k]);
        if let Some(slot) = v.get_mut(c as usize) {
            *slot = Some(s);
        }
    }
    let complete = |v: &Vec<Option<f64>>| -> Option<Vec<f64>> { v.iter().copied().collect() };

    let mut ranks: BTreeMap<Estimator, Vec<u32>> = BTreeMap::new();
    for (&e, v) in &by_est {
        if let Some(all) = complete(v) {
            let mut r = vec![0; k];
            for (pos, idx) in planner::rank_desc(&all).into_iter().enumerate() {
                r[idx as usize] = pos as u32 + 1;
            }
            ranks.insert(e, r);
        }
    }
    let truth: Option<Vec<f64>> = inp.candidates.iter().map(|c| c.true_value).collect();
    let true_ranks = truth.as_ref().map(|t| {
        let mut r = vec![0; k];
        for (pos, idx) in planner::rank_desc(t).into_iter().enumerate() {
            r[idx as usize] = pos as u32 + 1;
        }
        r
    });

    // FQE's refit intervals, by the rule the study's choice uses.
    let mut refit = planner::refit_intervals(&inp.spec, &inp.refits);
    let rankings = rankings(inp, k, &refit);
    let mut uncertainty: Vec<BTreeMap<Estimator, ScoreUncertainty>> = vec![BTreeMap::new(); k];
    for (c, e, u) in &inp.uncertainty {
        if let Some(m) = uncertainty.get_mut(*c as usize) {
            // Reports carry the interval and diagnostics; the replicates stay in the store.
            let mut u = u.clone();
            u.replicates = Vec::new();
            m.insert(*e, u);
        }
    }
    let warnings = warnings(inp, &uncertainty);
    // Reports omit the replicates.
    for u in refit.values_mut() {
        u.replicates = Vec::new();
    }
    let candidates = inp
        .candidates
        .iter()
        .map(|c| {
            let i = c.idx as usize;
            CandidateReport {
                candidate: c.idx,
                name: c.name.clone(),
                hyperparameters: c.hyper.clone(),
                policy: c.policy.clone(),
                scores: by_est
                    .iter()
                    .filter_map(|(&e, v)| v.get(i).copied().flatten().map(|s| (e, s)))
                    .collect(),
                ranks: ranks
                    .iter()
                    .filter_map(|(&e, r)| r.get(i).map(|&x| (e, x)))
                    .collect(),
                kept: c.kept,
                true_value: c.true_value,
                true_rank: true_ranks.as_ref().and_then(|r| r.get(i).copied()),
                uncertainty: uncertainty.get(i).cloned().unwrap_or_default(),
                ranking: rankings
                    .iter()
                    .filter_map(|(&e, r)| r.get(i).cloned().flatten().map(|x| (e, x)))
                    .collect(),
                fqe_refit: refit.remove(&c.idx),
                softening: None,
            }
        })
        .collect();

    let mut estimators = Vec::new();
    for (&e, v) in &by_est {
        let idx: Vec<usize> = (0..k).filter(|&i| v[i].is_some()).collect();
        let sc: Vec<f64> = idx.iter().filter_map(|&i| v[i]).collect();
        let mut m = EstimatorMetrics {
            estimator: e,
            scored: idx.len() as u32,
            spearman: None,
            regret: None,
            regret_at: BTreeMap::new(),
        };
        if let Some(t) = &truth {
            let tv: Vec<f64> = idx.iter().map(|&i| t[i]).collect();
            m.spearman = ope::metrics::spearman(&tv, &sc).ok();
            // Regret is measured against the best of *all* candidates, also for estimators
            // that only scored the kept ones.
            m.regret = ope::metrics::argmax(&sc)
                .ok()
                .and_then(|j| ope::metrics::regret_of(t, idx[j]).ok());
            for n in REGRET_AT {
                if let Ok(top) = ope::metrics::top_n(&sc, n.min(sc.len())) {
                    let best_kept = top
                        .iter()
                        .map(|&j| t[idx[j]])
                        .fold(f64::NEG_INFINITY, f64::max);
                    let best = t.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    m.regret_at.insert(n.to_string(), best - best_kept);
                }
            }
        }
        estimators.push(m);
    }
    let chosen_regret = match (&truth, &inp.chosen) {
        (Some(t), Some(c)) => ope::metrics::regret_of(t, c.candidate as usize).ok(),
        _ => None,
    };

    StudyReport {
        study_id: inp.study_id,
        state: inp.state,
        candidates,
        gate: inp.gate.clone(),
        chosen: inp.chosen.clone(),
        chosen_regret,
        estimators,
        compute: compute(inp),
        warnings,
        behavior: inp.spec.behavior,
        behavior_value: None,
        undefined: undefined(inp),
    }
}

/// The estimates that could not be computed, by candidate then estimator, with their reason.
fn undefined(inp: &ReportInputs) -> Vec<UndefinedCandidate> {
    let mut out: Vec<UndefinedCandidate> = inp
        .undefined
        .iter()
        .map(|(c, e, reason)| UndefinedCandidate {
            candidate: *c,
            name: inp
                .candidates
                .iter()
                .find(|r| r.idx == *c)
                .map(|r| r.name.clone())
                .unwrap_or_default(),
            estimator: *e,
            reason: reason.clone(),
        })
        .collect();
    out.sort_by_key(|u| (u.candidate, u.estimator));
    out
}

/// The estimators that score a deterministic candidate's ε-softened policy: the importance
/// ratios need π(a|x) > 0 wherever the behaviour policy acted.
const SOFTENED_BY: [Estimator; 2] = [Estimator::Wis, Estimator::WdrFqe];

/// Records where ε-softening was applied to each candidate, given whether each is deterministic
/// (`None` where that is not known: its artifact is not stored).
pub fn set_softening(report: &mut StudyReport, epsilon: f64, deterministic: &[Option<bool>]) {
    for (c, d) in report.candidates.iter_mut().zip(deterministic) {
        c.softening = d.map(|deterministic| {
            let epsilon = if deterministic { epsilon } else { 0.0 };
            Softening {
                deterministic,
                epsilon,
                estimators: SOFTENED_BY
                    .into_iter()
                    .filter(|e| epsilon > 0.0 && c.scores.contains_key(e))
                    .collect(),
            }
        });
    }
}

/// P(best) and rank intervals per estimator, among the candidates it scored with paired
/// replicates (all of the study's replicate count; others are left out). With FQE refits,
/// once every kept candidate's refits are in, FQE's come from the refits among the kept
/// candidates: the replicates the `p_best` rule chose by ([`refit_rankings`]).
fn rankings(
    inp: &ReportInputs,
    k: usize,
    refit: &BTreeMap<u32, ScoreUncertainty>,
) -> BTreeMap<Estimator, Vec<Option<CandidateRanking>>> {
    let b = inp.spec.uncertainty.replicates as usize;
    let mut by_est: BTreeMap<Estimator, Vec<(u32, &ScoreUncertainty)>> = BTreeMap::new();
    for (c, e, u) in &inp.uncertainty {
        if u.replicates.len() == b && (*c as usize) < k {
            by_est.entry(*e).or_default().push((*c, u));
        }
    }
    let mut out = BTreeMap::new();
    for (e, list) in by_est {
        out.insert(e, ranked(inp, k, list));
    }
    if let Some(v) = refit_rankings(inp, k, refit) {
        out.insert(Estimator::Fqe, v);
    }
    out
}

/// FQE's rankings from its refits: among the kept candidates once each has all its refits
/// (`None` before, or without refits), so P(best) sums to 1 over the candidates the study's
/// choice is made among.
fn refit_rankings(
    inp: &ReportInputs,
    k: usize,
    refit: &BTreeMap<u32, ScoreUncertainty>,
) -> Option<Vec<Option<CandidateRanking>>> {
    let kept = &inp.gate.as_ref()?.kept;
    if inp.spec.uncertainty.fqe_refits == 0 || kept.is_empty() {
        return None;
    }
    let list: Vec<(u32, &ScoreUncertainty)> = kept
        .iter()
        .map(|c| refit.get(c).map(|u| (*c, u)))
        .collect::<Option<_>>()?;
    Some(ranked(inp, k, list))
}

/// P(best) and rank intervals of `list`'s candidates across their paired replicates.
fn ranked(
    inp: &ReportInputs,
    k: usize,
    mut list: Vec<(u32, &ScoreUncertainty)>,
) -> Vec<Option<CandidateRanking>> {
    list.sort_by_key(|(c, _)| *c);
    let reps: Vec<&[f64]> = list.iter().map(|(_, u)| &u.replicates[..]).collect();
    let p = ope::uncertainty::p_best(&reps);
    let ranks = ope::uncertainty::rank_intervals(&reps, inp.spec.uncertainty.level);
    let mut v = vec![None; k];
    for (i, (c, u)) in list.iter().enumerate() {
        if let Some(slot) = v.get_mut(*c as usize) {
            *slot = Some(CandidateRanking {
                p_best: p[i],
                rank_lower: ranks[i].0,
                rank_upper: ranks[i].1,
                method: u.method,
                replicates: u.replicates.len() as u32,
                among: list.len() as u32,
            });
        }
    }
    v
}

/// Below these an importance-weighted estimate is called out in the report.
const WARN_MIN_ESS: f64 = 10.0;
const WARN_MIN_EPISODES: u32 = 10;
const WARN_MAX_WEIGHT_SHARE: f64 = 0.5;
const WARN_MIN_SUPPORT: f64 = 0.8;

/// An estimator's name in sentences.
pub fn estimator_label(e: Estimator) -> &'static str {
    match e {
        Estimator::Wis => "WIS",
        Estimator::Am => "AM",
        Estimator::Fqe => "FQE",
        Estimator::WdrFqe => "WDR-FQE",
    }
}

/// Warnings in words where an importance-weighted estimate rests on little: one sentence per
/// estimate, "<estimator> of candidate <i>" followed by each reason as its predicate (e.g.
/// "WIS of candidate 12 rests on 3 episodes; ESS 2.1").
fn warnings(
    inp: &ReportInputs,
    per_candidate: &[BTreeMap<Estimator, ScoreUncertainty>],
) -> Vec<String> {
    let mut out = Vec::new();
    for (c, m) in per_candidate.iter().enumerate() {
        for (&e, u) in m {
            let Some(d) = &u.diagnostics else { continue };
            let mut why = Vec::new();
            if d.nonzero_episodes < WARN_MIN_EPISODES || d.ess < WARN_MIN_ESS {
                why.push(format!(
                    "rests on {} episodes; ESS {:.1}",
                    d.nonzero_episodes, d.ess
                ));
            }
            if d.max_weight_share > WARN_MAX_WEIGHT_SHARE {
                why.push(format!(
                    "has one episode carrying {:.0} % of the weight",
                    d.max_weight_share * 100.0
                ));
            }
            if d.support < WARN_MIN_SUPPORT {
                why.push(format!(
                    "has support (behaviour probability ≥ {} for its actions) at only {:.0} % of \
                     validation steps",
                    d.tau,
                    d.support * 100.0
                ));
            }
            if !why.is_empty() {
                let name = inp.candidates.get(c).map(|r| r.idx).unwrap_or(c as u32);
                out.push(format!(
                    "{} of candidate {name} {}",
                    estimator_label(e),
                    why.join("; ")
                ));
            }
        }
    }
    out
}

/// What the study spent, and what the gate saved. Stage 2 of a candidate is its stage-2
/// kinds and, with `uncertainty.fqe_refits = B`, its B `fqe_refit` jobs.
fn compute(inp: &ReportInputs) -> ComputeReport {
    let k = inp.candidates.len();
    let kinds = planner::stage2_kinds(inp.spec.selection.stage2);
    let refits = inp.spec.uncertainty.fqe_refits as usize;
    let is_stage2 = |kind: JobKind| kinds.contains(&kind) || kind == JobKind::FqeRefit;
    let mut by_kind: BTreeMap<JobKind, f64> = BTreeMap::new();
    let mut total = 0.0;
    let mut stage2_spent = 0.0;
    let mut per_candidate: BTreeMap<u32, (f64, usize)> = BTreeMap::new();
    // Stage 2 is what the kept candidates cost: the same kinds on pruned candidates ran as
    // extra estimators (for comparisons) and are not the selection's cost, though they do
    // measure the mean per candidate.
    let kept: Option<std::collections::BTreeSet<u32>> =
        inp.gate.as_ref().map(|g| g.kept.iter().copied().collect());
    for j in &inp.jobs {
        let Some(cpu) = j.cpu_seconds else { continue };
        total += cpu;
        *by_kind.entry(j.kind).or_default() += cpu;
        if is_stage2(j.kind) {
            let in_stage2 = match (&kept, j.candidate) {
                (Some(kept), Some(c)) => kept.contains(&c),
                _ => true,
            };
            if in_stage2 {
                stage2_spent += cpu;
            }
            if let Some(c) = j.candidate {
                let e = per_candidate.entry(c).or_default();
                e.0 += cpu;
                e.1 += 1;
            }
        }
    }
    // Mean over candidates whose every stage-2 job (refits included) finished.
    let full: Vec<f64> = per_candidate
        .values()
        .filter(|(_, n)| *n == kinds.len() + refits)
        .map(|(c, _)| *c)
        .collect();
    let mean = (!full.is_empty()).then(|| full.iter().sum::<f64>() / full.len() as f64);
    let all_k = mean.map(|m| m * k as f64);
    let kept = inp.gate.as_ref().map(|g| g.kept.len()).unwrap_or(0) as u32;
    let mut avoided = 0;
    if let Some(g) = &inp.gate {
        for &p in &g.pruned {
            let planned = |kind: JobKind| {
                inp.jobs
                    .iter()
                    .filter(|j| j.kind == kind && j.candidate == Some(p))
                    .count()
            };
            for kind in kinds {
                if planned(*kind) == 0 {
                    avoided += 1;
                }
            }
            avoided += refits.saturating_sub(planned(JobKind::FqeRefit)) as u32;
        }
    }
    ComputeReport {
        cpu_seconds_total: total,
        cpu_seconds_by_kind: by_kind,
        cpu_seconds_failed_attempts: inp.failed_attempt_cpu_seconds,
        stage2_candidates: kept,
        stage2_jobs_avoided: avoided,
        stage2_mean_cpu_seconds_per_candidate: mean,
        stage2_cpu_seconds: stage2_spent,
        stage2_all_k_estimated_cpu_seconds: all_k,
        estimated_cpu_seconds_saved: all_k.map(|a| a - stage2_spent),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opesel_protocol::uncertainty::{GateRule, UncertaintyMethod};

    const B: u32 = 10;

    /// Three uploaded candidates, AM then FQE, α = 2, B bootstrap replicates and B refits.
    fn inputs() -> ReportInputs {
        let h = "1".repeat(64);
        let spec: StudySpec = serde_json::from_value(serde_json::json!({
            "training_dataset": h, "validation_dataset": h,
            "candidates": {"type": "uploaded", "policies": [
                {"name": "a", "policy": h}, {"name": "b", "policy": h}, {"name": "c", "policy": h}]},
            "selection": {"stage1": "am", "stage2": "fqe", "alpha": 2, "rule": "p_best"},
            "uncertainty": {"replicates": B, "fqe_refits": B},
        }))
        .unwrap();
        let fixed = |reps: Vec<f64>| ScoreUncertainty {
            method: UncertaintyMethod::InitialStateBootstrap,
            level: 0.9,
            lower: 0.0,
            upper: 1.0,
            se: 0.1,
            replicates: reps,
            diagnostics: None,
        };
        let job = |kind, stage, candidate| JobCost {
            kind,
            stage,
            candidate: Some(candidate),
            state: JobState::Completed,
            cpu_seconds: Some(2.0),
        };
        let mut jobs: Vec<JobCost> = (0..3).map(|c| job(JobKind::Am, Stage::Stage1, c)).collect();
        // Candidate 2 also ran FQE as if an extra estimator had planned it.
        for c in 0..3 {
            jobs.push(job(JobKind::Fqe, Stage::Stage2, c));
        }
        for c in [0, 1] {
            for _ in 0..B {
                jobs.push(job(JobKind::FqeRefit, Stage::Stage2, c));
            }
        }
        ReportInputs {
            study_id: "00000000-0000-4000-8000-000000000000".parse().unwrap(),
            state: StudyState::Completed,
            spec,
            candidates: (0..3)
                .map(|i| CandidateRow {
                    idx: i,
                    name: format!("c{i}"),
                    hyper: None,
                    policy: None,
                    true_value: None,
                    kept: Some(i < 2),
                })
                .collect(),
            scores: (0..3).map(|c| (c, Estimator::Fqe, f64::from(c))).collect(),
            undefined: vec![],
            // Initial-state bootstrap: 1 beats 0 in every replicate, 2 beats both.
            uncertainty: (0..3)
                .map(|c| (c, Estimator::Fqe, fixed(vec![f64::from(c); B as usize])))
                .collect(),
            gate: Some(GateDecision {
                stage1: opesel_protocol::studies::Stage1::Am,
                alpha: 2,
                kept: vec![0, 1],
                pruned: vec![2],
                scores: vec![Some(3.0), Some(2.0), Some(1.0)],
                decided_at: 0,
                rule: GateRule::TopAlpha,
                lower: vec![],
                upper: vec![],
                threshold: None,
                reason: None,
                undefined: vec![],
            }),
            chosen: None,
            jobs,
            // Refits: 0 beats 1 in the first 4 resamples, 1 beats 0 in the other 6.
            refits: (0..B)
                .flat_map(|b| [(0, b, 1.0), (1, b, if b < 4 { 0.0 } else { 2.0 })])
                .collect(),
            failed_attempt_cpu_seconds: 0.0,
        }
    }

    #[test]
    fn fqe_rankings_come_from_the_refits_once_every_kept_candidate_has_them() {
        let report = build(&inputs());
        let r = |c: usize| report.candidates[c].ranking[&Estimator::Fqe].clone();
        assert_eq!((r(0).p_best, r(1).p_best), (0.4, 0.6));
        assert_eq!((r(0).rank_lower, r(0).rank_upper), (1, 2));
        assert_eq!(
            (r(1).method, r(1).replicates, r(1).among),
            (UncertaintyMethod::RefitBootstrap, B, 2)
        );
        assert!(
            !report.candidates[2].ranking.contains_key(&Estimator::Fqe),
            "among the kept candidates only"
        );

        // A kept candidate's refit missing: the initial-state bootstrap over all three.
        let mut inp = inputs();
        inp.refits.retain(|&(c, b, _)| (c, b) != (1, 7));
        let report = build(&inp);
        let r = |c: usize| report.candidates[c].ranking[&Estimator::Fqe].clone();
        assert_eq!((r(0).p_best, r(1).p_best, r(2).p_best), (0.0, 0.0, 1.0));
        assert_eq!((r(1).rank_lower, r(1).rank_upper), (2, 2));
        assert_eq!(
            (r(1).method, r(1).among),
            (UncertaintyMethod::InitialStateBootstrap, 3)
        );
    }

    #[test]
    fn stage2_compute_counts_the_refits() {
        let c = build(&inputs()).compute;
        // Pruned candidate 2: its FQE ran (as an extra would), its B refits did not.
        assert_eq!(c.stage2_jobs_avoided, B);
        // Kept 0 and 1: FQE and B refits of 2 CPU-seconds each.
        let per = 2.0 * f64::from(1 + B);
        assert_eq!(c.stage2_cpu_seconds, 2.0 * per);
        assert_eq!(c.stage2_mean_cpu_seconds_per_candidate, Some(per));
        assert_eq!(c.stage2_all_k_estimated_cpu_seconds, Some(3.0 * per));
        assert_eq!(c.cpu_seconds_total, 2.0 * f64::from(3 + 3 + 2 * B));
        // Without refits asked for, the same jobs count as before.
        let mut inp = inputs();
        inp.spec.uncertainty.fqe_refits = 0;
        inp.jobs.retain(|j| j.kind != JobKind::FqeRefit);
        let c = build(&inp).compute;
        assert_eq!((c.stage2_jobs_avoided, c.stage2_cpu_seconds), (0, 4.0));
    }

    /// Weight diagnostics of a well-supported WIS estimate (every figure at its threshold,
    /// none past it), for the warning tests to spoil one figure at a time.
    fn supported() -> opesel_protocol::uncertainty::WeightDiagnostics {
        opesel_protocol::uncertainty::WeightDiagnostics {
            episodes: 40,
            ess: WARN_MIN_ESS,
            ess_fraction: WARN_MIN_ESS / 40.0,
            nonzero_episodes: WARN_MIN_EPISODES,
            max_weight_share: WARN_MAX_WEIGHT_SHARE,
            support: WARN_MIN_SUPPORT,
            tau: 0.05,
        }
    }

    /// The report's warnings when candidate `c` has WIS diagnostics `d[c]` (and FQE, without
    /// diagnostics, as in [`inputs`]).
    fn warnings_for(d: [opesel_protocol::uncertainty::WeightDiagnostics; 3]) -> Vec<String> {
        let mut inp = inputs();
        for (c, d) in (0..3).zip(d) {
            let mut u = inp.uncertainty[c as usize].2.clone();
            u.diagnostics = Some(d);
            inp.uncertainty.push((c, Estimator::Wis, u));
        }
        build(&inp).warnings
    }

    #[test]
    fn well_supported_candidates_get_no_warning() {
        assert_eq!(
            warnings_for([supported(), supported(), supported()]),
            Vec::<String>::new()
        );
        // Without diagnostics (FQE here) there is nothing to warn of.
        assert!(build(&inputs()).warnings.is_empty());
    }

    #[test]
    fn warnings_name_the_candidate_and_what_its_estimate_rests_on() {
        let few = opesel_protocol::uncertainty::WeightDiagnostics {
            nonzero_episodes: 3,
            ess: 2.1,
            ..supported()
        };
        let low_ess = opesel_protocol::uncertainty::WeightDiagnostics {
            ess: 4.24,
            ..supported()
        };
        let dominant = opesel_protocol::uncertainty::WeightDiagnostics {
            max_weight_share: 0.62,
            ..supported()
        };
        let low_support = opesel_protocol::uncertainty::WeightDiagnostics {
            support: 0.35,
            ..supported()
        };
        assert_eq!(
            warnings_for([few.clone(), supported(), supported()]),
            ["WIS of candidate 0 rests on 3 episodes; ESS 2.1"]
        );
        assert_eq!(
            warnings_for([supported(), low_ess, supported()]),
            ["WIS of candidate 1 rests on 10 episodes; ESS 4.2"]
        );
        assert_eq!(
            warnings_for([supported(), supported(), dominant]),
            ["WIS of candidate 2 has one episode carrying 62 % of the weight"]
        );
        assert_eq!(
            warnings_for([low_support, supported(), supported()]),
            [
                "WIS of candidate 0 has support (behaviour probability ≥ 0.05 for its actions) at \
                 only 35 % of validation steps"
            ]
        );
        // Everything at once, on one candidate; the others stay silent.
        let all = opesel_protocol::uncertainty::WeightDiagnostics {
            nonzero_episodes: 3,
            ess: 1.6,
            max_weight_share: 0.75,
            support: 0.5,
            ..supported()
        };
        assert_eq!(
            warnings_for([supported(), all, supported()]),
            [
                "WIS of candidate 1 rests on 3 episodes; ESS 1.6; has one episode carrying 75 % \
                 of the weight; has support (behaviour probability ≥ 0.05 for its actions) at \
                 only 50 % of validation steps"
            ]
        );
    }
}
