//! The study report for people: the chosen policy and its hyperparameters and why it was
//! chosen, the ten best candidates by stage 2 with their intervals and P(best), each
//! estimator's ranking quality, what the intervals are and where an estimate rests on little,
//! the selection's regret and what the gate saved.

use std::collections::BTreeMap;
use std::fmt::Write;

use opesel_protocol::jobs::JobKind;
use opesel_protocol::studies::{
    BehaviorSource, CandidateReport, Estimator, FqiCandidate, StudyReport,
};
use opesel_protocol::uncertainty::UncertaintyMethod;

use opesel_figures::curves::{
    cost_by_alpha, regret_by_alpha, stage1_cpu_seconds, stage1_estimator, stage1_order,
};

fn hyper(h: &Option<FqiCandidate>) -> String {
    match h {
        Some(h) if h.layers > 0 => format!(
            "{} × {} units, lr {:e}, FQI iteration {}",
            h.layers, h.units, h.learning_rate, h.iteration
        ),
        Some(h) => format!("tabular, FQI iteration {}", h.iteration),
        None => "uploaded policy".into(),
    }
}

fn num(v: Option<f64>) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{v:.4}"))
}

/// Candidate indices as ranges: `0–3, 6`.
fn ranges(idx: &[u32]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && idx[j + 1] == idx[j] + 1 {
            j += 1;
        }
        parts.push(if j > i {
            format!("{}–{}", idx[i], idx[j])
        } else {
            idx[i].to_string()
        });
        i = j + 1;
    }
    parts.join(", ")
}

/// Where ε-softening was applied, the candidates grouped by what was done to them.
fn softening_section(out: &mut String, report: &StudyReport) {
    let mut softened: BTreeMap<Vec<Estimator>, Vec<u32>> = BTreeMap::new();
    let mut as_given = Vec::new();
    let mut epsilon = None;
    for c in &report.candidates {
        let Some(s) = &c.softening else { continue };
        if !s.deterministic {
            as_given.push(c.candidate);
        } else if !s.estimators.is_empty() {
            epsilon = Some(s.epsilon);
            softened
                .entry(s.estimators.clone())
                .or_default()
                .push(c.candidate);
        }
    }
    if let Some(eps) = epsilon {
        let _ = writeln!(
            out,
            "ε-softening of deterministic candidates (1 − ε on their action, ε = {eps}):"
        );
        for (estimators, cands) in &softened {
            let names: Vec<&str> = estimators.iter().map(|e| e.as_str()).collect();
            let _ = writeln!(
                out,
                "  in {}: candidate{} {}",
                names.join(", "),
                if cands.len() == 1 { "" } else { "s" },
                ranges(cands)
            );
        }
    }
    if !as_given.is_empty() {
        let _ = writeln!(
            out,
            "No ε-softening (stochastic, scored as given): candidate{} {}",
            if as_given.len() == 1 { "" } else { "s" },
            ranges(&as_given)
        );
    }
}

/// The estimates that could not be computed, each with its reason: those candidates are left
/// out of the gate or of the choice.
fn undefined_section(out: &mut String, report: &StudyReport) {
    if report.undefined.is_empty() {
        return;
    }
    let _ = writeln!(out, "Undefined estimates (left out of selection):");
    for u in &report.undefined {
        let _ = writeln!(
            out,
            "  candidate {} ({}), {}: {}",
            u.candidate,
            u.name,
            u.estimator.as_str(),
            u.reason
        );
    }
    let _ = writeln!(out);
}

/// The candidates of the top table: those with a stage-2 score by that score (best first,
/// ties → lower index), then the rest in stage-1 order, at most `n`.
pub fn top_candidates(report: &StudyReport, stage2: Estimator, n: usize) -> Vec<&CandidateReport> {
    let mut scored: Vec<&CandidateReport> = report
        .candidates
        .iter()
        .filter(|c| c.scores.contains_key(&stage2))
        .collect();
    scored.sort_by(|a, b| {
        b.scores[&stage2]
            .total_cmp(&a.scores[&stage2])
            .then(a.candidate.cmp(&b.candidate))
    });
    let rest = stage1_order(report)
        .unwrap_or_else(|| report.candidates.iter().map(|c| c.candidate).collect())
        .into_iter()
        .filter_map(|i| report.candidates.get(i as usize))
        .filter(|c| !c.scores.contains_key(&stage2));
    scored.into_iter().chain(rest).take(n).collect()
}

