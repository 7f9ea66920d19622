//! `generate_dataset`: simulate a sepsis dataset and upload its canonical JSON, reporting its
//! summary so the coordinator registers the dataset without reading it back.

use ope::dataset::Convention;
use ope::sepsis::{generate, Behavior, GenerateOptions, SepsisMdp};
use opesel_protocol::datasets::SimBehavior;
use opesel_protocol::jobs::{GenerateDatasetSpec, JobResult};
use opesel_protocol::simulations::DatasetSummary;

use crate::runner::{JobOutput, OutputArtifacts};
use crate::JobError;

/// Largest number of episodes one job simulates (the reference uses 10,000 per split).
const MAX_EPISODES: u32 = 1_000_000;

pub(crate) fn run(spec: &GenerateDatasetSpec) -> Result<JobOutput, JobError> {
    let sim = &spec.simulate;
    if sim.episodes == 0 || sim.episodes > MAX_EPISODES {
        return Err(JobError::InvalidInput(format!(
            "episodes must be in 1..={MAX_EPISODES}, got {}",
            sim.episodes
        )));
    }
    let behavior = match &sim.behavior {
        SimBehavior::Uniform => Behavior::Uniform,
        SimBehavior::EpsilonGreedy { epsilon } => Behavior::EpsilonGreedy(*epsilon),
        SimBehavior::Constant { action } => Behavior::Constant(*action),
    };
    let options = GenerateOptions {
        behavior,
        episodes: u64::from(sim.episodes),
        seed: sim.seed,
        skip: sim.skip,
        convention: match sim.convention {
            opesel_protocol::Convention::Native => Convention::Native,
            opesel_protocol::Convention::TangWiens2021 => Convention::TangWiens2021,
        },
    };
    let dataset = generate(&SepsisMdp::new(), &options)
        .map_err(|e| JobError::InvalidInput(format!("simulation: {e}")))?;
    let bytes = dataset.to_json_vec();
    let summary = summary(&dataset, bytes.len());
    // The episodes are freed before the upload: only the bytes are held from here on.
    drop(dataset);
    let mut artifacts = OutputArtifacts::new();
    let hash = artifacts.add(bytes);
    Ok(JobOutput {
        result: JobResult::GenerateDataset {
            dataset: hash,
            summary: Some(summary),
        },
        artifacts,
    })
}

/// What the coordinator records of the dataset (it never reads the file back): the counts
/// and shape of `d`, whose canonical JSON is `bytes` long.
pub(crate) fn summary(d: &ope::dataset::Dataset, bytes: usize) -> DatasetSummary {
    DatasetSummary {
        episodes: d.episodes.len() as u64,
        steps: d.n_steps() as u64,
        // The simulator's shapes are small constants; saturate rather than wrap regardless.
        feature_dim: u32::try_from(d.feature_dim).unwrap_or(u32::MAX),
        n_actions: u32::try_from(d.n_actions).unwrap_or(u32::MAX),
        n_states: d.n_states.map(|n| u32::try_from(n).unwrap_or(u32::MAX)),
        gamma: d.gamma,
        bytes: bytes as u64,
    }
}
