//! Selection under uncertainty through the coordinator: scores arrive with intervals and
//! paired replicates, the `overlap` gate keeps what stage 1 cannot tell apart from its α best,
//! `lower_bound` chooses by the stage-2 lower bound, `p_best` by P(best) over FQE's refits
//! (or, without refits, its initial-state replicates) even against the point estimate, and a
//! malformed interval is refused with a 422 naming the field.

use reqwest::StatusCode;
use serde_json::json;

use opesel_protocol::jobs::{ClaimedJob, CompleteRequest, JobResult, JobSpec};
use opesel_protocol::studies::{Estimator, StudyReport};
use opesel_protocol::uncertainty::{GateRule, ScoreUncertainty, SelectionRule, UncertaintyMethod};

use crate::helpers::*;

const B: usize = 10;

fn interval(method: UncertaintyMethod, lower: f64, upper: f64, reps: Vec<f64>) -> ScoreUncertainty {
    ScoreUncertainty {
        method,
        level: 0.9,
        lower,
        upper,
        se: (upper - lower) / 3.3,
        replicates: reps,
        diagnostics: None,
    }
}

async fn complete_with_key(
    app: &TestApp,
    job: &ClaimedJob,
    key: &str,
    result: JobResult,
) -> (StatusCode, serde_json::Value) {
    let req = CompleteRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        idempotency_key: key.into(),
        result,
        artifacts: vec![],
        cpu_seconds: 1.0,
        wall_seconds: 1.0,
    };
    app.post(
        &format!("/v1/jobs/{}/complete", job.job_id),
        &serde_json::to_value(req).unwrap(),
    )
    .await
}