/// Renders the report as aligned plain text.
pub fn render(report: &StudyReport, stage2: Estimator) -> String {
    let mut out = String::new();
    let k = report.candidates.len();
    let stage1 = report
        .gate
        .as_ref()
        .map(|g| stage1_estimator(g.stage1))
        .unwrap_or(Estimator::Wis);
    let _ = writeln!(
        out,
        "Study {} — {:?}, {k} candidates",
        report.study_id, report.state
    );
    let _ = writeln!(
        out,
        "Behaviour policy in WIS/WDR: {}",
        match report.behavior {
            BehaviorSource::Fitted => "a model fitted on the validation data",
            BehaviorSource::Logged => "the propensities logged in the validation data",
        }
    );
    if let Some(v) = report.behavior_value {
        let _ = writeln!(
            out,
            "Behaviour policy's own value (mean discounted return of the validation episodes): \
             {v:.4}"
        );
    }
    softening_section(&mut out, report);
    let _ = writeln!(out);
    match &report.chosen {
        Some(ch) => {
            let cand = report.candidates.get(ch.candidate as usize);
            let _ = writeln!(
                out,
                "Chosen policy: candidate {} ({}): {}",
                ch.candidate,
                ch.name,
                hyper(&cand.and_then(|c| c.hyperparameters.clone()))
            );
            let _ = writeln!(
                out,
                "  {} score {:.4}; true value {}; true rank {}",
                stage2.as_str(),
                ch.stage2_score,
                num(cand.and_then(|c| c.true_value)),
                cand.and_then(|c| c.true_rank)
                    .map_or_else(|| "—".into(), |r| format!("{r} of {k}")),
            );
            if let Some(reason) = &ch.reason {
                let _ = writeln!(out, "  chosen by {reason}");
            }
            if let Some(p) = &ch.policy {
                let _ = writeln!(out, "  policy artifact {p}");
            }
        }
        None => {
            let _ = writeln!(out, "No policy chosen yet.");
        }
    }
    let _ = writeln!(out);

    if let Some(reason) = report.gate.as_ref().and_then(|g| g.reason.as_ref()) {
        let _ = writeln!(out, "Gate: {reason}");
        let _ = writeln!(out);
    }
    undefined_section(&mut out, report);
    let kept = report.gate.as_ref().map(|g| g.kept.len());
    let _ = writeln!(
        out,
        "Top 10 by {} score{}:",
        stage2.as_str(),
        kept.map_or_else(String::new, |n| format!(
            " (the {n} kept by {} of {k})",
            stage1.as_str()
        ))
    );
    let (s1, s2) = (stage1.as_str(), stage2.as_str());
    let _ = writeln!(
        out,
        "  {:>4}  {:>5}  {:<38}  {:>9}  {:>9}  {:>9}  {:>9}  {:>19}  {:>7}",
        "#",
        "cand",
        "hyperparameters",
        s1,
        s2,
        "true",
        "true rank",
        format!("{s2} interval"),
        "P(best)"
    );
    for (i, c) in top_candidates(report, stage2, 10).into_iter().enumerate() {
        let mark = if report.chosen.as_ref().map(|ch| ch.candidate) == Some(c.candidate) {
            "*"
        } else {
            " "
        };
        let _ = writeln!(
            out,
            "{mark} {:>4}  {:>5}  {:<38}  {:>9}  {:>9}  {:>9}  {:>9}  {:>19}  {:>7}",
            i + 1,
            c.candidate,
            hyper(&c.hyperparameters),
            num(c.scores.get(&stage1).copied()),
            num(c.scores.get(&stage2).copied()),
            num(c.true_value),
            c.true_rank.map_or_else(|| "—".into(), |r| r.to_string()),
            c.uncertainty.get(&stage2).map_or_else(
                || "—".into(),
                |u| format!("[{:.4}, {:.4}]", u.lower, u.upper)
            ),
            c.ranking
                .get(&stage2)
                .map_or_else(|| "—".into(), |r| format!("{:.3}", r.p_best)),
        );
    }
    // Which replicates P(best) is over (FQE's refits, when the report has them).
    if let Some(r) = report
        .candidates
        .iter()
        .find_map(|c| c.ranking.get(&stage2))
    {
        let over = match r.method {
            UncertaintyMethod::RefitBootstrap => {
                format!("its {} refits on bootstrap resamples", r.replicates)
            }
            UncertaintyMethod::EpisodeBootstrap => {
                format!("{} replicates of its episode bootstrap", r.replicates)
            }
            UncertaintyMethod::InitialStateBootstrap => {
                format!("{} replicates of its initial-state bootstrap", r.replicates)
            }
        };
        let _ = writeln!(
            out,
            "  P(best) under {s2}: over {over}, among {} candidates",
            r.among
        );
    }
    let _ = writeln!(out);

    if report.estimators.is_empty() {
        let _ = writeln!(out, "Estimator metrics: none (no ground truth).");
    } else {
        let _ = writeln!(out, "Estimators against the true values:");
        let _ = writeln!(
            out,
            "  {:<9}  {:>6}  {:>10}  {:>9}  {:>9}  {:>9}",
            "estimator", "scored", "Spearman ρ", "regret", "regret@5", "regret@10"
        );
        for m in &report.estimators {
            let _ = writeln!(
                out,
                "  {:<9}  {:>6}  {:>10}  {:>9}  {:>9}  {:>9}",
                m.estimator.as_str(),
                m.scored,
                m.spearman.map_or_else(|| "—".into(), |r| format!("{r:.3}")),
                num(m.regret),
                num(m.regret_at.get("5").copied()),
                num(m.regret_at.get("10").copied()),
            );
        }
    }
    let alpha = report.gate.as_ref().map(|g| g.alpha);
    let _ = writeln!(
        out,
        "Selection regret ({} → {}{}): {}",
        s1,
        s2,
        alpha.map_or_else(String::new, |a| format!(", α = {a}")),
        num(report.chosen_regret)
    );
    let _ = writeln!(out);

    by_alpha_section(&mut out, report, stage1, stage2);
    uncertainty_section(&mut out, report, stage1, stage2);

    let c = &report.compute;
    let by = |kinds: &[JobKind]| -> f64 {
        kinds
            .iter()
            .filter_map(|k| c.cpu_seconds_by_kind.get(k))
            .sum()
    };
    let _ = writeln!(
        out,
        "Compute: {:.1} CPU-s in all (training {:.1}, auxiliary models {:.1}, estimators {:.1}, \
         ground truth {:.1}; failed attempts {:.1})",
        c.cpu_seconds_total,
        by(&[JobKind::TrainCandidates]),
        by(&[JobKind::FitBehavior, JobKind::FitAmModels]),
        by(&[
            JobKind::Wis,
            JobKind::Am,
            JobKind::Fqe,
            JobKind::WdrFqe,
            JobKind::FqeRefit
        ]),
        by(&[JobKind::GroundTruth]),
        c.cpu_seconds_failed_attempts,
    );
    // With stage 2 also run on every candidate (an extra estimator), "on all K" is measured,
    // not extrapolated; stage 2 itself is still what the kept cost.
    let stage2_everywhere = k > 0
        && report
            .candidates
            .iter()
            .all(|cand| cand.scores.contains_key(&stage2));
    match (
        c.stage2_mean_cpu_seconds_per_candidate,
        c.stage2_all_k_estimated_cpu_seconds,
    ) {
        (Some(mean), Some(all)) if stage2_everywhere => {
            let saved = c
                .estimated_cpu_seconds_saved
                .unwrap_or(all - c.stage2_cpu_seconds);
            let pct = if all > 0.0 { 100.0 * saved / all } else { 0.0 };
            let _ = writeln!(
                out,
                "  stage 2 on {} of {k} candidates: {:.1} CPU-s",
                c.stage2_candidates, c.stage2_cpu_seconds
            );
            let _ = writeln!(
                out,
                "  {s2} on all {k} (run as an extra estimator, for the comparison): {all:.1} \
                 CPU-s measured ({mean:.2} CPU-s per candidate); the gate saves {saved:.1} \
                 CPU-s ({pct:.0} %)"
            );
        }
        (Some(mean), Some(all)) => {
            let _ = writeln!(
                out,
                "  stage 2 on {} of {k} candidates: {:.1} CPU-s ({} stage-2 jobs avoided)",
                c.stage2_candidates, c.stage2_cpu_seconds, c.stage2_jobs_avoided
            );
            let saved = c
                .estimated_cpu_seconds_saved
                .unwrap_or(all - c.stage2_cpu_seconds);
            let pct = if all > 0.0 { 100.0 * saved / all } else { 0.0 };
            let _ = writeln!(
                out,
                "  {s2} on all {k}: {all:.1} CPU-s estimated ({mean:.2} CPU-s measured per \
                 candidate); saved {saved:.1} CPU-s ({pct:.0} %)"
            );
        }
        _ => {
            let _ = writeln!(
                out,
                "  stage 2 on {} of {k} candidates: {:.1} CPU-s ({} stage-2 jobs avoided)",
                c.stage2_candidates, c.stage2_cpu_seconds, c.stage2_jobs_avoided
            );
            let _ = writeln!(out, "  no stage-2 job has completed yet");
        }
    }
    out
}

