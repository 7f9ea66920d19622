//! A self-consistent report for the tests of the figures and the printer: the gate, the chosen
//! policy, the regret and the metrics are derived from the candidates' scores the way the
//! coordinator derives them, so a test that checks consistency checks something.

use std::collections::BTreeMap;

use opesel_protocol::jobs::JobKind;
use opesel_protocol::studies::{
    CandidateReport, ChosenPolicy, ComputeReport, Estimator, EstimatorMetrics, FqiCandidate,
    GateDecision, Stage1, StudyReport, StudyState,
};
use opesel_protocol::uncertainty::{
    CandidateRanking, GateRule, ScoreUncertainty, SelectionRule, UncertaintyMethod,
    WeightDiagnostics,
};
use opesel_protocol::StudyId;

/// An interval of half-width `h` around `score`, with weight diagnostics when `ess` is given.
fn interval(score: f64, h: f64, ess: Option<f64>) -> ScoreUncertainty {
    ScoreUncertainty {
        method: if ess.is_some() {
            UncertaintyMethod::EpisodeBootstrap
        } else {
            UncertaintyMethod::InitialStateBootstrap
        },
        level: 0.9,
        lower: score - h,
        upper: score + h,
        se: h / 1.645,
        replicates: Vec::new(),
        diagnostics: ess.map(|ess| WeightDiagnostics {
            episodes: 1000,
            ess,
            ess_fraction: ess / 1000.0,
            nonzero_episodes: (ess.ceil() as u32).max(1),
            max_weight_share: 1.0 / ess.max(1.0),
            support: 0.95,
            tau: 0.01,
        }),
    }
}

/// K candidates on a small grid, α kept, WIS on all, FQE on the kept, ground truth on.
pub fn sample_report(k: u32, alpha: u32) -> StudyReport {
    // Deterministic "noise" so WIS and FQE disagree with the truth in a known way.
    let truth: Vec<f64> = (0..k)
        .map(|i| ((i * 37 % k) as f64) / k as f64 - 0.5)
        .collect();
    let wis: Vec<f64> = (0..k)
        .map(|i| truth[i as usize] + 0.2 * (((i * 11) % 7) as f64 / 7.0 - 0.5))
        .collect();
    let mut order: Vec<u32> = (0..k).collect();
    order.sort_by(|&a, &b| wis[b as usize].total_cmp(&wis[a as usize]).then(a.cmp(&b)));
    let kept: Vec<u32> = order[..alpha as usize].to_vec();
    let pruned: Vec<u32> = order[alpha as usize..].to_vec();
    let fqe = |i: u32| truth[i as usize] + 0.05 * (((i * 5) % 3) as f64 - 1.0);

    let mut candidates = Vec::new();
    for i in 0..k {
        let mut scores = BTreeMap::new();
        scores.insert(Estimator::Wis, wis[i as usize]);
        let is_kept = kept.contains(&i);
        if is_kept {
            scores.insert(Estimator::Fqe, fqe(i));
        }
        let true_rank = 1 + truth.iter().filter(|&&t| t > truth[i as usize]).count() as u32;
        let wis_rank = 1 + order.iter().position(|&c| c == i).unwrap_or(0) as u32;
        // Candidate 3 rests on almost nothing, so the report has a warning to show.
        let ess = if i == 3 { 2.1 } else { 40.0 + i as f64 };
        let mut uncertainty =
            BTreeMap::from([(Estimator::Wis, interval(wis[i as usize], 0.1, Some(ess)))]);
        let mut ranking = BTreeMap::from([(
            Estimator::Wis,
            CandidateRanking {
                p_best: if wis_rank == 1 {
                    0.6
                } else {
                    0.4 / (k - 1).max(1) as f64
                },
                rank_lower: wis_rank.saturating_sub(3).max(1),
                rank_upper: (wis_rank + 3).min(k),
                method: UncertaintyMethod::EpisodeBootstrap,
                replicates: 200,
                among: k,
            },
        )]);
        if is_kept {
            uncertainty.insert(Estimator::Fqe, interval(fqe(i), 0.03, None));
            ranking.insert(
                Estimator::Fqe,
                CandidateRanking {
                    p_best: 1.0 / alpha as f64,
                    rank_lower: 1,
                    rank_upper: alpha,
                    method: UncertaintyMethod::InitialStateBootstrap,
                    replicates: 200,
                    among: alpha,
                },
            );
        }
        candidates.push(CandidateReport {
            candidate: i,
            name: format!("fqi-{i}"),
            hyperparameters: Some(FqiCandidate {
                layers: 1 + i / 6 % 2,
                units: 100,
                learning_rate: 1e-3,
                iteration: 1 << (i % 6),
            }),
            policy: None,
            scores,
            ranks: BTreeMap::from([(Estimator::Wis, wis_rank)]),
            kept: Some(is_kept),
            true_value: Some(truth[i as usize]),
            true_rank: Some(true_rank),
            uncertainty,
            ranking,
            fqe_refit: None,
            softening: None,
        });
    }
    let chosen = kept
        .iter()
        .copied()
        .reduce(|a, b| {
            if fqe(b) > fqe(a) || (fqe(b) == fqe(a) && b < a) {
                b
            } else {
                a
            }
        })
        .unwrap_or(0);
    let best = truth.iter().copied().fold(f64::MIN, f64::max);
    let wis_metrics = EstimatorMetrics {
        estimator: Estimator::Wis,
        scored: k,
        spearman: ope::metrics::spearman(&truth, &wis).ok(),
        regret: Some(best - truth[order[0] as usize]),
        regret_at: BTreeMap::new(),
    };
    let kept_truth: Vec<f64> = kept.iter().map(|&c| truth[c as usize]).collect();
    let kept_fqe: Vec<f64> = kept.iter().map(|&c| fqe(c)).collect();
    let fqe_metrics = EstimatorMetrics {
        estimator: Estimator::Fqe,
        scored: alpha,
        spearman: ope::metrics::spearman(&kept_truth, &kept_fqe).ok(),
        regret: Some(best - truth[chosen as usize]),
        regret_at: BTreeMap::new(),
    };
    let fqe_cost = 2.5;
    StudyReport {
        study_id: "00000000-0000-0000-0000-000000000000"
            .parse::<StudyId>()
            .expect("a valid UUID"),
        state: StudyState::Completed,
        candidates,
        gate: Some(GateDecision {
            stage1: Stage1::Wis,
            alpha,
            kept,
            pruned,
            scores: wis.iter().copied().map(Some).collect(),
            decided_at: 0,
            rule: GateRule::TopAlpha,
            lower: wis.iter().map(|w| w - 0.1).collect(),
            upper: wis.iter().map(|w| w + 0.1).collect(),
            threshold: None,
            reason: Some(format!(
                "top_alpha: kept the {alpha} best of {k} stage-1 scores"
            )),
            undefined: Vec::new(),
        }),
        chosen: Some(ChosenPolicy {
            candidate: chosen,
            name: format!("fqi-{chosen}"),
            policy: None,
            stage2_score: fqe(chosen),
            rule: SelectionRule::Argmax,
            reason: Some(format!(
                "argmax: the best stage-2 score of {alpha} kept candidates"
            )),
        }),
        chosen_regret: Some(best - truth[chosen as usize]),
        estimators: vec![wis_metrics, fqe_metrics],
        compute: ComputeReport {
            cpu_seconds_total: 10.0 + alpha as f64 * fqe_cost + 1.5,
            cpu_seconds_by_kind: BTreeMap::from([
                (JobKind::TrainCandidates, 10.0),
                (JobKind::FitBehavior, 1.0),
                (JobKind::Wis, 0.5),
                (JobKind::Fqe, alpha as f64 * fqe_cost),
            ]),
            cpu_seconds_failed_attempts: 0.0,
            stage2_candidates: alpha,
            stage2_jobs_avoided: k - alpha,
            stage2_mean_cpu_seconds_per_candidate: Some(fqe_cost),
            stage2_cpu_seconds: alpha as f64 * fqe_cost,
            stage2_all_k_estimated_cpu_seconds: Some(k as f64 * fqe_cost),
            estimated_cpu_seconds_saved: Some((k - alpha) as f64 * fqe_cost),
        },
        warnings: vec!["WIS of candidate 3 rests on 3 episodes; ESS 2.1".into()],
        behavior: Default::default(),
        behavior_value: Some(0.2),
        undefined: Vec::new(),
    }
}

