//! Counters exported at `/metrics` in the Prometheus text format. Counters live in memory
//! (they restart at zero, as Prometheus expects); gauges such as jobs by state are read from
//! the database at scrape time.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

/// The coordinator's event counters.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Jobs leased.
    pub claims: AtomicU64,
    /// Results recorded (not counting idempotent replays).
    pub completions: AtomicU64,
    /// Leases that expired and were reaped.
    pub lease_expiries: AtomicU64,
    /// Heartbeats, completions, failures or releases rejected with 409 for a stale lease.
    pub fenced_writes: AtomicU64,
    /// Attempts that ended in `retryable`.
    pub retries: AtomicU64,
    /// Jobs that ended in `dead`.
    pub dead_jobs: AtomicU64,
    /// Jobs made available by the completion of their dependencies.
    pub promotions: AtomicU64,
    /// Stage-2 jobs the two-stage gate did not enqueue.
    pub stage2_jobs_avoided: AtomicU64,
    /// SQLITE_BUSY errors seen by the store (should stay 0 with one writer).
    pub sqlite_busy: AtomicU64,
    /// Requests answered with a 5xx.
    pub server_errors: AtomicU64,
    /// Write transactions committed by the group-commit writer (each one fsync).
    pub write_batches: AtomicU64,
    /// Write requests those transactions carried (÷ batches = mean batch size).
    pub write_batch_requests: AtomicU64,
    /// Terminal jobs whose bulky data maintenance pruned.
    pub pruned_jobs: AtomicU64,
}

impl Metrics {
    /// Adds `n` to a counter.
    pub fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Ordering::Relaxed);
    }

    /// Renders the counters, and the given per-state job counts, as Prometheus text.
    pub fn render(&self, jobs_by_state: &[(String, u64)]) -> String {
        let mut out = String::new();
        let counters: [(&str, &str, &AtomicU64); 13] = [
            ("opesel_claims_total", "Jobs leased.", &self.claims),
            (
                "opesel_completions_total",
                "Results recorded.",
                &self.completions,
            ),
            (
                "opesel_lease_expiries_total",
                "Leases that expired and were reaped.",
                &self.lease_expiries,
            ),
            (
                "opesel_fenced_writes_total",
                "Writes rejected with 409 for a stale lease.",
                &self.fenced_writes,
            ),
            (
                "opesel_retries_total",
                "Attempts that ended retryable.",
                &self.retries,
            ),
            (
                "opesel_dead_jobs_total",
                "Jobs that ended dead.",
                &self.dead_jobs,
            ),
            (
                "opesel_promotions_total",
                "Jobs made available by their dependencies.",
                &self.promotions,
            ),
            (
                "opesel_stage2_jobs_avoided_total",
                "Stage-2 jobs the two-stage gate did not enqueue.",
                &self.stage2_jobs_avoided,
            ),
            (
                "opesel_sqlite_busy_total",
                "SQLITE_BUSY errors seen by the store.",
                &self.sqlite_busy,
            ),
            (
                "opesel_server_errors_total",
                "Responses with a 5xx status.",
                &self.server_errors,
            ),
            (
                "opesel_write_batches_total",
                "Write transactions committed together by the group-commit writer.",
                &self.write_batches,
            ),
            (
                "opesel_write_batch_requests_total",
                "Write requests carried by those transactions.",
                &self.write_batch_requests,
            ),
            (
                "opesel_pruned_jobs_total",
                "Terminal jobs whose specs and attempt error texts were pruned.",
                &self.pruned_jobs,
            ),
        ];
        for (name, help, c) in counters {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
            let _ = writeln!(out, "{name} {}", c.load(Ordering::Relaxed));
        }
        let _ = writeln!(
            out,
            "# HELP opesel_jobs Jobs by state.\n# TYPE opesel_jobs gauge"
        );
        for (state, n) in jobs_by_state {
            let _ = writeln!(out, "opesel_jobs{{state=\"{state}\"}} {n}");
        }
        out
    }
}