/// Columns of the regret-by-α table (K rows would scroll a terminal away).
const ALPHA_COLUMNS: usize = 4;

/// The paper's comparison: the regret and the CPU-seconds of selecting by stage 1 alone, by
/// stage 2 alone on every candidate, and of two-stage selection for every α from 1 to K. The
/// curve reaches K only when stage 2 also ran on every candidate (an extra estimator); without
/// that it stops at the study's α and says so.
fn by_alpha_section(out: &mut String, report: &StudyReport, stage1: Estimator, stage2: Estimator) {
    let k = report.candidates.len();
    let regret = regret_by_alpha(report, stage2);
    if regret.is_empty() || k == 0 {
        return;
    }
    let cost = cost_by_alpha(report);
    let (s1, s2) = (stage1.as_str(), stage2.as_str());
    let stage1_cost = stage1_cpu_seconds(report);
    let c = &report.compute;
    let _ = writeln!(
        out,
        "Selection by α (regret = best true value − true value of the pick; CPU-s of the measured jobs):"
    );
    let _ = writeln!(
        out,
        "  {s1} alone (α = 1, no {s2}):  regret {:.4}  {stage1_cost:.1} CPU-s",
        regret[0].1
    );
    if regret.len() == k {
        // Stage 2 ran on every candidate, so K × the measured mean is the measured total.
        let all = c
            .stage2_all_k_estimated_cpu_seconds
            .map_or_else(|| "—".into(), |a| format!("{a:.1}"));
        let _ = writeln!(
            out,
            "  {s2} alone on all {k}:  regret {:.4}  {all} CPU-s ({s2} on every candidate, \
             no {s1})",
            regret[k - 1].1
        );
    } else {
        let _ = writeln!(
            out,
            "  {s2} alone on all {k}: not run ({s2} scored only the kept; add it to \
             selection.extra_estimators for the whole curve)"
        );
    }
    if let Some(alpha) = report.gate.as_ref().map(|g| g.alpha as usize) {
        if let Some(&(_, r)) = regret.get(alpha.wrapping_sub(1)) {
            let spent = cost
                .get(alpha - 1)
                .map_or_else(|| "—".into(), |p| format!("{:.1}", p.1));
            let _ = writeln!(
                out,
                "  {s1} → {s2} at the study's α = {alpha}:  regret {r:.4}  {spent} CPU-s"
            );
        }
    }
    let _ = writeln!(
        out,
        "  {s1} → {s2} for α = 1..{} (CPU-s = {s1} + α × the mean {s2} CPU-s per candidate):",
        regret.len()
    );
    let rows = regret.len().div_ceil(ALPHA_COLUMNS);
    let header = format!("{:>5}  {:>8}  {:>8}", "α", "regret", "CPU-s");
    let _ = writeln!(
        out,
        "  {}",
        vec![header; ALPHA_COLUMNS.min(regret.len())].join("   ")
    );
    for row in 0..rows {
        let cells: Vec<String> = (0..ALPHA_COLUMNS)
            .filter_map(|col| regret.get(col * rows + row))
            .map(|&(a, r)| {
                let spent = cost
                    .get(a as usize - 1)
                    .map_or_else(|| "—".into(), |p| format!("{:.1}", p.1));
                format!("{a:>5}  {r:>8.4}  {spent:>8}")
            })
            .collect();
        let _ = writeln!(out, "  {}", cells.join("   "));
    }
    let _ = writeln!(out);
}

