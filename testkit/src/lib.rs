//! The test kit that the server, worker and end-to-end tests share (as a dev-dependency):
//! one way to start a coordinator, talk to it and wait on it, so a guarantee is tested the
//! same way wherever it is tested.
//!
//! - [`serve`]: a coordinator in the test's own process, on a loopback port;
//! - [`processes`]: the real `opesel` binary as child processes (server, worker, CLI);
//! - [`client`]: a typed client for the study API;
//! - [`fixtures`]: simulated episodes and the small tabular study most tests run;
//! - [`wait`]: bounded polling;
//! - [`postgres`]: a throwaway PostgreSQL cluster started from the distribution's binaries,
//!   one per test binary, with a fresh database per test and the skip rule for machines
//!   without PostgreSQL ([`postgres::postgres_or_skip`]).

pub mod client;
pub mod fixtures;
pub mod postgres;
pub mod processes;
pub mod serve;
pub mod wait;
