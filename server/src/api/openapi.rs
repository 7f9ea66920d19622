//! `/openapi.json`, generated from one table of routes ([`ROUTES`]) whose path constants the
//! router itself uses. Request and response bodies are named by their `opesel_protocol` type;
//! that crate's documentation is the field-level reference.

use serde_json::{json, Map, Value};

/// Every path the API serves (the router is built from these constants).
pub mod paths {
    /// Upload a dataset.
    pub const DATASETS: &str = "/v1/datasets";
    /// Simulate a dataset.
    pub const DATASETS_SIMULATE: &str = "/v1/datasets/simulate";
    /// One dataset.
    pub const DATASET: &str = "/v1/datasets/{id}";
    /// Create / list studies.
    pub const STUDIES: &str = "/v1/studies";
    /// One study.
    pub const STUDY: &str = "/v1/studies/{id}";
    /// A study's report.
    pub const STUDY_REPORT: &str = "/v1/studies/{id}/report";
    /// Cancel a study.
    pub const STUDY_CANCEL: &str = "/v1/studies/{id}/cancel";
    /// Claim a job.
    pub const JOBS_CLAIM: &str = "/v1/jobs/claim";
    /// One job.
    pub const JOB: &str = "/v1/jobs/{id}";
    /// Extend a lease.
    pub const JOB_HEARTBEAT: &str = "/v1/jobs/{id}/heartbeat";
    /// Report a result.
    pub const JOB_COMPLETE: &str = "/v1/jobs/{id}/complete";
    /// Report a failure.
    pub const JOB_FAIL: &str = "/v1/jobs/{id}/fail";
    /// Give a job back.
    pub const JOB_RELEASE: &str = "/v1/jobs/{id}/release";
    /// Content-addressed bytes.
    pub const ARTIFACT: &str = "/v1/artifacts/{sha256}";
    /// Liveness.
    pub const HEALTHZ: &str = "/healthz";
    /// Readiness.
    pub const READYZ: &str = "/readyz";
    /// Prometheus metrics.
    pub const METRICS: &str = "/metrics";
    /// This document.
    pub const OPENAPI: &str = "/openapi.json";
}

/// One documented operation.
#[derive(Debug, Clone, Copy)]
pub struct RouteDoc {
    /// HTTP method, lowercase.
    pub method: &'static str,
    /// Path template.
    pub path: &'static str,
    /// One-line summary.
    pub summary: &'static str,
    /// Request body type (`opesel_protocol` name), if any.
    pub request: Option<&'static str>,
    /// Success response type, or a media type for non-JSON answers.
    pub response: &'static str,
    /// Whether a bearer token is required.
    pub auth: bool,
}

const fn r(
    method: &'static str,
    path: &'static str,
    summary: &'static str,
    request: Option<&'static str>,
    response: &'static str,
    auth: bool,
) -> RouteDoc {
    RouteDoc {
        method,
        path,
        summary,
        request,
        response,
        auth,
    }
}

