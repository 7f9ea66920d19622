//! The REST API: one composition function [`app`] that wires thin handlers to the
//! [`Coordinator`], plus authentication, body limits, request ids and spans (tower-http) and
//! the error shape.

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put, MethodRouter};
use axum::Router;

use opesel_protocol::jobs::WORKER_ID_HEADER;
use tower::ServiceBuilder;
use tower_http::request_id::{PropagateRequestIdLayer, RequestId, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::coordinator::Coordinator;
use crate::metrics::Metrics;
use auth::{Access, Roles, Tokens};

pub mod auth;
pub mod dashboard;
pub mod error;
pub mod extract;
mod handlers;
pub mod openapi;
mod simulations;
mod streams;
mod views;

pub use error::{ApiError, RETRY_AFTER_SECONDS};

/// What every handler gets.
pub type AppState = Arc<Coordinator>;

/// One operation the router serves.
struct Operation {
    method: &'static str,
    path: &'static str,
    /// Who may call it.
    access: Access,
    handler: MethodRouter<AppState>,
}

/// Every operation the router serves; [`app`] is built from this list and nothing else, so
/// [`served_routes`] is exactly what the router answers.
fn operations(upload_limit: DefaultBodyLimit) -> Vec<Operation> {
    use openapi::paths as p;
    use Access::{Any, Client, Open, Worker};
    let op = |method, path, access, handler| Operation {
        method,
        path,
        access,
        handler,
    };
    vec![
        op(
            "post",
            p::DATASETS,
            Client,
            post(handlers::upload_dataset).layer(upload_limit),
        ),
        op(
            "post",
            p::DATASETS_SIMULATE,
            Client,
            post(simulations::simulate_dataset),
        ),
        op(
            "get",
            p::SIMULATION,
            Client,
            get(simulations::get_simulation),
        ),
        op("get", p::DATASET, Any, get(handlers::get_dataset)),
        op("get", p::DATASET_STATS, Client, get(views::dataset_stats)),
        op("post", p::STUDIES, Client, post(handlers::create_study)),
        op("get", p::STUDIES, Client, get(handlers::list_studies)),
        op("get", p::STUDY, Client, get(handlers::get_study)),
        op("get", p::STUDY_REPORT, Client, get(handlers::study_report)),
        op("get", p::STUDY_FIGURES, Client, get(views::study_figures)),
        op(
            "post",
            p::STUDY_CANCEL,
            Client,
            post(handlers::cancel_study),
        ),
        op("post", p::STUDY_RETRY, Client, post(handlers::retry_study)),
        op("get", p::WORKERS, Client, get(views::workers)),
        op("post", p::JOBS_CLAIM, Worker, post(handlers::claim)),
        op("get", p::JOB, Any, get(handlers::get_job)),
        op("post", p::JOB_HEARTBEAT, Worker, post(handlers::heartbeat)),
        op("post", p::JOB_COMPLETE, Worker, post(handlers::complete)),
        op("post", p::JOB_FAIL, Worker, post(handlers::fail)),
        op("post", p::JOB_RELEASE, Worker, post(handlers::release)),
        // Workers store what they compute; clients upload the policies of their studies.
        op(
            "put",
            p::ARTIFACT,
            Any,
            put(handlers::put_artifact).layer(upload_limit),
        ),
        op("get", p::ARTIFACT, Any, get(handlers::get_artifact)),
        op("get", p::METRICS, Any, get(handlers::metrics)),
        op("get", p::HEALTHZ, Open, get(handlers::healthz)),
        op("get", p::READYZ, Open, get(handlers::readyz)),
        op("get", p::OPENAPI, Open, get(handlers::openapi)),
    ]
}

/// `(method, path, needs a token)` of every operation the router serves (lowercase method).
pub fn served_routes() -> Vec<(&'static str, &'static str, bool)> {
    operations(DefaultBodyLimit::disable())
        .into_iter()
        .map(|o| (o.method, o.path, o.access != Access::Open))
        .collect()
}

/// `(method, path, who may call it)` of every operation the router serves.
pub fn route_access() -> Vec<(&'static str, &'static str, Access)> {
    operations(DefaultBodyLimit::disable())
        .into_iter()
        .map(|o| (o.method, o.path, o.access))
        .collect()
}

/// Builds the router from [`operations`]; paths are [`openapi::paths`] constants, and a test
/// checks every served operation against `/openapi.json` and requests every documented one.
pub fn app(state: AppState) -> Router {
    let tokens = Arc::new(Tokens::of(&state.config));
    let mut open = Router::new();
    for o in operations(DefaultBodyLimit::max(state.config.max_upload_bytes)) {
        // Two operations on one path merge into one method router; each keeps its own check.
        let handler = if o.access == Access::Open {
            o.handler
        } else {
            o.handler.route_layer(middleware::from_fn_with_state(
                (tokens.clone(), o.access),
                require_token,
            ))
        };
        open = open.route(o.path, handler);
    }
    let router = open
        .merge(dashboard::routes())
        .fallback(no_route)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes));
    around(router, state.clone()).with_state(state)
}

/// A path no route serves: the dashboard's not-found page for a browser asking for a page,
/// the JSON 404 for everything else (every `/v1/` path included).
async fn no_route(method: Method, uri: Uri, headers: HeaderMap) -> Response {
    dashboard::not_found_page(&method, &uri, &headers)
        .unwrap_or_else(|| ApiError::NotFound("no such route".into()).into_response())
}

