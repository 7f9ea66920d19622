//! The one error type of the HTTP layer. Every failure becomes a status code and the JSON body
//! `{"error": {"code", "message", "field"}}`; internal causes are logged, not sent.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use opesel_protocol::error::codes;
use opesel_protocol::ErrorBody;

use crate::coordinator::DatasetRejection;
use crate::store::StoreError;

/// The `Retry-After` of every 503, in seconds. Both causes are short: a busy database clears
/// in milliseconds, and a coordinator that is shutting down is about to be replaced (a
/// restart or another replica answers within seconds). One second keeps a refused worker
/// from hammering the coordinator without leaving it idle for long; the worker's own backoff
/// takes over once connections are refused.
pub const RETRY_AFTER_SECONDS: u64 = 1;

/// The `Retry-After` of a 503 for a full disk, in seconds: space is freed by an operator or a
/// cleanup job, not in milliseconds, so clients back off for longer.
pub const FULL_RETRY_AFTER_SECONDS: u64 = 30;

/// An error answer of the API.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The body is not JSON or not the expected shape (400).
    #[error("{message}")]
    BadJson {
        /// What is wrong.
        message: String,
        /// Where.
        field: Option<String>,
    },
    /// A value is out of its domain (422; 400 for path and query parameters).
    #[error("{message}")]
    Invalid {
        /// Status to answer with.
        status: StatusCode,
        /// Stable code.
        code: &'static str,
        /// What is wrong.
        message: String,
        /// Where.
        field: Option<String>,
    },
    /// Missing or wrong credentials (401).
    #[error("missing or invalid bearer token")]
    Unauthorized,
    /// A valid token whose role may not use the operation (403).
    #[error("{0}")]
    Forbidden(&'static str),
    /// No such resource (404).
    #[error("{0}")]
    NotFound(String),
    /// The lease in the request is not current (409).
    #[error("{0}")]
    StaleLease(String),
    /// The job was cancelled (409).
    #[error("job {0} was cancelled")]
    JobCancelled(i64),
    /// Conflicts with stored state (409).
    #[error("{0}")]
    Conflict(String),
    /// The body is over the limit (413).
    #[error("the request body is over this coordinator's limit of {limit} bytes")]
    PayloadTooLarge {
        /// The limit, in bytes.
        limit: usize,
    },
    /// Uploaded bytes do not match the hash in the URL (422).
    #[error("the body hashes to {actual}, not {expected}")]
    HashMismatch {
        /// Hash in the URL.
        expected: String,
        /// Hash of the body.
        actual: String,
    },
    /// Shutting down or the database is momentarily unavailable (503; the response carries
    /// `Retry-After`, see [`RETRY_AFTER_SECONDS`]).
    #[error("{0}")]
    Unavailable(String),
    /// The disk (or the database's size limit) is full: nothing was written (503, with
    /// [`FULL_RETRY_AFTER_SECONDS`]).
    #[error("the coordinator's storage is full; nothing was written, retry later")]
    StorageFull,
    /// A fault of the coordinator (500); the detail is logged only.
    #[error("internal error")]
    Internal(String),
}

impl ApiError {
    /// A 422 for a body field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: codes::INVALID_INPUT,
            message: message.into(),
            field: Some(field.into()),
        }
    }

    /// A 400 for a path or query parameter.
    pub fn bad_param(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            status: StatusCode::BAD_REQUEST,
            code: codes::INVALID_INPUT,
            message: message.into(),
            field: Some(field.into()),
        }
    }

    /// The status code of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadJson { .. } => StatusCode::BAD_REQUEST,
            ApiError::Invalid { status, .. } => *status,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::StaleLease(_) | ApiError::JobCancelled(_) | ApiError::Conflict(_) => {
                StatusCode::CONFLICT
            }
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::HashMismatch { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Unavailable(_) | ApiError::StorageFull => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn code(&self) -> &'static str {
        match self {
            ApiError::BadJson { .. } => codes::INVALID_JSON,
            ApiError::Invalid { code, .. } => code,
            ApiError::Unauthorized => codes::UNAUTHORIZED,
            ApiError::Forbidden(_) => codes::FORBIDDEN,
            ApiError::NotFound(_) => codes::NOT_FOUND,
            ApiError::StaleLease(_) => codes::STALE_LEASE,
            ApiError::JobCancelled(_) => codes::JOB_CANCELLED,
            ApiError::Conflict(_) => codes::CONFLICT,
            ApiError::PayloadTooLarge { .. } => codes::PAYLOAD_TOO_LARGE,
            ApiError::HashMismatch { .. } => codes::HASH_MISMATCH,
            ApiError::Unavailable(_) | ApiError::StorageFull => codes::UNAVAILABLE,
            ApiError::Internal(_) => codes::INTERNAL,
        }
    }

    fn field(&self) -> Option<String> {
        match self {
            ApiError::BadJson { field, .. } | ApiError::Invalid { field, .. } => field.clone(),
            ApiError::HashMismatch { .. } => Some("sha256".into()),
            ApiError::PayloadTooLarge { .. } => Some("body".into()),
            _ => None,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        if let ApiError::Internal(detail) = &self {
            tracing::error!(%detail, "internal error");
        }
        let body = ErrorBody::new(self.code(), self.to_string(), self.field());
        let mut resp = (status, Json(body)).into_response();
        if matches!(self, ApiError::StorageFull) {
            tracing::error!("a write failed: the database or its disk is full");
            resp.headers_mut().insert(
                header::RETRY_AFTER,
                HeaderValue::from(FULL_RETRY_AFTER_SECONDS),
            );
        }
        if matches!(self, ApiError::Unauthorized) {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Unavailable(m) => ApiError::Unavailable(format!("{m}; retry")),
            StoreError::Full(_) => ApiError::StorageFull,
            StoreError::NotFound { what, id } => {
                ApiError::NotFound(format!("{what} {id} not found"))
            }
            StoreError::StaleLease(m) => ApiError::StaleLease(m),
            StoreError::JobCancelled(id) => ApiError::JobCancelled(id),
            StoreError::Conflict(m) => ApiError::Conflict(m),
            StoreError::Invalid { field, message } => ApiError::invalid(field, message),
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<DatasetRejection> for ApiError {
    fn from(e: DatasetRejection) -> Self {
        match e {
            DatasetRejection::Invalid {
                code,
                message,
                field,
            } => ApiError::Invalid {
                status: if code == codes::INVALID_JSON {
                    StatusCode::BAD_REQUEST
                } else {
                    StatusCode::UNPROCESSABLE_ENTITY
                },
                code,
                message,
                field,
            },
            DatasetRejection::TooLarge { limit } => ApiError::PayloadTooLarge { limit },
            DatasetRejection::Store(s) => s.into(),
        }
    }
}
