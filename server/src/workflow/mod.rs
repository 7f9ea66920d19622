//! The study workflow, written once for every backend.
//!
//! Every rule of a job's and a study's life lives here: which lease a write must hold, what a
//! result must look like to be recorded, which dependents a completion makes ready, when the
//! two-stage gate runs and whom it keeps, when a study is finished and whom it chose, what a
//! dead job takes down with it, and how a failed attempt is retried. The rules run inside one
//! transaction of a backend, through the narrow interface [`Tx`]: a backend adapter
//! (`store::sqlite`, and any other) implements its primitives with SQL and row mapping only,
//! and decides nothing.
//!
//! Each function takes the transaction, the scheduling [`Rules`] and an [`Effects`] tally. The
//! tally counts what happened (retries, dead jobs, expired leases, stage-2 jobs avoided) so the
//! caller can record the counters once the transaction committed, never before: a write that
//! rolls back leaves the metrics as they were.
//!
//! - [`claims`]: handing out a granted lease, burying a job whose spec cannot be read;
//! - [`leases`]: heartbeat, fail, release and the reaper (fencing, backoff, exhaustion);
//! - [`completion`]: checking a result against its job, recording it, promoting dependents,
//!   and what the study owes after it (the gate, the end);
//! - [`gate`]: the two-stage gate and the study's final choice;
//! - [`cascade`]: a dead job's dependents, cancellation and the end of a study;
//! - [`creation`]: a study planned and stored with its jobs, and a ready job's spec;
//! - [`retry`]: a failed study's dead and cancelled jobs run again;
//! - [`simulation`]: a simulation run as a job of no study, and the dataset its result registers.

pub mod cascade;
pub mod claims;
pub mod completion;
pub mod creation;
pub mod gate;
pub mod leases;
pub mod model;
pub mod retry;
pub mod simulation;
mod tx;

pub use model::{Effects, Rules};
pub use tx::Tx;
