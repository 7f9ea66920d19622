//! The client commands' failure paths, with the built binary: every failure is one line on
//! stderr and a non-zero exit (2 for usage errors). The 401 and 4xx cases are answered by a
//! one-shot HTTP responder on loopback, so the client's real HTTP handling is what is tested.

use std::io::{Read, Write};
use std::net::TcpListener;
use std::process::{Command, Output};
use std::thread;
use std::time::Duration;

fn opesel(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_opesel"))
        .args(args)
        .env_remove("OPESEL_TOKEN")
        .env_remove("OPESEL_COORDINATOR")
        .output()
        .expect("the opesel binary runs")
}

fn one_line_error(out: &Output, code: i32) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(code), "stderr: {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line expected: {err:?}"
    );
    assert!(err.starts_with("error: "), "{err}");
    err
}

/// A port with nothing listening: bind, read the port, drop the listener.
fn closed_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Answers exactly one HTTP request with `status` and a JSON `body`; returns its base URL.
fn respond_once(status: &'static str, body: &'static str) -> (String, thread::JoinHandle<String>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", l.local_addr().unwrap());
    let h = thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut req = Vec::new();
        let mut buf = [0u8; 4096];
        // Read the head and as much body as Content-Length says.
        loop {
            let n = s.read(&mut buf).unwrap_or(0);
            if n == 0 {
                break;
            }
            req.extend_from_slice(&buf[..n]);
            let text = String::from_utf8_lossy(&req).into_owned();
            if let Some(head_end) = text.find("\r\n\r\n") {
                let len = text[..head_end]
                    .lines()
                    .find_map(|l| {
                        let (k, v) = l.split_once(':')?;
                        k.eq_ignore_ascii_case("content-length")
                            .then(|| v.trim().parse::<usize>().ok())?
                    })
                    .unwrap_or(0);
                if req.len() >= head_end + 4 + len {
                    break;
                }
            }
        }
        let resp = format!(
            "HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\
             connection: close\r\n\r\n{body}",
            body.len()
        );
        s.write_all(resp.as_bytes()).unwrap();
        String::from_utf8_lossy(&req).into_owned()
    });
    (url, h)
}

const ID: &str = "6f0e1b1c-8f52-4a57-9c55-1a2b3c4d5e6f";

#[test]
fn unreachable_coordinator_is_one_line() {
    let url = format!("http://127.0.0.1:{}", closed_port());
    let out = opesel(&["study", "--coordinator", &url, "--token", "t", "watch", ID]);
    let err = one_line_error(&out, 1);
    assert!(err.contains("cannot reach the coordinator at"), "{err}");
    assert!(err.contains(&url), "{err}");
}

