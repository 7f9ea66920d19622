//! Artifacts above the inline threshold are content-addressed files beside the database:
//! they round-trip byte-identical and survive a restart, a damaged file never comes back as
//! a complete body (it is counted and readiness reports it), an upload over the limit is a
//! JSON 413 naming the limit and leaves no file, and a dataset stored as a file keeps the id
//! and summary it had in the database.

use reqwest::StatusCode;
use serde_json::Value;

use opesel_server::coordinator::{default_artifact_dir, sha256_hex};
use opesel_server::Config;

use crate::helpers::*;

/// Files are used above 4 KiB here, so small test artifacts are files.
fn files_config() -> Config {
    Config {
        inline_artifact_bytes: 4096,
        ..test_config()
    }
}

/// Bytes that do not repeat (a flipped byte anywhere changes the hash).
fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

/// The names in the artifact directory (hashes and temporary files).
fn files(app: &TestApp) -> Vec<String> {
    let dir = default_artifact_dir(&app.db);
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("no artifact directory {}: {e}", dir.display()))
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

async fn download(app: &TestApp, hash: &str) -> (StatusCode, Result<Vec<u8>, reqwest::Error>) {
    let resp = app
        .client
        .get(app.url(&format!("/v1/artifacts/{hash}")))
        .bearer_auth(TOKEN)
        .send()
        .await
        .expect("the request is answered");
    let status = resp.status();
    (status, resp.bytes().await.map(|b| b.to_vec()))
}

async fn upload(app: &TestApp, hash: &str, body: reqwest::Body) -> (StatusCode, Value) {
    let resp = app
        .client
        .put(app.url(&format!("/v1/artifacts/{hash}")))
        .bearer_auth(TOKEN)
        .body(body)
        .send()
        .await
        .expect("the upload is answered");
    let status = resp.status();
    (status, resp.json().await.unwrap_or(Value::Null))
}

/// `PUT /v1/artifacts/{hash}` with a chunked body (no Content-Length), over a plain socket.
async fn put_chunked(app: &TestApp, hash: &str, bytes: &[u8]) -> (StatusCode, Value) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = app.base.trim_start_matches("http://").to_owned();
    let mut conn = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let head = format!(
        "PUT /v1/artifacts/{hash} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {TOKEN}\r\n\
         Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
    );
    conn.write_all(head.as_bytes()).await.unwrap();
    for chunk in bytes.chunks(64 << 10) {
        let mut framed = format!("{:x}\r\n", chunk.len()).into_bytes();
        framed.extend_from_slice(chunk);
        framed.extend_from_slice(b"\r\n");
        if conn.write_all(&framed).await.is_err() {
            break; // refused and closed: the answer is already there
        }
    }
    let _ = conn.write_all(b"0\r\n\r\n").await;
    let mut answer = Vec::new();
    let _ = conn.read_to_end(&mut answer).await;
    let text = String::from_utf8_lossy(&answer);
    let status: u16 = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {text:?}"));
    let body = text.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    (
        StatusCode::from_u16(status).unwrap(),
        serde_json::from_str(body).unwrap_or(Value::Null),
    )
}

async fn readyz(app: &TestApp) -> StatusCode {
    app.client
        .get(app.url("/readyz"))
        .send()
        .await
        .unwrap()
        .status()
}

#[tokio::test]
async fn a_file_backed_artifact_round_trips_and_survives_a_restart() {
    let app = TestApp::spawn_with(files_config()).await;
    let bytes = noise(3 << 20, 1);
    let h = app.put_artifact(&bytes).await;
    // A file named by its hash, holding exactly the bytes; the row holds none of them.
    assert_eq!(files(&app), [h.to_string()]);
    let on_disk = std::fs::read(default_artifact_dir(&app.db).join(h.as_str())).unwrap();
    assert!(on_disk == bytes, "the file holds other bytes");
    let (s, got) = download(&app, h.as_str()).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        got.unwrap() == bytes,
        "the download differs from the upload"
    );
    // Uploading it again is idempotent.
    let (s, v) = upload(&app, h.as_str(), bytes.clone().into()).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["bytes"], bytes.len() as u64);
    // Small artifacts stay in the database.
    let small = app.put_artifact(b"a small model").await;
    assert_eq!(files(&app), [h.to_string()]);

    let app = app.crash_and_restart(1_000, 0).await;
    let (s, got) = download(&app, h.as_str()).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        got.unwrap() == bytes,
        "the download after a restart differs"
    );
    let (_, got) = download(&app, small.as_str()).await;
    assert_eq!(got.unwrap(), b"a small model");
    assert_eq!(readyz(&app).await, StatusCode::OK);
}

