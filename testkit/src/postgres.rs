//! Real PostgreSQL for tests: a throwaway cluster started from the distribution's binaries.
//!
//! The PostgreSQL backend is tested against the real server, not a mock, so the tests start one:
//! `initdb` on a temporary directory, then `pg_ctl start` on a free loopback port with its
//! unix socket inside that directory. PostgreSQL refuses to run as root, so when the tests run
//! as root the cluster runs as the unprivileged `postgres` user (which the Debian package
//! creates) and the directory is handed to that user.
//!
//! `initdb` takes seconds, so the tests of one binary share one cluster ([`shared_cluster`])
//! and each takes a fresh database on it ([`fresh_database`], or [`postgres_or_skip`], which
//! also applies the skip rule below). A test that stops and restarts the server
//! ([`Cluster::crash`], [`Cluster::start_again`]) starts its own [`Cluster`] instead.
//!
//! Clean-up: dropping a [`Cluster`] stops it (`pg_ctl stop -m immediate`) and removes its
//! directory. The shared cluster lives in a static and is never dropped, so every cluster also
//! has a watchdog process that waits for the end of a pipe held by this process; when the
//! process exits in any way (even killed), the pipe closes and the watchdog stops the cluster
//! and removes the directory.
//!
//! Skip rule: without the binaries, [`postgres_or_skip`] prints one line saying the tests were
//! skipped and why, and returns `None`; with `CI=true` in the environment it panics instead, so
//! a CI run without PostgreSQL fails rather than passing vacuously.

use std::io::Write as _;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Once, OnceLock};
use std::time::Duration;

/// The one install line named in the skip message and in the README.
pub const INSTALL_HINT: &str = "apt-get install -y postgresql";

/// The superuser of every cluster started here (also the user of the URLs).
pub const SUPERUSER: &str = "postgres";

/// The unprivileged OS user a cluster runs as when the tests run as root.
const RUN_AS_WHEN_ROOT: &str = "postgres";

/// The programs a cluster needs, all from one installation.
const PROGRAMS: [&str; 3] = ["initdb", "pg_ctl", "postgres"];

/// How long `pg_ctl` waits for the server to start or stop.
const PG_CTL_WAIT_SECONDS: &str = "60";

/// Why no cluster could be had.
#[derive(Debug, Clone, thiserror::Error)]
pub enum PgError {
    /// PostgreSQL is not installed (or cannot run here): the tests that need it may skip.
    #[error("{0}")]
    Unavailable(String),
    /// PostgreSQL is installed but starting or using it failed: always a test failure.
    #[error("{0}")]
    Failed(String),
}

/// Finds the directory holding `initdb`, `pg_ctl` and `postgres`: first on `PATH` (the
/// directory of the real file `initdb` resolves to, so a symlink in /usr/local/bin leads to
/// the installation), then the newest `/usr/lib/postgresql/<version>/bin` (the Debian layout,
/// which is not on `PATH`).
pub fn find_binaries() -> Result<PathBuf, PgError> {
    let mut candidates = Vec::new();
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let initdb = dir.join("initdb");
            if initdb.is_file() {
                let real = std::fs::canonicalize(&initdb).unwrap_or(initdb);
                if let Some(parent) = real.parent() {
                    candidates.push(parent.to_path_buf());
                }
            }
        }
    }
    candidates.extend(debian_bin_dirs());
    candidates
        .into_iter()
        .find(|dir| PROGRAMS.iter().all(|p| dir.join(p).is_file()))
        .ok_or_else(|| {
            PgError::Unavailable(format!(
                "no directory with {} on PATH or in /usr/lib/postgresql/*/bin",
                PROGRAMS.join(", ")
            ))
        })
}

/// `/usr/lib/postgresql/<version>/bin`, newest version first.
fn debian_bin_dirs() -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir("/usr/lib/postgresql") else {
        return Vec::new();
    };
    let mut versions: Vec<(Vec<u64>, PathBuf)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let version: Option<Vec<u64>> = name.split('.').map(|p| p.parse().ok()).collect();
            Some((version?, e.path().join("bin")))
        })
        .collect();
    versions.sort_by(|a, b| b.0.cmp(&a.0));
    versions.into_iter().map(|(_, dir)| dir).collect()
}

