//! The paper's figures of the main experiment, from kept runs (`opesel experiment summarize`):
//! each estimator's score against the true value for one run, the regret of two-stage
//! selection by α with the two single-estimator references, and its compute by α. Drawn with
//! the study figures' panels, so both look alike.

use super::svg::{document, padded, Panel, COLORS};

/// One estimator's scores of one run.
pub struct ScorePanel<'a> {
    /// Estimator name.
    pub method: &'a str,
    /// Spearman ρ with the true values.
    pub spearman: Option<f64>,
    /// `(true value, score)` per candidate.
    pub points: Vec<(f64, f64)>,
}

/// Score against true value, one panel per estimator.
pub fn scores_vs_truth(run: usize, panels: &[ScorePanel<'_>]) -> String {
    let cols = panels.len().clamp(1, 3);
    let rows = panels.len().div_ceil(cols);
    let mut out = String::new();
    for (i, p) in panels.iter().enumerate() {
        let pts: Vec<(f64, f64)> = p
            .points
            .iter()
            .copied()
            .filter(|(t, s)| t.is_finite() && s.is_finite())
            .collect();
        let mut panel = Panel::new(
            i % cols,
            i / cols,
            padded(pts.iter().map(|p| p.0)),
            padded(pts.iter().map(|p| p.1)),
        );
        let title = match p.spearman {
            Some(r) => format!("{} (Spearman ρ = {r:.2})", p.method),
            None => p.method.to_string(),
        };
        panel.frame(&title, "true value", &format!("{} score", p.method));
        for (k, &(t, s)) in pts.iter().enumerate() {
            panel.point(
                t,
                s,
                COLORS[i % COLORS.len()],
                &format!("candidate {k}: true {t:.4}, score {s:.4}"),
            );
        }
        panel.finish(p.method, &mut out);
    }
    document(
        cols,
        rows,
        &format!("OPE score against true value, run {run}"),
        &out,
    )
}

/// A curve by α: mean over runs and its population standard deviation.
pub struct AlphaCurve {
    /// `(α, mean, std)`.
    pub points: Vec<(usize, f64, f64)>,
}

/// Regret of two-stage WIS → FQE by α (mean over runs, ± one std as a band of dashed lines),
/// with FQE alone (α = K) and WIS alone (α = 1) as horizontal references.
pub fn regret_vs_alpha(curve: &AlphaCurve, runs: usize) -> String {
    let pts: Vec<(f64, f64)> = curve
        .points
        .iter()
        .map(|&(a, m, _)| (a as f64, m))
        .collect();
    let lo: Vec<(f64, f64)> = curve
        .points
        .iter()
        .map(|&(a, m, s)| (a as f64, m - s))
        .collect();
    let hi: Vec<(f64, f64)> = curve
        .points
        .iter()
        .map(|&(a, m, s)| (a as f64, m + s))
        .collect();
    let xr = padded(pts.iter().map(|p| p.0));
    let yr = padded(hi.iter().chain(&lo).map(|p| p.1).chain([0.0]));
    let yr = (yr.0, yr.1 + (yr.1 - yr.0) * 0.2);
    let mut panel = Panel::new(0, 0, xr, yr);
    panel.frame(
        &format!("Regret of two-stage WIS → FQE by α ({runs} runs)"),
        "α (candidates kept for FQE)",
        "regret (true value)",
    );
    panel.polyline(&pts, COLORS[0], false);
    panel.polyline(&lo, COLORS[0], true);
    panel.polyline(&hi, COLORS[0], true);
    for &(a, m, s) in &curve.points {
        panel.point(
            a as f64,
            m,
            COLORS[0],
            &format!("α = {a}: regret {m:.4} ± {s:.4}"),
        );
    }
    panel.legend(0, "two-stage, mean ± std over runs", COLORS[0]);
    if let (Some(first), Some(last)) = (curve.points.first(), curve.points.last()) {
        panel.polyline(&[(xr.0, last.1), (xr.1, last.1)], COLORS[1], true);
        panel.legend(1, &format!("FQE alone: {:.4}", last.1), COLORS[1]);
        panel.polyline(&[(xr.0, first.1), (xr.1, first.1)], COLORS[3], true);
        panel.legend(2, &format!("WIS alone: {:.4}", first.1), COLORS[3]);
    }
    let mut out = String::new();
    panel.finish("regret", &mut out);
    document(1, 1, "Regret against α", &out)
}

/// Measured compute of two-stage selection by α relative to FQE on all K (mean over runs),
/// beside the paper's illustrative α / K.
pub fn cost_vs_alpha(measured: &AlphaCurve, k: usize) -> String {
    let pts: Vec<(f64, f64)> = measured
        .points
        .iter()
        .map(|&(a, m, _)| (a as f64, m))
        .collect();
    let model: Vec<(f64, f64)> = measured
        .points
        .iter()
        .map(|&(a, _, _)| (a as f64, a as f64 / k as f64))
        .collect();
    let xr = padded(pts.iter().map(|p| p.0));
    let yr = padded(pts.iter().chain(&model).map(|p| p.1).chain([0.0]));
    let yr = (yr.0, yr.1 + (yr.1 - yr.0) * 0.15);
    let mut panel = Panel::new(0, 0, xr, yr);
    panel.frame(
        "Compute of two-stage selection by α",
        "α (candidates kept for FQE)",
        "CPU time relative to FQE on all K",
    );
    panel.polyline(&pts, COLORS[0], false);
    for &(a, m, s) in &measured.points {
        panel.point(a as f64, m, COLORS[0], &format!("α = {a}: {m:.3} ± {s:.3}"));
    }
    panel.legend(0, "measured: WIS on all K + FQE on the α kept", COLORS[0]);
    panel.polyline(&model, "#7f7f7f", true);
    panel.legend(1, "the paper's cost model α / K", "#7f7f7f");
    let mut out = String::new();
    panel.finish("cost", &mut out);
    document(1, 1, "Compute against α", &out)
}
