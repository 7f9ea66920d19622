//! A full disk is the coordinator's condition, not the client's fault: 503 with Retry-After,
//! /readyz not ready while writes fail, and writes succeed again once space is freed. The
//! disk is made "full" by the database's size limit (`max_db_bytes`, SQLite's
//! `max_page_count`), which fails writes with the same SQLITE_FULL a full file system gives.

use reqwest::StatusCode;

use opesel_server::coordinator::sha256_hex;
use opesel_server::Config;

use crate::helpers::*;

async fn put(app: &TestApp, bytes: Vec<u8>) -> (StatusCode, Option<String>, serde_json::Value) {
    let h = sha256_hex(&bytes);
    let resp = app
        .client
        .put(app.url(&format!("/v1/artifacts/{h}")))
        .bearer_auth(TOKEN)
        .body(bytes)
        .send()
        .await
        .unwrap();
    let status = resp.status();
    let retry = resp
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_owned());
    (status, retry, resp.json().await.unwrap_or_default())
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
async fn a_full_disk_is_503_with_retry_after_and_not_ready_until_space_frees() {
    let app = TestApp::spawn_with(Config {
        max_db_bytes: Some(1 << 20),
        ..test_config()
    })
    .await;
    assert_eq!(readyz(&app).await, StatusCode::OK);
    let mut stored = 0;
    let full = loop {
        let blob: Vec<u8> = (0..64 << 10).map(|i| (i * 7 + stored * 13) as u8).collect();
        let (s, retry, v) = put(&app, blob).await;
        if s.is_success() {
            stored += 1;
            assert!(
                stored < 64,
                "a 1 MiB database took {stored} blobs of 64 KiB"
            );
            continue;
        }
        break (s, retry, v);
    };
    let (s, retry, v) = full;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE, "{v}");
    assert_eq!(retry.as_deref(), Some("30"));
    assert_eq!(v["error"]["code"], "unavailable");
    assert!(stored >= 4, "only {stored} blobs before full");
    assert_eq!(readyz(&app).await, StatusCode::SERVICE_UNAVAILABLE);

    // Space frees (an operator deletes what nobody needs): the next write succeeds and the
    // coordinator is ready again.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", app.db.display()))
        .await
        .unwrap();
    sqlx::query("DELETE FROM artifacts WHERE sha256 NOT IN (SELECT id FROM datasets)")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let (s, _, v) = put(&app, vec![1u8; 16 << 10]).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(readyz(&app).await, StatusCode::OK);
}
