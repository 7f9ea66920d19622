//! The test kit that the server, worker and end-to-end tests share (as a dev-dependency).
//!
//! - [`postgres`]: a throwaway PostgreSQL cluster started from the distribution's binaries,
//!   one per test binary, with a fresh database per test and the skip rule for machines
//!   without PostgreSQL ([`postgres::postgres_or_skip`]).

pub mod postgres;
