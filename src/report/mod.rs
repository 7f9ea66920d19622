//! Presenting a study's report: the plain-text summary and the main experiment's figures here,
//! the study's SVG figures and the what-if curves over α from the shared `opesel_figures` crate
//! (the coordinator's dashboard draws the same figures). Pure functions of an
//! `opesel_protocol` report, so the CLI can render a report fetched from any coordinator.

pub use opesel_figures::{curves, svg};
pub mod experiment_svg;
pub mod text;
