//! The coordinator's client API (datasets and studies) over HTTP, for the CLI and the demo.
//! Every failure becomes one [`ClientError`] whose message is a complete sentence for stderr:
//! unreachable coordinator, rejected token, and the coordinator's own error body.

use std::fmt;
use std::time::Duration;

use clap::Args;
use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::jobs::ArtifactInfo;
use opesel_protocol::simulations::{Simulation, SimulationId, SimulationState};
use opesel_protocol::studies::{StudyList, StudyReport, StudySpec, StudyStatus};
use opesel_protocol::{ArtifactHash, ErrorBody, StudyId};
use serde::de::DeserializeOwned;

/// `--coordinator` and `--token`, shared by every subcommand that talks to a coordinator.
#[derive(Debug, Clone, Args)]
pub struct ConnectArgs {
    /// Base URL of the coordinator.
    #[arg(
        long,
        global = true,
        env = "OPESEL_COORDINATOR",
        default_value = "http://127.0.0.1:8080"
    )]
    pub coordinator: String,
    /// Bearer token accepted by the coordinator.
    #[arg(long, global = true, env = "OPESEL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

/// Why a request to the coordinator failed.
#[derive(Debug)]
pub enum ClientError {
    /// No token was given.
    NoToken,
    /// The URL is unusable.
    BadUrl(String),
    /// Connecting or reading failed.
    Unreachable {
        /// The coordinator's base URL.
        url: String,
        /// The transport error.
        reason: String,
    },
    /// 401: the token was refused.
    Unauthorized {
        /// The coordinator's base URL.
        url: String,
    },
    /// Any other error status, with the coordinator's error body when it sent one.
    Api {
        /// HTTP status.
        status: u16,
        /// Error code (`invalid_input`, `not_found`…), or the status text.
        code: String,
        /// Explanation.
        message: String,
        /// The offending field.
        field: Option<String>,
    },
    /// A 2xx whose body is not what the protocol says.
    Decode(String),
    /// A simulation run as a job failed (or was not done within the wait asked for).
    Simulation {
        /// The simulation.
        id: SimulationId,
        /// Why.
        reason: String,
    },
}

impl fmt::Display for ClientError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClientError::NoToken => {
                write!(f, "no token: pass --token or set OPESEL_TOKEN")
            }
            ClientError::BadUrl(u) => write!(
                f,
                "--coordinator {u:?} is not a URL like http://127.0.0.1:8080"
            ),
            ClientError::Unreachable { url, reason } => {
                write!(f, "cannot reach the coordinator at {url}: {reason}")
            }
            ClientError::Unauthorized { url } => write!(
                f,
                "the coordinator at {url} rejected the token (401 unauthorized)"
            ),
            ClientError::Api {
                status,
                code,
                message,
                field,
            } => {
                write!(f, "coordinator answered {status} {code}: {message}")?;
                if let Some(field) = field {
                    write!(f, " (field {field})")?;
                }
                Ok(())
            }
            ClientError::Decode(m) => write!(f, "unexpected answer from the coordinator: {m}"),
            ClientError::Simulation { id, reason } => write!(f, "simulation {id}: {reason}"),
        }
    }
}

impl std::error::Error for ClientError {}

/// What `POST /v1/datasets/simulate` answered.
#[derive(Debug, Clone)]
pub enum Simulated {
    /// Simulated at once.
    Inline(DatasetInfo),
    /// Run as a job: follow it with [`Client::simulation`].
    Job(Simulation),
}

/// How often a simulation run as a job is read while waiting for it.
const SIMULATION_POLL: Duration = Duration::from_millis(500);

/// A simulation state as the wire spells it.
pub fn state_name(state: SimulationState) -> &'static str {
    match state {
        SimulationState::Pending => "pending",
        SimulationState::Running => "running",
        SimulationState::Done => "done",
        SimulationState::Failed => "failed",
    }
}

/// A connection to one coordinator.
#[derive(Debug, Clone)]
pub struct Client {
    base: String,
    token: String,
    http: reqwest::Client,
}

/// The innermost cause of a transport error, which says what actually happened ("connection
/// refused") where the outer layers only say "error sending request".
fn root_cause(e: &reqwest::Error) -> String {
    let mut source: &dyn std::error::Error = e;
    while let Some(s) = source.source() {
        source = s;
    }
    let inner = source.to_string();
    if e.is_timeout() {
        format!("timed out ({inner})")
    } else {
        inner
    }
}