async fn method_not_allowed() -> Response {
    let body = opesel_protocol::ErrorBody::new(
        "method_not_allowed",
        "this route does not accept that method",
        None,
    );
    (StatusCode::METHOD_NOT_ALLOWED, axum::Json(body)).into_response()
}

/// Lets a request through when its bearer token grants a role that may use the operation
/// (see [`auth`]): 401 without a valid token, 403 with a valid one of the wrong role. With no
/// token configured nothing is accepted.
async fn require_token(
    State((tokens, access)): State<(Arc<Tokens>, Access)>,
    req: Request,
    next: Next,
) -> Response {
    let roles = tokens.roles(req.headers());
    if roles.allow(access) {
        return next.run(req).await;
    }
    if roles == Roles::default() {
        ApiError::Unauthorized.into_response()
    } else {
        ApiError::Forbidden(match access {
            Access::Worker => "this operation needs a worker token",
            _ => "this operation needs a client token",
        })
        .into_response()
    }
}

/// Rewrites an error answer that is not JSON (a rejection produced by a layer or extractor
/// outside our own types) into the JSON error shape, so clients parse one shape only.
fn json_errors(resp: Response) -> Response {
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    let page = resp
        .extensions()
        .get::<dashboard::DashboardPage>()
        .is_some();
    if !(status.is_client_error() || status.is_server_error()) || is_json || page {
        return resp;
    }
    let code = match status {
        StatusCode::NOT_FOUND => opesel_protocol::error::codes::NOT_FOUND,
        StatusCode::PAYLOAD_TOO_LARGE => opesel_protocol::error::codes::PAYLOAD_TOO_LARGE,
        StatusCode::SERVICE_UNAVAILABLE => opesel_protocol::error::codes::UNAVAILABLE,
        s if s.is_server_error() => opesel_protocol::error::codes::INTERNAL,
        _ => opesel_protocol::error::codes::INVALID_INPUT,
    };
    let message = status.canonical_reason().unwrap_or("error").to_lowercase();
    let (mut parts, _) = resp.into_parts();
    let body = opesel_protocol::ErrorBody::new(code, message, None);
    let mut fresh = (status, axum::Json(body)).into_response();
    for (name, value) in parts.headers.drain().filter_map(|(n, v)| Some((n?, v))) {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            fresh.headers_mut().insert(name, value);
        }
    }
    fresh
}

/// The header naming a request: the client's when it sends one, else a fresh UUID; echoed on
/// every response and recorded in the request's span.
pub const REQUEST_ID_HEADER: HeaderName = HeaderName::from_static("x-request-id");

/// The longest request id kept from a client; a longer one is replaced by a fresh id.
const MAX_REQUEST_ID_LEN: usize = 128;

/// Fresh request ids: a UUID v4, unless the client sent a usable one (see [`keep_request_id`]).
#[derive(Clone, Copy, Default)]
struct MakeRequestId;

impl tower_http::request_id::MakeRequestId for MakeRequestId {
    fn make_request_id<B>(&mut self, _: &axum::http::Request<B>) -> Option<RequestId> {
        HeaderValue::from_str(&uuid::Uuid::new_v4().to_string())
            .ok()
            .map(RequestId::new)
    }
}

/// Drops a client's request id that is too long to log, so a fresh one replaces it.
async fn keep_request_id(mut req: Request, next: Next) -> Response {
    if req
        .headers()
        .get(&REQUEST_ID_HEADER)
        .is_some_and(|v| v.len() > MAX_REQUEST_ID_LEN)
    {
        req.headers_mut().remove(&REQUEST_ID_HEADER);
    }
    next.run(req).await
}

/// The info-level `request` span every request runs in, carrying its id and the worker's
/// [`WORKER_ID_HEADER`] (when sent), so every log line of a handler, including the job
/// handlers' own spans with `job_id` and `attempt`, names the request and the worker.
fn request_span<B>(req: &axum::http::Request<B>) -> tracing::Span {
    let id = req
        .extensions()
        .get::<RequestId>()
        .and_then(|id| id.header_value().to_str().ok())
        .unwrap_or("-");
    let span = tracing::info_span!(
        "request",
        request_id = id,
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
    span
}

/// The request id, span and answer-shaping layers around the router: `x-request-id` set
/// (tower-http's `SetRequestIdLayer`) and echoed (`PropagateRequestIdLayer`), the request's
/// span (`TraceLayer`, which also logs each request's end at debug level and each 5xx as an
/// error), then [`answer_shape`].
fn around(router: Router<AppState>, state: AppState) -> Router<AppState> {
    router
        .layer(middleware::from_fn_with_state(state, answer_shape))
        .layer(
            ServiceBuilder::new()
                .layer(middleware::from_fn(keep_request_id))
                .layer(SetRequestIdLayer::new(REQUEST_ID_HEADER, MakeRequestId))
                .layer(PropagateRequestIdLayer::new(REQUEST_ID_HEADER))
                .layer(
                    TraceLayer::new_for_http()
                        .make_span_with(request_span)
                        .on_request(()),
                ),
        )
}

/// Gives every error answer the JSON error shape, every 503 a `Retry-After` (whichever layer
/// produced it), and counts 5xx.
async fn answer_shape(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let mut resp = json_errors(next.run(req).await);
    if resp.status().is_server_error() {
        Metrics::add(&state.metrics.server_errors, 1);
    }
    if resp.status() == StatusCode::SERVICE_UNAVAILABLE
        && !resp.headers().contains_key(header::RETRY_AFTER)
    {
        resp.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECONDS));
    }
    resp
}