#[test]
fn missing_token_bad_id_and_bad_url_are_usage_errors() {
    let err = one_line_error(&opesel(&["study", "list"]), 2);
    assert!(err.contains("--token"), "{err}");
    let err = one_line_error(&opesel(&["study", "--token", "t", "report", "nope"]), 2);
    assert!(err.contains("not a study id"), "{err}");
    let err = one_line_error(
        &opesel(&["study", "--token", "t", "--coordinator", "ftp:/x", "list"]),
        2,
    );
    assert!(err.contains("not a URL"), "{err}");
    // Neither a file nor a preset: clap's own usage error.
    let out = opesel(&["study", "--token", "t", "submit"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn rejected_token_is_one_line() {
    let (url, h) = respond_once(
        "401 Unauthorized",
        r#"{"error":{"code":"unauthorized","message":"bad token"}}"#,
    );
    let out = opesel(&["study", "--coordinator", &url, "--token", "wrong", "list"]);
    let err = one_line_error(&out, 1);
    assert!(err.contains("rejected the token"), "{err}");
    let req = h.join().unwrap();
    assert!(req.starts_with("GET /v1/studies "), "{req}");
    assert!(
        req.to_ascii_lowercase()
            .contains("authorization: bearer wrong"),
        "{req}"
    );
}

#[test]
fn coordinator_error_body_is_shown_with_its_field() {
    let (url, h) = respond_once(
        "422 Unprocessable Entity",
        r#"{"error":{"code":"invalid_input","message":"alpha must be in 1..=K","field":"selection.alpha"}}"#,
    );
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.json");
    let h64 = "a".repeat(64);
    std::fs::write(
        &spec,
        format!(
            r#"{{"training_dataset":"{h64}","validation_dataset":"{h64}",
            "candidates":{{"type":"fqi_grid","iterations":3,"snapshots":[1,2,3]}},
            "selection":{{"stage1":"wis","stage2":"fqe","alpha":9}},"approximator":"tabular"}}"#
        ),
    )
    .unwrap();
    let out = opesel(&[
        "study",
        "submit",
        spec.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    let err = one_line_error(&out, 1);
    assert!(
        err.contains("422 invalid_input: alpha must be in 1..=K (field selection.alpha)"),
        "{err}"
    );
    let req = h.join().unwrap();
    assert!(req.starts_with("POST /v1/studies "), "{req}");
    assert!(
        req.contains(r#""alpha":9"#),
        "the spec is sent as given: {req}"
    );
}

#[test]
fn invalid_files_fail_before_any_request() {
    // Nothing listens: a request would be "cannot reach", so these errors prove no request.
    let url = format!("http://127.0.0.1:{}", closed_port());
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, r#"{"training_dataset":"xyz"}"#).unwrap();
    let out = opesel(&[
        "study",
        "submit",
        spec.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    let err = one_line_error(&out, 1);
    assert!(err.contains("not a study spec"), "{err}");

    let data = dir.path().join("bad.json");
    std::fs::write(&data, r#"{"schema_version":1,"feature_dim":0}"#).unwrap();
    let out = opesel(&[
        "dataset",
        "upload",
        data.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    let err = one_line_error(&out, 1);
    assert!(err.contains("bad.json"), "{err}");

    let csv = dir.path().join("d.csv");
    std::fs::write(&csv, "episode,step,action,reward,f0\n1,0,0,0,0\n").unwrap();
    let out = opesel(&[
        "dataset",
        "upload",
        csv.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    let err = one_line_error(&out, 2);
    assert!(err.contains("--n-actions and --gamma"), "{err}");

    let out = opesel(&[
        "dataset",
        "simulate",
        "--episodes",
        "5",
        "--seed",
        "1",
        "--behavior",
        "constant:9",
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    assert_eq!(out.status.code(), Some(2), "clap rejects the behaviour");
}

#[test]
fn dataset_upload_sends_the_canonical_json() {
    let (url, h) = respond_once(
        "201 Created",
        r#"{"id":"1111111111111111111111111111111111111111111111111111111111111111",
            "episodes":1,"steps":2,"feature_dim":1,"n_actions":2,"n_states":null,"gamma":0.9,
            "bytes":10,"origin":{"type":"uploaded"},"created_at":0,"created":true}"#,
    );
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("d.csv");
    std::fs::write(
        &csv,
        "episode,step,action,reward,f0\n1,0,1,0,0.5\n1,1,,1,1\n",
    )
    .unwrap();
    let out = opesel(&[
        "dataset",
        "upload",
        csv.to_str().unwrap(),
        "--n-actions",
        "2",
        "--gamma",
        "0.9",
        "--coordinator",
        &url,
        "--token",
        "t",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "1".repeat(64));
    let req = h.join().unwrap();
    assert!(req.starts_with("POST /v1/datasets "), "{req}");
    let body = &req[req.find("\r\n\r\n").unwrap() + 4..];
    let v: serde_json::Value = serde_json::from_str(body).expect("JSON body");
    assert_eq!(v["schema_version"], 1);
    assert_eq!(v["n_actions"], 2);
    assert_eq!(v["episodes"].as_array().map(Vec::len), Some(1));
}