#[tokio::test]
async fn a_flipped_byte_fails_the_download_is_counted_and_reported_until_repaired() {
    let app = TestApp::spawn_with(files_config()).await;
    let bytes = noise(2 << 20, 2);
    let h = app.put_artifact(&bytes).await;
    let path = default_artifact_dir(&app.db).join(h.as_str());
    let mut damaged = std::fs::read(&path).unwrap();
    damaged[1 << 20] ^= 0x01;
    std::fs::write(&path, &damaged).unwrap();
    assert_eq!(app.metric("opesel_artifact_files_damaged_total").await, 0.0);

    // The answer may start (the file is streamed), but it never ends as a complete body.
    let (s, got) = download(&app, h.as_str()).await;
    match got {
        Ok(body) => panic!(
            "a damaged file was served as a complete body ({s}, {} bytes, intact: {})",
            body.len(),
            body == bytes
        ),
        Err(e) => assert!(s == StatusCode::OK || s.is_server_error(), "{s}: {e}"),
    }
    assert_eq!(app.metric("opesel_artifact_files_damaged_total").await, 1.0);
    assert_eq!(readyz(&app).await, StatusCode::SERVICE_UNAVAILABLE);

    // Uploading the artifact again replaces the file: served intact, ready again.
    let (s, v) = upload(&app, h.as_str(), bytes.clone().into()).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let (s, got) = download(&app, h.as_str()).await;
    assert_eq!(s, StatusCode::OK);
    assert!(got.unwrap() == bytes);
    assert_eq!(readyz(&app).await, StatusCode::OK);

    // A dataset the coordinator reads itself (its statistics) is verified whole.
    let dataset = opesel_testkit::fixtures::simulated_dataset(200, 5);
    let (s, v) = app
        .send(
            reqwest::Method::POST,
            "/v1/datasets",
            Some(dataset.bytes.clone()),
        )
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let id = dataset.info.id.to_string();
    let path = default_artifact_dir(&app.db).join(&id);
    let mut damaged = std::fs::read(&path).unwrap();
    let last = damaged.len() - 2;
    damaged[last] = if damaged[last] == b'0' { b'1' } else { b'0' };
    std::fs::write(&path, &damaged).unwrap();
    let (s, _) = app.get(&format!("/v1/datasets/{id}/stats")).await;
    assert!(s.is_server_error(), "statistics of a damaged dataset: {s}");
    assert_eq!(app.metric("opesel_artifact_files_damaged_total").await, 2.0);
    assert_eq!(readyz(&app).await, StatusCode::SERVICE_UNAVAILABLE);
}

#[tokio::test]
async fn an_upload_over_the_limit_is_a_json_413_naming_it_and_leaves_no_file() {
    let app = TestApp::spawn_with(Config {
        max_upload_bytes: 2 << 20,
        ..files_config()
    })
    .await;
    let fits = noise(1 << 20, 3);
    let kept = app.put_artifact(&fits).await;
    assert_eq!(files(&app), [kept.to_string()]);

    let over = noise((2 << 20) + 100_000, 4);
    let h = sha256_hex(&over);
    // Declared by its Content-Length, and sent in chunks without one (refused as the bytes
    // arrive).
    for how in ["with a length", "chunked"] {
        let (s, v) = if how == "chunked" {
            put_chunked(&app, h.as_str(), &over).await
        } else {
            upload(&app, h.as_str(), over.clone().into()).await
        };
        assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE, "{how}: {v}");
        assert_eq!(v["error"]["code"], "payload_too_large", "{how}: {v}");
        assert_eq!(v["error"]["field"], "body", "{how}: {v}");
        let message = v["error"]["message"].as_str().unwrap_or_default();
        assert!(message.contains("limit of 2097152 bytes"), "{how}: {v}");
        // No temporary file, no file, no row.
        assert_eq!(files(&app), [kept.to_string()], "{how}");
        let (s, _) = download(&app, h.as_str()).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{how}");
    }
    // A dataset over the limit: the same 413, and its scratch file is gone.
    let (s, v) = app
        .send(reqwest::Method::POST, "/v1/datasets", Some(over.clone()))
        .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .contains("limit of 2097152 bytes"),
        "{v}"
    );
    assert_eq!(files(&app), [kept.to_string()]);
    // A body that does not match its hash leaves nothing either.
    let (s, v) = upload(&app, sha256_hex(b"other").as_str(), fits.clone().into()).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert_eq!(v["error"]["code"], "hash_mismatch");
    assert_eq!(files(&app), [kept.to_string()]);
}

#[tokio::test]
async fn a_dataset_stored_as_a_file_keeps_its_id_and_summary() {
    let app = TestApp::spawn_with(files_config()).await;
    let dataset = opesel_testkit::fixtures::simulated_dataset(300, 9);
    assert!(dataset.bytes.len() > 4096);
    // Sent pretty-printed: the canonical form is what is stored and named.
    let value: Value = serde_json::from_slice(&dataset.bytes).unwrap();
    let pretty = serde_json::to_vec_pretty(&value).unwrap();
    let (s, v) = app
        .send(reqwest::Method::POST, "/v1/datasets", Some(pretty))
        .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    let info = &dataset.info;
    assert_eq!(v["id"], info.id.to_string());
    assert_eq!(v["episodes"], info.episodes);
    assert_eq!(v["steps"], info.steps);
    assert_eq!(v["feature_dim"], info.feature_dim);
    assert_eq!(v["n_actions"], info.n_actions);
    assert_eq!(v["bytes"], info.bytes);
    assert_eq!(v["bytes"], dataset.bytes.len() as u64);
    assert_eq!(files(&app), [info.id.to_string()]);
    let (s, got) = download(&app, info.id.as_str()).await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        got.unwrap() == dataset.bytes,
        "the stored form is not canonical"
    );
    // The coordinator reads it back for its statistics.
    let (s, stats) = app.get(&format!("/v1/datasets/{}/stats", info.id)).await;
    assert_eq!(s, StatusCode::OK, "{stats}");
    // The same dataset again: the same id, not created twice.
    let (s, again) = app
        .send(
            reqwest::Method::POST,
            "/v1/datasets",
            Some(dataset.bytes.clone()),
        )
        .await;
    assert_eq!(s, StatusCode::OK, "{again}");
    assert_eq!(again["id"], v["id"]);
    // A bad one is refused as before, naming the field, and leaves no file.
    let bad = String::from_utf8(dataset.bytes.clone()).unwrap().replacen(
        "\"action\":",
        "\"action\":-",
        1,
    );
    let (s, v) = app
        .send(
            reqwest::Method::POST,
            "/v1/datasets",
            Some(bad.into_bytes()),
        )
        .await;
    assert_eq!(s.as_u16() / 100, 4, "{v}");
    assert!(v["error"]["field"].is_string(), "{v}");
    assert_eq!(files(&app), [info.id.to_string()]);
}
