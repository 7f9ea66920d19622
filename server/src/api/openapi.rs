//! `/openapi.json`: the operations come from one table ([`ROUTES`]) whose path constants the
//! router itself uses; the request and response schemas are derived from the
//! `opesel_protocol` types (`utoipa::ToSchema`, behind that crate's `openapi` feature), so
//! every field, its type, whether it is required and each enum's variants are in the document.

use serde_json::{json, Map, Value};
use utoipa::OpenApi;

use opesel_protocol::{datasets, error, jobs, studies, views};

/// Every path the API serves (the router is built from these constants).
pub mod paths {
    /// Upload a dataset.
    pub const DATASETS: &str = "/v1/datasets";
    /// Simulate a dataset.
    pub const DATASETS_SIMULATE: &str = "/v1/datasets/simulate";
    /// One dataset.
    pub const DATASET: &str = "/v1/datasets/{id}";
    /// A dataset's statistics.
    pub const DATASET_STATS: &str = "/v1/datasets/{id}/stats";
    /// Create / list studies.
    pub const STUDIES: &str = "/v1/studies";
    /// One study.
    pub const STUDY: &str = "/v1/studies/{id}";
    /// A study's report.
    pub const STUDY_REPORT: &str = "/v1/studies/{id}/report";
    /// A study's figures.
    pub const STUDY_FIGURES: &str = "/v1/studies/{id}/figures";
    /// Cancel a study.
    pub const STUDY_CANCEL: &str = "/v1/studies/{id}/cancel";
    /// Runs a failed study's dead and cancelled jobs again.
    pub const STUDY_RETRY: &str = "/v1/studies/{id}/retry";
    /// The workers seen recently.
    pub const WORKERS: &str = "/v1/workers";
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
    /// Request body: a schema name in `components.schemas`, or a media type (with a `/`) for
    /// raw bytes.
    pub request: Option<&'static str>,
    /// Success response body, likewise.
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
        Some("Dataset"),
        "DatasetInfo",
        true,
    ),
    r(
        "post",
        paths::DATASETS_SIMULATE,
        "Generate a dataset with the sepsis simulator",
        Some("SimulateRequest"),
        "DatasetInfo",
        true,
    ),
    r(
        "get",
        paths::DATASET,
        "A dataset's summary",
        None,
        "DatasetInfo",
        true,
    ),
    r(
        "get",
        paths::DATASET_STATS,
        "A dataset's episodes, steps, length histogram, action counts and reward summary",
        None,
        "DatasetStats",
        true,
    ),
    r(
        "post",
        paths::STUDIES,
        "Create a study; its jobs are planned at once",
        Some("StudySpec"),
        "StudyStatus",
        true,
    ),
    r(
        "get",
        paths::STUDIES,
        "The newest studies with their progress (?limit=1..1000&offset=N)",
        None,
        "StudyList",
        true,
    ),
    r(
        "get",
        paths::STUDY,
        "A study's status and progress by job state and stage",
        None,
        "StudyStatus",
        true,
    ),
    r(
        "get",
        paths::STUDY_REPORT,
        "Per-candidate scores, ranks, true values, Spearman, regret@k, compute spent and saved",
        None,
        "StudyReport",
        true,
    ),
    r(
        "get",
        paths::STUDY_FIGURES,
        "The report's figures as SVG (score against truth, regret and compute by alpha)",
        None,
        "StudyFigures",
        true,
    ),
    r(
        "post",
        paths::STUDY_CANCEL,
        "Cancel a study's unfinished jobs",
        None,
        "StudyStatus",
        true,
    ),
    r(
        "post",
        paths::STUDY_RETRY,
        "Run a failed study's dead and cancelled jobs again, keeping what completed (409 unless the study failed)",
        None,
        "StudyStatus",
        true,
    ),
    r(
        "get",
        paths::WORKERS,
        "Workers seen in the last window_ms (default an hour): leases held, attempts, CPU-seconds",
        None,
        "WorkerList",
        true,
    ),
    r(
        "post",
        paths::JOBS_CLAIM,
        "Lease one job (long-poll with wait_ms)",
        Some("ClaimRequest"),
        "ClaimResponse",
        true,
    ),
    r(
        "get",
        paths::JOB,
        "A job's state, attempt history and result",
        None,
        "JobInfo",
        true,
    ),
    r(
        "post",
        paths::JOB_HEARTBEAT,
        "Extend a lease; reports cancellation",
        Some("HeartbeatRequest"),
        "HeartbeatResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_COMPLETE,
        "Record a result (fenced, idempotent)",
        Some("CompleteRequest"),
        "CompleteResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_FAIL,
        "Record a failed attempt (fenced)",
        Some("FailRequest"),
        "FailResponse",
        true,
    ),
    r(
        "post",
        paths::JOB_RELEASE,
        "Give a job back without using an attempt (fenced)",
        Some("ReleaseRequest"),
        "ReleaseResponse",
        true,
    ),
    r(
        "put",
        paths::ARTIFACT,
        "Store bytes under their SHA-256 (verified)",
        Some("application/octet-stream"),
        "ArtifactInfo",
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
    r("get", paths::HEALTHZ, "Liveness", None, "Health", false),
    r(
        "get",
        paths::READYZ,
        "Readiness: database reachable, migrations applied",
        None,
        "Health",
        false,
    ),
    r(
        "get",
        paths::OPENAPI,
        "This document",
        None,
        "OpenApiDocument",
        false,
    ),
];

