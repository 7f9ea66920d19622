//! The ONNX evaluator against the reference outputs `tools/make_onnx_fixtures.py` computed
//! with numpy for the committed fixtures, and its refusals of models it cannot use.
//!
//! Needs the `onnx` feature (on in every workspace build: the coordinator and the worker
//! enable it; alone, `cargo test -p ope --features onnx`).
#![cfg(feature = "onnx")]

use ope::onnx::{artifact, is_onnx, OnnxError, OnnxOutput, OnnxPolicy};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/onnx/");

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!("{DIR}{name}")).unwrap()
}

struct Reference {
    inputs: Vec<f32>,
    rows: usize,
    actions: usize,
    outputs: serde_json::Value,
}

fn reference() -> Reference {
    let v: serde_json::Value = serde_json::from_slice(&fixture("reference.json")).unwrap();
    let rows = v["inputs"].as_array().unwrap();
    let inputs: Vec<f32> = rows
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter())
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    Reference {
        rows: rows.len(),
        inputs,
        actions: v["actions"].as_u64().unwrap() as usize,
        outputs: v["outputs"].clone(),
    }
}

fn matrix(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter())
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn assert_close(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-5,
            "{what}[{i}]: {g} vs the reference {w}"
        );
    }
}

#[test]
fn every_fixture_reproduces_its_reference_outputs() {
    let r = reference();
    for (name, output) in [
        ("q", OnnxOutput::Q),
        ("logits", OnnxOutput::Logits),
        ("probs", OnnxOutput::Probs),
    ] {
        let model = OnnxPolicy::from_model(&fixture(&format!("{name}.onnx")), output).unwrap();
        assert_eq!((model.inputs(), model.width()), (21, r.actions), "{name}");
        let raw = model.run(&r.inputs).unwrap();
        assert_close(name, &raw, &matrix(&r.outputs[name]));
    }
    // π(a|x): softmax of the logits equals the probs network's output; one-hot for Q.
    let logits = OnnxPolicy::from_model(&fixture("logits.onnx"), OnnxOutput::Logits).unwrap();
    assert!(logits.is_stochastic());
    let pi = logits.probs(&r.inputs, r.actions).unwrap();
    assert_close("softmax(logits)", &pi, &matrix(&r.outputs["probs"]));
    let q = OnnxPolicy::from_model(&fixture("q.onnx"), OnnxOutput::Q).unwrap();
    let want_q = matrix(&r.outputs["q"]);
    let greedy = q.greedy_actions(&r.inputs, r.actions).unwrap();
    let one_hot = q.probs(&r.inputs, r.actions).unwrap();
    for row in 0..r.rows {
        let qs = &want_q[row * r.actions..(row + 1) * r.actions];
        assert_eq!(
            greedy[row] as usize,
            ope::policy::first_argmax(qs),
            "row {row}"
        );
        let p = &one_hot[row * r.actions..(row + 1) * r.actions];
        assert_eq!(p[greedy[row] as usize], 1.0);
        assert_eq!(p.iter().sum::<f64>(), 1.0);
    }
}

#[test]
fn a_d3rlpy_style_export_loads_as_is_with_any_batch() {
    let r = reference();
    let bytes = fixture("action.onnx");
    let want: Vec<u32> = r.outputs["action"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_u64().unwrap() as u32)
        .collect();
    // Declared with the header, and as bare bytes (an integer output is an action).
    for model in [
        OnnxPolicy::from_artifact(&artifact(OnnxOutput::Action, &bytes)).unwrap(),
        OnnxPolicy::from_artifact(&bytes).unwrap(),
    ] {
        assert_eq!(model.output(), OnnxOutput::Action);
        assert!(!model.is_stochastic());
        assert_eq!(model.greedy_actions(&r.inputs, r.actions).unwrap(), want);
        // One row, and more rows than one run of the runtime takes (the batch is dynamic).
        assert_eq!(
            model.greedy_actions(&r.inputs[..21], r.actions).unwrap(),
            want[..1]
        );
        let many: Vec<f32> = r.inputs.iter().copied().cycle().take(21 * 5000).collect();
        let actions = model.greedy_actions(&many, r.actions).unwrap();
        assert_eq!(actions.len(), 5000);
        assert!(actions.iter().zip(want.iter().cycle()).all(|(a, w)| a == w));
    }
    // An action out of the data's range is refused with its row.
    let model = OnnxPolicy::from_artifact(&bytes).unwrap();
    let max = *want.iter().max().unwrap() as usize;
    let e = model.greedy_actions(&r.inputs, max).unwrap_err();
    assert!(
        matches!(&e, OnnxError::Output { message, .. } if message.contains("is not one of")),
        "{e}"
    );
}

