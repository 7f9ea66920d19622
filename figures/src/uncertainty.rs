//! The figures that need no ground truth, drawn from the intervals, P(best) and diagnostics
//! every score carries (true values are overlaid where the study knows them):
//!
//! - `scores_with_intervals.svg`: every candidate's stage-1 and stage-2 score with its
//!   interval bar, sorted by score, one panel per stage;
//! - `stage1_vs_stage2.svg`: stage-2 against stage-1 score of the kept candidates, both bars;
//! - `p_best.svg`: P(best) of the leading candidates under the selecting estimator;
//! - `ess_overview.svg`: the stage-1 effective sample size of every candidate.
//!
//! FQE's bar is its refit interval where the report has one (`fqe_refit`), else its
//! initial-state bootstrap; titles and point labels say which.
//!
//! Drawn points are `<circle class="point">`, interval bars `<line class="interval">` and true
//! values `<rect class="truth">`, so tests can count them.

use opesel_protocol::studies::{CandidateReport, Estimator, StudyReport};
use opesel_protocol::uncertainty::{ScoreUncertainty, UncertaintyMethod};

use crate::curves::stage1_estimator;
use crate::svg::{document, padded, Figure, Panel, COLORS};

/// Every uncertainty figure the report has data for.
pub fn figures(report: &StudyReport, stage2: Estimator) -> Vec<Figure> {
    let stage1 = report
        .gate
        .as_ref()
        .map(|g| stage1_estimator(g.stage1))
        .unwrap_or(Estimator::Wis);
    let mut out = Vec::new();
    let mut push = |file_name, svg: Option<String>| {
        if let Some(svg) = svg {
            out.push(Figure { file_name, svg });
        }
    };
    push(
        "scores_with_intervals.svg",
        scores_with_intervals(report, &[stage1, stage2]),
    );
    push(
        "stage1_vs_stage2.svg",
        stage1_vs_stage2(report, stage1, stage2),
    );
    push("p_best.svg", p_best(report, stage1, stage2, 10));
    push("ess_overview.svg", ess_overview(report, stage1));
    out
}

/// The interval drawn for `est`'s score of `c`: FQE's refit interval where there is one,
/// else the estimator's own.
fn drawn_interval(c: &CandidateReport, est: Estimator) -> Option<&ScoreUncertainty> {
    match (est, &c.fqe_refit) {
        (Estimator::Fqe, Some(r)) => Some(r),
        _ => c.uncertainty.get(&est),
    }
}

/// How a point's label names its interval's method.
fn method_label(m: UncertaintyMethod) -> &'static str {
    match m {
        UncertaintyMethod::EpisodeBootstrap => "episode bootstrap",
        UncertaintyMethod::InitialStateBootstrap => "initial-state bootstrap",
        UncertaintyMethod::RefitBootstrap => "refit bootstrap",
    }
}

/// ", N from refits" for a title, when any of the drawn intervals is a refit interval.
fn refit_note(methods: impl Iterator<Item = UncertaintyMethod>) -> String {
    let n = methods
        .filter(|m| *m == UncertaintyMethod::RefitBootstrap)
        .count();
    if n == 0 {
        String::new()
    } else {
        format!(", {n} from refits")
    }
}

/// One drawn score: `(candidate, score, lower, upper, true value, interval method)`.
type Drawn = (u32, f64, f64, f64, Option<f64>, UncertaintyMethod);

/// Every candidate `est` scored with an interval ([`drawn_interval`]), best score first.
fn with_intervals(report: &StudyReport, est: Estimator) -> Vec<Drawn> {
    let mut v: Vec<_> = report
        .candidates
        .iter()
        .filter_map(|c| {
            let s = *c.scores.get(&est)?;
            let u = drawn_interval(c, est)?;
            Some((c.candidate, s, u.lower, u.upper, c.true_value, u.method))
        })
        .filter(|p| p.1.is_finite() && p.2.is_finite() && p.3.is_finite())
        .collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    v
}

fn level_of(report: &StudyReport) -> String {
    let level = report
        .candidates
        .iter()
        .flat_map(|c| c.uncertainty.values())
        .map(|u| u.level)
        .next()
        .unwrap_or(0.9);
    format!("{}%", (level * 100.0).round())
}

