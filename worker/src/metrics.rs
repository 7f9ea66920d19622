//! The worker's own `/metrics`: what this process did and whether it is claiming.
//!
//! The coordinator sees a worker only through its requests; a worker that paused claiming
//! (its circuit breaker is open) simply stops asking. An operator needs to see that, and why,
//! on the worker itself: `opesel worker --metrics-listen ADDR` serves these counters in the
//! Prometheus text format, with how this worker loaded its datasets (parsed, from the binary
//! file on disk, from memory: [`crate::datasets`]). A few dozen lines of text do not justify a
//! metrics registry here.

use std::fmt::Write as _;
use std::sync::Arc;

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

use crate::worker::StatsSnapshot;
use crate::WorkerStats;

/// The counters of one snapshot in the Prometheus text format (version 0.0.4).
pub fn render(stats: &StatsSnapshot) -> String {
    let counters = [
        (
            "opesel_worker_jobs_claimed_total",
            "Jobs leased.",
            stats.claimed,
        ),
        (
            "opesel_worker_jobs_completed_total",
            "Results the coordinator acknowledged.",
            stats.completed,
        ),
        (
            "opesel_worker_jobs_failed_total",
            "Failures the coordinator acknowledged.",
            stats.failed,
        ),
        (
            "opesel_worker_jobs_cancelled_total",
            "Jobs stopped because the coordinator cancelled them.",
            stats.cancelled,
        ),
        (
            "opesel_worker_jobs_released_total",
            "Jobs released during shutdown.",
            stats.released,
        ),
        (
            "opesel_worker_jobs_stale_total",
            "Outcomes dropped because the lease had been lost.",
            stats.stale,
        ),
        (
            "opesel_worker_kernel_runs_total",
            "Kernel runs started.",
            stats.kernel_runs,
        ),
        (
            "opesel_worker_infrastructure_failures_total",
            "Failures of this worker's machine (cache or outbox unwritable).",
            stats.infrastructure_failures,
        ),
        (
            "opesel_worker_breaker_opened_total",
            "Times claiming was paused because this machine kept failing jobs.",
            stats.breaker_opened,
        ),
    ];
    let mut out = String::new();
    for (name, help, value) in counters {
        let _ = writeln!(
            out,
            "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}"
        );
    }
    let _ = writeln!(
        out,
        "# HELP opesel_worker_dataset_loads_total Dataset loads by where the dataset came from.\n# TYPE opesel_worker_dataset_loads_total counter"
    );
    let sources = [
        ("parse", stats.dataset_parses, stats.dataset_parse_micros),
        ("disk", stats.dataset_disk_hits, stats.dataset_disk_micros),
        (
            "memory",
            stats.dataset_memory_hits,
            stats.dataset_memory_micros,
        ),
    ];
    for (source, count, _) in sources {
        let _ = writeln!(
            out,
            "opesel_worker_dataset_loads_total{{source=\"{source}\"}} {count}"
        );
    }
    let _ = writeln!(
        out,
        "# HELP opesel_worker_dataset_load_seconds_total Wall seconds spent loading datasets, by source.\n# TYPE opesel_worker_dataset_load_seconds_total counter"
    );
    for (source, _, micros) in sources {
        let _ = writeln!(
            out,
            "opesel_worker_dataset_load_seconds_total{{source=\"{source}\"}} {}",
            micros as f64 / 1e6
        );
    }
    let _ = writeln!(
        out,
        "# HELP opesel_worker_dataset_cache_rejected_total Cached binary datasets that failed their checks and were rebuilt.\n# TYPE opesel_worker_dataset_cache_rejected_total counter\nopesel_worker_dataset_cache_rejected_total {}",
        stats.dataset_cache_rejected
    );
    let _ = writeln!(
        out,
        "# HELP opesel_worker_claiming_paused 1 while the circuit breaker holds claims back.\n# TYPE opesel_worker_claiming_paused gauge\nopesel_worker_claiming_paused {}",
        u8::from(stats.claiming_paused)
    );
    out
}

/// A router serving `GET /metrics` from the live counters.
pub fn router(stats: Arc<WorkerStats>) -> Router {
    Router::new().route(
        "/metrics",
        get(move || {
            let text = render(&stats.snapshot());
            async move {
                (
                    [(
                        header::CONTENT_TYPE,
                        "text/plain; version=0.0.4; charset=utf-8",
                    )],
                    text,
                )
                    .into_response()
            }
        }),
    )
}

/// Serves [`router`] on `listener` until the process ends.
pub async fn serve(
    listener: tokio::net::TcpListener,
    stats: Arc<WorkerStats>,
) -> std::io::Result<()> {
    axum::serve(listener, router(stats)).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_counter_and_the_pause_gauge_are_rendered_with_their_values() {
        let text = render(&StatsSnapshot {
            claimed: 5,
            infrastructure_failures: 3,
            breaker_opened: 1,
            claiming_paused: true,
            dataset_parses: 2,
            dataset_memory_hits: 7,
            dataset_disk_micros: 1_500_000,
            dataset_cache_rejected: 1,
            ..StatsSnapshot::default()
        });
        assert!(text.contains("\nopesel_worker_jobs_claimed_total 5\n"));
        assert!(text.contains("\nopesel_worker_infrastructure_failures_total 3\n"));
        assert!(text.contains("\nopesel_worker_breaker_opened_total 1\n"));
        assert!(text.contains("\nopesel_worker_claiming_paused 1\n"));
        assert!(text.contains("\nopesel_worker_dataset_loads_total{source=\"parse\"} 2\n"));
        assert!(text.contains("\nopesel_worker_dataset_loads_total{source=\"memory\"} 7\n"));
        assert!(text.contains("\nopesel_worker_dataset_load_seconds_total{source=\"disk\"} 1.5\n"));
        assert!(text.contains("\nopesel_worker_dataset_cache_rejected_total 1\n"));
        assert_eq!(text.matches("# TYPE ").count(), 13);
    }
}
