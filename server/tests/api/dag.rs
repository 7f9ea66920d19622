//! The study DAG: atomic promotion, the two-stage gate, selection, reuse and the report.

use reqwest::StatusCode;
use serde_json::Value;

use opesel_protocol::jobs::JobKind;

use crate::helpers::*;

async fn study(app: &TestApp, id: &str) -> Value {
    let (s, v) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(s, StatusCode::OK);
    v
}

#[tokio::test]
async fn the_gate_enqueues_exactly_alpha_stage2_jobs_and_the_study_picks_their_best() {
    let app = TestApp::spawn().await;
    let train = app.simulate(30, 1).await;
    let val = app.simulate(30, 2).await;
    let alpha = 4;
    let id = create_study(&app, &grid_study(&train, &val, alpha, "wdr_fqe", true)).await;
    let st = study(&app, &id).await;
    assert_eq!(st["candidates"], 12);
    // 2 train, fit_behavior and ground truth... wis waits on all of them.
    assert_eq!(st["jobs_by_state"]["available"], 3, "{st}");
    assert_eq!(st["jobs_by_state"]["pending"], 2, "{st}");

    // Run everything except the last training job: wis must stay pending.
    let mut seen = Vec::new();
    let mut held = None;
    while let Some(job) = app.claim("w").await {
        assert!(
            !matches!(job.kind, JobKind::Wis | JobKind::Fqe | JobKind::WdrFqe),
            "{:?} too early",
            job.kind
        );
        if job.kind == JobKind::TrainCandidates && held.is_none() {
            held = Some(job);
            continue;
        }
        let (r, a) = scripted_result(&app, &job).await;
        assert_eq!(app.complete(&job, r, a).await.0, StatusCode::OK);
        seen.push(job.kind);
    }
    let st = study(&app, &id).await;
    assert!(st["gate"].is_null());
    let held = held.expect("a train job");
    let (r, a) = scripted_result(&app, &held).await;
    let (s, v) = app.complete(&held, r, a).await;
    assert_eq!(s, StatusCode::OK);
    // Its completion promoted wis and ground_truth (the latter waited on it too), atomically.
    assert_eq!(v["promoted"], 2, "{v}");

    let wis = app.claim("w").await.unwrap();
    assert_eq!(wis.kind, JobKind::Wis);
    let (r, a) = scripted_result(&app, &wis).await;
    let (s, v) = app.complete(&wis, r, a).await;
    assert_eq!(s, StatusCode::OK);
    // The gate ran in the same transaction: alpha FQE jobs became available.
    assert_eq!(v["promoted"], alpha, "{v}");
    let st = study(&app, &id).await;
    let gate = &st["gate"];
    // WIS score = min(k, 10)/10: 10 and 11 tie, the lower index wins; then 9, 8.
    let kept: Vec<u64> = gate["kept"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(kept, [10, 11, 9, 8]);
    assert_eq!(
        gate["pruned"].as_array().unwrap().len(),
        12 - alpha as usize
    );
    let stage2 = st["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "stage2")
        .unwrap();
    assert_eq!(
        stage2["total"],
        2 * alpha,
        "fqe + wdr_fqe for the kept only: {st}"
    );

    let rest = drain(&app, "w").await;
    assert_eq!(rest.iter().filter(|k| *k == "fqe").count(), alpha as usize);
    assert_eq!(
        rest.iter().filter(|k| *k == "wdr_fqe").count(),
        alpha as usize
    );
    let st = study(&app, &id).await;
    assert_eq!(st["state"], "completed", "{st}");
    // WDR score (3k mod 4) among kept {10, 11, 9, 8}: 10→2, 11→1, 9→3, 8→0 ⇒ 9.
    assert_eq!(st["chosen"]["candidate"], 9);
    assert_eq!(st["chosen"]["stage2_score"], 3.0);

    let (s, rep) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(s, StatusCode::OK);
    let c = &rep["compute"];
    assert_eq!(c["stage2_candidates"], alpha);
    assert_eq!(c["stage2_jobs_avoided"], 2 * (12 - alpha));
    // Every scripted job reports 1.5 CPU-seconds; stage 2 per candidate = fqe + wdr = 3.
    assert_eq!(c["stage2_mean_cpu_seconds_per_candidate"], 3.0);
    assert_eq!(c["stage2_all_k_estimated_cpu_seconds"], 36.0);
    assert_eq!(c["estimated_cpu_seconds_saved"], 36.0 - 3.0 * alpha as f64);
    let n_jobs = 2 + 1 + 1 + 1 + 2 * alpha as usize;
    assert_eq!(c["cpu_seconds_total"], 1.5 * n_jobs as f64);
    let wis_m = rep["estimators"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["estimator"] == "wis")
        .unwrap();
    let truth: Vec<f64> = (0..12).map(fake_truth).collect();
    let wis_scores: Vec<f64> = (0..12).map(|k| fake_score("wis", k)).collect();
    let rho = ope::metrics::spearman(&truth, &wis_scores).unwrap();
    assert!((wis_m["spearman"].as_f64().unwrap() - rho).abs() < 1e-12);
    assert_eq!(wis_m["scored"], 12);
    let chosen_regret = truth.iter().cloned().fold(f64::MIN, f64::max) - truth[9];
    assert!((rep["chosen_regret"].as_f64().unwrap() - chosen_regret).abs() < 1e-12);
    let c9 = &rep["candidates"][9];
    assert_eq!(c9["kept"], true);
    assert_eq!(c9["hyperparameters"]["units"], 20);
    assert_eq!(c9["hyperparameters"]["iteration"], 8);
    assert_eq!(c9["ranks"]["wis"], 3);
    assert_eq!(
        app.metric("opesel_stage2_jobs_avoided_total").await,
        2.0 * (12 - alpha) as f64
    );
}

#[tokio::test]
async fn auxiliary_models_are_fitted_once_and_reused_by_later_studies() {
    let app = TestApp::spawn().await;
    let train = app.simulate(20, 1).await;
    let val = app.simulate(20, 2).await;
    let first = create_study(&app, &grid_study(&train, &val, 2, "fqe", false)).await;
    // A second study on the same validation data while the fit is still queued: it waits on
    // the same job instead of planning its own.
    let second = create_study(&app, &grid_study(&train, &val, 3, "fqe", false)).await;
    let aux_of = |st: &Value| {
        st["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["stage"] == "aux")
            .map(|s| s["total"].as_u64().unwrap())
    };
    assert_eq!(aux_of(&study(&app, &first).await), Some(1));
    assert_eq!(aux_of(&study(&app, &second).await), None);
    let kinds = drain(&app, "w").await;
    assert_eq!(kinds.iter().filter(|k| *k == "fit_behavior").count(), 1);
    assert_eq!(study(&app, &first).await["state"], "completed");
    assert_eq!(study(&app, &second).await["state"], "completed");
    // A third study after the fit is stored: its WIS job needs nothing but training.
    let third = create_study(&app, &grid_study(&train, &val, 1, "fqe", false)).await;
    assert_eq!(aux_of(&study(&app, &third).await), None);
    let kinds = drain(&app, "w").await;
    assert!(!kinds.iter().any(|k| k == "fit_behavior"));
    assert_eq!(study(&app, &third).await["state"], "completed");
}

#[tokio::test]
async fn extra_estimators_run_on_every_candidate_and_the_gate_reuses_them() {
    let app = TestApp::spawn().await;
    let train = app.simulate(20, 1).await;
    let val = app.simulate(20, 2).await;
    let mut spec = grid_study(&train, &val, 3, "fqe", false);
    spec["selection"]["extra_estimators"] = serde_json::json!(["fqe", "am"]);
    let id = create_study(&app, &spec).await;
    let kinds = drain(&app, "w").await;
    assert_eq!(kinds.iter().filter(|k| *k == "fqe").count(), 12);
    assert_eq!(kinds.iter().filter(|k| *k == "am").count(), 12);
    let st = study(&app, &id).await;
    assert_eq!(st["state"], "completed");
    let (_, rep) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(rep["compute"]["stage2_jobs_avoided"], 0);
    // FQE score (7k mod 5) among kept {10, 11, 9}: 0, 2, 3 ⇒ 9.
    assert_eq!(st["chosen"]["candidate"], 9);
}

/// FQE as an extra estimator (the paper's comparison needs it on every candidate) is not
/// stage 2's cost: stage 2 is what the kept candidates cost, and the saving is stated against
/// FQE on all K, which the extras measured.
#[tokio::test]
async fn stage2_cost_counts_the_kept_only_when_fqe_also_runs_as_an_extra() {
    let app = TestApp::spawn().await;
    let train = app.simulate(30, 1).await;
    let val = app.simulate(30, 2).await;
    let alpha = 4;
    let mut spec = grid_study(&train, &val, alpha, "fqe", true);
    spec["selection"]["extra_estimators"] = serde_json::json!(["fqe"]);
    let id = create_study(&app, &spec).await;
    let done = drain(&app, "w").await;
    assert_eq!(done.iter().filter(|k| *k == "fqe").count(), 12, "{done:?}");
    let st = study(&app, &id).await;
    assert_eq!(st["state"], "completed", "{st}");
    let (s, rep) = app.get(&format!("/v1/studies/{id}/report")).await;
    assert_eq!(s, StatusCode::OK);
    let c = &rep["compute"];
    // Every scripted job reports 1.5 CPU-seconds.
    assert_eq!(c["cpu_seconds_by_kind"]["fqe"], 18.0, "{c}");
    assert_eq!(c["stage2_candidates"], alpha);
    assert_eq!(c["stage2_cpu_seconds"], 1.5 * alpha as f64, "{c}");
    assert_eq!(c["stage2_mean_cpu_seconds_per_candidate"], 1.5);
    assert_eq!(c["stage2_all_k_estimated_cpu_seconds"], 18.0);
    assert_eq!(c["estimated_cpu_seconds_saved"], 18.0 - 1.5 * alpha as f64);
}
