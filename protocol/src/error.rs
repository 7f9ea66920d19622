//! The one error body every 4xx/5xx response carries, and the stable codes clients match on.

use serde::{Deserialize, Serialize};

/// `{"error": {"code", "message", "field"}}`: the body of every error response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// The error itself (wrapped so that a success body can never be mistaken for an error).
    pub error: ErrorDetail,
}

/// What went wrong, for programs (`code`) and for people (`message`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorDetail {
    /// A stable machine-readable code, one of [`codes`].
    pub code: String,
    /// A human-readable explanation; wording may change between versions.
    pub message: String,
    /// The offending input, as a path into the request (`"selection.alpha"`,
    /// `"episodes[3].steps[7].action"`), when one field is to blame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// The error codes the coordinator emits, with the HTTP status each comes with.
pub mod codes {
    /// 400: the body is not JSON, or not the expected shape.
    pub const INVALID_JSON: &str = "invalid_json";
    /// 400/422: a field has a value outside its domain (`field` names it).
    pub const INVALID_INPUT: &str = "invalid_input";
    /// 422: an uploaded dataset fails validation (`field` names the step).
    pub const INVALID_DATASET: &str = "invalid_dataset";
    /// 401: missing or wrong bearer token.
    pub const UNAUTHORIZED: &str = "unauthorized";
    /// 403: the token is valid but its role may not use this operation (a worker token
    /// creating a study, a client token posting a job result).
    pub const FORBIDDEN: &str = "forbidden";
    /// 404: no such study, job, dataset or artifact.
    pub const NOT_FOUND: &str = "not_found";
    /// 409: the (attempt, lease_token) pair is not the job's current lease; nothing changed.
    pub const STALE_LEASE: &str = "stale_lease";
    /// 409: the job was cancelled; its result is not accepted.
    pub const JOB_CANCELLED: &str = "job_cancelled";
    /// 409: the job already has a different completion or is otherwise not in a state that
    /// accepts this request.
    pub const CONFLICT: &str = "conflict";
    /// 413: the request body exceeds the configured limit.
    pub const PAYLOAD_TOO_LARGE: &str = "payload_too_large";
    /// 422: artifact bytes do not hash to the hash in the URL.
    pub const HASH_MISMATCH: &str = "hash_mismatch";
    /// 503: the coordinator is shutting down or the database is unavailable; retry later.
    pub const UNAVAILABLE: &str = "unavailable";
    /// 500: a fault of the coordinator itself (never caused by input).
    pub const INTERNAL: &str = "internal";
}

impl ErrorBody {
    /// Builds a body; `field` names the offending input when there is one.
    pub fn new(code: &str, message: impl Into<String>, field: Option<String>) -> Self {
        ErrorBody {
            error: ErrorDetail {
                code: code.to_owned(),
                message: message.into(),
                field,
            },
        }
    }
}
