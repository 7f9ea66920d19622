//! `opesel experiment main` as a user runs it (at the seconds-long smoke scale): the JSON
//! document's shape, its internal consistency, determinism, and usage errors.

use std::process::Command;

fn opesel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .output()
        .expect("run opesel")
}

#[test]
fn json_has_every_run_method_and_summary_and_is_deterministic() {
    let args = [
        "experiment",
        "main",
        "--runs",
        "0..2",
        "--scale",
        "smoke",
        "--convention",
        "tang-wiens-2021",
        "--threads",
        "2",
        "--json",
    ];
    let out = opesel(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(doc["convention"], "tang-wiens-2021");
    assert!(doc["description"]
        .as_str()
        .unwrap()
        .starts_with("scale smoke"));
    let runs = doc["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2);
    for (i, r) in runs.iter().enumerate() {
        assert_eq!(r["run"], i);
        assert_eq!(r["k"], 4);
        let truth: Vec<f64> = r["true_values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let best = truth.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let methods = r["methods"].as_array().unwrap();
        let names: Vec<&str> = methods
            .iter()
            .map(|m| m["method"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["FQE", "WIS", "AM", "WDR-FQE", "FQI", "RMS-TDE"]);
        // Regret@1 is the best true value minus that of the top-scored candidate.
        for (m, scores) in methods.iter().zip(r["scores"].as_array().unwrap()) {
            let s: Vec<f64> = scores
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let mut top = 0;
            for k in 1..s.len() {
                if s[k] > s[top] {
                    top = k;
                }
            }
            let r1 = m["regret1"].as_f64().unwrap();
            assert!((r1 - (best - truth[top])).abs() < 1e-12, "{m}");
        }
    }
    let summary = doc["summary"].as_array().unwrap();
    assert_eq!(summary.len(), 6);
    let r1: Vec<f64> = runs
        .iter()
        .map(|r| r["methods"][0]["regret1"].as_f64().unwrap())
        .collect();
    let mean = (r1[0] + r1[1]) / 2.0;
    assert!((summary[0]["regret1_mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    assert!(
        (summary[0]["regret1_std"].as_f64().unwrap() - (r1[0] - r1[1]).abs() / 2.0).abs() < 1e-12
    );
    // Same seeds, same numbers, whatever the thread count.
    let mut one = args.to_vec();
    one[9] = "1";
    let again = opesel(&one);
    let doc2: serde_json::Value = serde_json::from_slice(&again.stdout).expect("JSON");
    for i in 0..2 {
        assert_eq!(doc["runs"][i]["scores"], doc2["runs"][i]["scores"]);
        assert_eq!(
            doc["runs"][i]["true_values"],
            doc2["runs"][i]["true_values"]
        );
    }
}

#[test]
fn bad_run_ranges_are_usage_errors() {
    for bad in ["3..2", "0..11", "x", "4..4"] {
        let out = opesel(&["experiment", "main", "--runs", bad, "--scale", "smoke"]);
        assert_eq!(out.status.code(), Some(2), "{bad}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("not a run range"),
            "{bad}"
        );
    }
    let out = opesel(&["experiment", "main", "--runs", "0", "--scale", "huge"]);
    assert_eq!(out.status.code(), Some(2));
}

fn run_ok(args: &[&str]) -> std::process::Output {
    let out = opesel(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn read(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).expect("read")).expect("JSON")
}

/// A run file names the commit its binary was built from, also when the command runs outside
/// any checkout (the working directory's commit, `source_commit`, is then absent).
#[test]
fn a_run_file_names_the_commit_its_binary_was_built_from() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(["experiment", "main", "--scale", "smoke", "--runs", "0..1"])
        .args(["--threads", "1", "--out", "runs"])
        .current_dir(tmp.path())
        .output()
        .expect("run opesel");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = read(&tmp.path().join("runs").join("run-0.json"));
    let head = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    match head {
        Some(head) => assert_eq!(run["provenance"]["build_commit"], head.as_str()),
        // Built from a source tree that is no checkout: nothing to name.
        None => assert!(run["provenance"].get("build_commit").is_none()),
    }
    if !std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(tmp.path())
        .output()
        .is_ok_and(|o| o.status.success())
    {
        assert!(run["provenance"]["source_commit"].is_null());
    }
}

/// `--out` keeps each run with its provenance, a kept run is read instead of recomputed, a run
/// interrupted after some FQI settings resumes from them to the same numbers, results of other
/// numerics are refused, and `summarize` prints the paper's table and writes its figures.
#[test]
fn kept_runs_resume_and_summarize() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let full = tmp.path().join("full");
    let base = [
        "experiment",
        "main",
        "--scale",
        "smoke",
        "--threads",
        "2",
        "--runs",
        "0..2",
        "--out",
    ];
    let mut args = base.to_vec();
    args.push(full.to_str().unwrap());
    run_ok(&args);
    let run0 = read(&full.join("run-0.json"));
    assert_eq!(run0["run"], 0);
    assert_eq!(run0["key"]["scale"], "smoke");
    assert!(run0["provenance"]["command"]
        .as_str()
        .unwrap()
        .contains("--scale smoke"));
    assert_eq!(run0["provenance"]["version"], env!("CARGO_PKG_VERSION"));
    let settings = run0["settings"].as_array().unwrap();
    assert_eq!(
        settings.len(),
        2,
        "smoke: 1 layer × 1 width × 2 learning rates"
    );
    let c = &settings[1]["candidates"][0];
    assert_eq!(c["learning_rate"], 1e-4);
    assert_eq!(c["scores"].as_array().unwrap().len(), 6);
    assert_eq!(c["seconds"].as_array().unwrap().len(), 6);
    assert!(!full.join("run-0.partial").exists());

    // A second invocation reads the kept runs.
    let again = run_ok(&args);
    assert!(String::from_utf8_lossy(&again.stderr).contains("not recomputed"));

    // Resume: a directory holding setting 0 of run 1 as an unfinished run computes setting 1
    // only and ends with the same numbers.
    let part = tmp.path().join("part");
    let run1 = read(&full.join("run-1.json"));
    std::fs::create_dir_all(part.join("run-1.partial")).unwrap();
    let partial = serde_json::json!({
        "format": run1["format"], "key": run1["key"], "run": 1, "index": 0,
        "provenance": run1["provenance"], "result": run1["settings"][0],
    });
    let setting0 = part.join("run-1.partial").join("setting-00.json");
    std::fs::write(&setting0, serde_json::to_vec(&partial).unwrap()).unwrap();
    let mut args2 = base.to_vec();
    args2[7] = "1";
    args2.push(part.to_str().unwrap());
    let out = run_ok(&args2);
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 of 2 FQI settings kept"));
    let resumed = read(&part.join("run-1.json"));
    assert_eq!(
        resumed["settings"][1]["candidates"][0]["scores"],
        run1["settings"][1]["candidates"][0]["scores"]
    );
    assert_eq!(resumed["report"]["methods"], run1["report"]["methods"]);

    // Results of other shared models are not mixed in.
    std::fs::remove_file(part.join("run-1.json")).unwrap();
    std::fs::create_dir_all(part.join("run-1.partial")).unwrap();
    let mut bad = partial.clone();
    bad["provenance"]["shared_models"] = "0000000000000000".into();
    std::fs::write(&setting0, serde_json::to_vec(&bad).unwrap()).unwrap();
    let out = opesel(&args2);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("numerics changed"));

    // The summary: one row per estimator beside the paper's ρ, and the three figures. Thread
    // CPU time advances only at scheduler events, so smoke-sized estimators can measure 0: the
    // costs in the kept files are set to known values (1 s per WIS, 10 s per FQE) to check the
    // summary's cost arithmetic exactly.
    for r in 0..2 {
        let path = full.join(format!("run-{r}.json"));
        let mut doc = read(&path);
        for s in doc["settings"].as_array_mut().unwrap() {
            for c in s["candidates"].as_array_mut().unwrap() {
                c["seconds"][0] = 10.0.into();
                c["seconds"][1] = 1.0.into();
            }
        }
        std::fs::write(&path, serde_json::to_vec(&doc).unwrap()).unwrap();
    }
    let out = run_ok(&["experiment", "summarize", full.to_str().unwrap(), "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(doc["runs"], serde_json::json!([0, 1]));
    let methods = doc["methods"].as_array().unwrap();
    assert_eq!(methods[0]["method"], "FQE");
    assert_eq!(methods[0]["paper_spearman"][0], 0.89);
    let r1: Vec<f64> = [&run0, &run1]
        .iter()
        .map(|r| r["report"]["methods"][1]["regret1"].as_f64().unwrap())
        .collect();
    assert!((methods[1]["regret1"][0].as_f64().unwrap() - (r1[0] + r1[1]) / 2.0).abs() < 1e-12);
    // K = 4: α = 1 is WIS alone (4 s), α = 2 adds two FQE (24 s), α = 4 all four (44 s);
    // relative to FQE on all K (40 s).
    let alphas: Vec<(u64, f64, f64)> = doc["alphas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            (
                a["alpha"].as_u64().unwrap(),
                a["cpu_seconds"][0].as_f64().unwrap(),
                a["relative_cost"][0].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(alphas, [(1, 4.0, 0.1), (2, 24.0, 0.6), (4, 44.0, 1.1)]);
    for f in [
        "scores_vs_truth.svg",
        "regret_vs_alpha.svg",
        "cost_vs_alpha.svg",
    ] {
        let svg = std::fs::read_to_string(full.join(f)).expect(f);
        roxmltree::Document::parse(&svg).expect("well-formed SVG");
    }
    let text = run_ok(&["experiment", "summarize", full.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("0.89 ± 0.05"), "{text}");
}

/// `experiment compare` matches one run's candidates across two paths (merged rows against the
/// paper's per-row fits here) and reports, per estimator, each path's ρ against its own truth —
/// the ρ each run file reports — and how alike the two paths' scores are; a run compared with
/// itself agrees perfectly. `--layers` outside the scale's grid, and runs that are not one
/// run's two paths, are refused.
#[test]
fn compare_reports_each_paths_rho_and_their_agreement() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (merged, per_row) = (tmp.path().join("merged"), tmp.path().join("per-row"));
    let base = [
        "experiment",
        "main",
        "--scale",
        "smoke",
        "--runs",
        "0",
        "--out",
    ];
    let mut args = base.to_vec();
    args.push(per_row.to_str().unwrap());
    run_ok(&args);
    let mut args = base.to_vec();
    args.push(merged.to_str().unwrap());
    args.extend(["--merge-rows", "--layers", "1"]);
    run_ok(&args);
    let (a, b) = (merged.join("run-0.json"), per_row.join("run-0.json"));
    // The whole smoke grid is one layer: the restriction to it is the whole grid.
    assert!(read(&a)["key"].get("layers").is_none());

    let out = run_ok(&[
        "experiment",
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--json",
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(doc["shared"], 4);
    assert_eq!(doc["a"]["path"], "merged rows");
    assert_eq!(doc["b"]["path"], "per-row fits (the paper's procedure)");
    let (ra, rb) = (read(&a), read(&b));
    for (m, method) in doc["methods"].as_array().unwrap().iter().enumerate() {
        for (col, run) in [("a_vs_truth", &ra), ("b_vs_truth", &rb)] {
            let want = &run["report"]["methods"][m]["spearman"];
            match (method[col].as_f64(), want.as_f64()) {
                (Some(got), Some(want)) => assert!((got - want).abs() < 1e-12, "{method}"),
                (got, want) => assert_eq!(got, want, "{method}"),
            }
        }
        for (col, run) in [("a_regret1", &ra), ("b_regret1", &rb)] {
            let want = run["report"]["methods"][m]["regret1"].as_f64().unwrap();
            assert!(
                (method[col].as_f64().unwrap() - want).abs() < 1e-12,
                "{method}"
            );
        }
        if let Some(r) = method["between_paths"].as_f64() {
            assert!((-1.0..=1.0).contains(&r), "{method}");
        }
    }

    let same = run_ok(&[
        "experiment",
        "compare",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "--json",
    ]);
    let same: serde_json::Value = serde_json::from_slice(&same.stdout).expect("JSON");
    assert_eq!(same["truth_mean_abs_difference"], 0.0);
    for method in same["methods"].as_array().unwrap() {
        if method["a_vs_truth"].is_number() {
            assert_eq!(method["between_paths"], 1.0, "{method}");
        }
    }

    let out = opesel(&[
        "experiment",
        "main",
        "--scale",
        "smoke",
        "--runs",
        "0",
        "--layers",
        "2",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("--layers: the smoke scale's grid has layers [1]; 2 is not one of them"));

    let mut args = base.to_vec();
    args[5] = "1";
    args.push(per_row.to_str().unwrap());
    run_ok(&args);
    let out = opesel(&[
        "experiment",
        "compare",
        a.to_str().unwrap(),
        per_row.join("run-1.json").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("compare one run's two paths"));
}

/// `experiment am-sensitivity` builds the main experiment's candidates: its seed-0 cell at the
/// scale's AM horizon is the run file's AM column, bit for bit, and its candidates carry the
/// run file's true values; another seed fits other models; bad seeds and horizons are refused.
#[test]
fn am_sensitivity_reproduces_the_runs_am_and_varies_its_models() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("runs");
    let file = tmp.path().join("am.json");
    let common = [
        "--scale",
        "smoke",
        "--convention",
        "tang-wiens-2021",
        "--merge-rows",
    ];
    let mut args = vec![
        "experiment",
        "main",
        "--runs",
        "1",
        "--out",
        dir.to_str().unwrap(),
    ];
    args.extend(common);
    run_ok(&args);
    let mut args = vec![
        "experiment",
        "am-sensitivity",
        "--run",
        "1",
        "--seeds",
        "0,7",
        "--horizons",
        "3,1",
        "--actions-at",
        "network,nearest-state",
        "--out",
        file.to_str().unwrap(),
    ];
    args.extend(common);
    let out = run_ok(&args);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("H = 3") && text.contains("mean±sd"), "{text}");

    let run = read(&dir.join("run-1.json"));
    let am = read(&file);
    assert_eq!(am["format"], "opesel-am-sensitivity/1");
    assert!(am["command"]
        .as_str()
        .unwrap()
        .contains("am-sensitivity --run 1"));
    let run_cands: Vec<&serde_json::Value> = run["settings"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s["candidates"].as_array().unwrap())
        .collect();
    let cands = am["study"]["candidates"].as_array().unwrap();
    assert_eq!(cands.len(), run_cands.len());
    for (c, r) in cands.iter().zip(&run_cands) {
        assert_eq!(c["index"], r["index"]);
        assert_eq!(c["true_value"], r["true_value"]);
    }
    let cells = am["study"]["cells"].as_array().unwrap();
    let order: Vec<(u64, &str, u64)> = cells
        .iter()
        .map(|c| {
            (
                c["seed"].as_u64().unwrap(),
                c["actions_at"].as_str().unwrap(),
                c["horizon"].as_u64().unwrap(),
            )
        })
        .collect();
    let (n, s) = ("network", "nearest-state");
    assert_eq!(
        order,
        [
            (0, n, 3),
            (0, n, 1),
            (0, s, 3),
            (0, s, 1),
            (7, n, 3),
            (7, n, 1),
            (7, s, 3),
            (7, s, 1)
        ]
    );
    assert!(text.contains("nearest real state"), "{text}");
    let run_am: Vec<&serde_json::Value> = run_cands.iter().map(|c| &c["scores"][2]).collect();
    let seed0: Vec<&serde_json::Value> = cells[0]["scores"].as_array().unwrap().iter().collect();
    assert_eq!(seed0, run_am, "seed 0 at H = 3 is the run's AM");
    assert_ne!(
        cells[2]["scores"], cells[0]["scores"],
        "seed 7 fits other models"
    );

    for (flag, bad, says) in [
        ("--horizons", "0", "--horizons: 0 is not a horizon"),
        ("--seeds", "x", "--seeds"),
        ("--layers", "3", "--layers"),
        ("--actions-at", "anywhere", "--actions-at"),
    ] {
        let out = opesel(&[
            "experiment",
            "am-sensitivity",
            "--run",
            "0",
            "--scale",
            "smoke",
            flag,
            bad,
        ]);
        assert!(!out.status.success(), "{flag} {bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{flag} {bad}: {err}");
    }
}
