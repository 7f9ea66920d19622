//! `generate_dataset`: simulate a sepsis dataset and upload its canonical JSON.

use ope::dataset::Convention;
use ope::sepsis::{generate, Behavior, GenerateOptions, SepsisMdp};
use opesel_protocol::datasets::SimBehavior;
use opesel_protocol::jobs::{GenerateDatasetSpec, JobResult};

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
    let mut artifacts = OutputArtifacts::new();
    let hash = artifacts.add(dataset.to_json_vec());
    Ok(JobOutput {
        result: JobResult::GenerateDataset { dataset: hash },
        artifacts,
    })
}
