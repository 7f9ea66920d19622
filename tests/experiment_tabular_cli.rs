//! `opesel experiment tabular` as a user runs it: the JSON document's shape and numbers, the
//! table, and usage errors.

use std::process::Command;

fn opesel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .output()
        .expect("run opesel")
}

#[test]
fn json_output_has_every_candidate_and_the_reference_numbers() {
    let out = opesel(&[
        "experiment",
        "tabular",
        "--run",
        "9",
        "--validation",
        "separate",
        "--convention",
        "tang-wiens-2021",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(doc["run"], 9);
    assert_eq!(doc["validation"], "separate");
    assert_eq!(doc["convention"], "tang-wiens-2021");
    let candidates = doc["candidates"].as_array().expect("candidates");
    assert_eq!(candidates.len(), 101);
    for (k, c) in candidates.iter().enumerate() {
        assert_eq!(c["iteration"], k);
        assert!(c["true_value"].is_f64());
        for m in ["FQI", "WIS", "AM", "WDR-AM", "FQE", "WDR-FQE"] {
            assert!(c["scores"][m].is_f64(), "candidate {k} lacks {m}");
        }
    }
    let fqe = &doc["methods"]["FQE"];
    let round6 = |v: &serde_json::Value| (v.as_f64().expect("number") * 1e6).round() / 1e6;
    assert_eq!(round6(&fqe["mse"]), 0.033752);
    assert_eq!(round6(&fqe["spearman"]), 0.603490);
    assert_eq!(round6(&fqe["performance"]), 0.434260);
    assert_eq!(round6(&fqe["regret"]), 0.001771);
    assert_eq!(fqe["regret_at"]["1"], fqe["regret"]);
    assert!(fqe["regret_at"]["5"].as_f64().unwrap() <= fqe["regret_at"]["1"].as_f64().unwrap());
    assert!(fqe["regret_at"]["10"].is_f64());
}

#[test]
fn table_output_and_usage_errors() {
    let out = opesel(&[
        "experiment",
        "tabular",
        "--run",
        "0",
        "--validation",
        "train",
        "--convention",
        "native",
        "--iterations",
        "5",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.starts_with(
        "tabular experiment: run 0, validation train, convention native, 6 candidates"
    ));
    assert!(text.contains("WDR-FQE") && text.contains("Regret@10"));

    for bad in [
        &[
            "experiment",
            "tabular",
            "--run",
            "10",
            "--validation",
            "train",
            "--convention",
            "native",
        ][..],
        &[
            "experiment",
            "tabular",
            "--run",
            "1",
            "--validation",
            "test",
            "--convention",
            "native",
        ],
        &[
            "experiment",
            "tabular",
            "--run",
            "1",
            "--validation",
            "train",
            "--convention",
            "tw",
        ],
        &[
            "experiment",
            "tabular",
            "--validation",
            "train",
            "--convention",
            "native",
        ],
    ] {
        let out = opesel(bad);
        assert_eq!(out.status.code(), Some(2), "{bad:?}");
        assert!(!out.stderr.is_empty());
    }
}
