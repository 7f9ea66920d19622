//! The report's figures for the dashboard: the same SVG documents the CLI writes to files
//! (drawn by `opesel_figures`), with a title each, ready to be inlined in a page.

use opesel_protocol::studies::{Stage2, StudyReport};
use opesel_protocol::views::{Figure, StudyFigures};

/// Every figure the report has data for, in the CLI's order.
pub fn study_figures(report: &StudyReport, stage2: Stage2) -> StudyFigures {
    let stage2 = opesel_figures::curves::stage2_estimator(stage2);
    let figures = opesel_figures::svg::figures(report, stage2)
        .into_iter()
        .map(|f| Figure {
            name: f.file_name.to_owned(),
            title: title(f.file_name).to_owned(),
            // The XML declaration is for files; a document inlined in HTML starts at <svg>.
            svg: f
                .svg
                .find("<svg")
                .map_or(f.svg.as_str(), |i| &f.svg[i..])
                .to_owned(),
        })
        .collect();
    StudyFigures { figures }
}

fn title(file_name: &str) -> &'static str {
    match file_name {
        "scores_vs_truth.svg" => "Each estimator's score against the true value",
        "regret_vs_alpha.svg" => "Regret of two-stage selection for each α",
        "cost_vs_alpha.svg" => "Compute of two-stage selection for each α",
        "scores_with_intervals.svg" => "Every candidate's score with its interval, sorted",
        "stage1_vs_stage2.svg" => "Stage-2 against stage-1 score, with both intervals",
        "p_best.svg" => "P(best) of the leading candidates",
        "ess_overview.svg" => "Effective sample size of the stage-1 weights",
        _ => "Figure",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_without_scores_has_no_figures() {
        let report: StudyReport = serde_json::from_value(serde_json::json!({
            "study_id": "00000000-0000-4000-8000-000000000000",
            "state": "running",
            "candidates": [],
            "gate": null,
            "chosen": null,
            "chosen_regret": null,
            "estimators": [],
            "compute": {
                "cpu_seconds_total": 0.0,
                "cpu_seconds_by_kind": {},
                "cpu_seconds_failed_attempts": 0.0,
                "stage2_candidates": 0,
                "stage2_jobs_avoided": 0,
                "stage2_mean_cpu_seconds_per_candidate": null,
                "stage2_cpu_seconds": 0.0,
                "stage2_all_k_estimated_cpu_seconds": null,
                "estimated_cpu_seconds_saved": null
            }
        }))
        .unwrap();
        assert!(study_figures(&report, Stage2::Fqe).figures.is_empty());
    }
}
