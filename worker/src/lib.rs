//! The opesel worker: claims jobs from the coordinator, runs `ope` kernels, reports results.
//!
//! The worker owns execution and nothing else: it never touches the database, it talks to the
//! coordinator over HTTP only. Its building blocks:
//!
//! - [`cache`]: content-addressed artifacts on local disk, verified on every read and write;
//! - [`datasets`]: datasets parsed once per worker, kept in memory and in a compact binary
//!   form on disk;
//! - [`outbox`]: computed results kept on disk until the coordinator acknowledges them;
//! - [`cputime`]: the thread CPU time each result reports;
//! - [`backoff`]: exponential backoff with jitter for network faults;
//! - [`breaker`]: the circuit breaker that stops claiming while this machine fails jobs;
//! - [`cancel`]: the cooperative cancel flag job code polls;
//! - [`error`]: job failures classified as retryable or not;
//! - [`client`]: the coordinator's worker API over HTTP, errors classified for retrying;
//! - [`runner`]: the [`JobRunner`] seam between the claim loop and the kernels;
//! - [`worker`]: the claim loop, heartbeats, delivery and graceful shutdown;
//! - [`metrics`]: the worker's own `/metrics` (counters, whether claiming is paused);
//! - [`kinds`]: every job kind dispatched to its `ope` kernel ([`kinds::OpeRunner`]);
//! - [`artifacts`]: the byte formats of policies and models.

pub mod artifacts;
pub mod backoff;
pub mod breaker;
pub mod cache;
pub mod cancel;
pub mod client;
pub mod cputime;
pub mod datasets;
pub mod error;
pub mod kinds;
pub mod metrics;
pub mod outbox;
pub mod runner;
pub mod worker;

pub use cancel::CancelFlag;
pub use error::JobError;
pub use runner::{JobInputs, JobOutput, JobRunner, OutputArtifacts};
pub use worker::{
    StatsSnapshot, Worker, WorkerConfig, WorkerError, WorkerStats, DEFAULT_DATASET_MEMORY_BYTES,
};
