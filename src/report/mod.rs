//! Presenting a study's report: the plain-text summary, the SVG figures, and the what-if
//! curves over α both draw on. Pure functions of an `opesel_protocol` report, so the CLI can
//! render a report fetched from any coordinator.

pub mod curves;
pub mod experiment_svg;
#[cfg(test)]
pub mod sample;
pub mod svg;
pub mod text;