#[test]
fn unusable_models_are_errors_never_panics() {
    let r = reference();
    assert!(is_onnx(&fixture("q.onnx")));
    assert!(is_onnx(&artifact(OnnxOutput::Q, b"")));
    assert!(!is_onnx(b"OPNN\x01"));
    assert!(!is_onnx(br#"{"format":"opesel.action_table.v1"}"#));
    let q = fixture("q.onnx");
    // Garbage, truncated files and an empty model.
    for (what, bytes) in [
        (
            "garbage",
            b"\x08\x07 this is not a protobuf at all \xff\xfe".to_vec(),
        ),
        ("truncated", q[..q.len() / 2].to_vec()),
        ("truncated early", q[..40].to_vec()),
        ("empty", Vec::new()),
    ] {
        let e = OnnxPolicy::from_model(&bytes, OnnxOutput::Q).unwrap_err();
        assert!(matches!(e, OnnxError::Model(_)), "{what}: {e}");
    }
    // Every byte of the model flipped in turn: an error or a model, never a panic.
    for i in (0..q.len()).step_by(7) {
        let mut bad = q.clone();
        bad[i] ^= 0x5a;
        if let Ok(m) = OnnxPolicy::from_model(&bad, OnnxOutput::Q) {
            let _ = m.probs(&r.inputs, r.actions);
        }
    }
    // A float output without its declaration; a declaration that does not fit the output.
    let e = OnnxPolicy::from_artifact(&q).unwrap_err().to_string();
    assert!(e.contains("--output q|logits|probs"), "{e}");
    let e = OnnxPolicy::from_model(&fixture("action.onnx"), OnnxOutput::Q)
        .unwrap_err()
        .to_string();
    assert!(e.contains("`--output action`"), "{e}");
    let e = OnnxPolicy::from_model(&q, OnnxOutput::Action)
        .unwrap_err()
        .to_string();
    assert!(e.contains("(batch,) or (batch, 1)"), "{e}");
    let e = OnnxPolicy::from_artifact(b"{\"format\":\"opesel.onnx_policy.v1\",\"output\":\"x\"}\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("header"), "{e}");
    // Shapes against the data.
    let model = OnnxPolicy::from_model(&q, OnnxOutput::Q).unwrap();
    assert!(model.check_shape(21, 8).is_ok());
    let e = model.check_shape(48, 8).unwrap_err().to_string();
    assert!(e.contains("takes 21 features, the data has 48"), "{e}");
    let e = model.check_shape(21, 25).unwrap_err().to_string();
    assert!(
        e.contains("gives 8 q per row, the data has 25 actions"),
        "{e}"
    );
    // Non-finite outputs, and logits read as probabilities, name the row.
    let nan = OnnxPolicy::from_model(&fixture("nonfinite.onnx"), OnnxOutput::Q).unwrap();
    let e = nan.probs(&r.inputs, 8).unwrap_err().to_string();
    assert!(e.starts_with("row 0: ") && e.contains("not finite"), "{e}");
    let wrong = OnnxPolicy::from_model(&fixture("logits.onnx"), OnnxOutput::Probs).unwrap();
    let e = wrong.probs(&r.inputs, 8).unwrap_err().to_string();
    assert!(
        e.starts_with("row 0: ") && (e.contains("negative") || e.contains("sum to")),
        "{e}"
    );
}
