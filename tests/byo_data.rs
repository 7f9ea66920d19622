//! Bring-your-own data through the real binary: a cohort-style CSV export (other column names,
//! metadata columns, a `bloc` from 1, a done flag, logged propensities) and the same data as
//! `.npz` arrays are read with a column mapping; the export is uploaded to an `opesel server`
//! process, split by episode, and a `behavior: logged` study over two policies uploaded with
//! `opesel policy upload` runs to completion on an `opesel worker` process.

use std::path::Path;
use std::process::{Command, Output};

use opesel_protocol::studies::{BehaviorSource, Estimator, StudyState};
use opesel_testkit::processes::{
    self, bin, report_of, start_server_in, start_worker, stdout_of, submit_and_watch,
};

const TOKEN: &str = "byo-test-token";

/// The CLI against the coordinator at `url`, with this test's token.
fn cli(url: &str, args: &[&str]) -> Output {
    processes::cli(url, TOKEN, args)
}

/// A seeded cohort export: 120 stays of 3 to 5 four-hour blocks, two actions, the behaviour
/// policy's probability of each logged action in `prob`, a death flag on the last block.
fn export(rows: &mut Vec<String>) {
    rows.push("icustay_id,bloc,charttime,HR,SysBP,gender,act,reward,prob,died".into());
    let mut s: u64 = 42;
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as f64 / (1u64 << 31) as f64
    };
    for stay in 0..120u32 {
        let len = 3 + (next() * 3.0) as u32;
        let mut hr = 80.0 + 20.0 * next();
        for bloc in 1..=len {
            let sbp = 120.0 - 0.3 * hr;
            // Behaviour: treat (action 1) with probability 0.3 when HR > 90, else 0.6.
            let p1 = if hr > 90.0 { 0.3 } else { 0.6 };
            let act = u32::from(next() < p1);
            let prob = if act == 1 { p1 } else { 1.0 - p1 };
            let last = bloc == len;
            let died = last && hr > 95.0;
            let reward = if last {
                if died {
                    -1.0
                } else {
                    1.0
                }
            } else {
                0.0
            };
            rows.push(format!(
                "{},{bloc},{},{hr:.2},{sbp:.2},{},{act},{reward},{prob},{}",
                200_000 + stay,
                1_000 * bloc,
                stay % 2,
                u8::from(died)
            ));
            hr += if act == 1 { -4.0 } else { 3.0 } + 4.0 * (next() - 0.5);
        }
    }
}

const MAPPING: [&str; 16] = [
    "--n-actions",
    "2",
    "--gamma",
    "0.9",
    "--episode-col",
    "icustay_id",
    "--step-col",
    "bloc",
    "--action-col",
    "act",
    "--propensity-col",
    "prob",
    "--end-col",
    "died",
    "--feature-cols",
    "HR,SysBP",
];

