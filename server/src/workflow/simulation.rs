//! Simulations as jobs: a `POST /v1/datasets/simulate` too large to run inside the
//! coordinator becomes a `generate_dataset` job of no study, which a worker claims, retries
//! and completes under the same lease rules as every other job.
//!
//! - [`start`]: the same canonical request names the same simulation; it gets a job unless it
//!   has a live or completed one (a failed simulation asked for again runs anew);
//! - [`record_dataset`]: the completion registers the dataset from the summary the worker
//!   computed, after checking it against the request, the simulator's header and the stored
//!   artifact's size, so the coordinator never reads the file back;
//! - [`view`]: the simulation as the API shows it, read off its job and result.

use opesel_protocol::datasets::{DatasetInfo, DatasetOrigin, SimulateRequest};
use opesel_protocol::jobs::{GenerateDatasetSpec, JobKind, JobResult, JobSpec, JobState};
use opesel_protocol::simulations::{DatasetSummary, Simulation, SimulationId, SimulationState};
use opesel_protocol::{ArtifactHash, JobId};

use super::model::JobRow;
use super::Tx;
use crate::store::codec::{from_json, to_json};
use crate::store::{StoreError, StoreResult};

/// The job key of a simulation's job (unique keys matter only within a study; it has none).
pub const JOB_KEY: &str = "simulate";

/// The simulation a request names: the SHA-256 of its canonical JSON (defaults filled in,
/// fields in their one order), so equal requests name one simulation.
pub fn simulation_id(req: &SimulateRequest) -> StoreResult<SimulationId> {
    Ok(SimulationId(crate::coordinator::sha256_hex(
        to_json(req)?.as_bytes(),
    )))
}

/// Gives the simulation `id` of `req` a job unless it has one that is live or completed;
/// true when a job was planned now (the first request, or one after a failure).
pub async fn start<T: Tx>(
    tx: &mut T,
    max_attempts: u32,
    id: &SimulationId,
    req: &SimulateRequest,
    now: i64,
) -> StoreResult<bool> {
    let sid = id.to_string();
    if let Some((_, state)) = tx.simulation_job(&sid).await? {
        if !matches!(state, JobState::Dead | JobState::Cancelled) {
            return Ok(false);
        }
    }
    let spec = to_json(&JobSpec::GenerateDataset(GenerateDatasetSpec {
        simulate: req.clone(),
    }))?;
    let job = tx
        .insert_free_job(JobKind::GenerateDataset, JOB_KEY, &spec, max_attempts, now)
        .await?;
    tx.put_simulation(&sid, &to_json(req)?, job, now).await?;
    Ok(true)
}

/// Registers the dataset a `generate_dataset` job uploaded, from the worker's summary: the
/// artifact must be stored with the stated size, and the summary must be what the job's
/// request gives (its episodes, the simulator's shape and discount, a step count its episodes
/// can have). The row's origin is the request. A dataset already stored keeps its row.
pub async fn record_dataset<T: Tx>(
    tx: &mut T,
    job: &JobRow,
    dataset: &ArtifactHash,
    summary: Option<&DatasetSummary>,
    now: i64,
) -> StoreResult<()> {
    let spec = job
        .spec
        .as_deref()
        .ok_or_else(|| StoreError::Corrupt(format!("job {} has no spec", job.id)))?;
    let JobSpec::GenerateDataset(spec) = from_json::<JobSpec>("job spec", spec)? else {
        return Err(StoreError::Corrupt(format!("job {} spec kind", job.id)));
    };
    let req = spec.simulate;
    let size = tx.artifact_size(dataset).await?.ok_or_else(|| {
        StoreError::invalid(
            "result.dataset",
            format!("artifact {dataset} was not uploaded"),
        )
    })?;
    let summary = summary.ok_or_else(|| {
        StoreError::invalid(
            "result.summary",
            "is required: the coordinator records the dataset from it",
        )
    })?;
    check_summary(&req, summary, size)?;
    let info = DatasetInfo {
        id: dataset.clone(),
        episodes: summary.episodes,
        steps: summary.steps,
        feature_dim: summary.feature_dim,
        n_actions: summary.n_actions,
        n_states: summary.n_states,
        gamma: summary.gamma,
        bytes: size,
        origin: DatasetOrigin::Simulated { request: req },
        created_at: now,
        created: true,
    };
    tx.insert_dataset(&info, now).await?;
    Ok(())
}