/// One panel per estimator with intervals: the candidates sorted by score (x = position),
/// score with its interval bar, the true value overlaid.
pub fn scores_with_intervals(report: &StudyReport, estimators: &[Estimator]) -> Option<String> {
    let mut est: Vec<Estimator> = estimators.to_vec();
    est.dedup();
    let series: Vec<(Estimator, Vec<_>)> = est
        .into_iter()
        .map(|e| (e, with_intervals(report, e)))
        .filter(|(_, v)| !v.is_empty())
        .collect();
    if series.is_empty() {
        return None;
    }
    let chosen = report.chosen.as_ref().map(|c| c.candidate);
    let mut panels = String::new();
    for (i, (e, pts)) in series.iter().enumerate() {
        let xr = padded([1.0, pts.len() as f64].into_iter());
        let yr = padded(pts.iter().flat_map(|p| [p.2, p.3].into_iter().chain(p.4)));
        let mut panel = Panel::new(i, 0, xr, yr);
        panel.frame(
            &format!(
                "{} with {} intervals (n = {}{})",
                e.as_str(),
                level_of(report),
                pts.len(),
                refit_note(pts.iter().map(|p| p.5))
            ),
            "candidates, best score first",
            &format!("{} score", e.as_str()),
        );
        let color = COLORS[i % COLORS.len()];
        for (pos, &(c, s, lo, hi, t, m)) in pts.iter().enumerate() {
            let x = pos as f64 + 1.0;
            panel.errbar(x, lo, hi, color);
            panel.point(
                x,
                s,
                color,
                &format!(
                    "candidate {c}: {s:.4} [{lo:.4}, {hi:.4}], {}",
                    method_label(m)
                ),
            );
            if let Some(t) = t {
                panel.truth(x, t, &format!("candidate {c}: true value {t:.4}"));
            }
            if Some(c) == chosen {
                panel.ring(x, s, &format!("chosen: candidate {c}"));
            }
        }
        panel.legend(0, "score and interval", color);
        if pts.iter().any(|p| p.4.is_some()) {
            panel.legend(1, "true value", "#d62728");
        }
        panel.finish(e.as_str(), &mut panels);
    }
    Some(document(
        series.len(),
        1,
        "Scores with their bootstrap intervals",
        &panels,
    ))
}

/// A score with the ends of its interval and what the interval resampled (`None`: a score
/// without one, drawn as a point): `(score, lower, upper, method)`.
type Bounds = (f64, f64, f64, Option<UncertaintyMethod>);

/// Stage-2 against stage-1 score of every candidate both scored, with both interval bars.
pub fn stage1_vs_stage2(
    report: &StudyReport,
    stage1: Estimator,
    stage2: Estimator,
) -> Option<String> {
    let bounds = |c: &CandidateReport, e: Estimator| {
        let s = *c.scores.get(&e)?;
        Some(
            drawn_interval(c, e).map_or((s, s, s, None), |u| (s, u.lower, u.upper, Some(u.method))),
        )
    };
    let pts: Vec<(u32, Bounds, Bounds)> = report
        .candidates
        .iter()
        .filter_map(|c| Some((c.candidate, bounds(c, stage1)?, bounds(c, stage2)?)))
        .collect();
    if pts.is_empty() || stage1 == stage2 {
        return None;
    }
    let xr = padded(pts.iter().flat_map(|p| [p.1 .1, p.1 .2]));
    let yr = padded(pts.iter().flat_map(|p| [p.2 .1, p.2 .2]));
    let mut panel = Panel::new(0, 0, xr, yr);
    let note = refit_note(pts.iter().filter_map(|p| p.2 .3));
    panel.frame(
        &format!(
            "{} against {} (n = {}{})",
            stage2.as_str(),
            stage1.as_str(),
            pts.len(),
            if note.is_empty() {
                String::new()
            } else {
                format!("; {} intervals{note}", stage2.as_str())
            }
        ),
        &format!("{} score", stage1.as_str()),
        &format!("{} score", stage2.as_str()),
    );
    let chosen = report.chosen.as_ref().map(|c| c.candidate);
    let shown = |e: Estimator, (s, lo, hi, m): Bounds| match m {
        Some(m) => format!(
            "{} {s:.4} [{lo:.4}, {hi:.4}], {}",
            e.as_str(),
            method_label(m)
        ),
        None => format!("{} {s:.4}", e.as_str()),
    };
    for &(c, b1, b2) in &pts {
        let ((x, xlo, xhi, _), (y, ylo, yhi, _)) = (b1, b2);
        panel.hbar(y, xlo, xhi, COLORS[0]);
        panel.errbar(x, ylo, yhi, COLORS[0]);
        panel.point(
            x,
            y,
            COLORS[0],
            &format!(
                "candidate {c}: {}; {}",
                shown(stage1, b1),
                shown(stage2, b2)
            ),
        );
        if Some(c) == chosen {
            panel.ring(x, y, &format!("chosen: candidate {c}"));
        }
    }
    let mut panels = String::new();
    panel.finish("stages", &mut panels);
    Some(document(1, 1, "Stage 1 against stage 2", &panels))
}

