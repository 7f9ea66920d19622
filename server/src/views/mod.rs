//! Read-only views for the dashboard, as pure functions of what is stored: a dataset's
//! statistics ([`dataset`]), the report's figures ([`figures`]), and the workers the
//! coordinator has heard from ([`sightings`] keeps the claims it saw; the store has the rest).

pub mod dataset;
pub mod figures;
pub mod sightings;
