//! Bring-your-own data through the real binary: a cohort-style CSV export (other column names,
//! metadata columns, a `bloc` from 1, a done flag, logged propensities) and the same data as
//! `.npz` arrays are read with a column mapping (and the same table as Parquet gives the same
//! dataset); the export is uploaded to an `opesel server`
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

/// One column of a Parquet file written by the test, nulls as `None`.
enum Col {
    I32(Vec<Option<i32>>),
    I64(Vec<Option<i64>>),
    F32(Vec<Option<f32>>),
    F64(Vec<Option<f64>>),
    Bool(Vec<Option<bool>>),
    Str(Vec<Option<String>>),
}

/// Writes `columns` (all OPTIONAL) as a Parquet file of two row groups with the `parquet`
/// crate's own writer, then checks every column chunk carries `compression`.
fn write_parquet(path: &Path, compression: parquet::basic::Compression, columns: &[(&str, Col)]) {
    use parquet::data_type::{
        BoolType, ByteArray, ByteArrayType, DoubleType, FloatType, Int32Type, Int64Type,
    };
    use parquet::file::properties::WriterProperties;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::file::writer::SerializedFileWriter;
    use std::sync::Arc;

    fn split<T: Clone>(v: &[Option<T>]) -> (Vec<T>, Vec<i16>) {
        let values = v.iter().flatten().cloned().collect();
        let defs = v.iter().map(|x| i16::from(x.is_some())).collect();
        (values, defs)
    }
    let fields: Vec<String> = columns
        .iter()
        .map(|(name, col)| {
            let ty = match col {
                Col::I32(_) => "INT32",
                Col::I64(_) => "INT64",
                Col::F32(_) => "FLOAT",
                Col::F64(_) => "DOUBLE",
                Col::Bool(_) => "BOOLEAN",
                Col::Str(_) => "BYTE_ARRAY",
            };
            let utf8 = if matches!(col, Col::Str(_)) {
                " (UTF8)"
            } else {
                ""
            };
            format!("OPTIONAL {ty} {name}{utf8};")
        })
        .collect();
    let schema = parquet::schema::parser::parse_message_type(&format!(
        "message export {{ {} }}",
        fields.join(" ")
    ))
    .unwrap();
    let props = WriterProperties::builder()
        .set_compression(compression)
        .build();
    let file = std::fs::File::create(path).unwrap();
    let mut writer = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(props)).unwrap();
    let n = match &columns[0].1 {
        Col::I64(v) => v.len(),
        _ => panic!("the first column is the INT64 episode id"),
    };
    for range in [0..n / 2, n / 2..n] {
        let mut group = writer.next_row_group().unwrap();
        for (_, col) in columns {
            let mut w = group.next_column().unwrap().unwrap();
            match col {
                Col::I32(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    w.typed::<Int32Type>()
                        .write_batch(&values, Some(&defs), None)
                }
                Col::I64(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    w.typed::<Int64Type>()
                        .write_batch(&values, Some(&defs), None)
                }
                Col::F32(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    w.typed::<FloatType>()
                        .write_batch(&values, Some(&defs), None)
                }
                Col::F64(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    w.typed::<DoubleType>()
                        .write_batch(&values, Some(&defs), None)
                }
                Col::Bool(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    w.typed::<BoolType>()
                        .write_batch(&values, Some(&defs), None)
                }
                Col::Str(v) => {
                    let (values, defs) = split(&v[range.clone()]);
                    let values: Vec<ByteArray> =
                        values.iter().map(|s| ByteArray::from(s.as_str())).collect();
                    w.typed::<ByteArrayType>()
                        .write_batch(&values, Some(&defs), None)
                }
            }
            .unwrap();
            w.close().unwrap();
        }
        group.close().unwrap();
    }
    writer.close().unwrap();

    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    assert_eq!(reader.num_row_groups(), 2);
    for g in reader.metadata().row_groups() {
        for c in g.columns() {
            assert_eq!(c.compression(), compression);
        }
    }
}

/// The export's CSV rows as typed Parquet columns: ids and steps as integers, `SysBP` as
/// float32, the death flag as booleans (or, with `died_as_int`, int32), plus a free-text
/// metadata column with commas and quotes that the mapping ignores.
fn export_columns(rows: &[String], died_as_int: bool) -> Vec<(&'static str, Col)> {
    let cells: Vec<Vec<&str>> = rows[1..].iter().map(|r| r.split(',').collect()).collect();
    let i64s = |k: usize| Col::I64(cells.iter().map(|c| Some(c[k].parse().unwrap())).collect());
    let i32s = |k: usize| Col::I32(cells.iter().map(|c| Some(c[k].parse().unwrap())).collect());
    let f64s = |k: usize| Col::F64(cells.iter().map(|c| Some(c[k].parse().unwrap())).collect());
    let died = if died_as_int {
        i32s(9)
    } else {
        Col::Bool(cells.iter().map(|c| Some(c[9] == "1")).collect())
    };
    vec![
        ("icustay_id", i64s(0)),
        ("bloc", i32s(1)),
        ("charttime", i64s(2)),
        ("HR", f64s(3)),
        (
            "SysBP",
            Col::F32(cells.iter().map(|c| Some(c[4].parse().unwrap())).collect()),
        ),
        ("gender", i32s(5)),
        ("act", i64s(6)),
        ("reward", f64s(7)),
        ("prob", f64s(8)),
        ("died", died),
        (
            "note",
            Col::Str(
                (0..cells.len())
                    .map(|i| (i % 3 != 0).then(|| format!("ward {i}, \"bed\" 2")))
                    .collect(),
            ),
        ),
    ]
}

