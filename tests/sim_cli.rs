//! End-to-end checks of `opesel sim`: exact outputs, JSON shape, usage errors, generation.

use std::process::{Command, Output};

fn opesel(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .output()
        .expect("run opesel")
}

/// Runs a command that must succeed and print exactly one JSON object.
fn json(args: &[&str]) -> serde_json::Value {
    let out = opesel(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1, "{args:?} printed {text}");
    serde_json::from_str(&text).unwrap()
}

/// Runs a command that must fail as a usage error: exit 2, one line on stderr.
fn usage_error(args: &[&str]) -> String {
    let out = opesel(args);
    assert_eq!(out.status.code(), Some(2), "{args:?}");
    let err = String::from_utf8(out.stderr).unwrap();
    assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
    assert!(out.stdout.is_empty());
    err
}

#[test]
fn mdp_value_row_and_optimal_policy() {
    let m = json(&["sim", "mdp", "--json"]);
    assert_eq!(m["death_type"], 832);
    assert_eq!(m["discharge_type"], 2);
    assert_eq!(m["non_terminating"], 606);
    assert_eq!(m["absorbing"], 2);
    assert_eq!(m["total"], 1442);
    assert_eq!(m["n_actions"], 8);
    assert_eq!(m["gamma"], 0.99);

    let v = json(&["sim", "value", "--policy", "optimal", "--json"]);
    assert_eq!(v["policy"], "optimal");
    let j = v["value"].as_f64().unwrap();
    assert!((j - 0.677_541_811_936_878_6).abs() < 1e-12);
    let random = json(&["sim", "value", "--policy", "random", "--json"])["value"]
        .as_f64()
        .unwrap();
    let eps = json(&["sim", "value", "--policy", "epsilon-greedy:0.1", "--json"])["value"]
        .as_f64()
        .unwrap();
    assert!(random < eps && eps < j, "{random} {eps} {j}");
    let zero = json(&["sim", "value", "--policy", "epsilon-greedy:0", "--json"])["value"]
        .as_f64()
        .unwrap();
    assert!((zero - j).abs() < 1e-12);
    let g = json(&[
        "sim",
        "value",
        "--policy",
        "constant:0",
        "--gamma",
        "0.5",
        "--json",
    ]);
    assert_eq!(g["gamma"], 0.5);

    let row = json(&["sim", "row", "--state", "856", "--action", "0", "--json"]);
    let next = row["next"].as_array().unwrap();
    assert_eq!(next.len(), 36);
    let p1096 = next.iter().find(|e| e[0] == 1096).unwrap()[1]
        .as_f64()
        .unwrap();
    assert!((p1096 - 0.0288).abs() < 1e-15);
    let terminal = json(&["sim", "row", "--state", "1370", "--action", "5", "--json"]);
    assert_eq!(terminal["reward"], -1.0);
    assert_eq!(terminal["next"], serde_json::json!([[1440, 1.0]]));

    let pi = json(&["sim", "optimal-policy", "--json"]);
    let actions = pi["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 1442);
    assert_eq!(actions[1440], 0);
    assert!(actions.iter().all(|a| a.as_u64().unwrap() < 8));
}

#[test]
fn bad_arguments_are_usage_errors() {
    usage_error(&["sim", "value", "--policy", "greedy"]);
    usage_error(&["sim", "value", "--policy", "epsilon-greedy:1.5"]);
    usage_error(&["sim", "value", "--policy", "constant:8"]);
    usage_error(&["sim", "value", "--policy", "random", "--gamma", "1"]);
    usage_error(&["sim", "row", "--state", "1442", "--action", "0"]);
    usage_error(&["sim", "row", "--state", "3", "--action", "8"]);
    usage_error(&["sim", "row", "--state", "-1", "--action", "0"]);
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-dir").join("out.json");
    let err = usage_error(&[
        "sim",
        "generate",
        "--behavior",
        "random",
        "--episodes",
        "5",
        "--seed",
        "1",
        "--out",
        missing.to_str().unwrap(),
    ]);
    assert!(err.contains("does not exist"));
    assert!(!missing.exists());
    usage_error(&[
        "sim",
        "generate",
        "--behavior",
        "random",
        "--episodes",
        "5",
        "--seed",
        "1",
        "--convention",
        "clean",
        "--out",
        "x.json",
    ]);
}

#[test]
fn generate_writes_a_valid_dataset_and_skip_is_the_tail_of_the_stream() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.json");
    let tail = dir.path().join("tail.json");
    let s = json(&[
        "sim",
        "generate",
        "--behavior",
        "random",
        "--episodes",
        "30",
        "--seed",
        "1",
        "--convention",
        "tang-wiens-2021",
        "--out",
        full.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(s["episodes"], 30);
    let n = |k: &str| s[k].as_u64().unwrap();
    assert_eq!(n("deaths") + n("discharges") + n("truncated"), 30);
    let t = json(&[
        "sim",
        "generate",
        "--behavior",
        "random",
        "--episodes",
        "10",
        "--seed",
        "1",
        "--skip",
        "20",
        "--convention",
        "tang-wiens-2021",
        "--out",
        tail.to_str().unwrap(),
        "--json",
    ]);
    let full = ope::dataset::Dataset::from_json_slice(&std::fs::read(&full).unwrap()).unwrap();
    let tail = ope::dataset::Dataset::from_json_slice(&std::fs::read(&tail).unwrap()).unwrap();
    assert_eq!(full.episodes.len(), 30);
    assert_eq!(&full.episodes[20..], &tail.episodes[..]);
    assert_eq!(full.episodes[0].id, 100_000);
    let first: Vec<u32> = full.episodes[0]
        .steps
        .iter()
        .map(|s| s.state.unwrap())
        .collect();
    assert_eq!(first, [299, 338, 459, 458, 699, 698, 662]);
    assert_eq!(full.n_states, Some(1442));
    let rows = ope::sepsis::tabular_rows(&tail, ope::dataset::Convention::TangWiens2021);
    assert_eq!(rows.len() as u64, t["tabular_rows"].as_u64().unwrap());
}

/// `opesel sim drift` writes the library's drift sample (logged propensities on every acted
/// step) and, with `--candidates`, the nine softmax candidates as action-table CSVs (rows in
/// `opesel dataset states` order, probabilities that round-trip exactly) and their Monte
/// Carlo true values.
#[test]
fn drift_writes_data_with_propensities_candidate_tables_and_their_truth() {
    use ope::drift::{DriftEnv, DriftPolicy};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("drift.json");
    let cands = dir.path().join("cands");
    std::fs::create_dir(&cands).unwrap();
    let args = [
        "sim",
        "drift",
        "--episodes",
        "40",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--candidates",
        cands.to_str().unwrap(),
        "--rollouts",
        "500",
        "--json",
    ];
    let s = json(&args);
    let env = DriftEnv::new(21, 8, 1);
    let want = env.sample(&DriftPolicy::behaviour(&env), 40, 3);
    let got = ope::dataset::Dataset::from_json_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(got, want);
    assert!(got
        .episodes
        .iter()
        .flat_map(|e| &e.steps)
        .all(|st| st.action.is_some() == st.propensity.is_some_and(|p| p > 0.0 && p <= 1.0)));
    assert_eq!(s["steps"], got.n_steps() as u64);
    assert_eq!(
        (s["features"].clone(), s["actions"].clone()),
        (21.into(), 8.into())
    );
    let behaviour = env.value(&DriftPolicy::behaviour(&env), 500, 0);
    assert_eq!(s["behavior_value"], behaviour.mean);

    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cands.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["candidates"], s["candidates"]);
    let near = DriftPolicy::near_candidates(&env);
    assert_eq!(near.len(), 9);
    for (k, (beta, policy)) in near.iter().enumerate() {
        let c = &truth["candidates"][k];
        assert_eq!(c["file"], format!("softmax-{k}.csv"));
        assert_eq!(c["beta"], *beta);
        assert_eq!(c["value"], env.value(policy, 500, 1 + k as u64).mean);
        let csv = std::fs::read_to_string(cands.join(format!("softmax-{k}.csv"))).unwrap();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some("episode,step,p0,p1,p2,p3,p4,p5,p6,p7"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        let order = got
            .episodes
            .iter()
            .flat_map(|e| e.steps.iter().enumerate().map(move |(t, st)| (e.id, t, st)));
        assert_eq!(rows.len(), got.n_steps());
        for (row, (id, t, st)) in rows.iter().zip(order) {
            assert_eq!((row[0], row[1]), (id as f64, t as f64));
            assert_eq!(row[2..], policy.probs(&st.features)[..]);
        }
    }
    // The same arguments write the same bytes.
    let first = std::fs::read(&out).unwrap();
    json(&args);
    assert_eq!(std::fs::read(&out).unwrap(), first);

    for (bad, want) in [
        (["--episodes", "0"], "--episodes must be in 1..=1000000"),
        (["--actions", "1"], "--actions must be in 2..=256"),
        (
            ["--features", "x"],
            "--features must be a non-negative integer",
        ),
        (
            ["--candidates", "/nonexistent/dir"],
            "--candidates: directory",
        ),
    ] {
        let mut a = vec![
            "sim",
            "drift",
            "--seed",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        if bad[0] != "--episodes" {
            a.extend(["--episodes", "5"]);
        }
        a.extend(bad);
        let err = usage_error(&a);
        assert!(err.contains(want), "{bad:?}: {err}");
    }
}