/// Most warnings printed (the JSON report has them all).
const MAX_WARNINGS: usize = 10;

/// What the intervals are, the stage-1 diagnostics in brief, and the warnings.
fn uncertainty_section(
    out: &mut String,
    report: &StudyReport,
    stage1: Estimator,
    stage2: Estimator,
) {
    let any = |e: Estimator| report.candidates.iter().find_map(|c| c.uncertainty.get(&e));
    let Some(u1) = any(stage1) else {
        return;
    };
    let _ = writeln!(
        out,
        "Uncertainty: {:.0} % percentile intervals of a paired bootstrap ({} resamples the \
         episodes{}).",
        u1.level * 100.0,
        stage1.as_str(),
        any(stage2).map_or_else(String::new, |u2| match u2.method {
            UncertaintyMethod::InitialStateBootstrap => format!(
                "; {} only the initial states, with its fit held fixed, so its intervals \
                 are too narrow",
                stage2.as_str()
            ),
            UncertaintyMethod::EpisodeBootstrap => {
                format!("; so does {}", stage2.as_str())
            }
            UncertaintyMethod::RefitBootstrap => {
                format!("; {} is refitted on each resample", stage2.as_str())
            }
        })
    );
    // FQE refitted on bootstrap resamples: the interval that includes the fit's own spread.
    let refitted: Vec<_> = report
        .candidates
        .iter()
        .filter_map(|c| Some((c, c.fqe_refit.as_ref()?)))
        .collect();
    if !refitted.is_empty() {
        let _ = writeln!(
            out,
            "  FQE refit intervals ({} kept candidates, FQE refitted on each of the first \
             resamples; the initial-state bootstrap in brackets):",
            refitted.len()
        );
        for (c, r) in refitted {
            let fixed = c
                .uncertainty
                .get(&Estimator::Fqe)
                .map_or_else(String::new, |u| {
                    format!(" ([{:.4}, {:.4}])", u.lower, u.upper)
                });
            let _ = writeln!(
                out,
                "    candidate {}: [{:.4}, {:.4}], se {:.4}{fixed}",
                c.candidate, r.lower, r.upper, r.se
            );
        }
    }
    let ess: Vec<f64> = report
        .candidates
        .iter()
        .filter_map(|c| {
            c.uncertainty
                .get(&stage1)?
                .diagnostics
                .as_ref()
                .map(|d| d.ess)
        })
        .collect();
    if !ess.is_empty() {
        let mut sorted = ess.clone();
        sorted.sort_by(f64::total_cmp);
        let _ = writeln!(
            out,
            "  {} effective sample size over {} candidates: min {:.1}, median {:.1}, max {:.1}",
            stage1.as_str(),
            ess.len(),
            sorted[0],
            sorted[sorted.len() / 2],
            sorted[sorted.len() - 1]
        );
    }
    if report.warnings.is_empty() {
        let _ = writeln!(out, "  no warnings");
    } else {
        let _ = writeln!(out, "Warnings ({}):", report.warnings.len());
        for w in report.warnings.iter().take(MAX_WARNINGS) {
            let _ = writeln!(out, "  - {w}");
        }
        if report.warnings.len() > MAX_WARNINGS {
            let _ = writeln!(
                out,
                "  … and {} more (see the JSON report)",
                report.warnings.len() - MAX_WARNINGS
            );
        }
    }
    let _ = writeln!(out);
}

