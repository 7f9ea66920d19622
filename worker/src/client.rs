//! The HTTP client of the coordinator's worker API, with errors classified for retrying.
//!
//! Every call maps the response to one of three outcomes the worker acts on differently:
//! success; a **transient** fault (connection refused or reset, timeout, 5xx, 429, a body that
//! does not decode) that is retried with backoff; or a **definite** answer (409 stale lease or
//! cancelled, another 4xx) that retrying cannot change.

use std::time::Duration;

use opesel_protocol::jobs::{
    ArtifactInfo, ClaimRequest, ClaimResponse, CompleteRequest, CompleteResponse, FailRequest,
    FailResponse, HeartbeatRequest, HeartbeatResponse, ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::{ArtifactHash, ErrorBody, JobId};
use reqwest::StatusCode;
use serde::de::DeserializeOwned;
use serde::Serialize;

/// Why a coordinator call did not succeed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The request did not get an HTTP answer (refused, reset, timed out).
    #[error("coordinator unreachable: {0}")]
    Network(String),
    /// The coordinator answered with a status that means "try again later" (5xx, 429).
    #[error("coordinator unavailable ({status}): {message}")]
    Unavailable {
        /// The HTTP status.
        status: u16,
        /// The error message, when the body had one.
        message: String,
        /// The wait the coordinator asked for (`Retry-After` in seconds), e.g. while it
        /// shuts down.
        retry_after: Option<Duration>,
    },
    /// 409: the lease is stale or the job cancelled; the worker must drop the job.
    #[error("conflict ({code}): {message}")]
    Conflict {
        /// `stale_lease`, `job_cancelled` or `conflict`.
        code: String,
        /// The coordinator's explanation.
        message: String,
    },
    /// Any other 4xx: the request itself is wrong and will be wrong again.
    #[error("coordinator rejected the request ({status} {code}): {message}")]
    Rejected {
        /// The HTTP status.
        status: u16,
        /// The error code of the body.
        code: String,
        /// The coordinator's explanation.
        message: String,
    },
    /// A 2xx whose body is not what the protocol says (e.g. a proxy page, or a truncated
    /// body); treated as transient.
    #[error("cannot decode the coordinator's response: {0}")]
    Decode(String),
}

impl ClientError {
    /// Whether the same request may succeed later.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            ClientError::Network(_) | ClientError::Unavailable { .. } | ClientError::Decode(_)
        )
    }

    /// The wait the coordinator asked for before the next try, if it named one.
    pub fn retry_after(&self) -> Option<Duration> {
        match self {
            ClientError::Unavailable { retry_after, .. } => *retry_after,
            _ => None,
        }
    }
}

/// How long a request may take beyond the long-poll wait before it counts as a network fault.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);
/// Artifact transfers can be large (datasets of tens of MB).
const ARTIFACT_TIMEOUT: Duration = Duration::from_secs(300);

/// A client of one coordinator, authenticated by one bearer token. Cheap to clone.
#[derive(Debug, Clone)]
pub struct CoordinatorClient {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl CoordinatorClient {
    /// A client of the coordinator at `base_url` (e.g. `http://127.0.0.1:8080`).
    pub fn new(base_url: &str, token: &str) -> Result<Self, ClientError> {
        Self::build(base_url, token, None)
    }

    /// Like [`CoordinatorClient::new`], naming the worker in the
    /// [`WORKER_ID_HEADER`](opesel_protocol::jobs::WORKER_ID_HEADER) of every request so the
    /// coordinator's logs say which worker sent it (skipped if the id is not a valid header).
    pub fn for_worker(base_url: &str, token: &str, worker_id: &str) -> Result<Self, ClientError> {
        Self::build(base_url, token, Some(worker_id))
    }

    fn build(base_url: &str, token: &str, worker_id: Option<&str>) -> Result<Self, ClientError> {
        let mut headers = reqwest::header::HeaderMap::new();
        if let Some(value) = worker_id.and_then(|w| reqwest::header::HeaderValue::from_str(w).ok())
        {
            headers.insert(opesel_protocol::jobs::WORKER_ID_HEADER, value);
        }
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(5))
            .default_headers(headers)
            .build()
            .map_err(|e| ClientError::Network(format!("cannot build HTTP client: {e}")))?;
        Ok(Self {
            http,
            base: base_url.trim_end_matches('/').to_owned(),
            token: token.to_owned(),
        })
    }

    /// `POST /v1/jobs/claim`, long-polling up to `request.wait_ms`.
    pub async fn claim(&self, request: &ClaimRequest) -> Result<ClaimResponse, ClientError> {
        let timeout = REQUEST_TIMEOUT + Duration::from_millis(request.wait_ms);
        self.post_json("/v1/jobs/claim", request, timeout).await
    }

    /// `POST /v1/jobs/{id}/heartbeat`.
    pub async fn heartbeat(
        &self,
        job: JobId,
        request: &HeartbeatRequest,
    ) -> Result<HeartbeatResponse, ClientError> {
        let path = format!("/v1/jobs/{job}/heartbeat");
        self.post_json(&path, request, REQUEST_TIMEOUT).await
    }

    /// `POST /v1/jobs/{id}/complete`.
    pub async fn complete(
        &self,
        job: JobId,
        request: &CompleteRequest,
    ) -> Result<CompleteResponse, ClientError> {
        let path = format!("/v1/jobs/{job}/complete");
        self.post_json(&path, request, REQUEST_TIMEOUT).await
    }

