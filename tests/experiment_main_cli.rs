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
