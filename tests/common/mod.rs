//! Shared pieces of the end-to-end tests: a small HTTP client for the study API and the
//! small tabular study every test runs (seconds of CPU, real kernels).
#![allow(dead_code)]

use std::time::{Duration, Instant};

use opesel_protocol::datasets::{DatasetInfo, SimBehavior, SimulateRequest};
use opesel_protocol::studies::{
    CandidateSource, FqiGrid, SelectionPlan, Stage1, Stage2, StudyReport, StudySpec, StudyState,
    StudyStatus,
};
use opesel_protocol::{Approximator, Convention, StudyId};

pub mod processes;

/// The study API over real HTTP.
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
                .unwrap(),
        }
    }

    async fn send<T: serde::de::DeserializeOwned>(
        &self,
        req: reqwest::RequestBuilder,
    ) -> Result<T, String> {
        let resp = req
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let status = resp.status();
        let text = resp.text().await.map_err(|e| e.to_string())?;
        if !status.is_success() {
            return Err(format!("{status}: {text}"));
        }
        serde_json::from_str(&text).map_err(|e| format!("{e}: {text}"))
    }

    /// GET `path` (e.g. `/v1/workers`) as JSON.
    pub async fn get_json(&self, path: &str) -> Result<serde_json::Value, String> {
        self.send(self.http.get(format!("{}{path}", self.base)))
            .await
    }

    /// POST `body` to `path` as JSON.
    pub async fn post_json(
        &self,
        path: &str,
        body: &serde_json::Value,
    ) -> Result<serde_json::Value, String> {
        self.send(self.http.post(format!("{}{path}", self.base)).json(body))
            .await
    }

    pub async fn simulate(&self, req: &SimulateRequest) -> Result<DatasetInfo, String> {
        self.send(
            self.http
                .post(format!("{}/v1/datasets/simulate", self.base))
                .json(req),
        )
        .await
    }

    pub async fn submit(&self, spec: &StudySpec) -> Result<StudyStatus, String> {
        self.send(
            self.http
                .post(format!("{}/v1/studies", self.base))
                .json(spec),
        )
        .await
    }

    pub async fn status(&self, id: StudyId) -> Result<StudyStatus, String> {
        self.send(self.http.get(format!("{}/v1/studies/{id}", self.base)))
            .await
    }

    pub async fn report(&self, id: StudyId) -> Result<StudyReport, String> {
        self.send(
            self.http
                .get(format!("{}/v1/studies/{id}/report", self.base)),
        )
        .await
    }

    /// Polls until the study leaves `running` or `limit` passes (then panics). Transport
    /// errors are tolerated: the coordinator may be restarting.
    pub async fn wait(&self, id: StudyId, limit: Duration) -> StudyStatus {
        let start = Instant::now();
        loop {
            if let Ok(s) = self.status(id).await {
                if s.state != StudyState::Running {
                    return s;
                }
            }
            assert!(
                start.elapsed() < limit,
                "study {id} still running after {limit:?}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

/// Uniform-behaviour sepsis episodes.
pub fn sim(episodes: u32, seed: u32) -> SimulateRequest {
    SimulateRequest {
        behavior: SimBehavior::Uniform,
        episodes,
        seed,
        skip: 0,
        convention: Convention::Native,
    }
}

/// A tabular study: FQI snapshots 0..k as the candidates, `stage1` → FQE with α kept,
/// ground truth on.
pub fn tabular_spec(
    train: &DatasetInfo,
    val: &DatasetInfo,
    k: u32,
    stage1: Stage1,
    alpha: u32,
) -> StudySpec {
    StudySpec {
        name: Some("e2e".into()),
        training_dataset: train.id.clone(),
        validation_dataset: val.id.clone(),
        candidates: CandidateSource::FqiGrid(FqiGrid {
            layers: vec![],
            units: vec![],
            learning_rates: vec![],
            iterations: k - 1,
            snapshots: (0..k).collect(),
        }),
        selection: SelectionPlan {
            stage1,
            stage2: Stage2::Fqe,
            alpha,
            epsilon: 0.01,
            horizon: 20,
            extra_estimators: vec![],
            rule: Default::default(),
            gate_rule: Default::default(),
        },
        ground_truth: true,
        convention: Convention::Native,
        approximator: Approximator::Tabular,
        networks: Default::default(),
        seed: 7,
        max_attempts: None,
        uncertainty: Default::default(),
        behavior: Default::default(),
        behavior_table: None,
    }
}