/// A running PostgreSQL cluster in a temporary directory, stopped and removed on drop.
#[derive(Debug)]
pub struct Cluster {
    /// The temporary directory: `data/`, `sock/` and `server.log`.
    dir: PathBuf,
    bin_dir: PathBuf,
    port: u16,
    /// `Some(user)` when the programs run as that user (the tests run as root).
    run_as: Option<String>,
    /// The watchdog's stdin; closing it (here on drop, or by the exit of this process) makes
    /// the watchdog stop the cluster and remove the directory.
    watchdog_pipe: Option<ChildStdin>,
    watchdog: Option<Child>,
}

impl Cluster {
    /// Starts a new cluster: finds the binaries, runs `initdb` on a fresh temporary directory
    /// (as the `postgres` user when this process is root) and starts the server on a free
    /// loopback port. Takes a few seconds.
    pub fn start() -> Result<Cluster, PgError> {
        let bin_dir = find_binaries()?;
        let dir = tempfile::Builder::new()
            .prefix("opesel-pg-")
            .tempdir()
            .map_err(|e| PgError::Failed(format!("creating a temporary directory: {e}")))?
            .keep();
        // Whoever owns the fresh directory is this process's effective user.
        let root = std::fs::metadata(&dir)
            .map(|m| m.uid() == 0)
            .unwrap_or(false);
        let mut cluster = Cluster {
            dir,
            bin_dir,
            port: 0,
            run_as: None,
            watchdog_pipe: None,
            watchdog: None,
        };
        // From here on, a failure drops `cluster`, which removes the directory.
        if root {
            let (uid, gid) = user_ids(RUN_AS_WHEN_ROOT)?;
            std::os::unix::fs::chown(&cluster.dir, Some(uid), Some(gid)).map_err(|e| {
                PgError::Failed(format!(
                    "handing {} to {RUN_AS_WHEN_ROOT}: {e}",
                    cluster.dir.display()
                ))
            })?;
            cluster.run_as = Some(RUN_AS_WHEN_ROOT.to_owned());
        }
        cluster.spawn_watchdog()?;
        cluster.init()?;
        cluster.start_on_free_port()?;
        Ok(cluster)
    }

    /// The loopback TCP port the server listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The superuser the URLs connect as ([`SUPERUSER`]); trust authentication, no password.
    pub fn user(&self) -> &str {
        SUPERUSER
    }

    /// The temporary directory (data directory, socket directory, server log).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `postgres://USER@127.0.0.1:PORT/DATABASE`.
    pub fn url(&self, database: &str) -> String {
        format!("postgres://{SUPERUSER}@127.0.0.1:{}/{database}", self.port)
    }

    /// Creates a database with a name not used before in this process, and returns it.
    pub fn create_database(&self) -> Result<Database, PgError> {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        let name = format!("opesel_test_{}", NEXT.fetch_add(1, Ordering::Relaxed));
        let admin_url = self.url("postgres");
        run_sql(&admin_url, &format!("CREATE DATABASE {name}"))
            .map_err(|e| PgError::Failed(format!("creating database {name}: {e}")))?;
        Ok(Database {
            url: self.url(&name),
            name,
            admin_url,
        })
    }

    /// Stops the server at once (`pg_ctl stop -m immediate`, as a crash would): connections
    /// break, the data stays. [`Cluster::start_again`] brings it back on the same port.
    pub fn crash(&self) -> Result<(), PgError> {
        let out = self.pg_ctl(&["stop", "-m", "immediate", "-w", "-t", PG_CTL_WAIT_SECONDS])?;
        if out.status.success() {
            Ok(())
        } else {
            Err(PgError::Failed(format!("pg_ctl stop: {}", describe(&out))))
        }
    }

    /// Starts the server again on the same port after [`Cluster::crash`].
    pub fn start_again(&self) -> Result<(), PgError> {
        self.start_server(self.port).map_err(|(e, _)| e)
    }

    /// Turns on what a throwaway cluster leaves off (`fsync`, `full_page_writes`,
    /// `synchronous_commit`) and reloads the configuration, so that a commit is as durable as
    /// on a production server: for measurements that compare commit costs.
    pub fn make_durable(&self) -> Result<(), PgError> {
        let admin_url = self.url("postgres");
        for statement in [
            "ALTER SYSTEM SET fsync = on",
            "ALTER SYSTEM SET full_page_writes = on",
            "ALTER SYSTEM SET synchronous_commit = on",
            "SELECT pg_reload_conf()",
        ] {
            run_sql(&admin_url, statement)
                .map_err(|e| PgError::Failed(format!("{statement}: {e}")))?;
        }
        Ok(())
    }

