//! The figures of the measurements that run beside the tests (ignored tests and benches), read
//! one way: latency percentiles and the CPU and memory of processes (from /proc, Linux), so
//! two measurements of one quantity report the same thing.

use std::path::Path;
use std::time::Duration;

/// The `p`-quantile (0 to 1) of `sorted` latencies: the sample at index round((n − 1)·p);
/// `None` when there is none.
pub fn percentile(sorted: &[Duration], p: f64) -> Option<Duration> {
    let last = sorted.len().checked_sub(1)?;
    let i = (last as f64 * p).round() as usize;
    Some(sorted[i.min(last)])
}

/// Latencies summarised in milliseconds as `{"p50", "p99", "max"}` (sorted first); `null`
/// figures when there is no latency.
pub fn latency_summary_ms(latencies: &mut [Duration]) -> serde_json::Value {
    latencies.sort();
    let ms = |p: f64| percentile(latencies, p).map(|d| d.as_secs_f64() * 1e3);
    serde_json::json!({
        "p50": ms(0.50),
        "p99": ms(0.99),
        "max": ms(1.0),
    })
}

/// Fields of /proc/PID/stat after the parenthesised command name (`pid` may be `self`): the
/// parent's pid is at index 1, utime, stime, cutime and cstime at 11 to 14.
fn stat_fields(pid: &str) -> Option<Vec<String>> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = stat.rsplit(')').next()?;
    Some(rest.split_whitespace().map(str::to_owned).collect())
}

/// Clock ticks of the stat fields `at`, in seconds (100 ticks a second on every Linux
/// configuration that matters here).
fn seconds(fields: &[String], at: &[usize]) -> f64 {
    at.iter()
        .map(|&i| {
            fields
                .get(i)
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(0.0)
        })
        .sum::<f64>()
        / 100.0
}

/// CPU seconds (user + system) process `pid` has used so far (`self` for this one).
pub fn cpu_seconds(pid: &str) -> Option<f64> {
    stat_fields(pid).map(|f| seconds(&f, &[11, 12]))
}

/// A field of /proc/PID/status in kB (`VmRSS`, `VmHWM`).
pub fn status_kb(pid: u32, field: &str) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Whether [`postgres_cpu_seconds`] counts the processes the postmaster has already reaped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reaped {
    /// Their CPU counts (the postmaster's cutime and cstime): everything since it started.
    Counted,
    /// Only live processes count: a run that keeps its connections open while measured sees
    /// the CPU of its own backends and not that of, say, an autovacuum worker that ended.
    Left,
}

/// CPU seconds used so far by the PostgreSQL server whose data directory is `data_dir`: its
/// postmaster (found through `postmaster.pid`) and every live process it started (backends,
/// WAL writer, checkpointer), with or without those it has reaped.
pub fn postgres_cpu_seconds(data_dir: &Path, reaped: Reaped) -> Option<f64> {
    let pid_file = std::fs::read_to_string(data_dir.join("postmaster.pid")).ok()?;
    let postmaster = pid_file.lines().next()?.trim().to_owned();
    let own = match reaped {
        Reaped::Counted => &[11, 12, 13, 14][..],
        Reaped::Left => &[11, 12][..],
    };
    let mut total = seconds(&stat_fields(&postmaster)?, own);
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if let Some(f) = stat_fields(&name) {
            if f.get(1) == Some(&postmaster) {
                total += seconds(&f, &[11, 12]);
            }
        }
    }
    Some(total)
}

/// The machine's one-minute load average.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}
