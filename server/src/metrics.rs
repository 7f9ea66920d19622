//! Counters exported at `/metrics` in the Prometheus text format. Counters live in memory
//! (they restart at zero, as Prometheus expects); gauges such as jobs by state are read from
//! the database at scrape time.
//!
//! The values are plain atomics that every layer (store, workflow, handlers) adds to without
//! locks; at each scrape a `prometheus-client` collector reads them and the library writes the
//! registry in the text format (names, help, types, labels, cumulative buckets, `+Inf`), so
//! none of that format is written by hand here.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, MetricEncoder, NoLabelSet};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;

/// The `Content-Type` of `/metrics`: the Prometheus text format, version 0.0.4.
pub const CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;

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

    /// Writes the histogram (per-bucket counts; the encoder makes them cumulative and adds
    /// `_sum` and `_count`).
    fn encode(&self, mut encoder: MetricEncoder) -> Result<(), std::fmt::Error> {
        let buckets: Vec<(f64, u64)> = LATENCY_BUCKETS
            .iter()
            .copied()
            .chain([f64::INFINITY])
            .zip(self.buckets.iter().map(|b| b.load(Ordering::Relaxed)))
            .collect();
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9;
        let count = buckets.iter().map(|(_, n)| n).sum();
        encoder.encode_histogram::<NoLabelSet>(sum, count, &buckets, None)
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
    /// Stage-2 jobs the two-stage gate did not enqueue (FQE refits included).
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
    /// Artifact files whose bytes did not match their hash (or were missing) when read.
    pub artifact_files_damaged: AtomicU64,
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
    pub fn render(self: &Arc<Self>, jobs_by_state: &[(String, u64)]) -> String {
        let mut registry = Registry::default();
        registry.register_collector(Box::new(Scrape {
            metrics: Arc::clone(self),
            jobs_by_state: jobs_by_state.to_vec(),
        }));
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut out, &registry);
        out
    }
}

/// One scrape: the counters as they are now and the job counts just read.
#[derive(Debug)]
struct Scrape {
    metrics: Arc<Metrics>,
    jobs_by_state: Vec<(String, u64)>,
}

impl Collector for Scrape {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let m = &*self.metrics;
        // Names without `_total`: the encoder appends it to counters.
        let counters: [(&str, &str, &AtomicU64); 14] = [
            ("opesel_claims", "Jobs leased.", &m.claims),
            ("opesel_completions", "Results recorded.", &m.completions),
            (
                "opesel_lease_expiries",
                "Leases that expired and were reaped.",
                &m.lease_expiries,
            ),
            (
                "opesel_fenced_writes",
                "Writes rejected with 409 for a stale lease.",
                &m.fenced_writes,
            ),
            (
                "opesel_retries",
                "Attempts that ended retryable.",
                &m.retries,
            ),
            ("opesel_dead_jobs", "Jobs that ended dead.", &m.dead_jobs),
            (
                "opesel_promotions",
                "Jobs made available by their dependencies.",
                &m.promotions,
            ),
            (
                "opesel_stage2_jobs_avoided",
                "Stage-2 jobs the two-stage gate did not enqueue (FQE refits included).",
                &m.stage2_jobs_avoided,
            ),
            (
                "opesel_sqlite_busy",
                "SQLITE_BUSY errors seen by the store.",
                &m.sqlite_busy,
            ),
            (
                "opesel_server_errors",
                "Responses with a 5xx status.",
                &m.server_errors,
            ),
            (
                "opesel_write_batches",
                "Write transactions committed together by the group-commit writer.",
                &m.write_batches,
            ),
            (
                "opesel_write_batch_requests",
                "Write requests carried by those transactions.",
                &m.write_batch_requests,
            ),
            (
                "opesel_pruned_jobs",
                "Terminal jobs whose specs and attempt error texts were pruned.",
                &m.pruned_jobs,
            ),
            (
                "opesel_simulations_abandoned",
                "Simulations stopped because their client left.",
                &m.simulations_abandoned,
            ),
        ];
        for (name, help, c) in counters {
            let counter = ConstCounter::new(c.load(Ordering::Relaxed));
            counter.encode(encoder.encode_descriptor(
                name,
                help,
                None,
                counter.metric_type(),
            )?)?;
        }
        let damaged = ConstCounter::new(m.artifact_files_damaged.load(Ordering::Relaxed));
        damaged.encode(encoder.encode_descriptor(
            "opesel_artifact_files_damaged",
            "Artifact files whose bytes did not match their hash (or were missing) when read.",
            None,
            damaged.metric_type(),
        )?)?;
        let running = ConstGauge::new(gauge(m.simulations_running.load(Ordering::Relaxed)));
        running.encode(encoder.encode_descriptor(
            "opesel_simulations_running",
            "Simulations computing now.",
            None,
            MetricType::Gauge,
        )?)?;
        let mut jobs =
            encoder.encode_descriptor("opesel_jobs", "Jobs by state.", None, MetricType::Gauge)?;
        for (state, n) in &self.jobs_by_state {
            ConstGauge::new(gauge(*n)).encode(jobs.encode_family(&[("state", state.as_str())])?)?;
        }
        let l = &m.request_latency;
        let mut requests = encoder.encode_descriptor(
            "opesel_request_duration_seconds",
            "Time to answer a worker request.",
            None,
            MetricType::Histogram,
        )?;
        for (endpoint, h) in [
            ("claim", &l.claim),
            ("heartbeat", &l.heartbeat),
            ("complete", &l.complete),
            ("fail", &l.fail),
        ] {
            h.encode(requests.encode_family(&[("endpoint", endpoint)])?)?;
        }
        for (name, help, h) in [
            (
                "opesel_write_transaction_seconds",
                "Write-lock hold time of each group-committed transaction, fsync included.",
                &m.write_transaction,
            ),
            (
                "opesel_write_commit_seconds",
                "Time of the COMMIT (fsync) ending each write transaction.",
                &m.write_commit,
            ),
            (
                "opesel_write_queue_wait_seconds",
                "Time a write request waited for the write lock (the writer's queue).",
                &m.write_queue_wait,
            ),
        ] {
            h.encode(encoder.encode_descriptor(name, help, None, MetricType::Histogram)?)?;
        }
        Ok(())
    }
}

/// A count as a gauge's value (saturating; counts never come near `i64::MAX`).
fn gauge(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}