    /// The server's log so far (for failure messages).
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.log_path()).unwrap_or_default()
    }

    fn data_dir(&self) -> PathBuf {
        self.dir.join("data")
    }

    fn log_path(&self) -> PathBuf {
        self.dir.join("server.log")
    }

    /// `initdb`, then the settings: loopback only, the socket inside the directory, and no
    /// fsync (a throwaway cluster survives a crash of the server, not of the machine).
    fn init(&self) -> Result<(), PgError> {
        let data = self.data_dir();
        let out = self
            .program("initdb")
            .arg("--pgdata")
            .arg(&data)
            .args([
                "--username",
                SUPERUSER,
                "--auth",
                "trust",
                "--encoding",
                "UTF8",
            ])
            .args(["--no-locale", "--no-sync", "--no-instructions"])
            .output()
            .map_err(|e| PgError::Failed(format!("running initdb: {e}")))?;
        if !out.status.success() {
            return Err(PgError::Failed(format!("initdb: {}", describe(&out))));
        }
        let sock = self.dir.join("sock");
        let sock_str = sock.to_string_lossy();
        if sock_str.contains('\'') {
            return Err(PgError::Failed(format!(
                "a quote in the temporary path {sock_str}"
            )));
        }
        std::fs::create_dir(&sock)
            .and_then(|()| self.hand_over(&sock))
            .map_err(|e| PgError::Failed(format!("creating {}: {e}", sock.display())))?;
        let settings = format!(
            "\n# opesel test kit\n\
             listen_addresses = '127.0.0.1'\n\
             unix_socket_directories = '{sock_str}'\n\
             fsync = off\n\
             full_page_writes = off\n\
             max_connections = 300\n\
             shared_buffers = 32MB\n"
        );
        let conf = data.join("postgresql.conf");
        std::fs::OpenOptions::new()
            .append(true)
            .open(&conf)
            .and_then(|mut f| f.write_all(settings.as_bytes()))
            .map_err(|e| PgError::Failed(format!("writing {}: {e}", conf.display())))
    }

    /// Gives `path` to the cluster's user (when it runs as another user).
    fn hand_over(&self, path: &Path) -> std::io::Result<()> {
        if let Some(user) = &self.run_as {
            let (uid, gid) = user_ids(user).map_err(std::io::Error::other)?;
            std::os::unix::fs::chown(path, Some(uid), Some(gid))?;
        }
        Ok(())
    }

    /// Starts the server on a port that was free a moment ago; another process may take it
    /// in between, so a failure to bind tries another port.
    fn start_on_free_port(&mut self) -> Result<(), PgError> {
        let mut last = None;
        for _ in 0..5 {
            let port = free_port()?;
            match self.start_server(port) {
                Ok(()) => {
                    self.port = port;
                    return Ok(());
                }
                Err((e, bind_failed)) => {
                    if !bind_failed {
                        return Err(e);
                    }
                    last = Some(e);
                }
            }
        }
        Err(last.unwrap_or_else(|| PgError::Failed("no free port".into())))
    }

    /// `pg_ctl start` on `port`; the flag says whether it failed to bind the port.
    fn start_server(&self, port: u16) -> Result<(), (PgError, bool)> {
        let log = self.log_path();
        let before = self.log().len();
        let out = self
            .program("pg_ctl")
            .arg("--pgdata")
            .arg(self.data_dir())
            .args([
                "-w",
                "-t",
                PG_CTL_WAIT_SECONDS,
                "-o",
                &format!("-p {port}"),
                "-l",
            ])
            .arg(&log)
            .arg("start")
            .output()
            .map_err(|e| (PgError::Failed(format!("running pg_ctl start: {e}")), false))?;
        if out.status.success() {
            return Ok(());
        }
        let log_now = self.log();
        let new_log = log_now.get(before..).unwrap_or(&log_now);
        let bind_failed = new_log.contains("could not bind") || new_log.contains("already in use");
        Err((
            PgError::Failed(format!(
                "pg_ctl start on port {port}: {}\nserver log:\n{}",
                describe(&out),
                tail(new_log, 30)
            )),
            bind_failed,
        ))
    }

    /// Runs `pg_ctl --pgdata DATA ARGS...` as the cluster's user.
    fn pg_ctl(&self, args: &[&str]) -> Result<std::process::Output, PgError> {
        self.program("pg_ctl")
            .arg("--pgdata")
            .arg(self.data_dir())
            .args(args)
            .output()
            .map_err(|e| PgError::Failed(format!("running pg_ctl: {e}")))
    }

    /// A command running the installation's `name` as the cluster's user, with the variables
    /// that would redirect it (PGDATA, PGPORT, ...) removed and no stdin.
    fn program(&self, name: &str) -> Command {
        let program = self.bin_dir.join(name);
        let mut cmd = match &self.run_as {
            Some(user) => {
                let mut c = Command::new("runuser");
                c.args(["-u", user, "--"]).arg(program);
                c
            }
            None => Command::new(program),
        };
        for var in [
            "PGDATA",
            "PGPORT",
            "PGHOST",
            "PGUSER",
            "PGDATABASE",
            "PGOPTIONS",
        ] {
            cmd.env_remove(var);
        }
        cmd.stdin(Stdio::null());
        cmd
    }

    /// The watchdog: `sh` blocked reading a pipe whose write end only this process holds.
    /// When it reads end-of-file it stops the server and removes the directory.
    fn spawn_watchdog(&mut self) -> Result<(), PgError> {
        let stop = self.program("pg_ctl");
        let mut stop_argv = vec![stop.get_program().to_os_string()];
        stop_argv.extend(stop.get_args().map(|a| a.to_os_string()));
        stop_argv.push("--pgdata".into());
        stop_argv.push(self.data_dir().into_os_string());
        stop_argv.extend(["stop", "-m", "immediate", "-w"].map(Into::into));
        // Interrupts of the terminal's process group must not kill it before it cleans up.
        let script =
            "trap '' INT HUP; dir=$1; shift; read -r _; \"$@\" >/dev/null 2>&1; rm -rf \"$dir\"";
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(script)
            .arg("opesel-pg-watchdog")
            .arg(&self.dir)
            .args(&stop_argv)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| PgError::Failed(format!("starting the clean-up watchdog (sh): {e}")))?;
        self.watchdog_pipe = child.stdin.take();
        self.watchdog = Some(child);
        Ok(())
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.data_dir().join("postmaster.pid").exists() {
            let _ = self.pg_ctl(&["stop", "-m", "immediate", "-w", "-t", PG_CTL_WAIT_SECONDS]);
        }
        // Processes that were still exiting may hold files a moment longer.
        for _ in 0..20 {
            match std::fs::remove_dir_all(&self.dir) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    std::thread::sleep(Duration::from_millis(50));
                }
                _ => break,
            }
        }
        // Nothing left for the watchdog to do: release it and reap it.
        drop(self.watchdog_pipe.take());
        if let Some(mut w) = self.watchdog.take() {
            let _ = w.wait();
        }
    }
}