impl Client {
    /// A client for `args`; fails without a token or with a malformed URL.
    pub fn new(args: &ConnectArgs) -> Result<Self, ClientError> {
        let token = args.token.clone().filter(|t| !t.trim().is_empty());
        let token = token.ok_or(ClientError::NoToken)?;
        Self::with_token(&args.coordinator, token.trim())
    }

    /// A client for the coordinator at `base` with `token`.
    pub fn with_token(base: &str, token: &str) -> Result<Self, ClientError> {
        let base = base.trim_end_matches('/').to_owned();
        let parsed = reqwest::Url::parse(&base).map_err(|_| ClientError::BadUrl(base.clone()))?;
        if !matches!(parsed.scheme(), "http" | "https") || parsed.host().is_none() {
            return Err(ClientError::BadUrl(base));
        }
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .timeout(Duration::from_secs(600))
            .build()
            .map_err(|e| ClientError::Unreachable {
                url: base.clone(),
                reason: e.to_string(),
            })?;
        Ok(Client {
            base,
            token: token.to_owned(),
            http,
        })
    }

    async fn send<T: DeserializeOwned>(
        &self,
        req: reqwest::RequestBuilder,
    ) -> Result<T, ClientError> {
        let bytes = self.send_raw(req).await?;
        serde_json::from_slice(&bytes).map_err(|e| ClientError::Decode(e.to_string()))
    }

    /// Sends `req` and returns the body of a 2xx response; any other status is an error.
    async fn send_raw(&self, req: reqwest::RequestBuilder) -> Result<Vec<u8>, ClientError> {
        self.send_status(req).await.map(|(_, body)| body)
    }

