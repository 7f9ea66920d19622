//! Thin handlers: parse, call the coordinator, answer. No SQL and no scheduling logic here.

use std::time::Instant;

use axum::extract::{RawQuery, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use tracing::Instrument;

use opesel_protocol::datasets::DatasetInfo;
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimRequest, ClaimResponse, CompleteRequest, CompleteResponse, FailRequest,
    FailResponse, HeartbeatRequest, HeartbeatResponse, JobInfo, ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::studies::{StudyList, StudyReport, StudySpec, StudyStatus};
use opesel_protocol::{ArtifactHash, JobId, StudyId};

use super::error::ApiError;
use super::extract::{AppJson, PathParam};
use super::{openapi, streams, AppState};
use crate::coordinator::ArtifactBody;
use crate::metrics::Histogram;
use crate::store::blobs::Received;

pub(super) fn study_id(s: &str) -> Result<StudyId, ApiError> {
    // The one spelling the coordinator writes: hyphenated lowercase (the uuid crate also
    // parses braces, URNs, uppercase and unhyphenated forms).
    s.parse::<StudyId>()
        .ok()
        .filter(|id| id.to_string() == s)
        .ok_or_else(|| {
            ApiError::bad_param(
                "id",
                format!("{s:?} is not a study id (a hyphenated lowercase UUID)"),
            )
        })
}

fn job_id(s: &str) -> Result<JobId, ApiError> {
    // Canonical decimal only: no sign, no leading zero, so `+1` and `01` name no job.
    let canonical = !s.is_empty() && !s.starts_with('0') && s.bytes().all(|b| b.is_ascii_digit());
    canonical
        .then(|| s.parse::<i64>().ok())
        .flatten()
        .map(JobId)
        .ok_or_else(|| {
            ApiError::bad_param(
                "id",
                format!(
                    "{:?} is not a job id (a positive integer, no sign or leading zero)",
                    shown(s)
                ),
            )
        })
}

/// At most 80 characters of a rejected parameter, for the message.
fn shown(s: &str) -> String {
    s.chars().take(80).collect()
}

pub(super) fn hash(field: &str, s: &str) -> Result<ArtifactHash, ApiError> {
    ArtifactHash::parse(s).map_err(|e| ApiError::bad_param(field, e.to_string()))
}

pub(super) async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

pub(super) async fn readyz(State(c): State<AppState>) -> Response {
    match c.ready().await {
        Ok(()) if !c.is_draining() => {
            Json(serde_json::json!({ "status": "ready" })).into_response()
        }
        Ok(()) => ApiError::Unavailable("shutting down".into()).into_response(),
        Err(e) => ApiError::Unavailable(format!("database not ready: {e}")).into_response(),
    }
}

pub(super) async fn openapi() -> Json<serde_json::Value> {
    Json(openapi::document())
}

/// Records the time until it is dropped (every return path of a handler, errors included).
struct Timer<'a> {
    histogram: &'a Histogram,
    started: Instant,
}

impl<'a> Timer<'a> {
    fn start(histogram: &'a Histogram) -> Self {
        Timer {
            histogram,
            started: Instant::now(),
        }
    }
}

impl Drop for Timer<'_> {
    fn drop(&mut self) {
        self.histogram.observe(self.started.elapsed());
    }
}

pub(super) async fn metrics(State(c): State<AppState>) -> Result<Response, ApiError> {
    let counts = c.job_counts().await?;
    let counts: Vec<(String, u64)> = counts
        .into_iter()
        .map(|(s, n)| (s.as_str().to_owned(), n))
        .collect();
    Ok((
        [(header::CONTENT_TYPE, crate::metrics::CONTENT_TYPE)],
        c.metrics.render(&counts),
    )
        .into_response())
}

pub(super) async fn upload_dataset(
    State(c): State<AppState>,
    req: Request,
) -> Result<(StatusCode, Json<DatasetInfo>), ApiError> {
    // The raw body goes to a scratch file as it arrives and is parsed from there.
    let Received::File(raw) = streams::receive(req, c.scratch_intake()).await? else {
        return Err(ApiError::Internal("a dataset body was not staged".into()));
    };
    let info = c.upload_dataset(raw).await?;
    let status = if info.created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(info)))
}