/// [`sample_report`] with FQE also run on the pruned candidates, as an extra estimator does
/// (the paper's comparison): FQE's metrics are over all K, its CPU-seconds are K × the
/// per-candidate cost and no stage-2 job was avoided, while stage 2's own cost (the kept), the
/// gate, the chosen policy and its regret are unchanged.
pub fn sample_report_stage2_on_all(k: u32, alpha: u32) -> StudyReport {
    let mut report = sample_report(k, alpha);
    let fqe_cost = report
        .compute
        .stage2_mean_cpu_seconds_per_candidate
        .unwrap_or(2.5);
    for c in &mut report.candidates {
        let truth = c.true_value.unwrap_or(0.0);
        // Off from the truth by a deterministic amount, like the kept ones' scores.
        let score = truth + 0.05 * (((c.candidate * 5) % 3) as f64 - 1.0);
        c.scores.entry(Estimator::Fqe).or_insert(score);
    }
    let truth: Vec<f64> = report
        .candidates
        .iter()
        .map(|c| c.true_value.unwrap_or(0.0))
        .collect();
    let fqe: Vec<f64> = report
        .candidates
        .iter()
        .map(|c| c.scores[&Estimator::Fqe])
        .collect();
    let best = truth.iter().copied().fold(f64::MIN, f64::max);
    let pick = (0..fqe.len())
        .reduce(|a, b| if fqe[b] > fqe[a] { b } else { a })
        .unwrap_or(0);
    if let Some(m) = report
        .estimators
        .iter_mut()
        .find(|m| m.estimator == Estimator::Fqe)
    {
        m.scored = k;
        m.spearman = ope::metrics::spearman(&truth, &fqe).ok();
        m.regret = Some(best - truth[pick]);
    }
    // Stage 2 is still what the kept cost; the extras measure FQE on all K.
    let all = k as f64 * fqe_cost;
    let c = &mut report.compute;
    c.cpu_seconds_total += (k - alpha) as f64 * fqe_cost;
    c.cpu_seconds_by_kind.insert(JobKind::Fqe, all);
    c.stage2_jobs_avoided = 0;
    c.stage2_all_k_estimated_cpu_seconds = Some(all);
    report
}
