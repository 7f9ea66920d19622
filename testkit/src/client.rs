//! A small typed client for the study side of the REST API over real HTTP, for tests that
//! drive a coordinator as a user would (in-process or as a child process). Failures come back
//! as `Err("STATUS: BODY")` so a test can assert on a refusal or tolerate a restarting server.

use std::time::{Duration, Instant};

use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::jobs::JobInfo;
use opesel_protocol::studies::{StudyReport, StudySpec, StudyState, StudyStatus};
use opesel_protocol::{ArtifactHash, StudyId};
use opesel_server::coordinator::sha256_hex;

use crate::fixtures::sim;

/// The study API over real HTTP, with one bearer token.
pub struct Api {
    pub base: String,
    pub token: String,
    pub http: reqwest::Client,
}

impl Api {
    pub fn new(base: &str, token: &str) -> Self {
        Api {
            base: base.to_owned(),
            token: token.to_owned(),
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(30))
                .build()
                .expect("an HTTP client"),
        }
    }

    /// Sends `req` with the token; `Ok(None)` for a 404, the decoded body for a success.
    async fn send_opt<T: serde::de::DeserializeOwned>(
        &self,
        req: reqwest::RequestBuilder,
    ) -> Result<Option<T>, String> {
        let resp = req
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let status = resp.status();
        let text = resp.text().await.map_err(|e| e.to_string())?;
        if status == reqwest::StatusCode::NOT_FOUND {
            return Ok(None);
        }
        if !status.is_success() {
            return Err(format!("{status}: {text}"));
        }
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| format!("{e}: {text}"))
    }

    async fn send<T: serde::de::DeserializeOwned>(
        &self,
        req: reqwest::RequestBuilder,
    ) -> Result<T, String> {
        let url = req
            .try_clone()
            .and_then(|r| r.build().ok())
            .map(|r| r.url().to_string())
            .unwrap_or_default();
        self.send_opt(req)
            .await?
            .ok_or_else(|| format!("404 Not Found: {url}"))
    }

    /// GET `path` (e.g. `/v1/workers`), decoded.
    pub async fn get<T: serde::de::DeserializeOwned>(&self, path: &str) -> Result<T, String> {
        self.send(self.http.get(format!("{}{path}", self.base)))
            .await
    }

    /// GET `path`, `None` when it is not found.
    pub async fn get_opt<T: serde::de::DeserializeOwned>(
        &self,
        path: &str,
    ) -> Result<Option<T>, String> {
        self.send_opt(self.http.get(format!("{}{path}", self.base)))
            .await
    }

    /// POST `body` to `path` as JSON, decoded.
    pub async fn post<B: serde::Serialize, T: serde::de::DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
    ) -> Result<T, String> {
        self.send(self.http.post(format!("{}{path}", self.base)).json(body))
            .await
    }

    /// GET `path` as JSON.
    pub async fn get_json(&self, path: &str) -> Result<serde_json::Value, String> {
        self.get(path).await
    }

    /// POST `body` to `path` as JSON.
    pub async fn post_json(
        &self,
        path: &str,
        body: &serde_json::Value,
    ) -> Result<serde_json::Value, String> {
        self.post(path, body).await
    }

    /// PUT `bytes` as the artifact named by their hash; returns the hash.
    pub async fn put_artifact(&self, bytes: Vec<u8>) -> Result<ArtifactHash, String> {
        let hash = sha256_hex(&bytes);
        let resp = self
            .http
            .put(format!("{}/v1/artifacts/{hash}", self.base))
            .bearer_auth(&self.token)
            .body(bytes)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let status = resp.status();
        if !status.is_success() {
            let text = resp.text().await.unwrap_or_default();
            return Err(format!("{status}: {text}"));
        }
        Ok(hash)
    }

    pub async fn simulate(&self, req: &SimulateRequest) -> Result<DatasetInfo, String> {
        self.post("/v1/datasets/simulate", req).await
    }

    /// The training (seed 1) and validation (seed 2) datasets most studies run on: `episodes`
    /// simulated episodes each.
    pub async fn train_and_validation(
        &self,
        episodes: u32,
    ) -> Result<(DatasetInfo, DatasetInfo), String> {
        let train = self.simulate(&sim(episodes, 1)).await?;
        let val = self.simulate(&sim(episodes, 2)).await?;
        Ok((train, val))
    }

    pub async fn submit(&self, spec: &StudySpec) -> Result<StudyStatus, String> {
        self.post("/v1/studies", spec).await
    }

    pub async fn status(&self, id: StudyId) -> Result<StudyStatus, String> {
        self.get(&format!("/v1/studies/{id}")).await
    }

    pub async fn report(&self, id: StudyId) -> Result<StudyReport, String> {
        self.get(&format!("/v1/studies/{id}/report")).await
    }

    /// Every job of a fresh database (ids are allocated from 1), read until the first id
    /// that is not found.
    pub async fn jobs(&self) -> Result<Vec<JobInfo>, String> {
        let mut jobs = Vec::new();
        for id in 1.. {
            match self.get_opt::<JobInfo>(&format!("/v1/jobs/{id}")).await? {
                Some(job) => jobs.push(job),
                None => break,
            }
        }
        Ok(jobs)
    }

    /// Polls until the study leaves `running` or `limit` passes (then panics, showing the
    /// study's jobs by state). Transport errors are tolerated: the coordinator may be
    /// restarting.
    pub async fn wait(&self, id: StudyId, limit: Duration) -> StudyStatus {
        let start = Instant::now();
        let mut last = None;
        loop {
            if let Ok(s) = self.status(id).await {
                if s.state != StudyState::Running {
                    return s;
                }
                last = Some(s.jobs_by_state);
            }
            assert!(
                start.elapsed() < limit,
                "study {id} still running after {limit:?}; jobs by state: {last:?}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}
