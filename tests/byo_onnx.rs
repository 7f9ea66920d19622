//! ONNX candidates through the real binary: the committed fixtures
//! (`tools/make_onnx_fixtures.py`) uploaded with `opesel policy upload --format onnx`, checked
//! against the dataset first, and scored by an `opesel worker` process beside the same Q
//! network in opesel's format: the two forms of one policy get the same WIS and FQE scores,
//! and every estimator, AM included, scores the ONNX forms.

use std::path::{Path, PathBuf};
use std::process::Output;

use opesel_protocol::studies::{Estimator, StudyState};
use opesel_testkit::processes::{
    self, report_of, start_server_in, start_worker, stdout_of, submit_and_watch,
};

const TOKEN: &str = "onnx-test-token";

/// The CLI against the coordinator at `url`, with this test's token.
fn cli(url: &str, args: &[&str]) -> Output {
    processes::cli(url, TOKEN, args)
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("ope/tests/fixtures/onnx/{name}"))
}

fn upload(url: &str, file: &Path, format: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "policy",
        "upload",
        file.to_str().unwrap(),
        "--format",
        format,
    ];
    args.extend(extra);
    cli(url, &args)
}

#[test]
fn onnx_and_opesel_forms_of_one_policy_get_the_same_scores() {
    let dir = tempfile::tempdir().unwrap();
    let (_server, url) = start_server_in(dir.path(), TOKEN);
    let _worker = start_worker(&url, TOKEN, &dir.path().join("cache"), "w1", &[]);
    let sim = |seed: &str| {
        stdout_of(&cli(
            &url,
            &["dataset", "simulate", "--episodes", "150", "--seed", seed],
        ))
    };
    let (train, val) = (sim("1"), sim("2"));

    // Every form, checked against the validation dataset before it is stored.
    let mut policies = Vec::new();
    for (name, file, format, extra) in [
        ("opesel", "q.opesel", "opesel", &[][..]),
        ("onnx-q", "q.onnx", "onnx", &["--output", "q"][..]),
        ("d3rlpy", "action.onnx", "onnx", &["--output", "action"][..]),
        (
            "softmax",
            "logits.onnx",
            "onnx",
            &["--output", "logits"][..],
        ),
    ] {
        let mut args = vec!["--dataset", val.as_str(), "--name", name];
        args.extend(extra);
        let out = upload(&url, &fixture(file), format, &args);
        let hash = stdout_of(&out);
        assert_eq!(hash.len(), 64, "{hash}");
        policies.push(serde_json::json!({"name": name, "policy": hash}));
    }
    // The same file uploaded twice is the same artifact.
    let again = stdout_of(&upload(
        &url,
        &fixture("q.onnx"),
        "onnx",
        &["--output", "q"],
    ));
    assert_eq!(again, policies[1]["policy"]);

    // Refusals name the file and the problem; nothing is uploaded for them.
    let refused = |file: &Path, extra: &[&str], code: i32, want: &str| {
        let out = upload(&url, file, "onnx", extra);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{err}");
        assert!(err.contains(want), "{err}");
    };
    refused(
        &fixture("q.onnx"),
        &[],
        2,
        "needs --output q|logits|probs|action",
    );
    let bytes = std::fs::read(fixture("q.onnx")).unwrap();
    let truncated = dir.path().join("truncated.onnx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    refused(
        &truncated,
        &["--output", "q"],
        1,
        "truncated.onnx: not a usable ONNX policy",
    );
    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(&garbage, b"definitely not a model").unwrap();
    refused(
        &garbage,
        &["--output", "q"],
        1,
        "garbage.onnx: not a usable ONNX policy",
    );
    refused(
        &fixture("nonfinite.onnx"),
        &["--output", "q", "--dataset", &val],
        1,
        "does not fit dataset",
    );
    refused(
        &fixture("logits.onnx"),
        &["--output", "probs", "--dataset", &val],
        1,
        "episodes[0].steps[0]",
    );

    let spec = serde_json::json!({
        "name": "onnx",
        "training_dataset": train,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": policies},
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 4, "horizon": 3,
                      "extra_estimators": ["am", "wdr_fqe"]},
        "networks": {"auxiliary_hidden": [8], "auxiliary_max_epochs": 3, "patience": 2},
        "ground_truth": true,
        "seed": 5,
    });
    let id = submit_and_watch(
        &url,
        TOKEN,
        &dir.path().join("spec.json"),
        &spec.to_string(),
        300,
    );
    let report = report_of(&url, TOKEN, &id);
    assert_eq!(report.state, StudyState::Completed);
    let (opesel, onnx) = (&report.candidates[0], &report.candidates[1]);
    assert_eq!(onnx.name, "onnx-q");
    for e in [
        Estimator::Wis,
        Estimator::Fqe,
        Estimator::Am,
        Estimator::WdrFqe,
    ] {
        assert_eq!(opesel.scores[&e], onnx.scores[&e], "{e:?}");
    }
    assert_eq!(opesel.true_value, onnx.true_value);
    for c in &report.candidates {
        for e in [
            Estimator::Wis,
            Estimator::Fqe,
            Estimator::Am,
            Estimator::WdrFqe,
        ] {
            assert!(c.scores[&e].is_finite(), "{}: {e:?}", c.name);
        }
        assert!(c.true_value.is_some_and(f64::is_finite), "{}", c.name);
    }
}
