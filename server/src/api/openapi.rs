//! `/openapi.json`: the operations come from one table ([`ROUTES`]) whose path constants the
//! router itself uses; the request and response schemas are derived from the
//! `opesel_protocol` types (`utoipa::ToSchema`, behind that crate's `openapi` feature), so
//! every field, its type, whether it is required and each enum's variants are in the document.

use serde_json::{json, Map, Value};
use utoipa::OpenApi;

use opesel_protocol::{datasets, error, jobs, simulations, studies, views};

/// Every path the API serves (the router is built from these constants).
pub mod paths {
    /// Upload a dataset.
    pub const DATASETS: &str = "/v1/datasets";
    /// Simulate a dataset.
    pub const DATASETS_SIMULATE: &str = "/v1/datasets/simulate";
    /// One dataset.
    pub const DATASET: &str = "/v1/datasets/{id}";
    /// A simulation run as a job.
    pub const SIMULATION: &str = "/v1/simulations/{id}";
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
        "Upload a dataset in the canonical JSON format; validated and stored by content hash \
         (over the upload limit, --max-upload-mib: 413 naming it)",
        Some("Dataset"),
        "DatasetInfo",
        true,
    ),
    r(
        "post",
        paths::DATASETS_SIMULATE,
        "Generate a dataset with the sepsis simulator: a small one at once (201 with the dataset), a larger one as a job a worker runs (202 with the simulation; the same request gives the same simulation)",
        Some("SimulateRequest"),
        "DatasetInfo",
        true,
    ),
    r(
        "get",
        paths::SIMULATION,
        "A simulation run as a job: pending, running, done (with its dataset) or failed (with the reason)",
        None,
        "Simulation",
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
        "Store bytes under their SHA-256 (verified; streamed, over the upload limit 413 naming it)",
        Some("application/octet-stream"),
        "ArtifactInfo",
        true,
    ),
    r(
        "get",
        paths::ARTIFACT,
        "Fetch bytes by SHA-256 (verified on the way: a damaged file ends the body early)",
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
    simulations::Simulation,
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
    for schema in schemas.values_mut() {
        unsigned_ranges(schema);
    }
    for (schema, path, keywords) in bounds() {
        constrain(&mut schemas, schema, path, keywords);
    }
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

/// Bounds the server enforces that the derived schemas do not carry, so that a request the
/// document allows is one the server accepts (and a fuzzer's requests get past validation to
/// the state behind it): `(schema, path inside it, keywords to add)`.
fn bounds() -> Vec<(&'static str, &'static [&'static str], Value)> {
    let seconds = json!({ "minimum": 0, "exclusiveMaximum": 1e12 });
    let closed = json!({ "additionalProperties": false });
    vec![
        (
            "ArtifactHash",
            &[],
            json!({ "pattern": "^[0-9a-f]{64}$", "minLength": 64, "maxLength": 64 }),
        ),
        (
            "SimulateRequest",
            &["properties", "episodes"],
            json!({ "minimum": 1, "maximum": 1_000_000 }),
        ),
        // Each behaviour refuses fields its variant does not have.
        ("SimBehavior", &["oneOf", "0"], closed.clone()),
        ("SimBehavior", &["oneOf", "1"], closed.clone()),
        ("SimBehavior", &["oneOf", "2"], closed),
        (
            "SimBehavior",
            &["oneOf", "1", "properties", "epsilon"],
            json!({ "minimum": 0, "maximum": 1 }),
        ),
        (
            "SimBehavior",
            &["oneOf", "2", "properties", "action"],
            json!({ "maximum": 7 }),
        ),
        (
            "ClaimRequest",
            &["properties", "worker_id"],
            json!({ "minLength": 1, "maxLength": 200 }),
        ),
        (
            "CompleteRequest",
            &["properties", "idempotency_key"],
            json!({ "minLength": 1, "maxLength": 128 }),
        ),
        (
            "CompleteRequest",
            &["properties", "cpu_seconds"],
            seconds.clone(),
        ),
        (
            "CompleteRequest",
            &["properties", "wall_seconds"],
            seconds.clone(),
        ),
        (
            "FailRequest",
            &["properties", "cpu_seconds"],
            seconds.clone(),
        ),
        ("FailRequest", &["properties", "wall_seconds"], seconds),
        (
            "UndefinedEstimate",
            &["properties", "reason"],
            json!({ "minLength": 1, "maxLength": 1000 }),
        ),
        (
            "StudySpec",
            &["properties", "max_attempts"],
            json!({ "minimum": 1, "maximum": 100 }),
        ),
    ]
}

/// An unsigned integer is derived as `format: int32` (or `int64`) with `minimum: 0`, but a
/// `u32` takes values up to 2^32 − 1 and a `u64` up to 2^64 − 1, past what those formats allow:
/// a fuzzer then counts `seed: 2147483648` as invalid input accepted. Each such node gets its
/// type's true maximum instead of the signed format (unless a bound was set already).
fn unsigned_ranges(node: &mut Value) {
    match node {
        Value::Object(m) => {
            let unsigned = m.get("minimum") == Some(&json!(0))
                && matches!(
                    m.get("format").and_then(Value::as_str),
                    Some("int32" | "int64")
                );
            if unsigned {
                let max = match m.get("format").and_then(Value::as_str) {
                    Some("int32") => json!(u32::MAX),
                    _ => json!(u64::MAX),
                };
                m.remove("format");
                m.entry("maximum").or_insert(max);
            }
            for v in m.values_mut() {
                unsigned_ranges(v);
            }
        }
        Value::Array(a) => a.iter_mut().for_each(unsigned_ranges),
        _ => {}
    }
}

/// Adds `keywords` to the schema node at `path` inside `schemas[schema]` (array steps are
/// indices); a path that is not there changes nothing, and a test checks each one lands.
fn constrain(schemas: &mut Map<String, Value>, schema: &str, path: &[&str], keywords: Value) {
    let Some(mut node) = schemas.get_mut(schema) else {
        return;
    };
    for step in path {
        let next = match node {
            Value::Object(m) => m.get_mut(*step),
            Value::Array(a) => step.parse::<usize>().ok().and_then(|i| a.get_mut(i)),
            _ => None,
        };
        let Some(n) = next else { return };
        node = n;
    }
    if let (Value::Object(target), Value::Object(extra)) = (node, keywords) {
        target.extend(extra);
    }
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

/// The body of an operation's 202 (accepted: it runs as a job), when it has one.
fn accepts(route: &RouteDoc) -> Option<&'static str> {
    match (route.method, route.path) {
        ("post", paths::DATASETS_SIMULATE) => Some("Simulation"),
        _ => None,
    }
}

/// Whether an operation's success is always 201, never 200: every study created is a new one
/// (so no 200 is documented for it, nor any link from one).
fn only_creates(route: &RouteDoc) -> bool {
    matches!((route.method, route.path), ("post", paths::STUDIES))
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

/// The `operationId` of every operation (links name their targets by it).
pub fn operation_id(method: &str, path: &str) -> &'static str {
    match (method, path) {
        ("post", paths::DATASETS) => "uploadDataset",
        ("post", paths::DATASETS_SIMULATE) => "simulateDataset",
        ("get", paths::DATASET) => "getDataset",
        ("get", paths::DATASET_STATS) => "getDatasetStats",
        ("get", paths::SIMULATION) => "getSimulation",
        ("post", paths::STUDIES) => "createStudy",
        ("get", paths::STUDIES) => "listStudies",
        ("get", paths::STUDY) => "getStudy",
        ("get", paths::STUDY_REPORT) => "getStudyReport",
        ("get", paths::STUDY_FIGURES) => "getStudyFigures",
        ("post", paths::STUDY_CANCEL) => "cancelStudy",
        ("post", paths::STUDY_RETRY) => "retryStudy",
        ("get", paths::WORKERS) => "listWorkers",
        ("post", paths::JOBS_CLAIM) => "claimJob",
        ("get", paths::JOB) => "getJob",
        ("post", paths::JOB_HEARTBEAT) => "heartbeatJob",
        ("post", paths::JOB_COMPLETE) => "completeJob",
        ("post", paths::JOB_FAIL) => "failJob",
        ("post", paths::JOB_RELEASE) => "releaseJob",
        ("put", paths::ARTIFACT) => "putArtifact",
        ("get", paths::ARTIFACT) => "getArtifact",
        ("get", paths::METRICS) => "getMetrics",
        ("get", paths::HEALTHZ) => "getHealth",
        ("get", paths::READYZ) => "getReadiness",
        ("get", paths::OPENAPI) => "getOpenApi",
        _ => "unknown",
    }
}

/// How one operation's answer feeds the next: an OpenAPI link from a source operation's
/// success response to a target operation, with runtime expressions for the target's path
/// parameters and for its request body. Stateful fuzzing follows these, so a created dataset's
/// id reaches study creation and the dataset reads, a study's id its reads, cancel and retry,
/// and a claimed job's fencing pair its heartbeat and reports.
struct LinkDoc {
    source: &'static str,
    target: &'static str,
    parameters: &'static [(&'static str, &'static str)],
    body: LinkBody,
}

/// What a link puts in the target's request body.
#[derive(Clone, Copy)]
enum LinkBody {
    /// Fields (runtime expressions) merged into a generated body.
    Fields(&'static [(&'static str, &'static str)]),
    /// A whole body that replaces the generated one (`x-schemathesis.merge_body: false`).
    Whole(fn() -> Value),
    /// These bytes under their own SHA-256 (path parameter `sha256`), whole.
    Artifact(&'static str),
}

/// The body a created dataset's link gives study creation: a small tabular study on that
/// dataset, whole (it replaces the generated body), so that stateful fuzzing creates real
/// studies and reaches their reads, jobs, cancel and retry; the fuzzing phase covers every
/// other spec.
fn linked_study() -> Value {
    json!({
        "name": "linked",
        "training_dataset": "$response.body#/id",
        "validation_dataset": "$response.body#/id",
        "approximator": "tabular",
        "candidates": { "type": "fqi_grid", "iterations": 2, "snapshots": [1, 2] },
        "selection": { "stage1": "wis", "stage2": "fqe", "alpha": 1 },
        "max_attempts": 2,
    })
}

/// A small valid dataset (two discrete states, two episodes), which a client that found the
/// coordinator up uploads. A generated body cannot be one: the format's rules across fields
/// (`features` of `feature_dim` values, `action < n_actions`, only the last step without an
/// action) are not in the schema, so without this upload's links were never taken. The same
/// bytes each time: stored once (201), then found (200).
fn seed_dataset() -> Value {
    json!({
        "schema_version": 1,
        "feature_dim": 1,
        "n_actions": 2,
        "gamma": 0.9,
        "n_states": 2,
        "episodes": [
            { "id": 1, "end": "terminated", "steps": [
                { "features": [0.0], "state": 0, "action": 1, "reward": 0.0 },
                { "features": [1.0], "state": 1, "reward": 1.0 },
            ] },
            { "id": 2, "end": "truncated", "steps": [
                { "features": [0.0], "state": 0, "action": 0, "reward": 0.5 },
                { "features": [0.0], "state": 0, "reward": 0.0 },
            ] },
        ],
    })
}

/// [`seed_dataset`] with its feature named after the request that found the coordinator
/// ready, so each is new (201) and takes the links of a created dataset.
fn fresh_dataset() -> Value {
    let mut dataset = seed_dataset();
    dataset["feature_names"] = json!(["seed {$response.header.x-request-id}"]);
    dataset
}

/// The claim a worker makes after a study was created, retried or one of its jobs ended: any
/// kind, answered at once (a generated claim may long-poll up to 30 s for nothing).
fn claim_now() -> Value {
    json!({ "worker_id": "schema-fuzz", "wait_ms": 0 })
}

/// A claimed job's failure that no retry can mend (a dead job, so a failed study, which is
/// what `retryStudy` runs again).
fn fatal_failure() -> Value {
    json!({
        "attempt": "$response.body#/job/attempt",
        "lease_token": "$response.body#/job/lease_token",
        "message": "schema-fuzz: a failure no retry mends",
        "retryable": false,
    })
}

/// A small simulation, within the cost bound (a generated one mostly is not: the bound on
/// episodes × skip and the integer fields' spelling are refused, see `.ci/schema-fuzz`).
fn seed_simulation() -> Value {
    json!({ "behavior": { "type": "uniform" }, "episodes": 20, "seed": 1 })
}

/// Bytes a client stores under their hash: a generated body never matches the generated hash
/// in the path, so without these the stored-artifact answers (200 and 201) were never reached.
/// Each is new once per coordinator (201), then found (200).
pub const SEED_ARTIFACTS: [&str; 2] = [
    "opesel schema-fuzz seed artifact",
    "opesel schema-fuzz second seed artifact",
];

const DATASET_ID: &[(&str, &str)] = &[("id", "$response.body#/id")];
const DATASET_HASH: &[(&str, &str)] = &[("sha256", "$response.body#/id")];
const STUDY_ID: &[(&str, &str)] = &[("id", "$response.body#/id")];
const CLAIMED_JOB: &[(&str, &str)] = &[("id", "$response.body#/job/job_id")];
const CLAIMED_STUDY: &[(&str, &str)] = &[("id", "$response.body#/job/study_id")];
const JOB_STUDY: &[(&str, &str)] = &[("id", "$response.body#/study_id")];
const ANSWERED_JOB: &[(&str, &str)] = &[("id", "$response.body#/job_id")];
const FENCING: &[(&str, &str)] = &[
    ("attempt", "$response.body#/job/attempt"),
    ("lease_token", "$response.body#/job/lease_token"),
];
/// After a heartbeat, the same job and lease: the path and body of the heartbeat itself.
const HEARTBEAT_JOB: &[(&str, &str)] = &[("id", "$request.path.id")];
const HEARTBEAT_FENCING: &[(&str, &str)] = &[
    ("attempt", "$request.body#/attempt"),
    ("lease_token", "$request.body#/lease_token"),
];
const NOTHING: LinkBody = LinkBody::Fields(&[]);

const fn link(
    source: &'static str,
    target: &'static str,
    parameters: &'static [(&'static str, &'static str)],
    body: LinkBody,
) -> LinkDoc {
    LinkDoc {
        source,
        target,
        parameters,
        body,
    }
}

/// Every link of the document: each a step a client or worker really takes.
///
/// Transitions that cannot be made, so none is documented:
/// - any from `createStudy`'s 200, which it never answers (every study created is new);
/// - a dataset or artifact read into an upload of its bytes: reads answer
///   `application/octet-stream`, which a link cannot carry into a JSON or hashed body
///   (the seed links from `getHealth` and `getReadiness` upload and store instead);
/// - none leaves a 503 or a 4XX: they carry no new resource.
///
/// Documented, but out of a schema fuzzer's reach by construction:
/// - `completeJob`'s 200 and on (to `getJob`, `claimJob`, and the job calls a fuzzer infers
///   from its `job_id`): a result is what a worker computed from the job's inputs (its kind's
///   result, the artifacts it names, stored first); a generated one is refused (409 or 422).
///
/// The stateful phase's coverage (`.ci/schema-fuzz` lists what it did not reach) is best
/// effort past that: a transition from a response that needs a long chain (a heartbeat's 200
/// needs a dataset, a study, a claim) is reached in most runs, not all.
const LINKS: &[LinkDoc] = &[
    // Seeds: what a client does once the coordinator is up or ready.
    link(
        "getHealth",
        "uploadDataset",
        &[],
        LinkBody::Whole(seed_dataset),
    ),
    link(
        "getHealth",
        "simulateDataset",
        &[],
        LinkBody::Whole(seed_simulation),
    ),
    link(
        "getHealth",
        "putArtifact",
        &[],
        LinkBody::Artifact(SEED_ARTIFACTS[0]),
    ),
    link(
        "getReadiness",
        "uploadDataset",
        &[],
        LinkBody::Whole(fresh_dataset),
    ),
    link(
        "getReadiness",
        "putArtifact",
        &[],
        LinkBody::Artifact(SEED_ARTIFACTS[1]),
    ),
    // A dataset into its reads and a study on it.
    link("uploadDataset", "getDataset", DATASET_ID, NOTHING),
    link("uploadDataset", "getDatasetStats", DATASET_ID, NOTHING),
    link("uploadDataset", "getArtifact", DATASET_HASH, NOTHING),
    link(
        "uploadDataset",
        "createStudy",
        &[],
        LinkBody::Whole(linked_study),
    ),
    link("simulateDataset", "getDataset", DATASET_ID, NOTHING),
    link("simulateDataset", "getDatasetStats", DATASET_ID, NOTHING),
    link("simulateDataset", "getArtifact", DATASET_HASH, NOTHING),
    link(
        "simulateDataset",
        "createStudy",
        &[],
        LinkBody::Whole(linked_study),
    ),
    // A study into its reads, cancel, retry and its jobs.
    link("createStudy", "getStudy", STUDY_ID, NOTHING),
    link("createStudy", "getStudyReport", STUDY_ID, NOTHING),
    link("createStudy", "getStudyFigures", STUDY_ID, NOTHING),
    link("createStudy", "cancelStudy", STUDY_ID, NOTHING),
    link("createStudy", "retryStudy", STUDY_ID, NOTHING),
    link("createStudy", "listStudies", &[], NOTHING),
    link("createStudy", "claimJob", &[], LinkBody::Whole(claim_now)),
    link("getStudy", "getStudyReport", STUDY_ID, NOTHING),
    link("getStudy", "getStudyFigures", STUDY_ID, NOTHING),
    link("getStudy", "cancelStudy", STUDY_ID, NOTHING),
    link("getStudy", "retryStudy", STUDY_ID, NOTHING),
    link("cancelStudy", "getStudy", STUDY_ID, NOTHING),
    link("cancelStudy", "retryStudy", STUDY_ID, NOTHING),
    link("retryStudy", "getStudy", STUDY_ID, NOTHING),
    link("retryStudy", "claimJob", &[], LinkBody::Whole(claim_now)),
    link(
        "listStudies",
        "getStudy",
        &[("id", "$response.body#/studies/0/id")],
        NOTHING,
    ),
    // A claimed job into its lease's calls, its study and the worker list that shows it.
    link("claimJob", "getJob", CLAIMED_JOB, NOTHING),
    link(
        "claimJob",
        "heartbeatJob",
        CLAIMED_JOB,
        LinkBody::Fields(FENCING),
    ),
    link(
        "claimJob",
        "completeJob",
        CLAIMED_JOB,
        LinkBody::Fields(FENCING),
    ),
    link(
        "claimJob",
        "failJob",
        CLAIMED_JOB,
        LinkBody::Whole(fatal_failure),
    ),
    link(
        "claimJob",
        "releaseJob",
        CLAIMED_JOB,
        LinkBody::Fields(FENCING),
    ),
    link(
        "claimJob",
        "getArtifact",
        &[("sha256", "$response.body#/job/spec/dataset")],
        NOTHING,
    ),
    link("claimJob", "getStudy", CLAIMED_STUDY, NOTHING),
    link("claimJob", "retryStudy", CLAIMED_STUDY, NOTHING),
    link("claimJob", "listWorkers", &[], NOTHING),
    link(
        "heartbeatJob",
        "heartbeatJob",
        HEARTBEAT_JOB,
        LinkBody::Fields(HEARTBEAT_FENCING),
    ),
    link(
        "heartbeatJob",
        "completeJob",
        HEARTBEAT_JOB,
        LinkBody::Fields(HEARTBEAT_FENCING),
    ),
    link(
        "heartbeatJob",
        "failJob",
        HEARTBEAT_JOB,
        LinkBody::Fields(HEARTBEAT_FENCING),
    ),
    link(
        "heartbeatJob",
        "releaseJob",
        HEARTBEAT_JOB,
        LinkBody::Fields(HEARTBEAT_FENCING),
    ),
    link("getJob", "getStudy", JOB_STUDY, NOTHING),
    link("getJob", "retryStudy", JOB_STUDY, NOTHING),
    link("failJob", "getJob", ANSWERED_JOB, NOTHING),
    link("failJob", "claimJob", &[], LinkBody::Whole(claim_now)),
    link("releaseJob", "claimJob", &[], LinkBody::Whole(claim_now)),
    link("releaseJob", "getJob", ANSWERED_JOB, NOTHING),
    link("completeJob", "getJob", ANSWERED_JOB, NOTHING),
    link("completeJob", "claimJob", &[], LinkBody::Whole(claim_now)),
    link(
        "putArtifact",
        "getArtifact",
        &[("sha256", "$response.body#/sha256")],
        NOTHING,
    ),
];

/// The links that start at one operation, as an OpenAPI `links` object.
fn links_from(operation: &str) -> Option<Value> {
    let mut links = Map::new();
    for l in LINKS.iter().filter(|l| l.source == operation) {
        let mut entry = json!({ "operationId": l.target });
        let mut params: Map<String, Value> = l
            .parameters
            .iter()
            .map(|(k, v)| ((*k).to_owned(), json!(v)))
            .collect();
        match l.body {
            LinkBody::Fields(fields) if !fields.is_empty() => {
                let body: Map<String, Value> = fields
                    .iter()
                    .map(|(k, v)| ((*k).to_owned(), json!(v)))
                    .collect();
                entry["requestBody"] = Value::Object(body);
            }
            LinkBody::Fields(_) => {}
            LinkBody::Whole(body) => {
                entry["requestBody"] = body();
                entry["x-schemathesis"] = json!({ "merge_body": false });
            }
            LinkBody::Artifact(bytes) => {
                let hash = crate::coordinator::sha256_hex(bytes.as_bytes());
                params.insert("sha256".into(), json!(hash.to_string()));
                entry["requestBody"] = json!(bytes);
                entry["x-schemathesis"] = json!({ "merge_body": false });
            }
        }
        if !params.is_empty() {
            entry["parameters"] = Value::Object(params);
        }
        let name = format!("{}To{}", operation, capitalised(l.target));
        links.insert(name, entry);
    }
    (!links.is_empty()).then_some(Value::Object(links))
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    c.next()
        .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
        .unwrap_or_default()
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
        if let Some(accepted) = accepts(route) {
            op["responses"]["202"] = json!({ "description": "accepted: running as a job", "content": content(accepted) });
        }
        if only_creates(route) {
            if let Some(responses) = op["responses"].as_object_mut() {
                responses.remove("200");
            }
        }
        let id = operation_id(route.method, route.path);
        op["operationId"] = json!(id);
        if let Some(links) = links_from(id) {
            for status in ["200", "201"] {
                if op["responses"].get(status).is_some() {
                    op["responses"][status]["links"] = links.clone();
                }
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bound_lands_on_a_schema_node() {
        let components = ProtocolSchemas::openapi().components;
        let Ok(Value::Object(mut c)) = serde_json::to_value(components) else {
            panic!("no components");
        };
        let Some(Value::Object(mut raw)) = c.remove("schemas") else {
            panic!("no schemas");
        };
        inline_tagged_variants(&mut raw);
        let doc = schemas();
        for (schema, path, keywords) in bounds() {
            let mut node = &doc[schema];
            let mut before = &raw[schema];
            for step in path {
                node = match step.parse::<usize>() {
                    Ok(i) if node.is_array() => &node[i],
                    _ => &node[*step],
                };
                before = match step.parse::<usize>() {
                    Ok(i) if before.is_array() => &before[i],
                    _ => &before[*step],
                };
            }
            assert!(before.is_object(), "{schema} {path:?} is not in the schema");
            for (k, v) in keywords.as_object().unwrap() {
                assert_eq!(&node[k], v, "{schema} {path:?} {k}");
            }
        }
    }

    #[test]
    fn the_linked_study_is_one_the_planner_accepts() {
        let id = "ab".repeat(32);
        let mut body = linked_study();
        body["training_dataset"] = json!(id);
        body["validation_dataset"] = json!(id);
        let spec: opesel_protocol::studies::StudySpec =
            serde_json::from_value(body).expect("a study spec");
        crate::planner::plan(&spec).expect("a plan");
    }

    #[test]
    fn unsigned_integers_get_their_whole_range() {
        let doc = schemas();
        let seed = &doc["SimulateRequest"]["properties"]["seed"];
        assert_eq!(seed["maximum"], json!(u32::MAX), "{seed}");
        assert!(seed.get("format").is_none(), "{seed}");
        let skip = &doc["SimulateRequest"]["properties"]["skip"];
        assert_eq!(skip["maximum"], json!(u64::MAX), "{skip}");
        let episodes = &doc["SimulateRequest"]["properties"]["episodes"];
        assert_eq!(
            episodes["maximum"], 1_000_000,
            "a bound set on purpose stays"
        );
    }

    /// Every link names operations that exist, fills only parameters its target's path has
    /// and body fields its target's request schema has, and leaves only statuses its source
    /// documents (none from a study creation's 200, which the server never answers).
    #[test]
    fn every_link_names_real_operations_parameters_and_fields() {
        let doc = document();
        let route = |id: &str| {
            ROUTES
                .iter()
                .find(|r| operation_id(r.method, r.path) == id)
                .unwrap_or_else(|| panic!("no operation {id}"))
        };
        for l in LINKS {
            let (source, target) = (route(l.source), route(l.target));
            for (p, _) in l.parameters {
                assert!(
                    target.path.contains(&format!("{{{p}}}")),
                    "{} -> {}: no parameter {p}",
                    l.source,
                    l.target
                );
            }
            if let LinkBody::Fields(fields @ [_, ..]) = l.body {
                let schema = target.request.expect("a link body needs a request body");
                for (f, _) in fields {
                    assert!(
                        doc["components"]["schemas"][schema]["properties"][f].is_object(),
                        "{} -> {}: no field {f} in {schema}",
                        l.source,
                        l.target
                    );
                }
            }
            if let LinkBody::Artifact(_) = l.body {
                assert_eq!(l.target, "putArtifact");
            }
            let responses = &doc["paths"][source.path][source.method]["responses"];
            let mut attached = 0;
            for status in ["200", "201"] {
                let name = format!("{}To{}", l.source, capitalised(l.target));
                if responses[status]["links"][&name].is_object() {
                    attached += 1;
                }
            }
            assert!(
                attached > 0,
                "{} -> {} is in no response",
                l.source,
                l.target
            );
        }
        let create = &doc["paths"][paths::STUDIES]["post"]["responses"];
        assert!(create["200"].is_null() && create["201"]["links"].is_object());
    }

    /// The seeds are valid: the datasets pass the format's validation (the fresh one with its
    /// expression filled in), the simulation is a request the server parses, and each stored
    /// artifact's path is the hash of its body.
    #[test]
    fn the_seed_bodies_are_valid() {
        for dataset in [seed_dataset(), fresh_dataset()] {
            let text = dataset
                .to_string()
                .replace("{$response.header.x-request-id}", "0f0e");
            let parsed = ope::dataset::Dataset::from_json_slice(text.as_bytes()).expect("parses");
            parsed.validate().expect("valid");
        }
        let _: opesel_protocol::datasets::SimulateRequest =
            serde_json::from_value(seed_simulation()).expect("a simulation request");
        let _: opesel_protocol::jobs::ClaimRequest =
            serde_json::from_value(claim_now()).expect("a claim");
        let doc = document();
        let mut seeded = 0;
        for source in [paths::HEALTHZ, paths::READYZ] {
            let links = &doc["paths"][source]["get"]["responses"]["200"]["links"];
            for link in links.as_object().unwrap().values() {
                if link["operationId"] == "putArtifact" {
                    let body = link["requestBody"].as_str().unwrap();
                    let hash = crate::coordinator::sha256_hex(body.as_bytes()).to_string();
                    assert_eq!(link["parameters"]["sha256"], json!(hash));
                    seeded += 1;
                }
            }
        }
        assert_eq!(seeded, SEED_ARTIFACTS.len());
    }

    #[test]
    fn every_operation_has_its_own_id() {
        let mut seen = std::collections::BTreeSet::new();
        for r in ROUTES {
            let id = operation_id(r.method, r.path);
            assert_ne!(id, "unknown", "{} {}", r.method, r.path);
            assert!(seen.insert(id), "{id} twice");
        }
    }
}
