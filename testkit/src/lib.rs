//! The test kit that the server, worker and end-to-end tests share (as a dev-dependency):
//! one way to start a coordinator, talk to it and wait on it, so a guarantee is tested the
//! same way wherever it is tested.
//!
//! - [`serve`]: a coordinator in the test's own process, on a loopback port;
//! - [`processes`]: the real `opesel` binary as child processes (server, worker, CLI);
//! - [`client`]: a typed client for the study API;
//! - [`fixtures`]: simulated episodes, policy networks and the small studies most tests run;
//! - [`wait`]: bounded polling;
//! - [`measure`]: latency percentiles and process CPU and memory for the measurements;
//! - [`postgres`]: a throwaway PostgreSQL cluster started from the distribution's binaries,
//!   one per test binary, with a fresh database per test and the skip rule for machines
//!   without PostgreSQL ([`postgres::postgres_or_skip`]).
//!
//! Which harness a new test uses follows from what it must reach. A guarantee of the HTTP API
//! (a refusal, a lease, a view) goes in `server/tests/api/`, whose `TestApp` serves a
//! coordinator in process ([`serve::Served`]) on a fresh SQLite file with a fake clock, so
//! time moves only when the test says so; a guarantee of the store goes in
//! `server/tests/conformance/`, which runs each body once per backend. Workers against a real
//! coordinator, with the workers' own runners, stats and shutdown in reach, go in
//! `worker/tests/cluster.rs` ([`serve::Served`], [`client::Api`], [`wait::until`]). Anything a
//! user or operator does with the `opesel` binary, or that needs real processes to be killed
//! and restarted, goes in the root `tests/` with [`processes`]; a test there that drives the
//! API rather than the CLI talks to it through [`client::Api`]. A measurement, which reports
//! figures rather than asserting them, is an ignored test or a bench and reads its figures
//! with [`measure`].

pub mod client;
pub mod fixtures;
pub mod measure;
pub mod postgres;
pub mod processes;
pub mod serve;
pub mod wait;
