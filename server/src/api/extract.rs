//! Extractors that answer in our error shape instead of axum's plain-text rejections.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use serde::de::DeserializeOwned;

use super::error::ApiError;

/// A JSON body. Malformed JSON → 400 `invalid_json`; a well-formed body of the wrong shape →
/// 422 `invalid_input` naming the field (`selection.alpha`); too large → 413. The content
/// type is not enforced, so `curl -d @file` works.
pub struct AppJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for AppJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = body_bytes(req, state).await?;
        parse_json(&bytes).map(AppJson)
    }
}

/// The raw body, mapping the size limit to 413.
pub struct AppBytes(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for AppBytes {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        body_bytes(req, state).await.map(AppBytes)
    }
}

async fn body_bytes<S: Send + Sync>(req: Request, state: &S) -> Result<Bytes, ApiError> {
    Bytes::from_request(req, state).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge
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
        // "missing field `x`" is reported at the parent; name the field itself.
        let missing = message
            .strip_prefix("missing field `")
            .and_then(|rest| rest.split('`').next());
        let field = match (path.as_str(), missing) {
            (".", Some(m)) => m.to_owned(),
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