pub(super) async fn get_dataset(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<DatasetInfo>, ApiError> {
    let id = hash("id", &id)?;
    c.get_dataset(id.clone())
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("dataset {id} not found")))
}

pub(super) async fn create_study(
    State(c): State<AppState>,
    AppJson(spec): AppJson<StudySpec>,
) -> Result<(StatusCode, Json<StudyStatus>), ApiError> {
    let id = c.create_study(spec).await?;
    c.notify_jobs();
    let status = c
        .study_status(id)
        .await?
        .ok_or_else(|| ApiError::Internal(format!("study {id} vanished after creation")))?;
    Ok((StatusCode::CREATED, Json(status)))
}

pub(super) async fn list_studies(
    State(c): State<AppState>,
    RawQuery(q): RawQuery,
) -> Result<Json<StudyList>, ApiError> {
    let mut limit = 100u32;
    let mut offset = 0u32;
    for (k, v) in query_pairs(q.as_deref()) {
        match k {
            "limit" => {
                limit = v
                    .parse()
                    .ok()
                    .filter(|n| (1..=1000).contains(n))
                    .ok_or_else(|| {
                        ApiError::bad_param("limit", "must be an integer in 1..=1000")
                    })?;
            }
            "offset" => {
                offset = v
                    .parse()
                    .map_err(|_| ApiError::bad_param("offset", "must be a non-negative integer"))?;
            }
            other => return Err(ApiError::bad_param(other, "unknown query parameter")),
        }
    }
    Ok(Json(c.list_studies(limit, offset).await?))
}

/// The `key=value` pairs of a query string (values are not percent-decoded: every parameter
/// the API takes is a number).
pub(super) fn query_pairs(q: Option<&str>) -> impl Iterator<Item = (&str, &str)> {
    q.unwrap_or("")
        .split('&')
        .filter(|p| !p.is_empty())
        .map(|pair| pair.split_once('=').unwrap_or((pair, "")))
}

pub(super) async fn get_study(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<StudyStatus>, ApiError> {
    let id = study_id(&id)?;
    c.study_status(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("study {id} not found")))
}

pub(super) async fn study_report(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<StudyReport>, ApiError> {
    let id = study_id(&id)?;
    c.study_report(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("study {id} not found")))
}

pub(super) async fn cancel_study(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<StudyStatus>, ApiError> {
    let id = study_id(&id)?;
    if !c.cancel_study(id).await? {
        return Err(ApiError::NotFound(format!("study {id} not found")));
    }
    c.study_status(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("study {id} not found")))
}

pub(super) async fn retry_study(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<StudyStatus>, ApiError> {
    let id = study_id(&id)?;
    if c.retry_study(id).await?.is_none() {
        return Err(ApiError::NotFound(format!("study {id} not found")));
    }
    c.study_status(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("study {id} not found")))
}

pub(super) async fn claim(
    State(c): State<AppState>,
    AppJson(req): AppJson<ClaimRequest>,
) -> Result<Json<ClaimResponse>, ApiError> {
    let _timer = Timer::start(&c.metrics.request_latency.claim);
    let n = req.worker_id.chars().count();
    if n == 0 || n > 200 {
        return Err(ApiError::invalid(
            "worker_id",
            "must have 1 to 200 characters",
        ));
    }
    // The job and attempt are recorded once granted.
    let span = tracing::info_span!(
        "job",
        op = "claim",
        worker_id = req.worker_id.as_str(),
        job_id = tracing::field::Empty,
        attempt = tracing::field::Empty,
    );
    claim_in(&c, req).instrument(span).await
}

async fn claim_in(c: &AppState, req: ClaimRequest) -> Result<Json<ClaimResponse>, ApiError> {
    let draining = || ApiError::Unavailable("the coordinator is shutting down".into());
    if c.is_draining() {
        return Err(draining());
    }
    let job = c.claim(req).await?;
    if let Some(job) = &job {
        let span = tracing::Span::current();
        span.record("job_id", job.job_id.0);
        span.record("attempt", job.attempt);
        tracing::debug!(kind = job.kind.as_str(), "job leased");
    }
    // A long-poll that the shutdown ended is refused like a new claim, so the worker backs
    // off (Retry-After) instead of polling again at once.
    if job.is_none() && c.is_draining() {
        return Err(draining());
    }
    Ok(Json(ClaimResponse { job }))
}

