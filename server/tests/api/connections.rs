//! Partial requests cannot hold connections: a request head must arrive within the
//! header-read timeout, and at the connection limit new connections wait instead of running
//! the process out of file descriptors.

use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use opesel_server::Config;

use crate::helpers::*;

/// Opens a connection and sends half a request head.
async fn partial(app: &TestApp) -> TcpStream {
    let addr = app.base.trim_start_matches("http://").to_owned();
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    s
}

#[tokio::test]
async fn a_partial_request_is_closed_after_the_header_read_timeout() {
    let app = TestApp::spawn_with(Config {
        header_read_timeout_ms: 300,
        ..test_config()
    })
    .await;
    let mut s = partial(&app).await;
    let started = Instant::now();
    let mut buf = [0u8; 1024];
    // The server closes the connection (EOF or reset); it never answers the half request.
    let read = tokio::time::timeout(Duration::from_secs(5), s.read(&mut buf))
        .await
        .expect("the connection was held open");
    let held = started.elapsed();
    assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
    assert!(held >= Duration::from_millis(250), "closed after {held:?}");
}

#[tokio::test]
async fn at_the_connection_limit_new_connections_wait_for_a_free_slot() {
    let app = TestApp::spawn_with(Config {
        header_read_timeout_ms: 800,
        max_connections: 2,
        ..test_config()
    })
    .await;
    let _a = partial(&app).await;
    let _b = partial(&app).await;
    // Both slots are held by partial requests: a real request waits until the header-read
    // timeout closes one of them, and then it is served.
    let started = Instant::now();
    let r = reqwest::Client::new()
        .get(app.url("/healthz"))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let waited = started.elapsed();
    assert!(
        waited >= Duration::from_millis(500),
        "served after {waited:?}"
    );
}
