//! The REST API: one composition function [`app`] that wires thin handlers to the
//! [`Coordinator`], plus authentication, body limits, request ids and the error shape.

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::Router;

use crate::coordinator::Coordinator;
use crate::metrics::Metrics;

pub mod error;
pub mod extract;
mod handlers;
pub mod openapi;

pub use error::ApiError;

/// What every handler gets.
pub type AppState = Arc<Coordinator>;

/// Builds the router. Paths come from [`openapi::ROUTES`]' constants so the document and the
/// router cannot drift apart (a test requests every documented route).
pub fn app(state: AppState) -> Router {
    use openapi::paths as p;
    let upload_limit = DefaultBodyLimit::max(state.config.max_upload_bytes);
    let protected = Router::new()
        .route(
            p::DATASETS,
            post(handlers::upload_dataset).layer(upload_limit),
        )
        .route(p::DATASETS_SIMULATE, post(handlers::simulate_dataset))
        .route(p::DATASET, get(handlers::get_dataset))
        .route(
            p::STUDIES,
            post(handlers::create_study).get(handlers::list_studies),
        )
        .route(p::STUDY, get(handlers::get_study))
        .route(p::STUDY_REPORT, get(handlers::study_report))
        .route(p::STUDY_CANCEL, post(handlers::cancel_study))
        .route(p::JOBS_CLAIM, post(handlers::claim))
        .route(p::JOB, get(handlers::get_job))
        .route(p::JOB_HEARTBEAT, post(handlers::heartbeat))
        .route(p::JOB_COMPLETE, post(handlers::complete))
        .route(p::JOB_FAIL, post(handlers::fail))
        .route(p::JOB_RELEASE, post(handlers::release))
        .route(
            p::ARTIFACT,
            put(handlers::put_artifact)
                .layer(upload_limit)
                .get(handlers::get_artifact),
        )
        .route(p::METRICS, get(handlers::metrics))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    Router::new()
        .route(p::HEALTHZ, get(handlers::healthz))
        .route(p::READYZ, get(handlers::readyz))
        .route(p::OPENAPI, get(handlers::openapi))
        .merge(protected)
        .fallback(no_route)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(middleware::from_fn_with_state(state.clone(), request_id))
        .with_state(state)
}

async fn no_route() -> ApiError {
    ApiError::NotFound("no such route".into())
}

async fn method_not_allowed() -> Response {
    let body = opesel_protocol::ErrorBody::new(
        "method_not_allowed",
        "this route does not accept that method",
        None,
    );
    (StatusCode::METHOD_NOT_ALLOWED, axum::Json(body)).into_response()
}

/// Compares in time independent of where the strings differ, so a token cannot be guessed
/// byte by byte from response times.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Accepts a request whose `Authorization: Bearer T` names any configured token (several are
/// accepted so tokens can be rotated without downtime). With no token configured nothing is
/// accepted.
async fn require_token(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let presented = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    let ok = presented.is_some_and(|t| {
        state.config.tokens.iter().fold(false, |acc, known| {
            acc | constant_time_eq(known.as_bytes(), t.as_bytes())
        })
    });
    if !ok {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}

/// Gives every response an `x-request-id` (the client's, or a fresh one) and counts 5xx.
async fn request_id(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let id = req
        .headers()
        .get("x-request-id")
        .cloned()
        .filter(|v| v.len() <= 128)
        .unwrap_or_else(|| {
            HeaderValue::from_str(&uuid::Uuid::new_v4().to_string())
                .unwrap_or(HeaderValue::from_static("-"))
        });
    let mut resp = next.run(req).await;
    if resp.status().is_server_error() {
        Metrics::add(&state.metrics.server_errors, 1);
    }
    resp.headers_mut().insert("x-request-id", id);
    resp
}
