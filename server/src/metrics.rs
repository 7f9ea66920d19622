//! Counters exported at `/metrics` in the Prometheus text format. Counters live in memory
//! (they restart at zero, as Prometheus expects); gauges such as jobs by state are read from
//! the database at scrape time.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds, in seconds, of the latency histograms' buckets (`+Inf` is implicit): from
/// well under one fsync to a long-poll.
pub const LATENCY_BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0, 30.0,
];

/// A Prometheus histogram over [`LATENCY_BUCKETS`], lock-free.
#[derive(Debug, Default)]
pub struct Histogram {
    /// Observations per bucket (not cumulative; the last slot is `+Inf`).
    buckets: [AtomicU64; LATENCY_BUCKETS.len() + 1],
    count: AtomicU64,
    sum_ns: AtomicU64,
}

impl Histogram {
    /// Records one duration.
    pub fn observe(&self, d: Duration) {
        let secs = d.as_secs_f64();
        let i = LATENCY_BUCKETS
            .iter()
            .position(|&b| secs <= b)
            .unwrap_or(LATENCY_BUCKETS.len());
        self.buckets[i].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
    }

    /// Total of the observed durations (benchmarks turn it into a busy fraction).
    pub fn sum(&self) -> Duration {
        Duration::from_nanos(self.sum_ns.load(Ordering::Relaxed))
    }

    /// Number of observations.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// Appends the `_bucket` (cumulative), `_sum` and `_count` lines; `labels` is either
    /// empty or `key="value",` pairs ending in a comma.
    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let mut cumulative = 0;
        for (i, slot) in self.buckets.iter().enumerate() {
            cumulative += slot.load(Ordering::Relaxed);
            let le = LATENCY_BUCKETS
                .get(i)
                .map_or_else(|| "+Inf".to_owned(), |b| b.to_string());
            let _ = writeln!(out, "{name}_bucket{{{labels}le=\"{le}\"}} {cumulative}");
        }
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{}}}", labels.trim_end_matches(','))
        };
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9;
        let _ = writeln!(out, "{name}_sum{braces} {sum}");
        let count = self.count.load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_count{braces} {count}");
    }
}

/// Handling-time histograms of the worker endpoints.
#[derive(Debug, Default)]
pub struct RequestLatency {
    /// `POST /v1/jobs/claim`, including any long-poll wait the request asked for.
    pub claim: Histogram,
    /// `POST /v1/jobs/{id}/heartbeat`.
    pub heartbeat: Histogram,
    /// `POST /v1/jobs/{id}/complete`.
    pub complete: Histogram,
    /// `POST /v1/jobs/{id}/fail`.
    pub fail: Histogram,
}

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
    /// Simulations stopped because their client left before they finished.
    pub simulations_abandoned: AtomicU64,
    /// Simulations computing now (a gauge).
    pub simulations_running: AtomicU64,
    /// How long the worker endpoints took to answer.
    pub request_latency: RequestLatency,
    /// How long each group-committed write transaction held the write lock, from
    /// `BEGIN IMMEDIATE` to the end of its `COMMIT` (fsync included).
    pub write_transaction: Histogram,
    /// How long each of those transactions' final `COMMIT` took: the fsync, which says how
    /// much of the write path the disk costs.
    pub write_commit: Histogram,
    /// How long each write request waited in the writer's queue before its transaction
    /// began: the wait for the write lock, which grows when the writer is saturated.
    pub write_queue_wait: Histogram,
}

impl Metrics {
    /// Adds `n` to a counter.
    pub fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Ordering::Relaxed);
    }

    /// Renders the counters, and the given per-state job counts, as Prometheus text.
    pub fn render(&self, jobs_by_state: &[(String, u64)]) -> String {
        let mut out = String::new();
        let counters: [(&str, &str, &AtomicU64); 14] = [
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
            (
                "opesel_simulations_abandoned_total",
                "Simulations stopped because their client left.",
                &self.simulations_abandoned,
            ),
        ];
        for (name, help, c) in counters {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
            let _ = writeln!(out, "{name} {}", c.load(Ordering::Relaxed));
        }
        let _ = writeln!(
            out,
            "# HELP opesel_simulations_running Simulations computing now.\n# TYPE opesel_simulations_running gauge\nopesel_simulations_running {}",
            self.simulations_running.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP opesel_jobs Jobs by state.\n# TYPE opesel_jobs gauge"
        );
        for (state, n) in jobs_by_state {
            let _ = writeln!(out, "opesel_jobs{{state=\"{state}\"}} {n}");
        }
        let name = "opesel_request_duration_seconds";
        let _ = writeln!(
            out,
            "# HELP {name} Time to answer a worker request.\n# TYPE {name} histogram"
        );
        let l = &self.request_latency;
        for (endpoint, h) in [
            ("claim", &l.claim),
            ("heartbeat", &l.heartbeat),
            ("complete", &l.complete),
            ("fail", &l.fail),
        ] {
            h.render(&mut out, name, &format!("endpoint=\"{endpoint}\","));
        }
        let name = "opesel_write_transaction_seconds";
        let _ = writeln!(
            out,
            "# HELP {name} Write-lock hold time of each group-committed transaction, fsync included.\n# TYPE {name} histogram"
        );
        self.write_transaction.render(&mut out, name, "");
        let name = "opesel_write_commit_seconds";
        let _ = writeln!(
            out,
            "# HELP {name} Time of the COMMIT (fsync) ending each write transaction.\n# TYPE {name} histogram"
        );
        self.write_commit.render(&mut out, name, "");
        let name = "opesel_write_queue_wait_seconds";
        let _ = writeln!(
            out,
            "# HELP {name} Time a write request waited for the write lock (the writer's queue).\n# TYPE {name} histogram"
        );
        self.write_queue_wait.render(&mut out, name, "");
        out
    }
}
