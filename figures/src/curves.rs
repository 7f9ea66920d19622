//! What-if curves over a finished study: the regret and the compute two-stage selection would
//! have had with another α. Both come from the measured report alone — the stage-1 order of
//! the gate, the stage-2 scores of the kept candidates, the true values and the measured
//! CPU-seconds — so no estimate is recomputed.

use opesel_protocol::jobs::JobKind;
use opesel_protocol::studies::{Estimator, Stage1, Stage2, StudyReport};

/// The estimator whose score picks the policy in stage 2.
pub fn stage2_estimator(stage2: Stage2) -> Estimator {
    match stage2 {
        Stage2::Fqe => Estimator::Fqe,
        Stage2::WdrFqe => Estimator::WdrFqe,
    }
}

/// The estimator that ranked the candidates in stage 1.
pub fn stage1_estimator(stage1: Stage1) -> Estimator {
    match stage1 {
        Stage1::Wis => Estimator::Wis,
        Stage1::Am => Estimator::Am,
    }
}

/// The candidates in stage-1 order (best first, ties by index), as the gate recorded it.
pub fn stage1_order(report: &StudyReport) -> Option<Vec<u32>> {
    let gate = report.gate.as_ref()?;
    Some(gate.kept.iter().chain(&gate.pruned).copied().collect())
}

/// Regret of two-stage selection for α' = 1, 2, …: keep the α' best by stage 1, pick the best
/// stage-2 score among them (ties → lower index). It extends as far as stage-2 scores exist
/// along the stage-1 order (α for a plain study, K when stage 2 also ran on every candidate),
/// and is empty without a gate or without every true value.
pub fn regret_by_alpha(report: &StudyReport, stage2: Estimator) -> Vec<(u32, f64)> {
    let Some(order) = stage1_order(report) else {
        return Vec::new();
    };
    let truth: Option<Vec<f64>> = report.candidates.iter().map(|c| c.true_value).collect();
    let Some(truth) = truth else {
        return Vec::new();
    };
    let Some(best) = truth.iter().copied().reduce(f64::max) else {
        return Vec::new();
    };
    let mut curve = Vec::new();
    let mut pick: Option<(f64, u32)> = None;
    for (i, &c) in order.iter().enumerate() {
        let Some(cand) = report.candidates.get(c as usize) else {
            break;
        };
        let Some(&score) = cand.scores.get(&stage2) else {
            break;
        };
        let better = match pick {
            None => true,
            Some((s, idx)) => score > s || (score == s && c < idx),
        };
        if better {
            pick = Some((score, c));
        }
        if let Some((_, idx)) = pick {
            curve.push((i as u32 + 1, best - truth[idx as usize]));
        }
    }
    curve
}

/// CPU-seconds of selection with α' = 1..=K: the measured stage-1 cost (its auxiliary model
/// and its estimator jobs) plus α' times the measured mean stage-2 cost per candidate. Empty
/// until a stage-2 job has completed (there is no mean to extrapolate from).
pub fn cost_by_alpha(report: &StudyReport) -> Vec<(u32, f64)> {
    let Some(mean) = report.compute.stage2_mean_cpu_seconds_per_candidate else {
        return Vec::new();
    };
    let stage1 = stage1_cpu_seconds(report);
    let k = report.candidates.len() as u32;
    (1..=k).map(|a| (a, stage1 + a as f64 * mean)).collect()
}

/// Measured CPU-seconds of stage 1 (with the auxiliary model it needs).
pub fn stage1_cpu_seconds(report: &StudyReport) -> f64 {
    let kinds: &[JobKind] = match report.gate.as_ref().map(|g| g.stage1) {
        Some(Stage1::Am) => &[JobKind::FitAmModels, JobKind::Am],
        _ => &[JobKind::FitBehavior, JobKind::Wis],
    };
    kinds
        .iter()
        .filter_map(|k| report.compute.cpu_seconds_by_kind.get(k))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::sample_report;

    #[test]
    fn regret_curve_follows_the_stage1_order_and_ends_at_the_chosen_policy() {
        let report = sample_report(12, 4);
        let curve = regret_by_alpha(&report, Estimator::Fqe);
        assert_eq!(curve.len(), 4, "one point per kept candidate");
        assert_eq!(curve.iter().map(|p| p.0).collect::<Vec<_>>(), [1, 2, 3, 4]);
        // α' = 1 is the stage-1 argmax alone.
        let order = stage1_order(&report).unwrap();
        let truth: Vec<f64> = report
            .candidates
            .iter()
            .map(|c| c.true_value.unwrap())
            .collect();
        let best = truth.iter().copied().fold(f64::MIN, f64::max);
        assert_eq!(curve[0].1, best - truth[order[0] as usize]);
        // At the study's α the curve equals the chosen policy's regret.
        assert_eq!(Some(curve[3].1), report.chosen_regret);
        assert!(curve.iter().all(|p| p.1 >= 0.0));
    }

    #[test]
    fn cost_curve_is_linear_in_alpha_and_reaches_the_all_k_estimate() {
        let report = sample_report(12, 4);
        let curve = cost_by_alpha(&report);
        assert_eq!(curve.len(), 12);
        let mean = report
            .compute
            .stage2_mean_cpu_seconds_per_candidate
            .unwrap();
        for w in curve.windows(2) {
            assert!((w[1].1 - w[0].1 - mean).abs() < 1e-9);
        }
        let all_k = report.compute.stage2_all_k_estimated_cpu_seconds.unwrap();
        assert!((curve[11].1 - stage1_cpu_seconds(&report) - all_k).abs() < 1e-9);
    }
}
