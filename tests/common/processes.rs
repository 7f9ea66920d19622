//! The real binary as child processes: `opesel server` (its URL read from the line it prints
//! once listening) and `opesel worker`, each killed when dropped so a failing test leaves no
//! process behind.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// The `opesel` binary under test.
pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_opesel")
}

/// A child that is killed when dropped.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `opesel server` on a free loopback port, its log (at debug level) written to `log`;
/// returns it with its base URL.
pub fn start_server(db: &Path, token: &str, log: &Path) -> (Proc, String) {
    start_server_at(db.to_str().unwrap(), "127.0.0.1:0", token, &[], log)
}

/// Starts `opesel server --db DB` (a path, `sqlite://…` or `postgres://…`) on `listen`
/// (`127.0.0.1:0` for any free port, or the address of a coordinator being restarted) with
/// `extra` flags, its log (at debug level) written to `log`; returns it with its base URL,
/// read from the line it prints once listening.
pub fn start_server_at(
    db: &str,
    listen: &str,
    token: &str,
    extra: &[&str],
    log: &Path,
) -> (Proc, String) {
    start_server_logging(db, listen, token, extra, log, "debug")
}

/// [`start_server_at`] logging at `level` (`RUST_LOG`), for runs whose debug log would weigh
/// on what they measure.
pub fn start_server_logging(
    db: &str,
    listen: &str,
    token: &str,
    extra: &[&str],
    log: &Path,
    level: &str,
) -> (Proc, String) {
    let log = std::fs::File::create(log).expect("a server log file");
    let mut child = Command::new(bin())
        .env("RUST_LOG", level)
        .env_remove("OPESEL_TOKENS")
        .args(["server", "--db", db, "--listen", listen])
        .args(["--token", token])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .expect("opesel server starts");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the server prints its address");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no URL in {line:?}"))
        .to_owned();
    (Proc(child), url)
}

/// Starts `opesel worker` running one job at a time as `id` (`extra`: more flags, such as
/// `--kinds`).
pub fn start_worker(url: &str, token: &str, cache: &Path, id: &str, extra: &[&str]) -> Proc {
    let child = Command::new(bin())
        .args(["worker", "--coordinator", url, "--token", token])
        .args([
            "--concurrency",
            "1",
            "--grace-seconds",
            "2",
            "--worker-id",
            id,
        ])
        .args(["--cache-dir", cache.to_str().unwrap()])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("opesel worker starts");
    Proc(child)
}