    /// `POST /v1/jobs/{id}/fail`.
    pub async fn fail(
        &self,
        job: JobId,
        request: &FailRequest,
    ) -> Result<FailResponse, ClientError> {
        let path = format!("/v1/jobs/{job}/fail");
        self.post_json(&path, request, REQUEST_TIMEOUT).await
    }

    /// `POST /v1/jobs/{id}/release`.
    pub async fn release(
        &self,
        job: JobId,
        request: &ReleaseRequest,
    ) -> Result<ReleaseResponse, ClientError> {
        let path = format!("/v1/jobs/{job}/release");
        self.post_json(&path, request, REQUEST_TIMEOUT).await
    }

    /// `GET /v1/artifacts/{sha256}`: the raw bytes (the caller verifies the hash).
    pub async fn get_artifact(&self, hash: &ArtifactHash) -> Result<Vec<u8>, ClientError> {
        let url = format!("{}/v1/artifacts/{hash}", self.base);
        let response = self
            .http
            .get(url)
            .bearer_auth(&self.token)
            .timeout(ARTIFACT_TIMEOUT)
            .send()
            .await
            .map_err(network)?;
        let response = check_status(response).await?;
        let bytes = response.bytes().await.map_err(network)?;
        Ok(bytes.to_vec())
    }

    /// `PUT /v1/artifacts/{sha256}` of `bytes` (idempotent on the coordinator).
    pub async fn put_artifact(
        &self,
        hash: &ArtifactHash,
        bytes: Vec<u8>,
    ) -> Result<ArtifactInfo, ClientError> {
        let url = format!("{}/v1/artifacts/{hash}", self.base);
        let response = self
            .http
            .put(url)
            .bearer_auth(&self.token)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .timeout(ARTIFACT_TIMEOUT)
            .body(bytes)
            .send()
            .await
            .map_err(network)?;
        decode(check_status(response).await?).await
    }

    async fn post_json<B: Serialize, R: DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
        timeout: Duration,
    ) -> Result<R, ClientError> {
        let response = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .timeout(timeout)
            .json(body)
            .send()
            .await
            .map_err(network)?;
        decode(check_status(response).await?).await
    }
}

fn network(err: reqwest::Error) -> ClientError {
    // `reqwest` folds the cause chain into Display only partly; include it for diagnosis.
    let mut message = err.to_string();
    let mut source = std::error::Error::source(&err);
    while let Some(cause) = source {
        message.push_str(": ");
        message.push_str(&cause.to_string());
        source = cause.source();
    }
    ClientError::Network(message)
}

async fn decode<R: DeserializeOwned>(response: reqwest::Response) -> Result<R, ClientError> {
    let bytes = response.bytes().await.map_err(network)?;
    serde_json::from_slice(&bytes).map_err(|e| ClientError::Decode(e.to_string()))
}

/// Passes a 2xx through and turns anything else into a classified [`ClientError`].
async fn check_status(response: reqwest::Response) -> Result<reqwest::Response, ClientError> {
    let status = response.status();
    if status.is_success() {
        return Ok(response);
    }
    // Only the delay-seconds form; an HTTP date is ignored (the worker's backoff applies).
    let retry_after = response
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map(|s| Duration::from_secs(s.min(3_600)));
    let text = response.text().await.unwrap_or_default();
    let (code, message) = match serde_json::from_str::<ErrorBody>(&text) {
        Ok(body) => (body.error.code, body.error.message),
        Err(_) => (String::new(), text.chars().take(500).collect()),
    };
    Err(
        if status.is_server_error() || status == StatusCode::TOO_MANY_REQUESTS {
            ClientError::Unavailable {
                status: status.as_u16(),
                message,
                retry_after,
            }
        } else if status == StatusCode::CONFLICT {
            ClientError::Conflict { code, message }
        } else {
            ClientError::Rejected {
                status: status.as_u16(),
                code,
                message,
            }
        },
    )
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    /// A draining coordinator refuses claims with 503 and `Retry-After`; the client keeps the
    /// wait it asked for and classifies the refusal as transient.
    #[tokio::test]
    async fn a_draining_coordinators_retry_after_reaches_the_caller() {
        let dir = tempfile::tempdir().unwrap();
        let config = opesel_server::Config {
            tokens: vec!["t".into()],
            ..opesel_server::Config::default()
        };
        let coordinator = opesel_server::Coordinator::open(
            &dir.path().join("c.db"),
            config,
            Arc::new(opesel_server::SystemClock),
        )
        .await
        .unwrap();
        coordinator.start_draining();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let server = tokio::spawn(opesel_server::serve_with(
            coordinator,
            listener,
            std::future::pending(),
        ));
        let client = CoordinatorClient::for_worker(&base, "t", "w").unwrap();
        let err = client
            .claim(&ClaimRequest {
                worker_id: "w".into(),
                kinds: vec![],
                wait_ms: 0,
            })
            .await
            .unwrap_err();
        assert!(err.is_transient(), "{err}");
        assert!(
            matches!(err, ClientError::Unavailable { status: 503, .. }),
            "{err}"
        );
        assert_eq!(
            err.retry_after(),
            Some(Duration::from_secs(opesel_server::api::RETRY_AFTER_SECONDS))
        );
        server.abort();
    }
}