/// The protocol types whose schemas the document carries (the types they contain are
/// collected with them).
#[derive(OpenApi)]
#[openapi(components(schemas(
    datasets::SimulateRequest,
    datasets::DatasetInfo,
    studies::StudySpec,
    studies::StudyStatus,
    studies::StudyList,
    studies::StudyReport,
    jobs::ClaimRequest,
    jobs::ClaimResponse,
    jobs::HeartbeatRequest,
    jobs::HeartbeatResponse,
    jobs::CompleteRequest,
    jobs::CompleteResponse,
    jobs::FailRequest,
    jobs::FailResponse,
    jobs::ReleaseRequest,
    jobs::ReleaseResponse,
    jobs::ArtifactInfo,
    jobs::JobInfo,
    views::DatasetStats,
    views::WorkerList,
    views::StudyFigures,
    error::ErrorBody,
)))]
struct ProtocolSchemas;

/// The derived schemas, plus the few bodies that are not protocol types.
fn schemas() -> Map<String, Value> {
    let components = ProtocolSchemas::openapi().components;
    let mut schemas = match serde_json::to_value(components) {
        Ok(Value::Object(mut c)) => match c.remove("schemas") {
            Some(Value::Object(s)) => s,
            _ => Map::new(),
        },
        _ => Map::new(),
    };
    inline_tagged_variants(&mut schemas);
    schemas.insert(
        "Dataset".into(),
        json!({
            "type": "object",
            "description": "A dataset in the canonical JSON format of ope::dataset::Dataset \
                            (episodes of steps; validated on upload, errors name the field)",
        }),
    );
    schemas.insert(
        "Health".into(),
        json!({ "type": "object", "properties": { "status": { "type": "string" } } }),
    );
    schemas.insert(
        "OpenApiDocument".into(),
        json!({ "type": "object", "description": "An OpenAPI 3.1 document" }),
    );
    schemas
}