    /// [`Client::send_raw`] with the success status.
    async fn send_status(
        &self,
        req: reqwest::RequestBuilder,
    ) -> Result<(u16, Vec<u8>), ClientError> {
        let unreachable = |e: reqwest::Error| ClientError::Unreachable {
            url: self.base.clone(),
            reason: root_cause(&e),
        };
        let resp = req
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(unreachable)?;
        let status = resp.status();
        let bytes = resp.bytes().await.map_err(unreachable)?;
        if status.is_success() {
            return Ok((status.as_u16(), bytes.to_vec()));
        }
        if status == reqwest::StatusCode::UNAUTHORIZED {
            return Err(ClientError::Unauthorized {
                url: self.base.clone(),
            });
        }
        Err(match serde_json::from_slice::<ErrorBody>(&bytes) {
            Ok(body) => ClientError::Api {
                status: status.as_u16(),
                code: body.error.code,
                message: body.error.message,
                field: body.error.field,
            },
            Err(_) => ClientError::Api {
                status: status.as_u16(),
                code: status
                    .canonical_reason()
                    .unwrap_or("error")
                    .to_ascii_lowercase(),
                message: String::from_utf8_lossy(&bytes).chars().take(200).collect(),
                field: None,
            },
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// `POST /v1/datasets` with canonical dataset JSON bytes.
    pub async fn upload_dataset(
        &self,
        canonical_json: Vec<u8>,
    ) -> Result<DatasetInfo, ClientError> {
        let req = self
            .http
            .post(self.url("/v1/datasets"))
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(canonical_json);
        self.send(req).await
    }

    /// `GET /v1/artifacts/{sha256}`: the stored bytes (a dataset's canonical JSON, a policy).
    pub async fn artifact(&self, hash: &ArtifactHash) -> Result<Vec<u8>, ClientError> {
        self.send_raw(self.http.get(self.url(&format!("/v1/artifacts/{hash}"))))
            .await
    }

    /// `GET /v1/datasets/{id}`.
    pub async fn dataset(&self, id: &ArtifactHash) -> Result<DatasetInfo, ClientError> {
        self.send(self.http.get(self.url(&format!("/v1/datasets/{id}"))))
            .await
    }

    /// `PUT /v1/artifacts/{sha256}` with `bytes` (named by their SHA-256, computed here).
    pub async fn put_artifact(&self, bytes: Vec<u8>) -> Result<ArtifactInfo, ClientError> {
        let hash = opesel_server::coordinator::sha256_hex(&bytes);
        let req = self
            .http
            .put(self.url(&format!("/v1/artifacts/{hash}")))
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(bytes);
        self.send(req).await
    }

    /// `POST /v1/datasets/simulate`: the dataset when it was simulated at once (201/200), or
    /// the simulation a worker runs (202).
    pub async fn start_simulation(
        &self,
        request: &SimulateRequest,
    ) -> Result<Simulated, ClientError> {
        let req = self
            .http
            .post(self.url("/v1/datasets/simulate"))
            .json(request);
        let (status, body) = self.send_status(req).await?;
        let decode = |e: serde_json::Error| ClientError::Decode(e.to_string());
        if status == 202 {
            serde_json::from_slice(&body)
                .map(Simulated::Job)
                .map_err(decode)
        } else {
            serde_json::from_slice(&body)
                .map(Simulated::Inline)
                .map_err(decode)
        }
    }

    /// `GET /v1/simulations/{id}`.
    pub async fn simulation(&self, id: &SimulationId) -> Result<Simulation, ClientError> {
        self.send(self.http.get(self.url(&format!("/v1/simulations/{id}"))))
            .await
    }

    /// `POST /v1/datasets/simulate`, waiting until a simulation run as a job is done: the
    /// dataset either way. `progress` sees the simulation each time its state changes;
    /// `timeout` bounds the wait (none: until it is done or failed).
    pub async fn simulate_with(
        &self,
        request: &SimulateRequest,
        timeout: Option<Duration>,
        mut progress: impl FnMut(&Simulation),
    ) -> Result<DatasetInfo, ClientError> {
        let mut simulation = match self.start_simulation(request).await? {
            Simulated::Inline(info) => return Ok(info),
            Simulated::Job(s) => s,
        };
        let started = std::time::Instant::now();
        progress(&simulation);
        loop {
            match simulation.state {
                SimulationState::Done => {
                    return simulation.dataset.ok_or_else(|| {
                        ClientError::Decode(format!(
                            "simulation {} is done without its dataset",
                            simulation.id
                        ))
                    })
                }
                SimulationState::Failed => {
                    return Err(ClientError::Simulation {
                        reason: format!(
                            "failed: {}",
                            simulation.error.as_deref().unwrap_or("no reason given")
                        ),
                        id: simulation.id,
                    })
                }
                SimulationState::Pending | SimulationState::Running => {}
            }
            if timeout.is_some_and(|t| started.elapsed() >= t) {
                return Err(ClientError::Simulation {
                    reason: format!(
                        "still {} after {:.0} s (read it with GET /v1/simulations/{})",
                        state_name(simulation.state),
                        started.elapsed().as_secs_f64(),
                        simulation.id
                    ),
                    id: simulation.id,
                });
            }
            tokio::time::sleep(SIMULATION_POLL).await;
            let next = self.simulation(&simulation.id).await?;
            if next.state != simulation.state {
                progress(&next);
            }
            simulation = next;
        }
    }

    /// `POST /v1/datasets/simulate`, waiting for a simulation run as a job (see
    /// [`Client::simulate_with`]).
    pub async fn simulate(&self, request: &SimulateRequest) -> Result<DatasetInfo, ClientError> {
        self.simulate_with(request, None, |_| {}).await
    }

    /// `POST /v1/studies`.
    pub async fn submit(&self, spec: &StudySpec) -> Result<StudyStatus, ClientError> {
        self.send(self.http.post(self.url("/v1/studies")).json(spec))
            .await
    }

    /// `GET /v1/studies/{id}`.
    pub async fn status(&self, id: StudyId) -> Result<StudyStatus, ClientError> {
        self.send(self.http.get(self.url(&format!("/v1/studies/{id}"))))
            .await
    }

    /// `GET /v1/studies/{id}/report`.
    pub async fn report(&self, id: StudyId) -> Result<StudyReport, ClientError> {
        self.send(self.http.get(self.url(&format!("/v1/studies/{id}/report"))))
            .await
    }

    /// `POST /v1/studies/{id}/cancel`.
    pub async fn cancel(&self, id: StudyId) -> Result<StudyStatus, ClientError> {
        self.send(
            self.http
                .post(self.url(&format!("/v1/studies/{id}/cancel"))),
        )
        .await
    }

    /// `POST /v1/studies/{id}/retry`.
    pub async fn retry(&self, id: StudyId) -> Result<StudyStatus, ClientError> {
        self.send(self.http.post(self.url(&format!("/v1/studies/{id}/retry"))))
            .await
    }

    /// `GET /v1/studies`.
    pub async fn list(&self) -> Result<StudyList, ClientError> {
        self.send(self.http.get(self.url("/v1/studies"))).await
    }
}
