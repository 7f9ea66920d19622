//! The study's three figures as self-contained SVG, written by hand (a plotting crate would
//! cost more build time than these scatter and line charts are worth):
//!
//! - `scores_vs_truth.svg`: each estimator's score against the true value, one panel per
//!   estimator, the chosen policy ringed;
//! - `regret_vs_alpha.svg`: the regret two-stage selection would have had for each α;
//! - `cost_vs_alpha.svg`: the CPU-seconds of selection for each α, against stage 2 on all K;
//! - and the figures that need no ground truth ([`crate::uncertainty`]).
//!
//! Every data point is a `<circle class="point">` inside a `<g class="panel">`, so tests (and
//! scripts) can count what was drawn.

use std::fmt::Write;

use opesel_protocol::studies::{Estimator, StudyReport};

use crate::curves::{cost_by_alpha, regret_by_alpha, stage1_cpu_seconds};

/// One figure ready to be written to a file.
#[derive(Debug, Clone)]
pub struct Figure {
    /// File name to write it under.
    pub file_name: &'static str,
    /// The SVG document.
    pub svg: String,
}

/// Every figure the report has data for (score panels need true values, the α curves need a
/// gate and completed stage-2 jobs, the uncertainty figures need intervals).
pub fn figures(report: &StudyReport, stage2: Estimator) -> Vec<Figure> {
    let mut out = Vec::new();
    if let Some(svg) = scores_vs_truth(report) {
        out.push(Figure {
            file_name: "scores_vs_truth.svg",
            svg,
        });
    }
    if let Some(svg) = regret_vs_alpha(report, stage2) {
        out.push(Figure {
            file_name: "regret_vs_alpha.svg",
            svg,
        });
    }
    if let Some(svg) = cost_vs_alpha(report) {
        out.push(Figure {
            file_name: "cost_vs_alpha.svg",
            svg,
        });
    }
    out.extend(crate::uncertainty::figures(report, stage2));
    out
}

const PANEL_W: f64 = 300.0;
const PANEL_H: f64 = 240.0;
const MARGIN_L: f64 = 60.0;
const MARGIN_R: f64 = 16.0;
const MARGIN_T: f64 = 34.0;
const MARGIN_B: f64 = 46.0;