#[cfg(test)]
mod tests {
    use super::*;
    use opesel_figures::sample::{sample_report, sample_report_stage2_on_all};
    use opesel_protocol::studies::Softening;

    #[test]
    fn report_names_the_chosen_policy_and_lists_the_kept_first() {
        let report = sample_report(24, 6);
        let text = render(&report, Estimator::Fqe);
        let chosen = report.chosen.as_ref().unwrap();
        assert!(
            text.contains(&format!("Chosen policy: candidate {} ", chosen.candidate)),
            "{text}"
        );
        // The ten rows: the 6 kept in FQE order, then 4 pruned in WIS order.
        let top = top_candidates(&report, Estimator::Fqe, 10);
        assert_eq!(top.len(), 10);
        assert_eq!(top[0].candidate, chosen.candidate, "stage-2 argmax first");
        assert!(top[..6].iter().all(|c| c.kept == Some(true)));
        assert!(top[6..].iter().all(|c| c.kept == Some(false)));
        let gate = report.gate.as_ref().unwrap();
        let pruned: Vec<u32> = top[6..].iter().map(|c| c.candidate).collect();
        assert_eq!(pruned, gate.pruned[..4]);
        let rows = text.lines().filter(|l| l.contains("FQI iteration")).count();
        assert_eq!(rows, 11, "chosen line + 10 table rows:\n{text}");
        let rho = report.estimators[0].spearman.unwrap();
        assert!(text.contains(&format!("{rho:.3}")), "{text}");
        assert!(text.contains("saved 45.0 CPU-s (75 %)"), "{text}");
    }

