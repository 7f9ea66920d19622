//! The dashboard at `/`: one HTML shell, one script and one style sheet, embedded in the
//! binary. The shell carries no data: the script signs in with a bearer token kept in the
//! tab's `sessionStorage` and reads everything from the `/v1` API with it, so the pages need no
//! authentication of their own and a token never appears in a URL.
//!
//! Every response carries a strict Content-Security-Policy: scripts, styles and fetches from
//! this origin only, no inline script or style, no frames, no third-party request.
//!
//! A browser asking for a page at a path no route serves gets the shell with status 404, and
//! the script draws the not-found page; API clients and every `/v1/` path get the JSON 404.

use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::AppState;

const INDEX_HTML: &str = include_str!("../../dashboard/index.html");
const APP_JS: &str = include_str!("../../dashboard/app.js");
const APP_CSS: &str = include_str!("../../dashboard/app.css");
const FAVICON_SVG: &str = include_str!("../../dashboard/favicon.svg");

/// The policy of every dashboard response.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
     style-src 'self'; img-src 'self'; connect-src 'self'; base-uri 'none'; \
     form-action 'none'; frame-ancestors 'none'";

/// The pages (each is the same shell; the script draws the page its path names) and assets.
pub const PAGES: &[&str] = &["/", "/studies/{id}", "/datasets/{id}", "/workers"];

/// The dashboard's routes; they need no token (they hold no data).
pub(super) fn routes() -> Router<AppState> {
    let mut r = Router::new();
    for page in PAGES {
        r = r.route(page, get(index));
    }
    r.route("/assets/app.js", get(app_js))
        .route("/assets/app.css", get(app_css))
        .route("/favicon.ico", get(favicon))
        .route("/assets/favicon.svg", get(favicon))
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    let headers: [(HeaderName, HeaderValue); 7] = [
        (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        ),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ),
        (
            HeaderName::from_static("cross-origin-opener-policy"),
            HeaderValue::from_static("same-origin"),
        ),
        // Small enough to send every time; a new binary's assets are never served stale.
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    (headers, body).into_response()
}

async fn index() -> Response {
    index_response()
}

/// Marks a response as the dashboard's own page, so the API's error rewriting (which turns any
/// non-JSON error into the JSON error shape) leaves the not-found shell alone.
#[derive(Clone, Copy, Debug)]
pub(super) struct DashboardPage;

/// The answer to a path no route serves, when a browser asks for a page: the shell with status
/// 404, whose script draws the not-found page (so a mistyped dashboard URL shows that page,
/// never a JSON body or a blank screen). `None` for everything else — any path under `/v1/`,
/// any method but GET and HEAD, and any client that does not ask for HTML — which keeps the
/// API's JSON error shape.
pub(super) fn not_found_page(method: &Method, uri: &Uri, headers: &HeaderMap) -> Option<Response> {
    let path = uri.path();
    let api = path == "/v1" || path.starts_with("/v1/");
    let wants_html = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|m| m.split(';').next().is_some_and(|t| t.trim() == "text/html"));
    if api || !(method == Method::GET || method == Method::HEAD) || !wants_html {
        return None;
    }
    let mut resp = index_response();
    *resp.status_mut() = StatusCode::NOT_FOUND;
    resp.extensions_mut().insert(DashboardPage);
    Some(resp)
}

fn index_response() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

async fn app_js() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

async fn app_css() -> Response {
    asset("text/css; charset=utf-8", APP_CSS)
}

async fn favicon() -> Response {
    asset("image/svg+xml", FAVICON_SVG)
}