/// P(best) of the `n` leading candidates under the selecting estimator (stage 2, or stage 1
/// before any stage-2 ranking), as lollipops from 0.
pub fn p_best(
    report: &StudyReport,
    stage1: Estimator,
    stage2: Estimator,
    n: usize,
) -> Option<String> {
    let pick = |e: Estimator| {
        let mut v: Vec<(u32, f64)> = report
            .candidates
            .iter()
            .filter_map(|c| Some((c.candidate, c.ranking.get(&e)?.p_best)))
            .collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        v.truncate(n);
        (e, v)
    };
    let (e, pts) = [pick(stage2), pick(stage1)]
        .into_iter()
        .find(|(_, v)| !v.is_empty())?;
    // Which replicates ranked them (FQE's refits, or the estimator's own bootstrap).
    let how = pts
        .first()
        .and_then(|&(c, _)| {
            let c = report.candidates.iter().find(|x| x.candidate == c)?;
            c.ranking.get(&e)
        })
        .map_or_else(String::new, |r| {
            format!(
                " ({} replicates of the {}, among {})",
                r.replicates,
                method_label(r.method),
                r.among
            )
        });
    let xr = padded([1.0, pts.len() as f64].into_iter());
    let mut panel = Panel::new(0, 0, xr, (0.0, 1.05));
    panel.frame(
        &format!(
            "P(best) under {}{how}, the {} leading",
            e.as_str(),
            pts.len()
        ),
        "candidates, most likely best first",
        "P(best)",
    );
    for (pos, &(c, p)) in pts.iter().enumerate() {
        let x = pos as f64 + 1.0;
        panel.errbar(x, 0.0, p, COLORS[1]);
        panel.point(x, p, COLORS[1], &format!("candidate {c}: P(best) {p:.3}"));
    }
    let mut panels = String::new();
    panel.finish("p_best", &mut panels);
    Some(document(1, 1, "Probability of being the best", &panels))
}

