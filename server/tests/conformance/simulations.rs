//! Simulations run as jobs of no study, on every backend: the same request names one
//! simulation; its job is claimed like any other; the completion registers the dataset from
//! the worker's summary once it matches the stored artifact; a failed simulation shows its
//! reason and runs anew when asked for again.

use opesel_protocol::datasets::{DatasetOrigin, SimBehavior, SimulateRequest};
use opesel_protocol::jobs::{CompleteRequest, FailRequest, JobResult, JobSpec, JobState};
use opesel_protocol::simulations::{DatasetSummary, Simulation, SimulationState};
use opesel_protocol::Convention;
use opesel_server::coordinator::{sha256_hex, Simulated};
use opesel_server::store::StoreError;
use opesel_server::Coordinator;

use crate::conformance;
use crate::fixtures::claim;

/// One episode over the default inline cap: a job.
const EPISODES: u32 = opesel_server::config::DEFAULT_MAX_INLINE_SIMULATED_EPISODES + 1;

fn request(seed: u32) -> SimulateRequest {
    SimulateRequest {
        behavior: SimBehavior::Uniform,
        episodes: EPISODES,
        seed,
        skip: 0,
        convention: Convention::Native,
    }
}

async fn planned(c: &Coordinator, req: &SimulateRequest) -> Simulation {
    match c.simulate(req.clone()).await {
        Ok(Simulated::Job(s)) => s,
        Ok(Simulated::Inline(d)) => panic!("simulated inline: {d:?}"),
        Err(e) => panic!("refused: {e}"),
    }
}

conformance! {
    async fn a_simulation_job_registers_its_dataset_and_a_failed_one_runs_anew(h: Harness) {
        let req = request(9);
        let first = planned(&h.c, &req).await;
        assert!(first.created && first.state == SimulationState::Pending, "{first:?}");
        let again = planned(&h.c, &req).await;
        assert_eq!((&again.id, again.job_id, again.created), (&first.id, first.job_id, false));

        let job = claim(&h.c, "w").await.expect("the simulation's job");
        assert_eq!(job.job_id, first.job_id);
        assert!(job.study_id.is_none());
        assert!(matches!(&job.spec, JobSpec::GenerateDataset(g) if g.simulate == req));
        let running = h.c.simulation(first.id.clone()).await.unwrap().unwrap();
        assert_eq!(running.state, SimulationState::Running);

        // The worker's upload (its bytes stand in for the dataset) and its summary.
        let bytes = b"the dataset a worker uploaded".to_vec();
        let hash = sha256_hex(&bytes);
        h.c.put_artifact(hash.clone(), bytes.clone()).await.unwrap();
        let summary = DatasetSummary {
            episodes: u64::from(EPISODES),
            steps: 12 * u64::from(EPISODES),
            feature_dim: 21,
            n_actions: 8,
            n_states: Some(1442),
            gamma: 0.99,
            bytes: bytes.len() as u64,
        };
        let complete = |summary: DatasetSummary| CompleteRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            idempotency_key: "simulated".into(),
            result: JobResult::GenerateDataset {
                dataset: hash.clone(),
                summary: Some(summary),
            },
            artifacts: vec![hash.clone()],
            cpu_seconds: 1.0,
            wall_seconds: 1.0,
        };
        let wrong = DatasetSummary { bytes: 7, ..summary.clone() };
        match h.c.complete(job.job_id, complete(wrong)).await {
            Err(StoreError::Invalid { field, .. }) => assert_eq!(field, "result.summary.bytes"),
            other => panic!("{other:?}"),
        }
        let done = h.c.complete(job.job_id, complete(summary.clone())).await.unwrap();
        assert_eq!(done.state, JobState::Completed);
        let done = h.c.simulation(first.id.clone()).await.unwrap().unwrap();
        assert_eq!(done.state, SimulationState::Done);
        let dataset = done.dataset.expect("its dataset");
        assert_eq!((&dataset.id, dataset.episodes, dataset.steps), (&hash, summary.episodes, summary.steps));
        assert_eq!(dataset.origin, DatasetOrigin::Simulated { request: req.clone() });
        assert_eq!(h.c.get_dataset(hash.clone()).await.unwrap().map(|d| d.bytes), Some(bytes.len() as u64));
        let again = planned(&h.c, &req).await;
        assert_eq!((again.state, again.job_id, again.created), (SimulationState::Done, first.job_id, false));

        // Another request fails for good: failed with the reason, then planned anew.
        let other = planned(&h.c, &request(10)).await;
        let job = claim(&h.c, "w").await.expect("its job");
        h.c.fail(job.job_id, FailRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            message: "the worker ran out of memory".into(),
            retryable: false,
            cpu_seconds: None,
            wall_seconds: None,
        })
        .await
        .unwrap();
        let failed = h.c.simulation(other.id.clone()).await.unwrap().unwrap();
        assert_eq!(failed.state, SimulationState::Failed);
        assert_eq!(failed.error.as_deref(), Some("the worker ran out of memory"));
        let anew = planned(&h.c, &request(10)).await;
        assert_eq!((&anew.id, anew.state, anew.created), (&other.id, SimulationState::Pending, true));
        assert_ne!(anew.job_id, other.job_id);
    }
}