/// A database on a cluster, dropped (with its connections) on drop.
#[derive(Debug)]
pub struct Database {
    name: String,
    url: String,
    admin_url: String,
}

impl Database {
    /// `postgres://USER@127.0.0.1:PORT/NAME`.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The database's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for Database {
    fn drop(&mut self) {
        // Best effort: the cluster may be gone already, and it is thrown away anyway.
        let _ = run_sql(
            &self.admin_url,
            &format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name),
        );
    }
}

/// The cluster shared by the tests of this process, started by the first caller (the others
/// wait for it). A failure is remembered: every later caller gets the same error.
pub fn shared_cluster() -> Result<&'static Cluster, PgError> {
    static SHARED: OnceLock<Result<Cluster, PgError>> = OnceLock::new();
    SHARED
        .get_or_init(Cluster::start)
        .as_ref()
        .map_err(Clone::clone)
}

/// A fresh database on the [`shared_cluster`].
pub fn fresh_database() -> Result<Database, PgError> {
    shared_cluster()?.create_database()
}

/// A fresh database on the [`shared_cluster`], or `None` when PostgreSQL is not installed:
/// then it prints one line (once per process) saying the PostgreSQL tests were skipped and
/// why, unless `CI=true`, where it panics so that the run fails. Any other failure (PostgreSQL
/// installed but not starting) panics.
pub fn postgres_or_skip() -> Option<Database> {
    static SAID: Once = Once::new();
    or_skip(fresh_database(), in_ci(), |line| {
        SAID.call_once(|| {
            // Straight to the process's stderr: the test harness captures `eprintln!`.
            let _ = writeln!(std::io::stderr(), "{line}");
        });
    })
}