#[tokio::test]
async fn overlap_gate_and_lower_bound_rule_decide_from_the_intervals() {
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    let mut spec = uploaded_am_study(&app, &val, 4, 1).await;
    spec["selection"]["gate_rule"] = json!("overlap");
    spec["selection"]["rule"] = json!("lower_bound");
    spec["uncertainty"] = json!({"replicates": B});
    let study = create_study(&app, &spec).await;

    // Stage 1 (AM): 0 and 1 overlap the best lower bound 0.40; 2 just misses it (0.39).
    let am = [
        (0.50, 0.40, 0.60),
        (0.45, 0.30, 0.55),
        (0.20, 0.10, 0.39),
        (0.10, 0.00, 0.20),
    ];
    // Stage 2 (FQE): 0 has the better score, 1 the better lower bound; in 7 of 10 paired
    // replicates 1 beats 0.
    let fqe_reps = |c: u32| -> Vec<f64> {
        (0..B)
            .map(|b| match (c, b < 7) {
                (0, true) => 0.5,
                (0, false) => 1.2,
                (_, _) => 0.8,
            })
            .collect()
    };
    let fqe = [(0.9, 0.1, 1.5), (0.8, 0.7, 0.9)];
    let mut refused_once = false;
    let mut fqe_candidates = Vec::new();
    while let Some(job) = app.claim("w").await {
        let result = match &job.spec {
            JobSpec::Am(a) => {
                let c = a.candidate.candidate as usize;
                if !refused_once {
                    refused_once = true;
                    // An interval whose ends are swapped is refused, naming the field.
                    let bad = JobResult::Am {
                        score: Some(am[c].0),
                        uncertainty: Some(interval(
                            UncertaintyMethod::InitialStateBootstrap,
                            am[c].2,
                            am[c].1,
                            vec![],
                        )),
                        undefined: None,
                    };
                    let (s, v) = complete_with_key(&app, &job, "bad", bad).await;
                    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
                    assert_eq!(v["error"]["field"], "result.uncertainty.lower", "{v}");
                }
                JobResult::Am {
                    score: Some(am[c].0),
                    uncertainty: Some(interval(
                        UncertaintyMethod::InitialStateBootstrap,
                        am[c].1,
                        am[c].2,
                        vec![am[c].0; B],
                    )),
                    undefined: None,
                }
            }
            JobSpec::Fqe(f) => {
                let c = f.candidate.candidate;
                fqe_candidates.push(c);
                let h = app.put_artifact(format!("q{c}").as_bytes()).await;
                let (s, v) = app
                    .complete(
                        &job,
                        JobResult::Fqe {
                            score: Some(fqe[c as usize].0),
                            q_model: h.clone(),
                            uncertainty: Some(interval(
                                UncertaintyMethod::InitialStateBootstrap,
                                fqe[c as usize].1,
                                fqe[c as usize].2,
                                fqe_reps(c),
                            )),
                            undefined: None,
                        },
                        vec![h],
                    )
                    .await;
                assert_eq!(s, StatusCode::OK, "{v}");
                continue;
            }
            _ => {
                let (result, arts) = scripted_result(&app, &job).await;
                let (s, v) = app.complete(&job, result, arts).await;
                assert_eq!(s, StatusCode::OK, "{v}");
                continue;
            }
        };
        let (s, v) = app.complete(&job, result, vec![]).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    assert!(refused_once);
    fqe_candidates.sort();
    assert_eq!(
        fqe_candidates,
        [0, 1],
        "stage 2 ran on the kept candidates only"
    );

    let (s, v) = app.get(&format!("/v1/studies/{study}/report")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let report: StudyReport = serde_json::from_value(v).unwrap();
    let gate = report.gate.as_ref().expect("gate decision");
    assert_eq!(gate.rule, GateRule::Overlap);
    assert_eq!(
        (gate.kept.clone(), gate.pruned.clone()),
        (vec![0, 1], vec![2, 3])
    );
    assert_eq!(gate.threshold, Some(0.40));
    assert_eq!(gate.lower, [0.40, 0.30, 0.10, 0.00]);
    assert!(gate
        .reason
        .as_deref()
        .unwrap()
        .starts_with("overlap: kept the 2 of 4"));
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(
        (chosen.candidate, chosen.rule),
        (1, SelectionRule::LowerBound)
    );
    assert_eq!(chosen.stage2_score, 0.8);
    assert!(
        chosen.reason.as_deref().unwrap().contains("0.7000"),
        "{chosen:?}"
    );
    // The report carries the intervals (not the replicates) and P(best) from the replicates.
    let u = &report.candidates[2].uncertainty[&Estimator::Am];
    assert_eq!((u.lower, u.upper), (0.10, 0.39));
    assert!(u.replicates.is_empty());
    let p = |c: usize| report.candidates[c].ranking[&Estimator::Fqe].p_best;
    assert!((p(0) - 0.3).abs() < 1e-12 && (p(1) - 0.7).abs() < 1e-12);
    assert!(!report.candidates[2].ranking.contains_key(&Estimator::Fqe));
}

#[tokio::test]
async fn fqe_refits_are_planned_for_the_kept_candidates_and_give_their_interval() {
    const REFITS: u32 = 10;
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    // AM ranks candidate 0 first, then 1 (fake AM score −k); α = 2 keeps 0 and 1.
    let mut spec = uploaded_am_study(&app, &val, 4, 2).await;
    spec["selection"]["rule"] = json!("lower_bound");
    spec["uncertainty"] = json!({"replicates": B, "fqe_refits": REFITS});
    let study = create_study(&app, &spec).await;

    // FQE's point scores favour 1 (0 → 0, 1 → 2), and so does its initial-state bootstrap
    // (1's interval above 0's, 1 best in every replicate); but 1's refits spread widely and
    // 0's hardly: its refit lower bound is the better one, so lower_bound must choose 0, which
    // only the refit intervals can make it do; and P(best) and the rank intervals differ
    // between the two bootstraps, so the report's show which replicates they came from.
    let refit_score = |c: u32, b: u32| match c {
        0 => 0.01 * f64::from(b),
        _ => 2.0 + (f64::from(b) - 4.5),
    };
    let fqe_score = |c: u32| 2.0 * f64::from(c);
    let mut refits = Vec::new();
    let mut gated = false;
    let mut refused_once = false;
    while let Some(job) = app.claim("w").await {
        match &job.spec {
            JobSpec::Fqe(f) => {
                let c = f.candidate.candidate;
                let s = fqe_score(c);
                let h = app.put_artifact(format!("q{c}").as_bytes()).await;
                let result = JobResult::Fqe {
                    score: Some(s),
                    q_model: h.clone(),
                    uncertainty: Some(interval(
                        UncertaintyMethod::InitialStateBootstrap,
                        s - 0.1,
                        s + 0.1,
                        vec![s; B],
                    )),
                    undefined: None,
                };
                let (st, v) = app.complete(&job, result, vec![h]).await;
                assert_eq!(st, StatusCode::OK, "{v}");
            }
            JobSpec::FqeRefit(r) => {
                let c = r.candidate.candidate;
                assert!(gated, "refits are planned by the gate, after stage 1");
                assert_eq!(
                    (r.seed, r.horizon, r.dataset.to_string()),
                    (0, 20, val.clone()),
                    "the study's seed (the bootstrap's) and FQE's settings"
                );
                refits.push((c, r.replicate));
                if !refused_once {
                    refused_once = true;
                    // A result for another resample than the job's is refused, naming the field.
                    let wrong = JobResult::FqeRefit {
                        replicate: r.replicate + 1,
                        score: 0.0,
                    };
                    let (s, v) = complete_with_key(&app, &job, "wrong", wrong).await;
                    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
                    assert_eq!(v["error"]["field"], "result.replicate", "{v}");
                }
                let result = JobResult::FqeRefit {
                    replicate: r.replicate,
                    score: refit_score(c, r.replicate),
                };
                let (s, v) = app.complete(&job, result, vec![]).await;
                assert_eq!(s, StatusCode::OK, "{v}");
            }
            _ => {
                let (result, arts) = scripted_result(&app, &job).await;
                let (s, v) = app.complete(&job, result, arts).await;
                assert_eq!(s, StatusCode::OK, "{v}");
                let (_, st) = app.get(&format!("/v1/studies/{study}")).await;
                gated = !st["gate"].is_null();
            }
        }
    }
    refits.sort();
    let want: Vec<(u32, u32)> = [0, 1]
        .into_iter()
        .flat_map(|c| (0..REFITS).map(move |b| (c, b)))
        .collect();
    assert_eq!(
        refits, want,
        "B refits of each kept candidate, none for 2 and 3"
    );

    let (s, st) = app.get(&format!("/v1/studies/{study}")).await;
    assert_eq!(s, StatusCode::OK, "{st}");
    assert_eq!(st["state"], "completed", "{st}");
    let stage2 = st["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "stage2")
        .unwrap();
    assert_eq!(stage2["total"], 2 + 2 * REFITS, "{st}");

    let (s, v) = app.get(&format!("/v1/studies/{study}/report")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let report: StudyReport = serde_json::from_value(v).unwrap();
    for c in [0u32, 1] {
        let r = report.candidates[c as usize]
            .fqe_refit
            .as_ref()
            .expect("a refit interval for a kept candidate");
        let reps: Vec<f64> = (0..REFITS).map(|b| refit_score(c, b)).collect();
        let want = ope::uncertainty::summarize(&reps, 0.9).unwrap();
        assert_eq!(r.method, UncertaintyMethod::RefitBootstrap);
        assert_eq!((r.lower, r.upper, r.se), (want.lower, want.upper, want.se));
        assert!(r.replicates.is_empty(), "reports omit the replicates");
    }
    assert!(report.candidates[2].fqe_refit.is_none());
    assert!(report.candidates[3].fqe_refit.is_none());
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(
        (chosen.candidate, chosen.rule),
        (0, SelectionRule::LowerBound),
        "{chosen:?}"
    );
    assert!(
        chosen.reason.as_deref().unwrap().contains("from 10 refits"),
        "{chosen:?}"
    );
    let by_kind = &report.compute.cpu_seconds_by_kind;
    assert!(by_kind.contains_key(&opesel_protocol::jobs::JobKind::FqeRefit));

    // P(best) and the rank intervals of FQE are the refits', computed here from the refit
    // scores the workers stored: in replicate b, the candidate with the higher refit score
    // (ties to the lower index) is best; the rank interval is the nearest-rank 5 % and 95 %
    // quantiles of a candidate's rank over the replicates.
    let best_in = |b: u32| u32::from(refit_score(1, b) > refit_score(0, b));
    for c in [0u32, 1] {
        let r = &report.candidates[c as usize].ranking[&Estimator::Fqe];
        let wins = (0..REFITS).filter(|&b| best_in(b) == c).count();
        assert_eq!(r.p_best, wins as f64 / f64::from(REFITS), "candidate {c}");
        let mut ranks: Vec<u32> = (0..REFITS)
            .map(|b| if best_in(b) == c { 1 } else { 2 })
            .collect();
        ranks.sort_unstable();
        let at = |q: f64| ranks[((f64::from(REFITS) - 1.0) * q).round() as usize];
        assert_eq!((r.rank_lower, r.rank_upper), (at(0.05), at(0.95)));
        assert_eq!(
            (r.method, r.replicates, r.among),
            (UncertaintyMethod::RefitBootstrap, REFITS, 2),
            "labelled as the refits' ranking among the kept candidates"
        );
    }
    // (From the initial-state bootstrap, where 1 is best in every replicate, it would be 0.)
    assert_eq!(report.candidates[0].ranking[&Estimator::Fqe].p_best, 0.3);
    assert!(!report.candidates[2].ranking.contains_key(&Estimator::Fqe));

    // The figures draw FQE's refit interval and say so.
    let (s, v) = app.get(&format!("/v1/studies/{study}/figures")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let svg = |name: &str| -> String {
        v["figures"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == name)
            .unwrap_or_else(|| panic!("{name} in {v}"))["svg"]
            .as_str()
            .unwrap()
            .to_owned()
    };
    let (bars, stages) = (
        svg("scores_with_intervals.svg"),
        svg("stage1_vs_stage2.svg"),
    );
    for c in [0u32, 1] {
        let r = report.candidates[c as usize].fqe_refit.as_ref().unwrap();
        let drawn = format!(
            "{:.4} [{:.4}, {:.4}], refit bootstrap",
            fqe_score(c),
            r.lower,
            r.upper
        );
        assert!(
            bars.contains(&format!("candidate {c}: {drawn}")),
            "{c}: {bars}"
        );
        assert!(stages.contains(&format!("; fqe {drawn}")), "{c}: {stages}");
    }
    assert!(bars.contains("(n = 2, 2 from refits)"), "{bars}");
    assert!(!bars.contains("initial-state"), "{bars}");
    assert!(
        svg("p_best.svg").contains("under fqe (10 replicates of the refit bootstrap, among 2)"),
        "{v}"
    );

    // Compute: the pruned candidates' refits are avoided jobs, the kept ones' refits stage-2
    // CPU (every job here reports 1.5 CPU-seconds; stage 2 of a candidate is 1 FQE + 10
    // refits).
    let c = &report.compute;
    assert_eq!(c.stage2_jobs_avoided, 2 * (1 + REFITS));
    let per = 1.5 * f64::from(1 + REFITS);
    assert_eq!(c.stage2_cpu_seconds, 2.0 * per);
    assert_eq!(c.stage2_mean_cpu_seconds_per_candidate, Some(per));
    assert_eq!(c.stage2_all_k_estimated_cpu_seconds, Some(4.0 * per));
    assert_eq!(c.estimated_cpu_seconds_saved, Some(2.0 * per));
    assert_eq!(
        app.metric("opesel_stage2_jobs_avoided_total").await,
        f64::from(2 * (1 + REFITS))
    );
}

#[tokio::test]
async fn fqe_refits_out_of_bounds_are_refused_naming_the_field() {
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    let base = uploaded_am_study(&app, &val, 6, 6).await;
    for (refits, why) in [
        (json!(9), "below the minimum"),
        (json!(1001), "above the maximum"),
        (json!(-1), "negative"),
        // 6 kept × 1000 refits exceed the study's job cap.
        (json!(1000), "beyond the job cap"),
    ] {
        let mut spec = base.clone();
        spec["uncertainty"] = json!({ "fqe_refits": refits });
        let (s, v) = app.post("/v1/studies", &spec).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{why}: {v}");
        assert_eq!(v["error"]["field"], "uncertainty.fqe_refits", "{why}: {v}");
    }
    let mut spec = base.clone();
    spec["selection"]["alpha"] = json!(2);
    spec["uncertainty"] = json!({ "fqe_refits": 1000 });
    let (s, v) = app.post("/v1/studies", &spec).await;
    assert_eq!(
        s,
        StatusCode::CREATED,
        "2 kept × 1000 refits fit the cap: {v}"
    );
}

/// Runs a study over 4 uploaded candidates (AM keeps 0 and 1) with `selection.rule: p_best`
/// and `refits` FQE refits, completing FQE with `fqe_score` and the initial-state replicates
/// `fqe_reps`, and each refit with `refit_score(candidate, replicate)`; returns its report.
async fn p_best_study(
    refits: u32,
    fqe_score: impl Fn(u32) -> f64,
    fqe_reps: impl Fn(u32) -> Vec<f64>,
    refit_score: impl Fn(u32, u32) -> f64,
) -> StudyReport {
    let app = TestApp::spawn().await;
    let val = app.simulate(20, 2).await;
    let mut spec = uploaded_am_study(&app, &val, 4, 2).await;
    spec["selection"]["rule"] = json!("p_best");
    spec["uncertainty"] = json!({"replicates": B, "fqe_refits": refits});
    let study = create_study(&app, &spec).await;
    while let Some(job) = app.claim("w").await {
        let (result, arts) = match &job.spec {
            JobSpec::Fqe(f) => {
                let c = f.candidate.candidate;
                let s = fqe_score(c);
                let h = app.put_artifact(format!("q{c}").as_bytes()).await;
                let result = JobResult::Fqe {
                    score: Some(s),
                    q_model: h.clone(),
                    uncertainty: Some(interval(
                        UncertaintyMethod::InitialStateBootstrap,
                        s - 0.1,
                        s + 0.1,
                        fqe_reps(c),
                    )),
                    undefined: None,
                };
                (result, vec![h])
            }
            JobSpec::FqeRefit(r) => {
                let result = JobResult::FqeRefit {
                    replicate: r.replicate,
                    score: refit_score(r.candidate.candidate, r.replicate),
                };
                (result, vec![])
            }
            _ => scripted_result(&app, &job).await,
        };
        let (s, v) = app.complete(&job, result, arts).await;
        assert_eq!(s, StatusCode::OK, "{v}");
    }
    let (s, v) = app.get(&format!("/v1/studies/{study}/report")).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let report: StudyReport = serde_json::from_value(v).unwrap();
    assert_eq!(report.gate.as_ref().expect("a gate").kept, [0, 1]);
    report
}

/// P(best) of candidate `c` among 0 and 1 over `n` paired replicates `score(c, b)`, computed
/// here: in replicate b the higher score is best (the scores given never tie).
fn p_best_of(c: u32, n: u32, score: impl Fn(u32, u32) -> f64) -> f64 {
    let wins = (0..n)
        .filter(|&b| u32::from(score(1, b) > score(0, b)) == c)
        .count();
    wins as f64 / f64::from(n)
}

#[tokio::test]
async fn p_best_chooses_by_the_refits_against_the_fqe_point_estimate() {
    const REFITS: u32 = 10;
    // FQE's point estimate and its initial-state bootstrap favour 0 (1.0 against 0.0, 0 best
    // in every replicate); the refits put 1 above 0 in 7 of 10 resamples, so argmax would
    // choose 0 and P(best) by the refits must choose 1.
    let fqe_score = |c: u32| if c == 0 { 1.0 } else { 0.0 };
    let refit_score = |c: u32, b: u32| match c {
        0 => 0.5 + 0.01 * f64::from(b),
        _ => {
            if b % 10 < 7 {
                1.0 - 0.02 * f64::from(b)
            } else {
                0.1
            }
        }
    };
    let report = p_best_study(REFITS, fqe_score, |c| vec![fqe_score(c); B], refit_score).await;

    let want = p_best_of(1, REFITS, refit_score);
    assert_eq!(want, 0.7);
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(
        (chosen.candidate, chosen.rule),
        (1, SelectionRule::PBest),
        "{chosen:?}"
    );
    assert_eq!(chosen.stage2_score, fqe_score(1), "the FQE point estimate");
    let reason = chosen.reason.as_deref().unwrap();
    assert!(
        reason.starts_with(&format!(
            "p_best: the highest P(best) ({want:.3}) over {REFITS} paired replicates of 2 kept \
             candidates"
        )),
        "{reason}"
    );
    assert!(
        reason.contains(&format!("FQE intervals of 2 of them from {REFITS} refits")),
        "{reason}"
    );
    for c in [0u32, 1] {
        let r = &report.candidates[c as usize].ranking[&Estimator::Fqe];
        assert_eq!(r.p_best, p_best_of(c, REFITS, refit_score), "candidate {c}");
        assert_eq!(
            (r.method, r.replicates, r.among),
            (UncertaintyMethod::RefitBootstrap, REFITS, 2)
        );
    }
    // Argmax of the point estimate would have chosen 0.
    assert!(
        report.candidates[0].scores[&Estimator::Fqe] > report.candidates[1].scores[&Estimator::Fqe]
    );
}

#[tokio::test]
async fn p_best_without_refits_chooses_by_the_initial_state_replicates() {
    // FQE's point estimate favours 0; its initial-state replicates put 1 above 0 in 6 of 10.
    let fqe_score = |c: u32| if c == 0 { 1.0 } else { 0.0 };
    let rep = |c: u32, b: u32| match c {
        0 => 0.5,
        _ => {
            if b < 6 {
                0.9
            } else {
                0.1
            }
        }
    };
    let reps = |c: u32| (0..B as u32).map(|b| rep(c, b)).collect::<Vec<f64>>();
    let report = p_best_study(0, fqe_score, reps, |_, _| unreachable!("no refits planned")).await;

    let want = p_best_of(1, B as u32, rep);
    assert_eq!(want, 0.6);
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(
        (chosen.candidate, chosen.rule),
        (1, SelectionRule::PBest),
        "{chosen:?}"
    );
    assert_eq!(chosen.stage2_score, fqe_score(1));
    assert_eq!(
        chosen.reason.as_deref().unwrap(),
        format!("p_best: the highest P(best) ({want:.3}) over {B} paired replicates of 2 kept candidates"),
    );
    for c in [0u32, 1] {
        let r = &report.candidates[c as usize].ranking[&Estimator::Fqe];
        assert_eq!(r.p_best, p_best_of(c, B as u32, rep), "candidate {c}");
        assert_eq!(
            (r.method, r.replicates),
            (UncertaintyMethod::InitialStateBootstrap, B as u32)
        );
        assert!(report.candidates[c as usize].fqe_refit.is_none());
    }
}
