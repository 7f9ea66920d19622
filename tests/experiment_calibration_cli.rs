//! `opesel experiment calibration` as a user runs it: the JSON document's counts add up, the
//! same seeds give the same figures, the table has a row per estimator, and bad settings are
//! usage errors.

use std::process::Command;

fn opesel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .output()
        .expect("run opesel")
}

const SMALL: [&str; 12] = [
    "experiment",
    "calibration",
    "--seeds",
    "3",
    "--train-episodes",
    "200",
    "--validation-episodes",
    "200",
    "--iterations",
    "4",
    "--replicates",
    "30",
];

#[test]
fn json_counts_add_up_and_the_run_is_seeded() {
    let run = |threads: &str| {
        let mut args = SMALL.to_vec();
        args.extend(["--fqe-refits", "10", "--threads", threads, "--json"]);
        let out = opesel(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("JSON")
    };
    let doc = run("2");
    assert_eq!(doc["candidates"], 5);
    let est = doc["estimators"].as_array().unwrap();
    let names: Vec<&str> = est
        .iter()
        .map(|e| e["estimator"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["wis", "am", "fqe", "wdr_fqe", "fqe_refit"]);
    for e in est {
        assert_eq!(e["intervals"], 15, "3 datasets × 5 candidates");
        let (covered, n) = (e["covered"].as_f64().unwrap(), 15.0);
        assert!((e["coverage"].as_f64().unwrap() - covered / n).abs() < 1e-12);
        let rules: Vec<&str> = e["rules"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["rule"].as_str().unwrap())
            .collect();
        assert_eq!(rules, ["argmax", "lower_bound", "p_best"]);
    }
    assert_eq!(
        doc["estimators"],
        run("1")["estimators"],
        "seeded, whatever the threads"
    );
}

#[test]
fn the_table_has_a_row_per_estimator_and_bad_settings_exit_2() {
    let out = opesel(&SMALL);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("3 datasets × 200 validation episodes"),
        "{text}"
    );
    for name in ["wis ", "am ", "fqe ", "wdr_fqe "] {
        assert_eq!(
            text.lines().filter(|l| l.starts_with(name)).count(),
            1,
            "{text}"
        );
    }
    assert!(!text.contains("fqe_refit"), "no refits asked for: {text}");
    for bad in [
        ["--level", "1.5"],
        ["--replicates", "5"],
        ["--fqe-refits", "1"],
        ["--behavior", "sometimes"],
    ] {
        let mut args = SMALL.to_vec();
        args.extend(bad);
        let out = opesel(&args);
        let code = out.status.code();
        // An unknown behaviour is caught by the run itself (exit 1 with its message).
        if bad[0] == "--behavior" {
            assert!(!out.status.success(), "{bad:?}");
            assert!(String::from_utf8_lossy(&out.stderr).contains("sometimes"));
        } else {
            assert_eq!(
                code,
                Some(2),
                "{bad:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

#[test]
fn the_neural_calibration_runs_at_a_tiny_scale_and_is_seeded() {
    let args = [
        "experiment",
        "calibration",
        "--approximator",
        "neural",
        "--seeds",
        "2",
        "--train-episodes",
        "60",
        "--validation-episodes",
        "60",
        "--units",
        "8",
        "--aux-units",
        "8",
        "--learning-rates",
        "0.001",
        "--snapshots",
        "1,2",
        "--max-epochs",
        "2",
        "--horizon",
        "2",
        "--am-horizon",
        "2",
        "--replicates",
        "20",
        "--fqe-refits",
        "10",
    ];
    let run = |threads: &str, json: bool| {
        let mut a = args.to_vec();
        a.extend(["--threads", threads]);
        if json {
            a.push("--json");
        }
        let out = opesel(&a);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        out.stdout
    };
    let doc: serde_json::Value = serde_json::from_slice(&run("2", true)).expect("JSON");
    assert_eq!(doc["candidates"], 2);
    let est = doc["estimators"].as_array().unwrap();
    let names: Vec<&str> = est
        .iter()
        .map(|e| e["estimator"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["wis", "am", "fqe", "wdr_fqe", "fqe_refit"]);
    for e in est {
        assert_eq!(e["intervals"], 4, "2 datasets × 2 candidates");
        assert_eq!(e["rules"].as_array().unwrap().len(), 3);
    }
    let again: serde_json::Value = serde_json::from_slice(&run("1", true)).unwrap();
    assert_eq!(doc["estimators"], again["estimators"], "seeded");
    let text = String::from_utf8(run("1", false)).unwrap();
    assert!(
        text.starts_with("calibration (neural): 2 datasets"),
        "{text}"
    );
    assert_eq!(
        text.lines().filter(|l| l.starts_with("fqe_refit ")).count(),
        1,
        "{text}"
    );
    let mut bad = args.to_vec();
    bad.extend(["--snapshots", "2,1"]);
    assert_eq!(opesel(&bad).status.code(), Some(2));
}