    #[test]
    fn report_says_where_epsilon_softening_was_applied() {
        let mut report = sample_report(6, 2);
        assert!(!render(&report, Estimator::Fqe).contains("softening"));
        let soft = |estimators: Vec<Estimator>| {
            Some(Softening {
                deterministic: true,
                epsilon: 0.01,
                estimators,
            })
        };
        for c in &mut report.candidates {
            c.softening = soft(vec![Estimator::Wis]);
        }
        report.candidates[1].softening = soft(vec![Estimator::Wis, Estimator::WdrFqe]);
        report.candidates[4].softening = Some(Softening {
            deterministic: false,
            epsilon: 0.0,
            estimators: Vec::new(),
        });
        let text = render(&report, Estimator::Fqe);
        for line in [
            "ε-softening of deterministic candidates (1 − ε on their action, ε = 0.01):",
            "  in wis: candidates 0, 2–3, 5\n",
            "  in wis, wdr_fqe: candidate 1\n",
            "No ε-softening (stochastic, scored as given): candidate 4\n",
        ] {
            assert!(text.contains(line), "{line:?} in:\n{text}");
        }
    }

    #[test]
    fn report_states_intervals_reasons_and_warnings_in_words() {
        let report = sample_report(24, 6);
        let text = render(&report, Estimator::Fqe);
        let chosen = report.chosen.as_ref().unwrap().candidate;
        let c = &report.candidates[chosen as usize];
        let u = &c.uncertainty[&Estimator::Fqe];
        assert!(
            text.contains(&format!("[{:.4}, {:.4}]", u.lower, u.upper)),
            "the chosen row shows its FQE interval:\n{text}"
        );
        assert!(
            text.contains("chosen by argmax: the best stage-2 score"),
            "{text}"
        );
        assert!(
            text.contains("Gate: top_alpha: kept the 6 best of 24"),
            "{text}"
        );
        assert!(text.contains("90 % percentile intervals"), "{text}");
        assert!(text.contains("fqe only the initial states"), "{text}");
        assert!(text.contains("Warnings (1):"), "{text}");
        assert!(
            text.contains("WIS of candidate 3 rests on 3 episodes; ESS 2.1"),
            "{text}"
        );
        assert!(text.contains("min 2.1"), "{text}");
        assert!(!text.contains("FQE refit intervals"), "no refits: {text}");
        // With refits, the kept candidates' refit intervals are listed beside the fixed ones.
        assert!(
            text.contains("P(best) under fqe: over 200 replicates of its initial-state bootstrap, among 6 candidates"),
            "{text}"
        );
        let mut refitted = report.clone();
        let mut r = u.clone();
        r.method = UncertaintyMethod::RefitBootstrap;
        (r.lower, r.upper) = (u.lower - 0.125, u.upper + 0.125);
        refitted.candidates[chosen as usize].fqe_refit = Some(r.clone());
        for c in &mut refitted.candidates {
            if let Some(x) = c.ranking.get_mut(&Estimator::Fqe) {
                (x.method, x.replicates) = (UncertaintyMethod::RefitBootstrap, 20);
            }
        }
        let text = render(&refitted, Estimator::Fqe);
        assert!(
            text.contains(
                "P(best) under fqe: over its 20 refits on bootstrap resamples, among 6 candidates"
            ),
            "{text}"
        );
        assert!(
            text.contains(&format!(
                "candidate {chosen}: [{:.4}, {:.4}], se {:.4} ([{:.4}, {:.4}])",
                r.lower, r.upper, r.se, u.lower, u.upper
            )),
            "{text}"
        );
    }

