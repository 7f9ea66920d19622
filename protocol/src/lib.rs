//! Wire types shared by the coordinator, the workers and the CLI: one place defines what goes
//! over HTTP so the three can never disagree about a field.
//!
//! Everything here is a plain serde type with no behaviour beyond parsing and small helpers;
//! the math lives in `ope`, storage and scheduling in `opesel-server`.
//!
//! Conventions that hold for every type:
//! - times are integers, **milliseconds since the Unix epoch** (fields named `*_at`), or
//!   durations in milliseconds (fields named `*_ms`);
//! - content hashes ([`ArtifactHash`]) are lowercase hex SHA-256 of the exact stored bytes; a
//!   dataset's id is the hash of its canonical JSON bytes, so one dataset is stored once;
//! - enums serialize in `snake_case` (except [`Convention`], whose names follow the CLI);
//! - every error response is an [`ErrorBody`].
//!
//! Where to look:
//! - [`ids`]: identifiers and the content hash newtype;
//! - [`error`]: the error body and its stable codes;
//! - [`jobs`]: job kinds and states, claim/heartbeat/complete/fail, each kind's spec and result;
//! - [`networks`]: the neural network settings a study carries into its jobs;
//! - [`studies`]: the study spec, status, gate decision and report;
//! - [`datasets`]: dataset upload and simulation requests and the dataset summary;
//! - [`simulations`]: simulations run as jobs, and the summary a worker reports of one;
//! - [`uncertainty`]: bootstrap settings, score intervals and diagnostics, selection and gate
//!   rules.
//! - [`views`]: read-only views for the dashboard (dataset statistics, workers, figures).
//!
//! # Endpoints (all JSON, all but health under a bearer token)
//!
//! | method & path | request | response |
//! |---|---|---|
//! | `POST /v1/datasets` | canonical dataset JSON (`ope::dataset::Dataset`) | [`datasets::DatasetInfo`] |
//! | `POST /v1/datasets/simulate` | [`datasets::SimulateRequest`] | [`datasets::DatasetInfo`] (201, simulated at once) or [`simulations::Simulation`] (202, run as a job) |
//! | `GET /v1/simulations/{id}` | | [`simulations::Simulation`] |
//! | `GET /v1/datasets/{id}` | | [`datasets::DatasetInfo`] |
//! | `GET /v1/datasets/{id}/stats` | | [`views::DatasetStats`] |
//! | `POST /v1/studies` | [`studies::StudySpec`] | [`studies::StudyStatus`] (201) |
//! | `GET /v1/studies` | `?limit=&offset=` | [`studies::StudyList`] |
//! | `GET /v1/studies/{id}` | | [`studies::StudyStatus`] |
//! | `GET /v1/studies/{id}/report` | | [`studies::StudyReport`] |
//! | `GET /v1/studies/{id}/figures` | | [`views::StudyFigures`] |
//! | `POST /v1/studies/{id}/cancel` | | [`studies::StudyStatus`] |
//! | `GET /v1/workers` | `?window_ms=` | [`views::WorkerList`] |
//! | `POST /v1/jobs/claim` | [`jobs::ClaimRequest`] | [`jobs::ClaimResponse`] |
//! | `POST /v1/jobs/{id}/heartbeat` | [`jobs::HeartbeatRequest`] | [`jobs::HeartbeatResponse`] |
//! | `POST /v1/jobs/{id}/complete` | [`jobs::CompleteRequest`] | [`jobs::CompleteResponse`] |
//! | `POST /v1/jobs/{id}/fail` | [`jobs::FailRequest`] | [`jobs::FailResponse`] |
//! | `POST /v1/jobs/{id}/release` | [`jobs::ReleaseRequest`] | [`jobs::ReleaseResponse`] |
//! | `GET /v1/jobs/{id}` | | [`jobs::JobInfo`] |
//! | `PUT /v1/artifacts/{sha256}` | raw bytes | [`jobs::ArtifactInfo`] |
//! | `GET /v1/artifacts/{sha256}` | | raw bytes |
//! | `GET /healthz`, `GET /readyz`, `GET /metrics`, `GET /openapi.json` | | |

pub mod datasets;
pub mod error;
pub mod ids;
pub mod jobs;
pub mod networks;
pub mod simulations;
pub mod studies;
pub mod uncertainty;
pub mod views;

pub use error::{ErrorBody, ErrorDetail};
pub use ids::{ArtifactHash, JobId, StudyId};

use serde::{Deserialize, Serialize};

/// Which data and estimator conventions to follow; mirrors `ope::dataset::Convention` (same
/// names on the wire) so that this crate need not depend on the math crate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "kebab-case")]
pub enum Convention {
    /// Nothing dropped, terminal steps masked. The default.
    #[default]
    Native,
    /// The reference study's conventions, quirks included.
    #[serde(rename = "tang-wiens-2021")]
    TangWiens2021,
}

/// Whether value functions, behaviour and dynamics models are tables over discrete states or
/// neural networks over the features. One choice per study keeps the candidates and the
/// estimators that judge them comparable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Approximator {
    /// Multi-layer perceptrons over the step features. The default.
    #[default]
    Neural,
    /// Tables indexed by the steps' discrete `state` (requires `n_states` in the dataset).
    Tabular,
}
