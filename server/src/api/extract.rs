//! Extractors that answer in our error shape instead of axum's plain-text rejections.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use serde::de::DeserializeOwned;

use super::error::ApiError;
use super::AppState;

/// A JSON body. Malformed JSON → 400 `invalid_json`; a well-formed body of the wrong shape →
/// 422 `invalid_input` naming the field (`selection.alpha`); too large → 413. The content
/// type is not enforced, so `curl -d @file` works.
pub struct AppJson<T>(pub T);

impl<T: DeserializeOwned> FromRequest<AppState> for AppJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let limit = state.config.max_body_bytes;
        let bytes = body_bytes(req, state, limit).await?;
        parse_json(&bytes).map(AppJson)
    }
}

/// The body; over `limit` (the one the route's layer enforces) is a 413 that names it.
/// (Uploads are streamed instead: `streams::receive`.)
async fn body_bytes(req: Request, state: &AppState, limit: usize) -> Result<Bytes, ApiError> {
    Bytes::from_request(req, state).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge { limit }
        } else {
            ApiError::BadJson {
                message: format!("could not read the request body: {r}"),
                field: None,
            }
        }
    })
}

/// Parses JSON with the path of the failing field.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let parsed: Result<T, _> = serde_path_to_error::deserialize(&mut de);
    let value = parsed.map_err(|e| {
        let inner = e.inner();
        let path = e.path().to_string();
        let message = inner.to_string();
        if inner.is_syntax() || inner.is_eof() {
            return ApiError::BadJson {
                message,
                field: None,
            };
        }
        // "missing field `x`" and "unknown field `x`" are reported at the parent; name the
        // field itself.
        let named = ["missing field `", "unknown field `"]
            .iter()
            .find_map(|p| message.strip_prefix(p))
            .and_then(|rest| rest.split('`').next());
        let field = match (path.as_str(), named) {
            (".", Some(m)) => m.to_owned(),
            (p, Some(m)) if p == m || p.ends_with(&format!(".{m}")) => p.to_owned(),
            (p, Some(m)) => format!("{p}.{m}"),
            (".", None) => String::new(),
            (p, None) => p.to_owned(),
        };
        ApiError::Invalid {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: opesel_protocol::error::codes::INVALID_INPUT,
            message,
            field: (!field.is_empty()).then_some(field),
        }
    })?;
    de.end().map_err(|e| ApiError::BadJson {
        message: e.to_string(),
        field: None,
    })?;
    Ok(value)
}

/// The one parameter of a path such as `/v1/jobs/{id}`, as its raw text, with its name.
///
/// Ids have one spelling each (digits, a hyphenated lowercase UUID, lowercase hex), none of
/// which needs percent-encoding, so a path with a `%` is refused rather than decoded: `%31`
/// must not name job 1. Every rejection is a 400 in the JSON error shape, never axum's plain
/// text.
pub struct PathParam {
    /// The parameter's name in the route (`id`, `sha256`).
    pub name: &'static str,
    /// Its text, exactly as in the URL.
    pub value: String,
}

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for PathParam {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Self::Rejection> {
        let params = axum::extract::RawPathParams::from_request_parts(parts, state)
            .await
            .map_err(|e| ApiError::bad_param("path", format!("invalid path: {e}")))?;
        let (name, value) = params
            .iter()
            .next()
            .ok_or_else(|| ApiError::Internal("route without a path parameter".into()))?;
        let name = match name {
            "id" => "id",
            "sha256" => "sha256",
            other => {
                return Err(ApiError::Internal(format!(
                    "unexpected path parameter {other}"
                )))
            }
        };
        if parts.uri.path().contains('%') {
            return Err(ApiError::bad_param(
                name,
                "must be written without percent-encoding (ids have one spelling)",
            ));
        }
        Ok(PathParam {
            name,
            value: value.to_owned(),
        })
    }
}