#[test]
fn a_cohort_export_runs_a_logged_behaviour_study_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let mut rows = Vec::new();
    export(&mut rows);
    let csv = dir.path().join("cohort.csv");
    std::fs::write(&csv, rows.join("\n") + "\n").unwrap();
    let csv = csv.to_str().unwrap();

    // Checked locally: names kept, propensities counted, metadata columns ignored.
    let out = Command::new(bin())
        .args(["dataset", "check", csv, "--json"])
        .args(MAPPING)
        .output()
        .unwrap();
    let summary: serde_json::Value = serde_json::from_str(&stdout_of(&out)).unwrap();
    assert_eq!(summary["episodes"], 120);
    assert_eq!(summary["feature_names"], serde_json::json!(["HR", "SysBP"]));
    assert_eq!(summary["logged_propensities"], rows.len() - 1);

    // A missing value names its line and column, and nothing else runs.
    let mut broken = rows.clone();
    let fields: Vec<&str> = broken[7].split(',').collect();
    broken[7] = [&fields[..4], &[""], &fields[5..]].concat().join(",");
    let bad = dir.path().join("broken.csv");
    std::fs::write(&bad, broken.join("\n") + "\n").unwrap();
    let out = Command::new(bin())
        .args(["dataset", "check", bad.to_str().unwrap()])
        .args(MAPPING)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 8, column SysBP"), "{err}");

    let (_server, url) = start_server_in(dir.path(), TOKEN);
    let _worker = start_worker(&url, TOKEN, &dir.path().join("cache"), "w1", &[]);
    let mut upload = vec!["dataset", "upload", csv];
    upload.extend(MAPPING);
    let all = stdout_of(&cli(&url, &upload));
    let split = cli(
        &url,
        &[
            "dataset",
            "split",
            &all,
            "--validation",
            "0.5",
            "--seed",
            "3",
            "--json",
        ],
    );
    let parts: serde_json::Value = serde_json::from_str(&stdout_of(&split)).unwrap();
    assert_eq!(parts["training"]["episodes"], 60);
    assert_eq!(parts["validation"]["episodes"], 60);
    let train = parts["training"]["id"].as_str().unwrap().to_owned();
    let val = parts["validation"]["id"].as_str().unwrap().to_owned();
    // The same seed gives the same split (and so the same ids).
    let again: serde_json::Value = serde_json::from_str(&stdout_of(&cli(
        &url,
        &[
            "dataset",
            "split",
            &all,
            "--validation",
            "0.5",
            "--seed",
            "3",
            "--json",
        ],
    )))
    .unwrap();
    assert_eq!(again["validation"]["id"], parts["validation"]["id"]);

    // Two Q networks in opesel's format, checked against the dataset before upload.
    let mut policies = Vec::new();
    for seed in [1u64, 2] {
        let net = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[4], 2), seed);
        let path = dir.path().join(format!("q{seed}.opesel"));
        std::fs::write(&path, net.to_bytes()).unwrap();
        let hash = stdout_of(&cli(
            &url,
            &[
                "policy",
                "upload",
                path.to_str().unwrap(),
                "--format",
                "opesel",
                "--dataset",
                &val,
                "--name",
                &format!("q{seed}"),
            ],
        ));
        policies.push(serde_json::json!({"name": format!("q{seed}"), "policy": hash}));
    }
    // The first network again, as an action table read off `opesel dataset states`: the same
    // policy, so it must get the same WIS (with ε = 0) and FQE scores.
    let states = stdout_of(&cli(&url, &["dataset", "states", &val]));
    let mut lines = states.lines();
    assert_eq!(lines.next(), Some("row,episode,step,action,HR,SysBP"));
    let q1 = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(2, &[4], 2), 1);
    let mut table = String::from("episode,step,p0,p1\n");
    let mut n_rows = 0;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let x: Vec<f32> = f[4..].iter().map(|v| v.parse().unwrap()).collect();
        let greedy = ope::neural::greedy_actions(&q1.predict(&x), 2)[0];
        let (p0, p1) = if greedy == 0 { (1, 0) } else { (0, 1) };
        table.push_str(&format!("{},{},{p0},{p1}\n", f[1], f[2]));
        n_rows += 1;
    }
    assert_eq!(n_rows, parts["validation"]["steps"].as_u64().unwrap());
    let table_path = dir.path().join("q1-table.csv");
    std::fs::write(&table_path, &table).unwrap();
    let upload_table = |path: &Path| {
        cli(
            &url,
            &[
                "policy",
                "upload",
                path.to_str().unwrap(),
                "--format",
                "action-table",
                "--dataset",
                &val,
            ],
        )
    };
    let hash = stdout_of(&upload_table(&table_path));
    policies.push(serde_json::json!({"name": "q1-table", "policy": hash}));
    // A row out of order (its episode/step columns are checked) and a row that is not a
    // distribution are refused with the line.
    let swapped: Vec<&str> = table.lines().collect();
    let mut bad = swapped.clone();
    bad.swap(1, 2);
    std::fs::write(&table_path, bad.join("\n")).unwrap();
    let out = upload_table(&table_path);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("line 2: episode"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut bad = swapped.clone();
    let first = bad[1].rsplitn(3, ',').last().unwrap().to_owned();
    let replaced = format!("{first},0.5,0.6");
    bad[1] = &replaced;
    std::fs::write(&table_path, bad.join("\n")).unwrap();
    let out = upload_table(&table_path);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("table row 0 sums to 1.1"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let wrong = ope::nn::Mlp::glorot(ope::nn::MlpShape::new(3, &[4], 2), 1);
    let path = dir.path().join("wrong.opesel");
    std::fs::write(&path, wrong.to_bytes()).unwrap();
    let out = cli(
        &url,
        &[
            "policy",
            "upload",
            path.to_str().unwrap(),
            "--format",
            "opesel",
            "--dataset",
            &val,
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("maps 3 features to 2 actions"), "{err}");
    std::fs::write(&path, b"not a network").unwrap();
    let out = cli(
        &url,
        &[
            "policy",
            "upload",
            path.to_str().unwrap(),
            "--format",
            "opesel",
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("not an opesel network"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let spec = serde_json::json!({
        "name": "cohort",
        "training_dataset": train,
        "validation_dataset": val,
        "candidates": {"type": "uploaded", "policies": policies},
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 3, "horizon": 3, "epsilon": 0.0},
        "behavior": "logged",
        "networks": {"auxiliary_hidden": [8], "auxiliary_max_epochs": 3, "patience": 2},
        "seed": 5,
    });
    let id = submit_and_watch(
        &url,
        TOKEN,
        &dir.path().join("spec.json"),
        &spec.to_string(),
        120,
    );
    let report = report_of(&url, TOKEN, &id);
    assert_eq!(report.state, StudyState::Completed);
    assert_eq!(report.behavior, BehaviorSource::Logged);
    for c in &report.candidates {
        let wis = c.scores[&Estimator::Wis];
        // Rewards are ±1 at the end of 3–5 blocks: every WIS value lies in [−1, 1].
        assert!((-1.0..=1.0).contains(&wis), "{c:?}");
    }
    assert!(report.chosen.is_some());
    let (q1, q1_table) = (&report.candidates[0], &report.candidates[2]);
    assert_eq!(q1_table.name, "q1-table");
    assert_eq!(q1.scores[&Estimator::Wis], q1_table.scores[&Estimator::Wis]);
    assert_eq!(q1.scores[&Estimator::Fqe], q1_table.scores[&Estimator::Fqe]);
    assert!(report.behavior_value.is_some());
    let text = stdout_of(&cli(&url, &["study", "report", &id]));
    assert!(
        text.contains("Behaviour policy in WIS/WDR: the propensities logged"),
        "{text}"
    );
    assert!(text.contains("Behaviour policy's own value"), "{text}");
}