/// Every operation of the API.
pub const ROUTES: &[RouteDoc] = &[
    r(
        "post",
        paths::DATASETS,
        "Upload a dataset in the canonical JSON format; validated and stored by content hash",
        Some("ope::dataset::Dataset"),
        "datasets::DatasetInfo",
        true,
    ),
    r(
        "post",
        paths::DATASETS_SIMULATE,
        "Generate a dataset with the sepsis simulator",
        Some("datasets::SimulateRequest"),
        "datasets::DatasetInfo",
        true,
    ),
    r(
        "get",
        paths::DATASET,
        "A dataset's summary",
        None,
        "datasets::DatasetInfo",
        true,
    ),
    r(
        "post",
        paths::STUDIES,
        "Create a study; its jobs are planned at once",
        Some("studies::StudySpec"),
        "studies::StudyStatus",
        true,
    ),
    r(
        "get",
        paths::STUDIES,
        "The newest studies (?limit=1..1000)",
        None,
        "studies::StudyList",
        true,
    ),
    r(
        "get",
        paths::STUDY,
        "A study's status and progress by job state and stage",
        None,
        "studies::StudyStatus",
        true,
    ),
    r(
        "get",
        paths::STUDY_REPORT,
        "Per-candidate scores, ranks, true values, Spearman, regret@k, compute spent and saved",
        None,
        "studies::StudyReport",
        true,
    ),
    r(
        "post",
        paths::STUDY_CANCEL,
        "Cancel a study's unfinished jobs",
        None,
        "studies::StudyStatus",
        true,
    ),
    r(
        "post",
        paths::JOBS_CLAIM,
        "Lease one job (long-poll with wait_ms)",
        Some("jobs::ClaimRequest"),
        "jobs::ClaimResponse",
        true,
    ),
    r(
        "get",
        paths::JOB,
        "A job's state, attempt history and result",
        None,
        "jobs::JobInfo",
        true,
    ),
    r(
        "post",
        paths::JOB_HEARTBEAT,
        "Extend a lease; reports cancellation",
        Some("jobs::HeartbeatRequest"),
        "jobs::HeartbeatResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_COMPLETE,
        "Record a result (fenced, idempotent)",
        Some("jobs::CompleteRequest"),
        "jobs::CompleteResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_FAIL,
        "Record a failed attempt (fenced)",
        Some("jobs::FailRequest"),
        "jobs::FailResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_RELEASE,
        "Give a job back without using an attempt (fenced)",
        Some("jobs::ReleaseRequest"),
        "jobs::ReleaseResponse",
        true,
    ),
    r(
        "put",
        paths::ARTIFACT,
        "Store bytes under their SHA-256 (verified)",
        Some("application/octet-stream"),
        "jobs::ArtifactInfo",
        true,
    ),
    r(
        "get",
        paths::ARTIFACT,
        "Fetch bytes by SHA-256",
        None,
        "application/octet-stream",
        true,
    ),
    r(
        "get",
        paths::METRICS,
        "Prometheus text metrics",
        None,
        "text/plain",
        true,
    ),
    r("get", paths::HEALTHZ, "Liveness", None, "object", false),
    r(
        "get",
        paths::READYZ,
        "Readiness: database reachable, migrations applied",
        None,
        "object",
        false,
    ),
    r(
        "get",
        paths::OPENAPI,
        "This document",
        None,
        "object",
        false,
    ),
];

fn content(type_name: &str) -> Value {
    if type_name.contains('/') {
        json!({ type_name: { "schema": { "type": "string", "format": "binary" } } })
    } else {
        json!({ "application/json": { "schema": { "$ref": format!("#/components/schemas/{type_name}") } } })
    }
}

/// The OpenAPI 3.1 document.
pub fn document() -> Value {
    let mut paths = Map::new();
    let mut schemas = Map::new();
    let error_ref = json!({ "$ref": "#/components/schemas/ErrorBody" });
    for route in ROUTES {
        let mut op = json!({
            "summary": route.summary,
            "responses": {
                "200": { "description": "success", "content": content(route.response) },
                "4XX": { "description": "error", "content": { "application/json": { "schema": error_ref } } },
            },
        });
        let params: Vec<Value> = ["id", "sha256"]
            .iter()
            .filter(|p| route.path.contains(&format!("{{{p}}}")))
            .map(|p| json!({ "name": p, "in": "path", "required": true, "schema": { "type": "string" } }))
            .collect();
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        if let Some(req) = route.request {
            op["requestBody"] = json!({ "required": true, "content": content(req) });
        }
        if route.auth {
            op["security"] = json!([{ "bearer": [] }]);
        }
        for t in [route.request, Some(route.response)].into_iter().flatten() {
            if !t.contains('/') && t != "object" {
                schemas.insert(
                    t.to_owned(),
                    json!({ "type": "object", "description": format!("opesel_protocol::{t}; see the crate documentation for its fields") }),
                );
            }
        }
        let entry = paths
            .entry(route.path.to_owned())
            .or_insert_with(|| Value::Object(Map::new()));
        entry[route.method] = op;
    }
    schemas.insert("object".into(), json!({ "type": "object" }));
    schemas.insert(
        "ErrorBody".into(),
        json!({
            "type": "object",
            "required": ["error"],
            "properties": { "error": {
                "type": "object", "required": ["code", "message"],
                "properties": {
                    "code": { "type": "string" },
                    "message": { "type": "string" },
                    "field": { "type": "string" },
                },
            }},
        }),
    );
    json!({
        "openapi": "3.1.0",
        "info": { "title": "opesel coordinator", "version": env!("CARGO_PKG_VERSION") },
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer" } },
        },
    })
}
