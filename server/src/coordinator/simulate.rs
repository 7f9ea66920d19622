//! Where a simulation runs: inside the coordinator while it is small (cheap, answered with
//! its dataset at once), else as a `generate_dataset` job a worker runs, so a large
//! simulation's episodes, JSON and hashing cost a worker's memory and CPU, never the
//! coordinator's. Either way the request is checked first by the same rules
//! ([`Coordinator::simulation_options`]); the job's leases, retries and failures are the
//! workflow's ([`crate::workflow::simulation`]).

use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::simulations::{Simulation, SimulationId};

use super::{Coordinator, DatasetRejection};
use crate::store::{StoreError, StoreResult};
use crate::workflow::simulation::simulation_id;

/// What `POST /v1/datasets/simulate` gives.
#[derive(Debug, Clone)]
pub enum Simulated {
    /// Simulated here and stored (201, or 200 when it was stored already).
    Inline(DatasetInfo),
    /// Planned as a job (202): follow it with `GET /v1/simulations/{id}`.
    Job(Simulation),
}

impl Coordinator {
    /// The largest artifact the store holds, in bytes: a dataset whose worst-case size is
    /// over it is refused before anything runs, wherever it would run.
    pub fn largest_artifact_bytes(&self) -> u64 {
        self.config.max_upload_bytes as u64
    }

    /// Simulates `req` here when it has at most `max_inline_simulated_episodes` episodes,
    /// else plans it as a job (or finds the simulation the same request already planned).
    pub async fn simulate(&self, req: SimulateRequest) -> Result<Simulated, DatasetRejection> {
        self.simulation_options(&req)?;
        if req.episodes <= self.config.max_inline_simulated_episodes {
            return self.simulate_dataset(req).await.map(Simulated::Inline);
        }
        let id = simulation_id(&req)?;
        let planned = self
            .store
            .start_simulation(id.clone(), req, self.now())
            .await?;
        if planned {
            self.notify_jobs();
        }
        let mut simulation = self.simulation(id.clone()).await?.ok_or_else(|| {
            StoreError::Corrupt(format!("simulation {id} vanished after it was planned"))
        })?;
        simulation.created = planned;
        Ok(Simulated::Job(simulation))
    }

    /// A simulation run as a job, with its dataset once done.
    pub async fn simulation(&self, id: SimulationId) -> StoreResult<Option<Simulation>> {
        self.store.simulation(id).await
    }
}
