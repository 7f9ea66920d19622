//! The REST API: one composition function [`app`] that wires thin handlers to the
//! [`Coordinator`], plus authentication, body limits, request ids and the error shape.

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put, MethodRouter};
use axum::Router;

use opesel_protocol::jobs::WORKER_ID_HEADER;
use tracing::Instrument;

use crate::coordinator::Coordinator;
use crate::metrics::Metrics;

mod dashboard;
pub mod error;
pub mod extract;
mod handlers;
pub mod openapi;
mod views;

pub use error::{ApiError, RETRY_AFTER_SECONDS};

/// What every handler gets.
pub type AppState = Arc<Coordinator>;

/// One operation the router serves.
struct Operation {
    method: &'static str,
    path: &'static str,
    /// Whether a bearer token is required.
    auth: bool,
    handler: MethodRouter<AppState>,
}

/// Every operation the router serves; [`app`] is built from this list and nothing else, so
/// [`served_routes`] is exactly what the router answers.
fn operations(upload_limit: DefaultBodyLimit) -> Vec<Operation> {
    use openapi::paths as p;
    let op = |method, path, auth, handler| Operation {
        method,
        path,
        auth,
        handler,
    };
    vec![
        op(
            "post",
            p::DATASETS,
            true,
            post(handlers::upload_dataset).layer(upload_limit),
        ),
        op(
            "post",
            p::DATASETS_SIMULATE,
            true,
            post(handlers::simulate_dataset),
        ),
        op("get", p::DATASET, true, get(handlers::get_dataset)),
        op("get", p::DATASET_STATS, true, get(views::dataset_stats)),
        op("post", p::STUDIES, true, post(handlers::create_study)),
        op("get", p::STUDIES, true, get(handlers::list_studies)),
        op("get", p::STUDY, true, get(handlers::get_study)),
        op("get", p::STUDY_REPORT, true, get(handlers::study_report)),
        op("get", p::STUDY_FIGURES, true, get(views::study_figures)),
        op("post", p::STUDY_CANCEL, true, post(handlers::cancel_study)),
        op("get", p::WORKERS, true, get(views::workers)),
        op("post", p::JOBS_CLAIM, true, post(handlers::claim)),
        op("get", p::JOB, true, get(handlers::get_job)),
        op("post", p::JOB_HEARTBEAT, true, post(handlers::heartbeat)),
        op("post", p::JOB_COMPLETE, true, post(handlers::complete)),
        op("post", p::JOB_FAIL, true, post(handlers::fail)),
        op("post", p::JOB_RELEASE, true, post(handlers::release)),
        op(
            "put",
            p::ARTIFACT,
            true,
            put(handlers::put_artifact).layer(upload_limit),
        ),
        op("get", p::ARTIFACT, true, get(handlers::get_artifact)),
        op("get", p::METRICS, true, get(handlers::metrics)),
        op("get", p::HEALTHZ, false, get(handlers::healthz)),
        op("get", p::READYZ, false, get(handlers::readyz)),
        op("get", p::OPENAPI, false, get(handlers::openapi)),
    ]
}

/// `(method, path, needs a token)` of every operation the router serves (lowercase method).
pub fn served_routes() -> Vec<(&'static str, &'static str, bool)> {
    operations(DefaultBodyLimit::disable())
        .into_iter()
        .map(|o| (o.method, o.path, o.auth))
        .collect()
}

/// Builds the router from [`operations`]; paths are [`openapi::paths`] constants, and a test
/// checks every served operation against `/openapi.json` and requests every documented one.
pub fn app(state: AppState) -> Router {
    let mut protected = Router::new();
    let mut open = Router::new();
    for o in operations(DefaultBodyLimit::max(state.config.max_upload_bytes)) {
        // Two operations on one path merge into one method router.
        if o.auth {
            protected = protected.route(o.path, o.handler);
        } else {
            open = open.route(o.path, o.handler);
        }
    }
    let protected =
        protected.route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    open.merge(protected)
        .merge(dashboard::routes())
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

/// Gives every response an `x-request-id` (the client's, or a fresh one), every 503 a
/// `Retry-After` (whichever layer produced it), and counts 5xx.
///
/// The request runs inside an info-level `request` span carrying that id and the worker's
/// [`WORKER_ID_HEADER`] (when sent), so every log line of a handler, including the job
/// handlers' own spans with `job_id` and `attempt`, names the request and the worker. The
/// fields borrow from the request; nothing is formatted unless a subscriber wants the span.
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
    let span = tracing::info_span!(
        "request",
        request_id = id.to_str().unwrap_or("-"),
        worker_id = tracing::field::Empty,
    );
    if let Some(worker) = req
        .headers()
        .get(WORKER_ID_HEADER)
        .and_then(|v| v.to_str().ok())
        .filter(|w| w.len() <= 200)
    {
        span.record("worker_id", worker);
    }
    let mut resp = next.run(req).instrument(span).await;
    if resp.status().is_server_error() {
        Metrics::add(&state.metrics.server_errors, 1);
    }
    if resp.status() == StatusCode::SERVICE_UNAVAILABLE
        && !resp.headers().contains_key(header::RETRY_AFTER)
    {
        resp.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECONDS));
    }
    resp.headers_mut().insert("x-request-id", id);
    resp
}