/// An internally tagged enum's newtype variant is derived as `allOf: [{$ref: S}, {the tag}]`.
/// When `S` refuses unknown fields (`additionalProperties: false`), the tag itself is unknown to
/// it and no body validates; so each such variant becomes a copy of `S` with the tag's
/// properties and requirements added, which is exactly what the server accepts.
fn inline_tagged_variants(schemas: &mut Map<String, Value>) {
    let originals = schemas.clone();
    for schema in schemas.values_mut() {
        let Some(Value::Array(variants)) = schema.get_mut("oneOf") else {
            continue;
        };
        for variant in variants.iter_mut() {
            let Some(Value::Array(parts)) = variant.get("allOf") else {
                continue;
            };
            let [Value::Object(first), Value::Object(tag)] = parts.as_slice() else {
                continue;
            };
            let Some(name) = first
                .get("$ref")
                .and_then(Value::as_str)
                .and_then(|r| r.strip_prefix("#/components/schemas/"))
            else {
                continue;
            };
            let Some(Value::Object(mut merged)) = originals.get(name).cloned() else {
                continue;
            };
            if merged.get("additionalProperties") != Some(&Value::Bool(false)) {
                continue;
            }
            if let (Some(Value::Object(props)), Some(Value::Object(extra))) =
                (merged.get_mut("properties"), tag.get("properties"))
            {
                props.extend(extra.clone());
            }
            let mut required: Vec<Value> = merged
                .get("required")
                .and_then(Value::as_array)
                .cloned()
                .unwrap_or_default();
            required.extend(
                tag.get("required")
                    .and_then(Value::as_array)
                    .cloned()
                    .unwrap_or_default(),
            );
            merged.insert("required".into(), Value::Array(required));
            if let Some(d) = variant.get("description").cloned() {
                merged.insert("description".into(), d);
            }
            *variant = Value::Object(merged);
        }
    }
}

fn content(type_name: &str) -> Value {
    if type_name.contains('/') {
        json!({ type_name: { "schema": { "type": "string", "format": "binary" } } })
    } else {
        json!({ "application/json": { "schema": { "$ref": format!("#/components/schemas/{type_name}") } } })
    }
}

/// Whether an operation answers 201 when it stores something new (200 when it was there).
fn creates(route: &RouteDoc) -> bool {
    matches!(
        (route.method, route.path),
        ("post", paths::DATASETS)
            | ("post", paths::DATASETS_SIMULATE)
            | ("post", paths::STUDIES)
            | ("put", paths::ARTIFACT)
    )
}

/// The one spelling of a path's id (anything else is a 400): a job number without sign or
/// leading zero, a hyphenated lowercase UUID, or a lowercase SHA-256.
fn param_pattern(path: &str) -> &'static str {
    if path.starts_with("/v1/jobs/") {
        "^[1-9][0-9]{0,18}$"
    } else if path.starts_with("/v1/studies/") {
        "^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$"
    } else {
        "^[0-9a-f]{64}$"
    }
}

/// The OpenAPI 3.1 document.
pub fn document() -> Value {
    let mut paths = Map::new();
    let error_ref = json!({ "$ref": "#/components/schemas/ErrorBody" });
    for route in ROUTES {
        let error = json!({ "description": "error", "content": { "application/json": { "schema": error_ref } } });
        let mut op = json!({
            "summary": route.summary,
            "responses": {
                "200": { "description": "success", "content": content(route.response) },
                "4XX": error,
                "503": {
                    "description": "shutting down, storage full or database unavailable; retry after the header's seconds",
                    "headers": { "Retry-After": { "schema": { "type": "integer", "minimum": 1 } } },
                    "content": { "application/json": { "schema": error_ref } },
                },
            },
        });
        if creates(route) {
            op["responses"]["201"] =
                json!({ "description": "created", "content": content(route.response) });
        }
        let params: Vec<Value> = ["id", "sha256"]
            .iter()
            .filter(|p| route.path.contains(&format!("{{{p}}}")))
            .map(|p| {
                json!({ "name": p, "in": "path", "required": true,
                        "schema": { "type": "string", "pattern": param_pattern(route.path) } })
            })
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
        let entry = paths
            .entry(route.path.to_owned())
            .or_insert_with(|| Value::Object(Map::new()));
        entry[route.method] = op;
    }
    json!({
        "openapi": "3.1.0",
        "info": { "title": "opesel coordinator", "version": env!("CARGO_PKG_VERSION") },
        "paths": paths,
        "components": {
            "schemas": schemas(),
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer" } },
        },
    })
}
