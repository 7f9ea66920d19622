//! Artifact files on the real `opesel server`: a large upload and its download stream
//! through the coordinator in bounded memory (its peak RSS grows far less than the body),
//! and a full artifact disk is a 503 with Retry-After that stores nothing and leaves no
//! temporary file, with writes succeeding again once space frees.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};

use sha2::{Digest, Sha256};

use opesel_testkit::measure::status_kb;
use opesel_testkit::processes::{bin, start_server_at, Proc};

const TOKEN: &str = "files-token";

/// Block `i` of a deterministic, non-repeating body.
fn block(i: u64, len: usize) -> Vec<u8> {
    let mut x = (i + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

const BLOCK: usize = 1 << 20;

fn hash_of(total: usize) -> String {
    let mut h = Sha256::new();
    let mut left = total;
    for i in 0.. {
        if left == 0 {
            break;
        }
        let n = left.min(BLOCK);
        h.update(block(i, n));
        left -= n;
    }
    hex(&h.finalize())
}

fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

fn addr(url: &str) -> String {
    url.trim_start_matches("http://")
        .trim_end_matches('/')
        .to_owned()
}

/// Reads an HTTP/1.1 response head: the status and the headers (lowercase names).
fn read_head(r: &mut impl BufRead) -> (u16, Vec<(String, String)>) {
    let mut line = String::new();
    r.read_line(&mut line).expect("a status line");
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {line:?}"));
    let mut headers = Vec::new();
    loop {
        let mut h = String::new();
        r.read_line(&mut h).expect("a header line");
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_owned()));
        }
    }
    (status, headers)
}

/// PUTs `total` bytes of the generated body under `hash`, written block by block (the test
/// holds one block at a time); returns the status, the Retry-After header and the body.
fn put_generated(url: &str, hash: &str, total: usize) -> (u16, Option<String>, String) {
    let mut conn = TcpStream::connect(addr(url)).expect("connect");
    write!(
        conn,
        "PUT /v1/artifacts/{hash} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {TOKEN}\r\n\
         Content-Length: {total}\r\nConnection: close\r\n\r\n",
        addr(url)
    )
    .unwrap();
    let mut left = total;
    for i in 0.. {
        if left == 0 {
            break;
        }
        let n = left.min(BLOCK);
        if conn.write_all(&block(i, n)).is_err() {
            break; // refused early: the answer is waiting
        }
        left -= n;
    }
    let mut r = BufReader::new(conn);
    let (status, headers) = read_head(&mut r);
    let mut body = String::new();
    let _ = r.read_to_string(&mut body);
    let retry = headers
        .iter()
        .find(|(k, _)| k == "retry-after")
        .map(|(_, v)| v.clone());
    (status, retry, body)
}

/// GETs an artifact, hashing it as it arrives (nothing kept); returns the status, the
/// number of bytes and their hash.
fn get_hashed(url: &str, hash: &str) -> (u16, u64, String) {
    let mut conn = TcpStream::connect(addr(url)).expect("connect");
    write!(
        conn,
        "GET /v1/artifacts/{hash} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {TOKEN}\r\n\
         Connection: close\r\n\r\n",
        addr(url)
    )
    .unwrap();
    let mut r = BufReader::with_capacity(BLOCK, conn);
    let (status, _) = read_head(&mut r);
    let mut h = Sha256::new();
    let mut n = 0u64;
    let mut buf = vec![0u8; 256 << 10];
    loop {
        match r.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(k) => {
                h.update(&buf[..k]);
                n += k as u64;
            }
        }
    }
    (status, n, hex(&h.finalize()))
}

fn peak_kb(server: &Proc) -> f64 {
    status_kb(server.0.id(), "VmHWM").expect("the server's peak RSS")
}

#[test]
fn a_large_upload_and_its_download_stream_through_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("files.db");
    let (server, url) = start_server_at(
        db.to_str().unwrap(),
        "127.0.0.1:0",
        TOKEN,
        &["--max-upload-mib", "512"],
        &dir.path().join("server.log"),
    );
    // A small round trip first, so the baseline includes a served request.
    let small = 10_000;
    let small_hash = hash_of(small);
    assert_eq!(put_generated(&url, &small_hash, small).0, 201);
    let before = peak_kb(&server);

    let total = 200_000_000;
    let hash = hash_of(total);
    let (status, _, body) = put_generated(&url, &hash, total);
    assert_eq!(status, 201, "{body}");
    let after_upload = peak_kb(&server);
    let (status, n, got) = get_hashed(&url, &hash);
    assert_eq!((status, n), (200, total as u64));
    assert_eq!(got, hash, "the download differs from the upload");
    let after_download = peak_kb(&server);
    let file = db.with_extension("db.artifacts").join(&hash);
    assert_eq!(
        std::fs::metadata(&file).expect("the artifact's file").len(),
        total as u64
    );

    let mib = |kb: f64| kb / 1024.0;
    println!(
        "peak RSS of the coordinator: {:.1} MiB before, {:.1} MiB after a {} MB upload, {:.1} \
         MiB after its download",
        mib(before),
        mib(after_upload),
        total / 1_000_000,
        mib(after_download)
    );
    // The body is 190.7 MiB: a coordinator that held it would grow by at least that much.
    assert!(
        mib(after_upload - before) < 48.0,
        "the upload grew the peak RSS by {:.1} MiB",
        mib(after_upload - before)
    );
    assert!(
        mib(after_download - before) < 48.0,
        "the download grew the peak RSS by {:.1} MiB",
        mib(after_download - before)
    );
}