/// The summary's own rules against the request and the stored size (`result.summary.*`).
fn check_summary(req: &SimulateRequest, s: &DatasetSummary, size: u64) -> StoreResult<()> {
    let bad = |field: &str, message: String| {
        Err(StoreError::invalid(
            format!("result.summary.{field}"),
            message,
        ))
    };
    if s.bytes != size {
        return bad(
            "bytes",
            format!("the uploaded artifact is {size} bytes, not {}", s.bytes),
        );
    }
    if s.episodes != u64::from(req.episodes) {
        return bad(
            "episodes",
            format!(
                "the job simulates {} episodes, not {}",
                req.episodes, s.episodes
            ),
        );
    }
    // The simulator's header: every dataset it writes has this shape and discount.
    let header = ope::sepsis::convert::empty_dataset();
    let shape = [
        (
            "feature_dim",
            header.feature_dim as u64,
            u64::from(s.feature_dim),
        ),
        ("n_actions", header.n_actions as u64, u64::from(s.n_actions)),
    ];
    for (field, want, got) in shape {
        if want != got {
            return bad(
                field,
                format!("the simulator's datasets have {want}, not {got}"),
            );
        }
    }
    let want_states = header.n_states.map(|n| n as u64);
    if s.n_states.map(u64::from) != want_states {
        return bad(
            "n_states",
            format!(
                "the simulator's datasets have {want_states:?}, not {:?}",
                s.n_states
            ),
        );
    }
    if s.gamma.to_bits() != header.gamma.to_bits() {
        return bad(
            "gamma",
            format!(
                "the simulator's datasets have {}, not {}",
                header.gamma, s.gamma
            ),
        );
    }
    let convention = match req.convention {
        opesel_protocol::Convention::Native => ope::dataset::Convention::Native,
        opesel_protocol::Convention::TangWiens2021 => ope::dataset::Convention::TangWiens2021,
    };
    let most = s
        .episodes
        .saturating_mul(ope::sepsis::convert::max_episode_steps(convention) as u64);
    if s.steps > most {
        return bad(
            "steps",
            format!(
                "{} episodes have at most {most} steps, not {}",
                s.episodes, s.steps
            ),
        );
    }
    Ok(())
}

/// A simulation's row with its job's state and result, as a backend reads it.
#[derive(Debug, Clone)]
pub struct SimulationRow {
    /// Its id.
    pub id: String,
    /// JSON `SimulateRequest`.
    pub request: String,
    /// When it was first asked for.
    pub created_at: i64,
    /// Its latest job.
    pub job_id: i64,
    /// That job's state.
    pub job_state: JobState,
    /// That job's last error.
    pub last_error: Option<String>,
    /// That job's result (JSON `JobResult`), once completed.
    pub result: Option<String>,
}

impl SimulationRow {
    /// The dataset the job's result names, once completed.
    pub fn dataset(&self) -> StoreResult<Option<ArtifactHash>> {
        let Some(result) = &self.result else {
            return Ok(None);
        };
        match from_json::<JobResult>("simulation result", result)? {
            JobResult::GenerateDataset { dataset, .. } => Ok(Some(dataset)),
            other => Err(StoreError::Corrupt(format!(
                "simulation {} has a {} result",
                self.id,
                other.kind()
            ))),
        }
    }
}

/// The simulation as the API shows it: its state read off its job's (waiting and retrying
/// jobs are pending, completed ones done, dead or cancelled ones failed), with the dataset
/// the result registered (`dataset`, looked up by the caller) once done.
pub fn view(row: SimulationRow, dataset: Option<DatasetInfo>) -> StoreResult<Simulation> {
    let state = match row.job_state {
        JobState::Pending | JobState::Available | JobState::Retryable => SimulationState::Pending,
        JobState::Running => SimulationState::Running,
        JobState::Completed => SimulationState::Done,
        JobState::Dead | JobState::Cancelled => SimulationState::Failed,
    };
    if state == SimulationState::Done && dataset.is_none() {
        return Err(StoreError::Corrupt(format!(
            "simulation {} is done but its dataset is not stored",
            row.id
        )));
    }
    let error = match row.job_state {
        JobState::Retryable | JobState::Dead | JobState::Cancelled => row.last_error,
        _ => None,
    };
    Ok(Simulation {
        id: SimulationId(
            ArtifactHash::parse(&row.id).map_err(|e| StoreError::Corrupt(e.to_string()))?,
        ),
        state,
        request: from_json("simulation request", &row.request)?,
        job_id: JobId(row.job_id),
        dataset: if state == SimulationState::Done {
            dataset
        } else {
            None
        },
        error,
        created_at: row.created_at,
        created: false,
    })
}
