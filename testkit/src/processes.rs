//! The real `opesel` binary as child processes: `opesel server` (its URL read from the line it
//! prints once listening), `opesel worker`, and one-shot CLI commands. Every child is killed
//! when dropped, so a failing test leaves no process behind.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// The `opesel` binary under test: `$OPESEL_BIN` if set, otherwise the one cargo built beside
/// the running test executable (`target/<profile>/opesel` for `target/<profile>/deps/<test>`).
/// Cargo builds that binary before it runs the root package's integration tests, which are
/// the tests that start processes.
pub fn bin() -> PathBuf {
    if let Some(path) = std::env::var_os("OPESEL_BIN") {
        return PathBuf::from(path);
    }
    let exe = std::env::current_exe().expect("the test executable's path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("a test executable lives in target/<profile>/deps");
    let path = profile_dir.join(format!("opesel{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.is_file(),
        "no opesel binary at {} (build it, or set OPESEL_BIN)",
        path.display()
    );
    path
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
    start_server_at(db.to_str().expect("a UTF-8 path"), "127.0.0.1:0", token, &[], log)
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
    let stdout = child.stdout.take().expect("the server's piped stdout");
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
        .args(["--cache-dir", cache.to_str().expect("a UTF-8 path")])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("opesel worker starts");
    Proc(child)
}

/// Runs one CLI command (`opesel ARGS`) against the coordinator at `url` with `token`, both
/// given through the environment as a user would.
pub fn cli(url: &str, token: &str, args: &[&str]) -> Output {
    Command::new(bin())
        .args(args)
        .env("OPESEL_COORDINATOR", url)
        .env("OPESEL_TOKEN", token)
        .output()
        .expect("the CLI runs")
}

/// The trimmed standard output of a command that must have succeeded (its stderr shown if not).
pub fn stdout_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}