#[test]
fn a_parquet_export_gives_the_same_dataset_as_its_csv() {
    use parquet::basic::Compression;

    let dir = tempfile::tempdir().unwrap();
    let mut rows = Vec::new();
    export(&mut rows);
    let csv = dir.path().join("cohort.csv");
    std::fs::write(&csv, rows.join("\n") + "\n").unwrap();

    // Snappy (what pandas writes by default) with a boolean done flag, and uncompressed with
    // an integer one.
    let snappy = dir.path().join("cohort.parquet");
    write_parquet(&snappy, Compression::SNAPPY, &export_columns(&rows, false));
    let plain = dir.path().join("cohort-plain.parquet");
    write_parquet(
        &plain,
        Compression::UNCOMPRESSED,
        &export_columns(&rows, true),
    );
    // The end told in words on last rows (null elsewhere), as `terminated`/`truncated`.
    let worded = dir.path().join("cohort-worded.parquet");
    let mut columns = export_columns(&rows, false);
    let Some((_, Col::Bool(died))) = columns.iter().find(|(n, _)| *n == "died") else {
        unreachable!()
    };
    let ids: Vec<&str> = rows[1..]
        .iter()
        .map(|r| r.split(',').next().unwrap())
        .collect();
    let outcome: Vec<Option<String>> = (0..ids.len())
        .map(|i| {
            let last = ids.get(i + 1) != Some(&ids[i]);
            last.then(|| match died[i] {
                Some(true) => "terminated".to_owned(),
                _ => "truncated".to_owned(),
            })
        })
        .collect();
    columns.retain(|(n, _)| *n != "died");
    columns.push(("outcome", Col::Str(outcome)));
    write_parquet(&worded, Compression::SNAPPY, &columns);

    let (_server, url) = start_server_in(dir.path(), TOKEN);
    let upload = |path: &Path, end_col: &str| {
        let mut args = vec!["dataset", "upload", path.to_str().unwrap()];
        args.extend(MAPPING);
        let k = args.iter().position(|a| *a == "--end-col").unwrap();
        args[k + 1] = end_col;
        stdout_of(&cli(&url, &args))
    };
    let from_csv = upload(&csv, "died");
    assert_eq!(from_csv.len(), 64, "{from_csv}");
    assert_eq!(upload(&snappy, "died"), from_csv, "snappy Parquet vs CSV");
    assert_eq!(
        upload(&plain, "died"),
        from_csv,
        "uncompressed Parquet vs CSV"
    );
    assert_eq!(
        upload(&worded, "outcome"),
        from_csv,
        "worded end column vs CSV"
    );

    // The summary agrees too: names kept, propensities counted, episodes ended as flagged.
    let out = Command::new(bin())
        .args(["dataset", "check", snappy.to_str().unwrap(), "--json"])
        .args(MAPPING)
        .output()
        .unwrap();
    let summary: serde_json::Value = serde_json::from_str(&stdout_of(&out)).unwrap();
    assert_eq!(summary["episodes"], 120);
    assert_eq!(summary["feature_names"], serde_json::json!(["HR", "SysBP"]));
    assert_eq!(summary["logged_propensities"], rows.len() - 1);
    let died_count = rows[1..].iter().filter(|r| r.ends_with(",1")).count();
    assert!(died_count > 0);
    assert_eq!(summary["terminated"], died_count);
}

#[test]
fn a_parquet_export_with_a_null_or_an_unknown_column_is_refused_by_name() {
    use parquet::basic::Compression;

    let dir = tempfile::tempdir().unwrap();
    let mut rows = Vec::new();
    export(&mut rows);
    let check = |path: &Path, extra: &[&str]| {
        let out = Command::new(bin())
            .args(["dataset", "check", path.to_str().unwrap()])
            .args(MAPPING)
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{out:?}");
        assert!(out.stdout.is_empty());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };

    // A null SysBP on data row 7 (counted from 1).
    let mut columns = export_columns(&rows, false);
    if let Some((_, Col::F32(sbp))) = columns.iter_mut().find(|(n, _)| *n == "SysBP") {
        sbp[6] = None;
    }
    let nulls = dir.path().join("nulls.parquet");
    write_parquet(&nulls, Compression::SNAPPY, &columns);
    let err = check(&nulls, &[]);
    assert!(err.contains("row 7, column SysBP: missing value"), "{err}");

    // A null in a column the mapping ignores is harmless (`note` has nulls on every third
    // row); a null episode id is not.
    let mut columns = export_columns(&rows, false);
    if let Some((_, Col::I64(ids))) = columns.iter_mut().find(|(n, _)| *n == "icustay_id") {
        ids[99] = None;
    }
    let null_id = dir.path().join("null-id.parquet");
    write_parquet(&null_id, Compression::UNCOMPRESSED, &columns);
    let err = check(&null_id, &[]);
    assert!(
        err.contains("row 100, column icustay_id: missing value"),
        "{err}"
    );

    // A mapped column the file does not have is named.
    let fine = dir.path().join("fine.parquet");
    write_parquet(&fine, Compression::SNAPPY, &export_columns(&rows, false));
    let err = check(&fine, &["--feature-cols", "HR,Weight"]);
    assert!(
        err.contains("column Weight: missing feature column"),
        "{err}"
    );
    let err = check(&fine, &["--reward-col", "outcome_reward"]);
    assert!(err.contains("outcome_reward"), "{err}");

    // Not Parquet at all: a clear error, no panic.
    let junk = dir.path().join("junk.parquet");
    std::fs::write(&junk, b"icustay_id,bloc\n1,2\n").unwrap();
    let err = check(&junk, &[]);
    assert!(err.contains("not a readable Parquet file"), "{err}");
}
