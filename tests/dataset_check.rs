//! `opesel dataset check` end to end: the built binary on good and bad files, checking the
//! summary it prints, the one-line errors and the exit statuses (0 valid, 1 invalid, 2 usage).

use std::path::Path;
use std::process::{Command, Output};

fn opesel(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .output()
        .expect("the opesel binary runs")
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

const GOOD_JSON: &str = r#"{"schema_version":1,"feature_dim":2,"n_actions":3,"gamma":0.9,
  "episodes":[
    {"id":1,"end":"terminated","steps":[
      {"features":[0,1],"action":0,"reward":0},
      {"features":[1,0],"action":2,"reward":0},
      {"features":[1,1],"reward":-1}]},
    {"id":2,"end":"truncated","steps":[
      {"features":[0,0],"action":1,"reward":0.5},
      {"features":[0,1],"action":1,"reward":0}]}]}"#;

const GOOD_CSV: &str = "episode,step,action,reward,f0,f1\n\
                        1,0,0,0,0,1\n\
                        1,1,2,0,1,0\n\
                        1,2,,-1,1,1\n\
                        2,0,1,0.5,0,0\n\
                        2,1,1,0,0,1\n";

fn stdout_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("--json prints one JSON object")
}

#[test]
fn good_json_and_csv_files_give_the_same_summary() {
    let dir = tempfile::tempdir().unwrap();
    let json = write(dir.path(), "good.json", GOOD_JSON);
    let csv = write(dir.path(), "good.csv", GOOD_CSV);
    let expected = serde_json::json!({
        "episodes": 2, "steps": 5, "transitions": 3, "terminated": 1, "truncated": 1,
        "feature_dim": 2, "n_actions": 3, "gamma": 0.9, "n_states": null,
    });
    assert_eq!(
        stdout_json(&opesel(&["dataset", "check", &json, "--json"])),
        expected
    );
    let out = opesel(&[
        "dataset",
        "check",
        &csv,
        "--n-actions",
        "3",
        "--gamma",
        "0.9",
        "--json",
    ]);
    assert_eq!(stdout_json(&out), expected);
    let out = opesel(&["dataset", "check", &json]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("valid; 2 episodes (1 terminated, 1 truncated), 5 steps, 3 transitions"),
        "{text}"
    );
}

#[test]
fn invalid_files_fail_with_one_located_line() {
    let dir = tempfile::tempdir().unwrap();
    let json = write(
        dir.path(),
        "bad.json",
        &GOOD_JSON.replace(r#""action":2"#, r#""action":3"#),
    );
    let out = opesel(&["dataset", "check", &json]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("episode 0 (id 1), step 1: action 3 is out of range 0..3"),
        "{err}"
    );

    let csv = write(
        dir.path(),
        "bad.csv",
        &GOOD_CSV.replace("2,0,1,0.5", "2,0,one,0.5"),
    );
    let out = opesel(&[
        "dataset",
        "check",
        &csv,
        "--n-actions",
        "3",
        "--gamma",
        "0.9",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("line 5, column action: \"one\" is not an integer"),
        "{err}"
    );

    let out = opesel(&[
        "dataset",
        "check",
        &dir.path().join("missing.json").display().to_string(),
    ]);
    assert_eq!(out.status.code(), Some(1));
}

#[test]
fn usage_errors_exit_with_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let csv = write(dir.path(), "good.csv", GOOD_CSV);
    let out = opesel(&["dataset", "check", &csv, "--n-actions", "3"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--gamma"));
    let txt = write(dir.path(), "data.txt", GOOD_CSV);
    assert_eq!(opesel(&["dataset", "check", &txt]).status.code(), Some(2));
    // --format overrides the extension.
    let out = opesel(&[
        "dataset",
        "check",
        &txt,
        "--format",
        "csv",
        "--n-actions",
        "3",
        "--gamma",
        "0.9",
    ]);
    assert!(out.status.success());
    assert_eq!(opesel(&["dataset", "check"]).status.code(), Some(2));
}