/// The stage-1 Kish effective sample size of every candidate, sorted by it, with the level
/// below which the report warns.
pub fn ess_overview(report: &StudyReport, stage1: Estimator) -> Option<String> {
    let mut pts: Vec<(u32, f64, u32)> = report
        .candidates
        .iter()
        .filter_map(|c| {
            let d = c.uncertainty.get(&stage1)?.diagnostics.as_ref()?;
            Some((c.candidate, d.ess, d.nonzero_episodes))
        })
        .collect();
    if pts.is_empty() {
        return None;
    }
    pts.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let xr = padded([1.0, pts.len() as f64].into_iter());
    let yr = padded(pts.iter().map(|p| p.1).chain([0.0]));
    let mut panel = Panel::new(0, 0, xr, yr);
    panel.frame(
        &format!(
            "{} effective sample size (n = {})",
            stage1.as_str(),
            pts.len()
        ),
        "candidates, largest ESS first",
        "Kish ESS",
    );
    for (pos, &(c, ess, nz)) in pts.iter().enumerate() {
        panel.point(
            pos as f64 + 1.0,
            ess,
            COLORS[2],
            &format!("candidate {c}: ESS {ess:.1}, {nz} episodes with weight"),
        );
    }
    panel.hline(10.0, "ESS 10");
    let mut panels = String::new();
    panel.finish("ess", &mut panels);
    Some(document(1, 1, "Effective sample size", &panels))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::sample_report;

    /// (panel, points, interval bars, true values) of every panel.
    fn counts(svg: &str) -> Vec<(String, usize, usize, usize)> {
        let doc = roxmltree::Document::parse(svg).expect("well-formed XML");
        doc.descendants()
            .filter(|n| n.attribute("class") == Some("panel"))
            .map(|g| {
                let n = |class| {
                    g.descendants()
                        .filter(|n| n.attribute("class") == Some(class))
                        .count()
                };
                (
                    g.attribute("data-panel").unwrap_or("").to_owned(),
                    n("point"),
                    n("interval"),
                    n("truth"),
                )
            })
            .collect()
    }

    #[test]
    fn interval_figures_draw_a_bar_per_scored_candidate_and_truth_when_known() {
        let report = sample_report(12, 4);
        let svg = scores_with_intervals(&report, &[Estimator::Wis, Estimator::Fqe]).unwrap();
        assert_eq!(
            counts(&svg),
            [("wis".into(), 12, 12, 12), ("fqe".into(), 4, 4, 4)]
        );
        let svg = stage1_vs_stage2(&report, Estimator::Wis, Estimator::Fqe).unwrap();
        assert_eq!(counts(&svg), [("stages".into(), 4, 8, 0)]);
        let svg = p_best(&report, Estimator::Wis, Estimator::Fqe, 10).unwrap();
        assert_eq!(counts(&svg), [("p_best".into(), 4, 4, 0)]);
        let svg = ess_overview(&report, Estimator::Wis).unwrap();
        assert_eq!(counts(&svg), [("ess".into(), 12, 0, 0)]);
    }

    /// Every point label and panel title of a figure.
    fn texts(svg: &str) -> Vec<String> {
        let doc = roxmltree::Document::parse(svg).expect("well-formed XML");
        doc.descendants()
            .filter(|n| n.is_text())
            .filter_map(|n| n.text())
            .map(str::to_owned)
            .collect()
    }

    #[test]
    fn fqe_bars_are_the_refit_intervals_where_there_are_refits_and_say_so() {
        let mut report = sample_report(12, 4);
        let kept = report.gate.as_ref().unwrap().kept.clone();
        let (with, without) = (kept[0], kept[1]);
        let fixed = report.candidates[with as usize].uncertainty[&Estimator::Fqe].clone();
        let fqe = report.candidates[with as usize].scores[&Estimator::Fqe];
        // Without refits: the initial-state interval, labelled so.
        let before = format!(
            "candidate {with}: {fqe:.4} [{:.4}, {:.4}], initial-state bootstrap",
            fixed.lower, fixed.upper
        );
        let svg = scores_with_intervals(&report, &[Estimator::Wis, Estimator::Fqe]).unwrap();
        assert!(texts(&svg).contains(&before), "{svg}");
        assert!(!svg.contains("refit"), "{svg}");

        let mut refit = fixed.clone();
        refit.method = UncertaintyMethod::RefitBootstrap;
        (refit.lower, refit.upper) = (fixed.lower - 0.25, fixed.upper + 0.5);
        report.candidates[with as usize].fqe_refit = Some(refit.clone());
        let svg = scores_with_intervals(&report, &[Estimator::Wis, Estimator::Fqe]).unwrap();
        let t = texts(&svg);
        let after = format!(
            "candidate {with}: {fqe:.4} [{:.4}, {:.4}], refit bootstrap",
            refit.lower, refit.upper
        );
        assert!(t.contains(&after), "{svg}");
        assert!(!t.contains(&before), "{svg}");
        // A kept candidate without refits keeps its own interval.
        let other = &report.candidates[without as usize];
        let u = &other.uncertainty[&Estimator::Fqe];
        assert!(
            t.iter()
                .any(|l| l.starts_with(&format!("candidate {without}: "))
                    && l.ends_with(&format!(
                        "[{:.4}, {:.4}], initial-state bootstrap",
                        u.lower, u.upper
                    ))),
            "{svg}"
        );
        assert!(
            t.iter()
                .any(|l| l.contains("fqe with 90% intervals (n = 4, 1 from refits)")),
            "{svg}"
        );
        // Still one bar per scored candidate.
        assert_eq!(
            counts(&svg),
            [("wis".into(), 12, 12, 12), ("fqe".into(), 4, 4, 4)]
        );

        let svg = stage1_vs_stage2(&report, Estimator::Wis, Estimator::Fqe).unwrap();
        let t = texts(&svg);
        assert!(
            t.iter()
                .any(|l| l.starts_with(&format!("candidate {with}: wis "))
                    && l.ends_with(&format!(
                        "; fqe {fqe:.4} [{:.4}, {:.4}], refit bootstrap",
                        refit.lower, refit.upper
                    ))),
            "{svg}"
        );
        assert!(
            t.iter().any(|l| l.contains("fqe intervals, 1 from refits")),
            "{svg}"
        );
    }

    #[test]
    fn without_ground_truth_the_figures_remain_and_only_the_overlay_goes() {
        let mut report = sample_report(12, 4);
        for c in &mut report.candidates {
            c.true_value = None;
        }
        let names: Vec<_> = figures(&report, Estimator::Fqe)
            .into_iter()
            .map(|f| f.file_name)
            .collect();
        assert_eq!(
            names,
            [
                "scores_with_intervals.svg",
                "stage1_vs_stage2.svg",
                "p_best.svg",
                "ess_overview.svg"
            ]
        );
        let svg = scores_with_intervals(&report, &[Estimator::Wis]).unwrap();
        assert_eq!(counts(&svg), [("wis".into(), 12, 12, 0)]);
    }
}