/// The skip rule of [`postgres_or_skip`], given the attempt, whether this is a CI run and
/// where the skip line goes.
fn or_skip(got: Result<Database, PgError>, ci: bool, say: impl FnOnce(&str)) -> Option<Database> {
    match got {
        Ok(db) => Some(db),
        Err(PgError::Unavailable(reason)) => {
            if ci {
                panic!(
                    "PostgreSQL tests need the postgresql package ({INSTALL_HINT}) and CI=true \
                     makes its absence a failure: {reason}"
                );
            }
            say(&skip_line(&reason));
            None
        }
        Err(PgError::Failed(e)) => {
            panic!("PostgreSQL is installed but the test cluster failed: {e}")
        }
    }
}

/// The line printed when the PostgreSQL tests are skipped.
pub fn skip_line(reason: &str) -> String {
    format!("skipped: PostgreSQL tests need the postgresql package ({INSTALL_HINT}): {reason}")
}

/// Whether `CI` says this is a CI run (`true` or `1`).
fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1")
}

/// Runs one SQL statement outside any transaction (`CREATE DATABASE` must), on a thread of its
/// own with its own runtime so that it works from synchronous and asynchronous tests alike.
fn run_sql(url: &str, sql: &str) -> Result<(), String> {
    let (url, sql) = (url.to_owned(), sql.to_owned());
    std::thread::spawn(move || -> Result<(), String> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())?;
        rt.block_on(async {
            use sqlx::Connection as _;
            let mut conn = sqlx::PgConnection::connect(&url).await?;
            sqlx::raw_sql(&sql).execute(&mut conn).await?;
            conn.close().await
        })
        .map_err(|e| e.to_string())
    })
    .join()
    .map_err(|_| "the SQL thread panicked".to_owned())?
}

/// A loopback port nothing listened on a moment ago.
fn free_port() -> Result<u16, PgError> {
    std::net::TcpListener::bind(("127.0.0.1", 0))
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| PgError::Failed(format!("finding a free loopback port: {e}")))
}

/// The uid and gid of `user` (via `id`), or Unavailable when there is no such user.
fn user_ids(user: &str) -> Result<(u32, u32), PgError> {
    let id = |flag: &str| -> Result<u32, PgError> {
        let out = Command::new("id")
            .args([flag, user])
            .output()
            .map_err(|e| PgError::Failed(format!("running id: {e}")))?;
        if !out.status.success() {
            return Err(PgError::Unavailable(format!(
                "running as root and there is no unprivileged `{user}` user to run PostgreSQL as"
            )));
        }
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .map_err(|e| PgError::Failed(format!("id {flag} {user}: {e}")))
    };
    Ok((id("-u")?, id("-g")?))
}

/// A command's exit status and output, for error messages.
fn describe(out: &std::process::Output) -> String {
    format!(
        "{}; {}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout).trim(),
        String::from_utf8_lossy(&out.stderr).trim()
    )
}

/// The last `n` lines of `text`.
fn tail(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_skip_line_names_the_package_and_the_reason() {
        assert_eq!(
            skip_line("no initdb"),
            "skipped: PostgreSQL tests need the postgresql package \
             (apt-get install -y postgresql): no initdb"
        );
    }

    fn panic_message(f: impl FnOnce() -> Option<Database>) -> String {
        let e = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).expect_err("no panic");
        e.downcast_ref::<String>().cloned().unwrap_or_default()
    }

    #[test]
    fn missing_postgres_skips_outside_ci_and_fails_in_ci() {
        let missing = || Err(PgError::Unavailable("no initdb on PATH".into()));
        let mut said = Vec::new();
        assert!(or_skip(missing(), false, |l| said.push(l.to_owned())).is_none());
        assert_eq!(said, [skip_line("no initdb on PATH")]);
        let m = panic_message(|| or_skip(missing(), true, |l| panic!("said {l} in CI")));
        assert!(m.contains("CI=true") && m.contains(INSTALL_HINT), "{m}");
        assert!(m.contains("no initdb on PATH"), "{m}");
    }

    #[test]
    fn a_broken_installation_fails_even_outside_ci() {
        let broken = || Err(PgError::Failed("initdb: exit status 1".into()));
        let m = panic_message(|| or_skip(broken(), false, |l| panic!("skipped: {l}")));
        assert!(!m.starts_with("skipped"), "{m}");
        assert!(m.contains("initdb: exit status 1"), "{m}");
    }
}
