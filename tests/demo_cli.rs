//! `opesel demo` end to end at its tabular size (seconds): the first line states the reduced
//! scale, FQE runs on every candidate as an extra estimator, and the printed report carries
//! the paper's comparison — WIS alone, FQE alone on all K and two-stage selection at every
//! α from 1 to K — with values that agree with the scores and true values in `report.json`.
//! (The neural default takes minutes and is never run here; its training settings are tested
//! in the binary's unit tests.)

use std::process::Command;

use serde_json::Value;

/// Two-stage regret at α from the report's own scores: the α best by WIS (ties → lower
/// index), then the best FQE among them (ties → lower index).
fn two_stage_regret(rep: &Value, alpha: usize) -> f64 {
    let cands = rep["candidates"].as_array().unwrap();
    let score = |i: usize, e: &str| cands[i]["scores"][e].as_f64().unwrap();
    let truth: Vec<f64> = cands
        .iter()
        .map(|c| c["true_value"].as_f64().unwrap())
        .collect();
    let mut order: Vec<usize> = (0..cands.len()).collect();
    order.sort_by(|&a, &b| score(b, "wis").total_cmp(&score(a, "wis")).then(a.cmp(&b)));
    let mut kept = order[..alpha].to_vec();
    kept.sort_by(|&a, &b| score(b, "fqe").total_cmp(&score(a, "fqe")).then(a.cmp(&b)));
    let best = truth.iter().copied().fold(f64::MIN, f64::max);
    best - truth[kept[0]]
}

#[test]
fn the_demo_reports_wis_alone_fqe_alone_and_two_stage_at_every_alpha() {
    let dir = tempfile::tempdir().unwrap();
    let demo_dir = dir.path().join("demo");
    let out = Command::new(opesel_testkit::processes::bin())
        .args(["demo", "--approximator", "tabular", "--workers", "1"])
        .arg("--dir")
        .arg(&demo_dir)
        .output()
        .expect("opesel demo runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let first = text.lines().next().unwrap_or_default();
    assert!(
        first.starts_with("opesel demo: scale demo (reduced)")
            && first.contains("FQE also on all 96"),
        "{first}"
    );

    let rep: Value =
        serde_json::from_slice(&std::fs::read(demo_dir.join("report.json")).unwrap()).unwrap();
    let k = rep["candidates"].as_array().unwrap().len();
    assert_eq!(k, 96);
    assert!(
        rep["candidates"]
            .as_array()
            .unwrap()
            .iter()
            .all(|c| c["scores"]["fqe"].is_number()),
        "FQE scored every candidate"
    );
    assert_eq!(rep["gate"]["kept"].as_array().unwrap().len(), 24);
    let metric = |e: &str| {
        rep["estimators"]
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["estimator"] == e)
            .unwrap_or_else(|| panic!("{e} metrics"))
            .clone()
    };
    assert_eq!(metric("fqe")["scored"], 96);
    let wis_alone = format!(
        "wis alone (α = 1, no fqe):  regret {:.4}",
        metric("wis")["regret"].as_f64().unwrap()
    );
    let fqe_alone = format!(
        "fqe alone on all 96:  regret {:.4}",
        metric("fqe")["regret"].as_f64().unwrap()
    );
    assert!(text.contains(&wis_alone), "{wis_alone:?} in\n{text}");
    assert!(text.contains(&fqe_alone), "{fqe_alone:?} in\n{text}");
    assert!(text.contains("for α = 1..96 "), "{text}");

    // Every α from 1 to K has its row, with the regret computed here from the JSON.
    let cells: Vec<(usize, f64)> = text
        .lines()
        .skip_while(|l| !l.contains("for α = 1..96"))
        .skip(2)
        .take_while(|l| !l.trim().is_empty())
        .flat_map(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            w.chunks(3)
                .map(|c| (c[0].parse().unwrap(), c[1].parse().unwrap()))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut alphas: Vec<usize> = cells.iter().map(|c| c.0).collect();
    alphas.sort_unstable();
    assert_eq!(alphas, (1..=96).collect::<Vec<_>>(), "{text}");
    for (a, r) in cells {
        let want = two_stage_regret(&rep, a);
        assert!(
            (r - want).abs() < 5e-5,
            "α = {a}: printed {r}, expected {want}"
        );
    }
    assert!(
        (two_stage_regret(&rep, 24) - rep["chosen_regret"].as_f64().unwrap()).abs() < 1e-12,
        "the study's own pick is the curve at α = 24"
    );
}
