//! Presenting a study's report graphically: the what-if curves over α and the SVG figures
//! drawn from them and from the scores' intervals. Pure functions of an `opesel_protocol`
//! report, so the CLI (which writes the figures to files) and the coordinator (which inlines
//! them in its dashboard) draw the same pictures from the same code.

pub mod curves;
#[cfg(any(test, feature = "sample"))]
pub mod sample;
pub mod svg;
pub mod uncertainty;
