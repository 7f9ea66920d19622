//! CPU time of the calling thread, the cost figure every job result reports.
//!
//! Wall time on a shared 2-core box says little about what a job costs (it grows with every
//! neighbour), so the coordinator's "compute spent vs. saved" accounting uses the CPU time of
//! the thread that ran the kernel. It is read from procfs so no `unsafe` FFI is needed:
//!
//! - `/proc/thread-self/schedstat`, whose first field is the nanoseconds this thread has spent
//!   on a CPU (scheduler accounting, nanosecond resolution);
//! - failing that, `utime + stime` from `/proc/thread-self/stat`, in clock ticks of 1/100 s
//!   (`USER_HZ` is 100 in the Linux ABI on every architecture Rust targets there).
//!
//! The measurement covers the job thread only: a kernel that fans out to helper threads
//! under-reports by their share, which the kernels of this project do not do.

use std::time::{Duration, Instant};

/// Why the CPU time could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CpuTimeError {
    /// Neither procfs file was readable (not Linux, or procfs not mounted).
    #[error("thread CPU time unavailable: {0}")]
    Unavailable(String),
}

/// Clock ticks per second of `/proc/*/stat` times (`USER_HZ`).
const USER_HZ: u64 = 100;

/// CPU time consumed so far by the calling thread.
pub fn thread_cpu_time() -> Result<Duration, CpuTimeError> {
    match std::fs::read_to_string("/proc/thread-self/schedstat") {
        Ok(text) => parse_schedstat(&text),
        Err(schedstat_err) => match std::fs::read_to_string("/proc/thread-self/stat") {
            Ok(text) => parse_stat(&text),
            Err(stat_err) => Err(CpuTimeError::Unavailable(format!(
                "schedstat: {schedstat_err}; stat: {stat_err}"
            ))),
        },
    }
}

fn parse_schedstat(text: &str) -> Result<Duration, CpuTimeError> {
    let nanos = text
        .split_whitespace()
        .next()
        .and_then(|field| field.parse::<u64>().ok())
        .ok_or_else(|| CpuTimeError::Unavailable(format!("unparsable schedstat {text:?}")))?;
    Ok(Duration::from_nanos(nanos))
}

fn parse_stat(text: &str) -> Result<Duration, CpuTimeError> {
    // The command name (field 2) is parenthesised and may itself contain spaces or ')', so
    // fields are counted from after the last ')'; utime and stime are fields 14 and 15, i.e.
    // the 12th and 13th after the name.
    let bad = || CpuTimeError::Unavailable(format!("unparsable stat {text:?}"));
    let after_name = text.rfind(')').map(|i| &text[i + 1..]).ok_or_else(bad)?;
    let mut fields = after_name.split_whitespace().skip(11);
    let mut tick_field = || {
        fields
            .next()
            .and_then(|f| f.parse::<u64>().ok())
            .ok_or_else(bad)
    };
    let ticks = tick_field()? + tick_field()?;
    Ok(Duration::from_nanos(ticks * (1_000_000_000 / USER_HZ)))
}

/// What a job cost: thread CPU time and wall time, in seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobCost {
    /// CPU seconds of the job thread (0 when the platform cannot tell; a warning is logged).
    pub cpu_seconds: f64,
    /// Elapsed wall-clock seconds.
    pub wall_seconds: f64,
}

/// Measures one job from construction to [`Stopwatch::stop`]; must be started and stopped on
/// the thread that runs the job.
#[derive(Debug)]
pub struct Stopwatch {
    wall_start: Instant,
    cpu_start: Option<Duration>,
}

impl Stopwatch {
    /// Starts measuring on the current thread.
    pub fn start() -> Self {
        let cpu_start = match thread_cpu_time() {
            Ok(t) => Some(t),
            Err(err) => {
                tracing::warn!(%err, "job CPU time will be reported as 0");
                None
            }
        };
        Self {
            wall_start: Instant::now(),
            cpu_start,
        }
    }

    /// The cost since [`Stopwatch::start`].
    pub fn stop(&self) -> JobCost {
        let wall_seconds = self.wall_start.elapsed().as_secs_f64();
        let cpu_seconds = match (self.cpu_start, thread_cpu_time()) {
            (Some(start), Ok(now)) => now.saturating_sub(start).as_secs_f64(),
            _ => 0.0,
        };
        JobCost {
            cpu_seconds,
            wall_seconds,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_schedstat_nanoseconds() {
        assert_eq!(
            parse_schedstat("891365 0 1\n").unwrap(),
            Duration::from_nanos(891_365)
        );
        assert!(parse_schedstat("").is_err());
    }

    #[test]
    fn parses_stat_ticks_even_with_a_hostile_command_name() {
        // utime = 7, stime = 5 ticks → 120 ms.
        let line = "42 (a b) c) R 1 1 1 0 -1 4194304 102 0 0 0 7 5 0 0 20 0 1 0 47519";
        assert_eq!(parse_stat(line).unwrap(), Duration::from_millis(120));
        assert!(parse_stat("42 (x) R 1").is_err());
    }

    #[test]
    fn busy_thread_accrues_cpu_time_and_sleeping_does_not() {
        let watch = Stopwatch::start();
        // Spin until this thread has used 50 ms of CPU. Waiting on CPU time rather than wall
        // time keeps the test meaningful on a loaded box, where the thread may be descheduled
        // for most of any fixed wall interval; the wall bound only stops a broken clock.
        let give_up = Instant::now() + Duration::from_secs(20);
        let mut x = 0u64;
        loop {
            for _ in 0..100_000 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            }
            if watch.stop().cpu_seconds >= 0.05 || Instant::now() > give_up {
                break;
            }
        }
        std::hint::black_box(x);
        let busy = watch.stop();
        assert!(busy.cpu_seconds >= 0.05, "{busy:?}");
        // CPU time of one thread never exceeds the wall time it spanned (up to tick rounding).
        assert!(busy.cpu_seconds <= busy.wall_seconds + 0.02, "{busy:?}");

        let watch = Stopwatch::start();
        std::thread::sleep(Duration::from_millis(100));
        let idle = watch.stop();
        assert!(idle.wall_seconds >= 0.1);
        assert!(idle.cpu_seconds < 0.05, "{idle:?}");
    }
}