/// Whether this machine lets an unprivileged process mount a small tmpfs in its own user
/// and mount namespaces (the full disk below).
fn can_mount_tmpfs() -> bool {
    Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// `opesel server` whose artifact directory `art` is a 4 MiB tmpfs of its own.
fn server_on_small_disk(db: &Path, art: &Path, log: &Path) -> (Proc, String) {
    let mut child = Command::new("unshare")
        .args(["-rm", "sh", "-c"])
        .arg("mount -t tmpfs -o size=4m tmpfs \"$1\" && shift && exec \"$@\"")
        .arg("sh")
        .arg(art)
        .arg(bin())
        .args(["server", "--db"])
        .arg(db)
        .args([
            "--listen",
            "127.0.0.1:0",
            "--token",
            TOKEN,
            "--artifact-dir",
        ])
        .arg(art)
        .env_remove("OPESEL_TOKENS")
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("unshare runs");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .expect("the server prints its address");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no URL in {line:?}"))
        .to_owned();
    (Proc(child), url)
}

fn readyz(url: &str) -> u16 {
    let mut conn = TcpStream::connect(addr(url)).expect("connect");
    write!(
        conn,
        "GET /readyz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    read_head(&mut BufReader::new(conn)).0
}

#[test]
fn a_full_artifact_disk_is_503_with_retry_after_and_stores_nothing() {
    if !can_mount_tmpfs() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI must be able to mount a tmpfs in a user namespace (unshare -rm)"
        );
        println!("skipped: this machine cannot mount a tmpfs in a user namespace");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let art = dir.path().join("artifacts");
    std::fs::create_dir(&art).unwrap();
    let (server, url) = server_on_small_disk(
        &dir.path().join("c.db"),
        &art,
        &dir.path().join("server.log"),
    );
    // The server's own view of its artifact directory (inside its mount namespace).
    let seen =
        Path::new(&format!("/proc/{}/root", server.0.id())).join(art.strip_prefix("/").unwrap());
    let names = || -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&seen)
            .expect("the server's artifact directory")
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };

    let first = 3 << 20;
    let first_hash = hash_of(first);
    let (s, _, body) = put_generated(&url, &first_hash, first);
    assert_eq!(s, 201, "{body}");
    assert_eq!(names(), std::slice::from_ref(&first_hash));
    assert_eq!(readyz(&url), 200);

    // 2 MiB more do not fit on the 4 MiB disk.
    let second = 2 << 20;
    let second_hash = {
        // Another body: blocks from a later index.
        let mut h = Sha256::new();
        h.update(block(7, second));
        hex(&h.finalize())
    };
    let put_second = || {
        let mut conn = TcpStream::connect(addr(&url)).expect("connect");
        write!(
            conn,
            "PUT /v1/artifacts/{second_hash} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer \
             {TOKEN}\r\nContent-Length: {second}\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let _ = conn.write_all(&block(7, second));
        let mut r = BufReader::new(conn);
        let (status, headers) = read_head(&mut r);
        let mut body = String::new();
        let _ = r.read_to_string(&mut body);
        let retry = headers
            .into_iter()
            .find(|(k, _)| k == "retry-after")
            .map(|(_, v)| v);
        (status, retry, body)
    };
    let (s, retry, body) = put_second();
    assert_eq!(s, 503, "{body}");
    assert_eq!(retry.as_deref(), Some("30"));
    assert!(body.contains("\"unavailable\""), "{body}");
    // No temporary file, no row, not ready.
    assert_eq!(names(), std::slice::from_ref(&first_hash));
    assert_eq!(get_hashed(&url, &second_hash).0, 404);
    assert_eq!(readyz(&url), 503);

    // Space frees (an operator deletes a file nobody needs): the upload succeeds, ready again.
    std::fs::remove_file(seen.join(&first_hash)).unwrap();
    let (s, _, body) = put_second();
    let log = std::fs::read_to_string(dir.path().join("server.log")).unwrap_or_default();
    assert_eq!(s, 201, "{body}; left: {:?}; log:\n{log}", names());
    let (s, n, got) = get_hashed(&url, &second_hash);
    assert_eq!((s, n), (200, second as u64));
    assert_eq!(got, second_hash);
    assert_eq!(readyz(&url), 200);
}
