//! `POST /v1/datasets/simulate` and `GET /v1/simulations/{id}`: a small simulation answered
//! with its dataset (201, or 200 when it was stored already), a larger one with the
//! simulation a worker runs (202), read until it is done or failed.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use opesel_protocol::datasets::SimulateRequest;
use opesel_protocol::simulations::{Simulation, SimulationId};

use super::error::ApiError;
use super::extract::{AppJson, PathParam};
use super::handlers::hash;
use super::AppState;
use crate::coordinator::Simulated;

pub(super) async fn simulate_dataset(
    State(c): State<AppState>,
    AppJson(req): AppJson<SimulateRequest>,
) -> Result<Response, ApiError> {
    Ok(match c.simulate(req).await? {
        Simulated::Inline(info) => {
            let status = if info.created {
                StatusCode::CREATED
            } else {
                StatusCode::OK
            };
            (status, Json(info)).into_response()
        }
        Simulated::Job(simulation) => (StatusCode::ACCEPTED, Json(simulation)).into_response(),
    })
}

pub(super) async fn get_simulation(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<Simulation>, ApiError> {
    let id = SimulationId(hash("id", &id)?);
    c.simulation(id.clone())
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("simulation {id} not found")))
}
