//! `tools/torch_to_opesel.py`, the converter from a PyTorch `nn.Sequential` of Linear/ReLU to
//! opesel's network bytes: its encoder (the `--from-json` path, PyTorch's weight layout, no
//! PyTorch needed) must write exactly the bytes `ope::nn::Mlp::to_bytes` writes for the same
//! weights, and refuse a malformed network with one line.

use std::path::Path;
use std::process::Command;

use ope::nn::{Mlp, MlpShape};

/// `python3`, or `None` (with one printed line) when it is missing outside CI.
fn python() -> Option<&'static str> {
    if Command::new("python3").arg("--version").output().is_ok() {
        return Some("python3");
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "python3 is required in CI (.ci/run installs it)"
    );
    println!("skipped: python3 is not installed");
    None
}

fn script() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tools/torch_to_opesel.py")
        .to_string_lossy()
        .into_owned()
}

/// The network's layers as PyTorch holds them: `weight[out][in]`, `bias[out]`.
fn torch_layers(net: &Mlp) -> serde_json::Value {
    let widths = net.shape().widths();
    let params = net.params();
    let mut at = 0;
    let mut layers = Vec::new();
    for pair in widths.windows(2) {
        let (n_in, n_out) = (pair[0], pair[1]);
        let w = &params[at..at + n_in * n_out];
        let weight: Vec<Vec<f32>> = (0..n_out)
            .map(|o| (0..n_in).map(|i| w[i * n_out + o]).collect())
            .collect();
        let bias = params[at + n_in * n_out..at + n_in * n_out + n_out].to_vec();
        at += n_in * n_out + n_out;
        layers.push(serde_json::json!({"weight": weight, "bias": bias}));
    }
    serde_json::Value::Array(layers)
}

#[test]
fn the_converter_writes_the_bytes_opesel_writes() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (shape, seed) in [
        (MlpShape::new(48, &[64, 32], 25), 1),
        (MlpShape::new(3, &[], 2), 2),
    ] {
        let net = Mlp::glorot(shape, seed);
        let json = dir.path().join("layers.json");
        std::fs::write(&json, torch_layers(&net).to_string()).unwrap();
        let out = dir.path().join("q.opesel");
        let run = Command::new(python)
            .args([&script(), "--from-json"])
            .arg(&json)
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(bytes, net.to_bytes(), "bit-identical network bytes");
        assert_eq!(Mlp::from_bytes(&bytes).unwrap().params(), net.params());
    }
    // Layers that do not chain are refused with one line, and nothing is written.
    let json = dir.path().join("bad.json");
    std::fs::write(
        &json,
        r#"[{"weight": [[1, 2]], "bias": [0]}, {"weight": [[1, 2, 3]], "bias": [0]}]"#,
    )
    .unwrap();
    let target = dir.path().join("bad.opesel");
    let run = Command::new(python)
        .args([&script(), "--from-json"])
        .arg(&json)
        .arg(&target)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("layer 1 takes 3 inputs"), "{err}");
    assert!(!target.exists());
}