    /// Two-stage selection's regret at α, computed here from the scores and the truth alone:
    /// the α best by WIS (ties → lower index), then the best FQE among them.
    fn two_stage_regret(report: &StudyReport, alpha: usize) -> f64 {
        let mut order: Vec<&CandidateReport> = report.candidates.iter().collect();
        let wis = |c: &CandidateReport| c.scores[&Estimator::Wis];
        let fqe = |c: &CandidateReport| c.scores[&Estimator::Fqe];
        order.sort_by(|a, b| {
            wis(b)
                .total_cmp(&wis(a))
                .then(a.candidate.cmp(&b.candidate))
        });
        let pick = order[..alpha]
            .iter()
            .copied()
            .reduce(|a, b| if fqe(b) > fqe(a) { b } else { a })
            .unwrap();
        let best = report
            .candidates
            .iter()
            .filter_map(|c| c.true_value)
            .fold(f64::MIN, f64::max);
        best - pick.true_value.unwrap()
    }

    #[test]
    fn report_compares_wis_alone_fqe_alone_and_two_stage_at_every_alpha() {
        let (k, alpha) = (24, 6);
        let report = sample_report_stage2_on_all(k, alpha);
        let text = render(&report, Estimator::Fqe);
        // Stage 1 costs π̂_b (1.0) + WIS (0.5); FQE 2.5 CPU-s per candidate.
        let metric = |e: Estimator| {
            report
                .estimators
                .iter()
                .find(|m| m.estimator == e)
                .and_then(|m| m.regret)
                .unwrap()
        };
        assert!(
            text.contains(&format!(
                "wis alone (α = 1, no fqe):  regret {:.4}  1.5 CPU-s",
                metric(Estimator::Wis)
            )),
            "{text}"
        );
        assert!(
            text.contains(&format!(
                "fqe alone on all {k}:  regret {:.4}  60.0 CPU-s",
                metric(Estimator::Fqe)
            )),
            "{text}"
        );
        assert!(
            text.contains(&format!(
                "wis → fqe at the study's α = {alpha}:  regret {:.4}  16.5 CPU-s",
                report.chosen_regret.unwrap()
            )),
            "{text}"
        );
        for a in 1..=k as usize {
            let cell = format!(
                "{a:>5}  {:>8.4}  {:>8.1}",
                two_stage_regret(&report, a),
                1.5 + 2.5 * a as f64
            );
            assert!(
                text.contains(&cell),
                "no row for α = {a} ({cell:?}):\n{text}"
            );
        }
        assert!(text.contains(&format!("for α = 1..{k} ")), "{text}");
        // The extra FQE jobs are the comparison's cost, not stage 2's: the gate's saving is
        // still stated against FQE on all K.
        assert!(
            text.contains(
                "60.0 CPU-s measured (2.50 CPU-s per candidate); the gate saves 45.0 CPU-s (75 %)"
            ),
            "{text}"
        );
    }

    #[test]
    fn without_stage2_on_every_candidate_the_curve_stops_at_alpha_and_says_why() {
        let report = sample_report(24, 6);
        let text = render(&report, Estimator::Fqe);
        assert!(text.contains("fqe alone on all 24: not run"), "{text}");
        assert!(text.contains("for α = 1..6 "), "{text}");
        let cell = format!("{:>5}  {:>8.4}", 6, two_stage_regret_kept(&report, 6));
        assert!(text.contains(&cell), "{text}");
    }

    /// [`two_stage_regret`] where only the kept candidates have FQE scores.
    fn two_stage_regret_kept(report: &StudyReport, alpha: usize) -> f64 {
        let kept = &report.gate.as_ref().unwrap().kept[..alpha];
        let fqe = |c: u32| report.candidates[c as usize].scores[&Estimator::Fqe];
        let pick = kept
            .iter()
            .copied()
            .reduce(|a, b| if fqe(b) > fqe(a) { b } else { a })
            .unwrap();
        let best = report
            .candidates
            .iter()
            .filter_map(|c| c.true_value)
            .fold(f64::MIN, f64::max);
        best - report.candidates[pick as usize].true_value.unwrap()
    }
}
