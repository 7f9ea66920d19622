//! The store conformance suite: every guarantee the coordinator's storage makes, as one test
//! body per guarantee, run once per backend.
//!
//! The bodies talk to a [`Coordinator`] built over the backend under test (in process, with a
//! fake clock), so they exercise the workflow layer and the backend's primitives together,
//! exactly as the HTTP handlers do. [`conformance!`] expands each body into one `#[tokio::test]`
//! per backend of [`backends`]; adding a backend means adding it there. [`replicas`] holds
//! what only a database shared by several coordinators (PostgreSQL) can show.

mod artifact_files;
mod backends;
mod batches;
mod fixtures;
mod guarantees;
mod replicas;
mod simulations;
mod undefined;
mod waits;