pub(super) async fn get_job(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
) -> Result<Json<JobInfo>, ApiError> {
    let id = job_id(&id)?;
    c.job_info(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("job {id} not found")))
}

pub(super) async fn heartbeat(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
    AppJson(req): AppJson<HeartbeatRequest>,
) -> Result<Json<HeartbeatResponse>, ApiError> {
    let _timer = Timer::start(&c.metrics.request_latency.heartbeat);
    let id = job_id(&id)?;
    let span = job_span("heartbeat", id, req.attempt);
    async {
        let resp = c.heartbeat(id, req).await?;
        tracing::debug!(cancelled = resp.cancelled, "lease extended");
        Ok(Json(resp))
    }
    .instrument(span)
    .await
}

/// The span of a request about one attempt of one job (`op` is the operation; the request
/// span around it names the request and the worker).
fn job_span(op: &'static str, job: JobId, attempt: u32) -> tracing::Span {
    tracing::info_span!("job", op, job_id = job.0, attempt)
}

pub(super) async fn complete(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
    AppJson(req): AppJson<CompleteRequest>,
) -> Result<Json<CompleteResponse>, ApiError> {
    let _timer = Timer::start(&c.metrics.request_latency.complete);
    let id = job_id(&id)?;
    let span = job_span("complete", id, req.attempt);
    async {
        let resp = c.complete(id, req).await?;
        tracing::debug!(promoted = resp.promoted, "job completed");
        Ok(Json(resp))
    }
    .instrument(span)
    .await
}

pub(super) async fn fail(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
    AppJson(req): AppJson<FailRequest>,
) -> Result<Json<FailResponse>, ApiError> {
    let _timer = Timer::start(&c.metrics.request_latency.fail);
    let id = job_id(&id)?;
    let span = job_span("fail", id, req.attempt);
    async {
        let resp = c.fail(id, req).await?;
        tracing::debug!(state = resp.state.as_str(), "attempt failed");
        Ok(Json(resp))
    }
    .instrument(span)
    .await
}

pub(super) async fn release(
    State(c): State<AppState>,
    PathParam { value: id, .. }: PathParam,
    AppJson(req): AppJson<ReleaseRequest>,
) -> Result<Json<ReleaseResponse>, ApiError> {
    let id = job_id(&id)?;
    let span = job_span("release", id, req.attempt);
    async {
        let resp = c.release(id, req).await?;
        tracing::debug!(state = resp.state.as_str(), "job released");
        Ok(Json(resp))
    }
    .instrument(span)
    .await
}

pub(super) async fn put_artifact(
    State(c): State<AppState>,
    PathParam { value: sha, .. }: PathParam,
    req: Request,
) -> Result<(StatusCode, Json<ArtifactInfo>), ApiError> {
    let expected = hash("sha256", &sha)?;
    // Streamed: hashed and counted as it arrives, to a file once over the inline threshold.
    let received = streams::receive(req, c.artifact_intake()).await?;
    let actual = match &received {
        Received::Memory(_, h) => Some(h),
        Received::File(staged) => staged.hash.as_ref(),
    };
    let actual = actual.ok_or_else(|| ApiError::Internal("an upload was not hashed".into()))?;
    if *actual != expected {
        // Dropping `received` removes its temporary file.
        return Err(ApiError::HashMismatch {
            expected: expected.to_string(),
            actual: actual.to_string(),
        });
    }
    let info = c.put_received(received).await?;
    let status = if info.created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(info)))
}

pub(super) async fn get_artifact(
    State(c): State<AppState>,
    PathParam { value: sha, .. }: PathParam,
) -> Result<Response, ApiError> {
    let h = hash("sha256", &sha)?;
    let body = c
        .open_artifact(h.clone())
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("artifact {h} not found")))?;
    let octets = [(header::CONTENT_TYPE, "application/octet-stream")];
    Ok(match body {
        ArtifactBody::Bytes(bytes) => (octets, bytes).into_response(),
        ArtifactBody::Stream { size, chunks } => {
            let body = streams::FileBody {
                chunks,
                remaining: size,
            };
            (
                octets,
                [(header::CONTENT_LENGTH, size.to_string())],
                axum::body::Body::new(body),
            )
                .into_response()
        }
    })
}