/// Escapes text for XML content and attribute values.
pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Tick positions at 1/2/5 × 10^k steps covering `[lo, hi]`.
fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= target as f64)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e4).contains(&a) {
        format!("{v:.1e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    }
}

/// Data range padded by 5 % (and widened when flat) so points never sit on the frame.
pub fn padded(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        let w = lo.abs().max(1.0) * 0.05;
        return (lo - w, hi + w);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// One chart area: maps data coordinates to pixels and draws into an SVG group.
pub struct Panel {
    x0: f64,
    y0: f64,
    xr: (f64, f64),
    yr: (f64, f64),
    body: String,
}

impl Panel {
    pub fn new(col: usize, row: usize, xr: (f64, f64), yr: (f64, f64)) -> Self {
        Panel {
            x0: col as f64 * (MARGIN_L + PANEL_W + MARGIN_R) + MARGIN_L,
            y0: row as f64 * (MARGIN_T + PANEL_H + MARGIN_B) + MARGIN_T,
            xr,
            yr,
            body: String::new(),
        }
    }

    fn px(&self, x: f64) -> f64 {
        self.x0 + (x - self.xr.0) / (self.xr.1 - self.xr.0) * PANEL_W
    }

    fn py(&self, y: f64) -> f64 {
        self.y0 + PANEL_H - (y - self.yr.0) / (self.yr.1 - self.yr.0) * PANEL_H
    }

    pub fn frame(&mut self, title: &str, xlabel: &str, ylabel: &str) {
        let (x0, y0) = (self.x0, self.y0);
        let b = &mut self.body;
        let _ = write!(
            b,
            r##"<rect x="{x0:.1}" y="{y0:.1}" width="{PANEL_W}" height="{PANEL_H}" fill="#fff" stroke="#444"/>"##
        );
        let _ = write!(
            b,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="14" font-weight="bold">{}</text>"#,
            x0 + PANEL_W / 2.0,
            y0 - 10.0,
            esc(title)
        );
        let _ = write!(
            b,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="12">{}</text>"#,
            x0 + PANEL_W / 2.0,
            y0 + PANEL_H + 36.0,
            esc(xlabel)
        );
        let (lx, ly) = (x0 - 46.0, y0 + PANEL_H / 2.0);
        let _ = write!(
            b,
            r#"<text x="{lx:.1}" y="{ly:.1}" text-anchor="middle" font-size="12" transform="rotate(-90 {lx:.1} {ly:.1})">{}</text>"#,
            esc(ylabel)
        );
        for t in ticks(self.xr.0, self.xr.1, 5) {
            let x = self.px(t);
            let _ = write!(
                self.body,
                r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#444"/><text x="{x:.1}" y="{:.1}" text-anchor="middle" font-size="10">{}</text>"##,
                y0 + PANEL_H,
                y0 + PANEL_H + 4.0,
                y0 + PANEL_H + 16.0,
                fmt_tick(t)
            );
        }
        for t in ticks(self.yr.0, self.yr.1, 5) {
            let y = self.py(t);
            let _ = write!(
                self.body,
                r##"<line x1="{:.1}" y1="{y:.1}" x2="{x0:.1}" y2="{y:.1}" stroke="#444"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="10">{}</text>"##,
                x0 - 4.0,
                x0 - 6.0,
                y + 3.5,
                fmt_tick(t)
            );
        }
    }

    pub fn point(&mut self, x: f64, y: f64, fill: &str, label: &str) {
        let (cx, cy) = (self.px(x), self.py(y));
        let _ = write!(
            self.body,
            r#"<circle class="point" cx="{cx:.2}" cy="{cy:.2}" r="3" fill="{fill}" fill-opacity="0.75"><title>{}</title></circle>"#,
            esc(label)
        );
    }

    /// A vertical interval bar from `lo` to `hi` at `x`.
    pub fn errbar(&mut self, x: f64, lo: f64, hi: f64, stroke: &str) {
        let (px, y1, y2) = (self.px(x), self.py(lo), self.py(hi));
        let _ = write!(
            self.body,
            r#"<line class="interval" x1="{px:.2}" y1="{y1:.2}" x2="{px:.2}" y2="{y2:.2}" stroke="{stroke}" stroke-opacity="0.6"/>"#
        );
    }

    /// A horizontal interval bar from `lo` to `hi` at `y`.
    pub fn hbar(&mut self, y: f64, lo: f64, hi: f64, stroke: &str) {
        let (py, x1, x2) = (self.py(y), self.px(lo), self.px(hi));
        let _ = write!(
            self.body,
            r#"<line class="interval" x1="{x1:.2}" y1="{py:.2}" x2="{x2:.2}" y2="{py:.2}" stroke="{stroke}" stroke-opacity="0.6"/>"#
        );
    }

    /// A known true value: an open square at `(x, y)`.
    pub fn truth(&mut self, x: f64, y: f64, label: &str) {
        let (cx, cy) = (self.px(x), self.py(y));
        let _ = write!(
            self.body,
            r##"<rect class="truth" x="{:.2}" y="{:.2}" width="6" height="6" fill="none" stroke="#d62728"><title>{}</title></rect>"##,
            cx - 3.0,
            cy - 3.0,
            esc(label)
        );
    }

    /// A dashed horizontal reference line at `y`, labelled at the right.
    pub fn hline(&mut self, y: f64, label: &str) {
        let py = self.py(y);
        let _ = write!(
            self.body,
            r##"<line x1="{:.1}" y1="{py:.1}" x2="{:.1}" y2="{py:.1}" stroke="#888" stroke-dasharray="3,3"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="10" fill="#666">{}</text>"##,
            self.x0,
            self.x0 + PANEL_W,
            self.x0 + PANEL_W - 3.0,
            py - 3.0,
            esc(label)
        );
    }

    pub fn ring(&mut self, x: f64, y: f64, label: &str) {
        let (cx, cy) = (self.px(x), self.py(y));
        let _ = write!(
            self.body,
            r##"<circle class="marker" cx="{cx:.2}" cy="{cy:.2}" r="7" fill="none" stroke="#d62728" stroke-width="2"><title>{}</title></circle>"##,
            esc(label)
        );
    }

    pub fn polyline(&mut self, pts: &[(f64, f64)], stroke: &str, dashed: bool) {
        if pts.len() < 2 {
            return;
        }
        let coords: Vec<String> = pts
            .iter()
            .map(|&(x, y)| format!("{:.2},{:.2}", self.px(x), self.py(y)))
            .collect();
        let dash = if dashed {
            r#" stroke-dasharray="5,4""#
        } else {
            ""
        };
        let _ = write!(
            self.body,
            r#"<polyline points="{}" fill="none" stroke="{stroke}" stroke-width="1.5"{dash}/>"#,
            coords.join(" ")
        );
    }

    pub fn vline(&mut self, x: f64, label: &str) {
        let px = self.px(x);
        // The label sits at the panel's foot, where legends never are, and on whichever side
        // of the line keeps it inside the panel.
        let (lx, anchor) = if px > self.x0 + PANEL_W / 2.0 {
            (px - 3.0, "end")
        } else {
            (px + 3.0, "start")
        };
        let _ = write!(
            self.body,
            r##"<line x1="{px:.1}" y1="{:.1}" x2="{px:.1}" y2="{:.1}" stroke="#d62728" stroke-dasharray="3,3"/><text x="{lx:.1}" y="{:.1}" text-anchor="{anchor}" font-size="10" fill="#d62728">{}</text>"##,
            self.y0,
            self.y0 + PANEL_H,
            self.y0 + PANEL_H - 6.0,
            esc(label)
        );
    }

    pub fn legend(&mut self, row: usize, text: &str, color: &str) {
        let (x, y) = (self.x0 + 8.0, self.y0 + 14.0 + 14.0 * row as f64);
        let _ = write!(
            self.body,
            r#"<rect x="{x:.1}" y="{:.1}" width="10" height="3" fill="{color}"/><text x="{:.1}" y="{:.1}" font-size="10">{}</text>"#,
            y - 4.0,
            x + 14.0,
            y,
            esc(text)
        );
    }

    pub fn finish(self, id: &str, out: &mut String) {
        let _ = write!(
            out,
            r#"<g class="panel" data-panel="{}">{}</g>"#,
            esc(id),
            self.body
        );
    }
}

pub fn document(cols: usize, rows: usize, title: &str, panels: &str) -> String {
    let w = cols as f64 * (MARGIN_L + PANEL_W + MARGIN_R);
    let h = rows as f64 * (MARGIN_T + PANEL_H + MARGIN_B) + 24.0;
    format!(
        r##"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif">
<title>{}</title>
<rect width="100%" height="100%" fill="#fafafa"/>
<g transform="translate(0 24)">{panels}</g>
</svg>
"##,
        esc(title)
    )
}

pub const COLORS: [&str; 4] = ["#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e"];

/// One panel per estimator that scored a candidate with a known true value: its score (y)
/// against the true value (x), the chosen policy ringed. None without ground truth.
pub fn scores_vs_truth(report: &StudyReport) -> Option<String> {
    let estimators: Vec<Estimator> = {
        let mut e: Vec<Estimator> = report
            .candidates
            .iter()
            .filter(|c| c.true_value.is_some())
            .flat_map(|c| c.scores.keys().copied())
            .collect();
        e.sort();
        e.dedup();
        e
    };
    if estimators.is_empty() {
        return None;
    }
    let cols = estimators.len().min(3);
    let rows = estimators.len().div_ceil(cols);
    let chosen = report.chosen.as_ref().map(|c| c.candidate);
    let mut panels = String::new();
    for (i, &est) in estimators.iter().enumerate() {
        let pts: Vec<(u32, f64, f64)> = report
            .candidates
            .iter()
            .filter_map(|c| Some((c.candidate, c.true_value?, *c.scores.get(&est)?)))
            .filter(|p| p.1.is_finite() && p.2.is_finite())
            .collect();
        let xr = padded(pts.iter().map(|p| p.1));
        let yr = padded(pts.iter().map(|p| p.2));
        let mut panel = Panel::new(i % cols, i / cols, xr, yr);
        let rho = report
            .estimators
            .iter()
            .find(|m| m.estimator == est)
            .and_then(|m| m.spearman);
        let title = match rho {
            Some(r) => format!("{} (Spearman ρ = {r:.2}, n = {})", est.as_str(), pts.len()),
            None => format!("{} (n = {})", est.as_str(), pts.len()),
        };
        panel.frame(&title, "true value", &format!("{} score", est.as_str()));
        for &(c, t, s) in &pts {
            panel.point(
                t,
                s,
                COLORS[i % COLORS.len()],
                &format!("candidate {c}: true {t:.4}, score {s:.4}"),
            );
            if Some(c) == chosen {
                panel.ring(t, s, &format!("chosen: candidate {c}"));
            }
        }
        panel.finish(est.as_str(), &mut panels);
    }
    Some(document(
        cols,
        rows,
        "OPE score against true value",
        &panels,
    ))
}

/// Regret of two-stage selection against α (see [`regret_by_alpha`]), the study's α marked.
/// None without ground truth or before any stage-2 score.
pub fn regret_vs_alpha(report: &StudyReport, stage2: Estimator) -> Option<String> {
    let curve = regret_by_alpha(report, stage2);
    if curve.is_empty() {
        return None;
    }
    let pts: Vec<(f64, f64)> = curve.iter().map(|&(a, r)| (a as f64, r)).collect();
    let xr = padded(pts.iter().map(|p| p.0));
    let yr = padded(pts.iter().map(|p| p.1).chain([0.0]));
    let mut panel = Panel::new(0, 0, xr, yr);
    let stage1 = report
        .gate
        .as_ref()
        .map(|g| crate::curves::stage1_estimator(g.stage1).as_str())
        .unwrap_or("stage 1");
    panel.frame(
        &format!("Regret of {stage1} → {} by α", stage2.as_str()),
        "α (candidates kept for stage 2)",
        "regret (true value)",
    );
    panel.polyline(&pts, COLORS[0], false);
    for &(a, r) in &pts {
        panel.point(a, r, COLORS[0], &format!("α = {a}: regret {r:.4}"));
    }
    if let Some(g) = &report.gate {
        panel.vline(g.alpha as f64, &format!("α = {}", g.alpha));
    }
    let mut panels = String::new();
    panel.finish("regret", &mut panels);
    Some(document(1, 1, "Regret against α", &panels))
}

/// CPU-seconds of selection against α (see [`cost_by_alpha`]), with the measured point of the
/// study and the cost of stage 2 on every candidate. None before any stage-2 job completed.
pub fn cost_vs_alpha(report: &StudyReport) -> Option<String> {
    let curve = cost_by_alpha(report);
    if curve.is_empty() {
        return None;
    }
    let k = report.candidates.len() as f64;
    let stage1 = stage1_cpu_seconds(report);
    let all_k = report
        .compute
        .stage2_all_k_estimated_cpu_seconds
        .map(|v| v + stage1);
    let measured = report
        .gate
        .as_ref()
        .map(|g| (g.alpha as f64, stage1 + report.compute.stage2_cpu_seconds));
    let pts: Vec<(f64, f64)> = curve.iter().map(|&(a, c)| (a as f64, c)).collect();
    let xr = padded(pts.iter().map(|p| p.0));
    let (y_lo, y_hi) = padded(
        pts.iter()
            .map(|p| p.1)
            .chain(all_k)
            .chain(measured.map(|m| m.1))
            .chain([0.0]),
    );
    // Headroom above the highest cost keeps the two legend rows clear of the curves.
    let yr = (y_lo, y_hi + (y_hi - y_lo) * 0.15);
    let mut panel = Panel::new(0, 0, xr, yr);
    panel.frame(
        "Selection compute by α",
        "α (candidates kept for stage 2)",
        "CPU-seconds (stage 1 + stage 2)",
    );
    panel.polyline(&pts, COLORS[0], false);
    for &(a, c) in &pts {
        panel.point(a, c, COLORS[0], &format!("α = {a}: {c:.1} CPU-s"));
    }
    panel.legend(
        0,
        "estimated from the measured mean stage-2 cost",
        COLORS[0],
    );
    if let Some(v) = all_k {
        panel.polyline(&[(xr.0, v), (xr.1.max(k), v)], "#7f7f7f", true);
        panel.legend(1, &format!("stage 2 on all K: {v:.1} CPU-s"), "#7f7f7f");
    }
    if let Some((a, c)) = measured {
        panel.ring(a, c, &format!("measured at α = {a}: {c:.1} CPU-s"));
        panel.vline(a, &format!("α = {a}"));
    }
    let mut panels = String::new();
    panel.finish("cost", &mut panels);
    Some(document(1, 1, "Compute against α", &panels))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::sample_report;

    fn panels(svg: &str) -> Vec<(String, usize, usize)> {
        let doc = roxmltree::Document::parse(svg).expect("well-formed XML");
        assert_eq!(doc.root_element().tag_name().name(), "svg");
        doc.descendants()
            .filter(|n| n.attribute("class") == Some("panel"))
            .map(|g| {
                let points = g
                    .descendants()
                    .filter(|n| n.tag_name().name() == "circle")
                    .filter(|n| n.attribute("class") == Some("point"))
                    .count();
                let markers = g
                    .descendants()
                    .filter(|n| n.attribute("class") == Some("marker"))
                    .count();
                (
                    g.attribute("data-panel").unwrap_or("").to_owned(),
                    points,
                    markers,
                )
            })
            .collect()
    }

    #[test]
    fn score_panels_one_per_estimator_with_one_point_per_scored_candidate() {
        let report = sample_report(12, 4);
        let svg = scores_vs_truth(&report).unwrap();
        let p = panels(&svg);
        assert_eq!(
            p,
            [("wis".to_owned(), 12, 1), ("fqe".to_owned(), 4, 1)],
            "WIS scored all 12, FQE the 4 kept; the chosen one is ringed in both"
        );
    }

    #[test]
    fn alpha_figures_have_a_point_per_alpha() {
        let report = sample_report(12, 4);
        let regret = regret_vs_alpha(&report, Estimator::Fqe).unwrap();
        assert_eq!(panels(&regret), [("regret".to_owned(), 4, 0)]);
        let cost = cost_vs_alpha(&report).unwrap();
        assert_eq!(panels(&cost), [("cost".to_owned(), 12, 1)]);
        let all = figures(&report, Estimator::Fqe);
        let names: Vec<_> = all.iter().map(|f| f.file_name).collect();
        assert_eq!(
            names[..3],
            [
                "scores_vs_truth.svg",
                "regret_vs_alpha.svg",
                "cost_vs_alpha.svg"
            ]
        );
    }

    #[test]
    fn figures_without_data_are_skipped_and_labels_are_escaped() {
        let mut report = sample_report(6, 2);
        for c in &mut report.candidates {
            c.true_value = None;
        }
        report.compute.stage2_mean_cpu_seconds_per_candidate = None;
        let needing_truth = [
            "scores_vs_truth.svg",
            "regret_vs_alpha.svg",
            "cost_vs_alpha.svg",
        ];
        let drawn = figures(&report, Estimator::Fqe);
        assert!(
            !drawn.is_empty(),
            "the uncertainty figures need no ground truth"
        );
        assert!(drawn.iter().all(|f| !needing_truth.contains(&f.file_name)));
        for c in &mut report.candidates {
            c.uncertainty.clear();
            c.ranking.clear();
        }
        // Without intervals only the stage-1 against stage-2 scatter (as points) is left...
        let names: Vec<_> = figures(&report, Estimator::Fqe)
            .iter()
            .map(|f| f.file_name)
            .collect();
        assert_eq!(names, ["stage1_vs_stage2.svg"]);
        // ...and without stage-2 scores nothing.
        for c in &mut report.candidates {
            c.scores.remove(&Estimator::Fqe);
        }
        assert!(figures(&report, Estimator::Fqe).is_empty());
        assert_eq!(esc(r#"a<b & "c">"#), "a&lt;b &amp; &quot;c&quot;&gt;");
    }

    #[test]
    fn ticks_cover_the_range_at_round_steps() {
        assert_eq!(
            ticks(0.0, 1.0, 5),
            [0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
        );
        let t = ticks(-0.37, 0.52, 5);
        assert!(t.len() >= 3 && t.len() <= 6, "{t:?}");
        assert!(t.iter().all(|v| (-0.37..=0.52).contains(v)));
    }
}
