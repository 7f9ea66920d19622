//! The real `opesel` binary as child processes: `opesel server` (its URL read from the line it
//! prints once listening), `opesel worker`, and one-shot CLI commands. Every child is killed
//! when dropped, so a failing test leaves no process behind.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use opesel_protocol::studies::StudyReport;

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

impl Proc {
    /// Stops it as an operator would (SIGTERM) and asserts that it exited successfully: a
    /// graceful stop.
    pub fn terminate(mut self) {
        let pid = self.0.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let status = self.0.wait().expect("the process's exit status");
        assert!(status.success(), "graceful stop on SIGTERM: {status:?}");
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `opesel server` on a free loopback port, its log (at debug level) written to `log`;
/// returns it with its base URL.
pub fn start_server(db: &Path, token: &str, log: &Path) -> (Proc, String) {
    start_server_at(
        db.to_str().expect("a UTF-8 path"),
        "127.0.0.1:0",
        token,
        &[],
        log,
    )
}

/// Starts `opesel server` on a fresh database `opesel.db` in `dir`, its log (at debug level)
/// in `dir/server.log`; returns it with its base URL.
pub fn start_server_in(dir: &Path, token: &str) -> (Proc, String) {
    start_server(&dir.join("opesel.db"), token, &dir.join("server.log"))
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
    let mut command = server_command(db, listen, token, extra);
    command.env("RUST_LOG", level).stderr(log);
    listening(command)
}

/// Starts `opesel server --db DB` on a free loopback port with `token`, its log discarded, for
/// the tests of the server's own start and stop; returns it with its base URL.
pub fn start_server_quiet(db: &str, token: &str) -> (Proc, String) {
    let mut command = server_command(db, "127.0.0.1:0", token, &[]);
    command.stderr(Stdio::null());
    listening(command)
}

/// Runs `opesel server --db DB` (on a free port, with `token` and `extra` flags) expecting it
/// to refuse to start, and returns what it printed and how it exited. A coordinator that
/// started anyway would serve forever: it is killed after 60 s, and its stdout then shows
/// that it listened.
pub fn refused_server(db: &str, token: &str, extra: &[&str]) -> Output {
    let mut child = server_command(db, "127.0.0.1:0", token, extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("opesel server starts");
    let started = Instant::now();
    while child.try_wait().expect("the server's status").is_none() {
        if started.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("the server's output")
}

/// `opesel server` with the options every test gives it; no token comes from the
/// environment, and no log level either unless the caller sets one.
fn server_command(db: &str, listen: &str, token: &str, extra: &[&str]) -> Command {
    let mut command = Command::new(bin());
    command
        .env_remove("OPESEL_TOKENS")
        .env_remove("RUST_LOG")
        .args(["server", "--db", db, "--listen", listen])
        .args(["--token", token])
        .args(extra);
    command
}

/// Spawns `command` (a server) and returns it with the URL of the line it prints once
/// listening (at most 30 s).
fn listening(mut command: Command) -> (Proc, String) {
    let mut child = command
        .stdout(Stdio::piped())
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

/// What a user does with a spec file: writes the study `spec` (JSON) to `spec_path`, submits
/// it with `opesel study submit`, and waits for it with `opesel study watch --timeout
/// SECONDS`, which must succeed (the study completed in time); returns the study's id.
pub fn submit_and_watch(
    url: &str,
    token: &str,
    spec_path: &Path,
    spec: &str,
    timeout_seconds: u32,
) -> String {
    std::fs::write(spec_path, spec).expect("the spec file is written");
    let path = spec_path.to_str().expect("a UTF-8 path");
    let id = stdout_of(&cli(url, token, &["study", "submit", path]));
    let timeout = timeout_seconds.to_string();
    let watch = cli(url, token, &["study", "watch", &id, "--timeout", &timeout]);
    assert!(
        watch.status.success(),
        "watch: {}",
        String::from_utf8_lossy(&watch.stderr)
    );
    id
}

/// The report of study `id` as `opesel study report ID --json` prints it.
pub fn report_of(url: &str, token: &str, id: &str) -> StudyReport {
    let out = stdout_of(&cli(url, token, &["study", "report", id, "--json"]));
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("a report ({e}): {out}"))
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
