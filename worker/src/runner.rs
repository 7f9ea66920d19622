//! The seam between the claim loop and the computation: a [`JobRunner`] turns a job spec and
//! its fetched inputs into a result, on a blocking thread, polling a cancel flag.
//!
//! The claim loop knows nothing of estimators and the runner nothing of HTTP, leases or
//! retries; [`crate::kinds::OpeRunner`] is the runner that dispatches to the `ope` kernels.

use std::collections::HashMap;
use std::sync::Arc;

use opesel_protocol::jobs::{JobResult, JobSpec};
use opesel_protocol::ArtifactHash;
use serde::de::DeserializeOwned;

use crate::cache::artifact_hash;
use crate::{CancelFlag, JobError};

/// Computes jobs. Implementations must be deterministic for a given spec and inputs (every
/// stochastic step is seeded by the spec), must return [`JobError::Cancelled`] soon after
/// `cancel` is set, and must not panic on bad input (a panic is caught, but reported as a bug).
pub trait JobRunner: Send + Sync + 'static {
    /// Runs one job to completion.
    fn run(
        &self,
        spec: &JobSpec,
        inputs: &JobInputs,
        cancel: &CancelFlag,
    ) -> Result<JobOutput, JobError>;
}

/// The artifacts a job's spec names, fetched and hash-verified before the job starts.
#[derive(Debug, Clone, Default)]
pub struct JobInputs {
    artifacts: HashMap<ArtifactHash, Arc<Vec<u8>>>,
}

impl JobInputs {
    /// No inputs.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds the verified bytes of `hash`.
    pub fn insert(&mut self, hash: ArtifactHash, bytes: Arc<Vec<u8>>) {
        self.artifacts.insert(hash, bytes);
    }

    /// Number of distinct artifacts.
    pub fn len(&self) -> usize {
        self.artifacts.len()
    }

    /// True when there are no inputs.
    pub fn is_empty(&self) -> bool {
        self.artifacts.is_empty()
    }

    /// The bytes of `hash`. Missing bytes mean the worker did not fetch what the spec names, a
    /// worker fault worth a retry.
    pub fn bytes(&self, hash: &ArtifactHash) -> Result<&[u8], JobError> {
        self.artifacts
            .get(hash)
            .map(|b| b.as_slice())
            .ok_or_else(|| JobError::Internal(format!("input artifact {hash} was not fetched")))
    }

    /// Decodes the JSON artifact `hash` as a `T`; `what` names it in the error. Bytes that do
    /// not decode are invalid input: their hash is right, so they are what the spec asked for.
    pub fn json<T: DeserializeOwned>(
        &self,
        hash: &ArtifactHash,
        what: &str,
    ) -> Result<T, JobError> {
        serde_json::from_slice(self.bytes(hash)?).map_err(|e| {
            JobError::InvalidInput(format!("{what} artifact {hash} does not decode: {e}"))
        })
    }
}

/// What a job produced: its result and the artifacts the result names (uploaded by the
/// worker before completing).
#[derive(Debug, Clone)]
pub struct JobOutput {
    /// The typed result posted to the coordinator.
    pub result: JobResult,
    /// Every artifact the result refers to.
    pub artifacts: OutputArtifacts,
}

/// Artifacts written by a job, each named by its hash.
#[derive(Debug, Clone, Default)]
pub struct OutputArtifacts {
    items: Vec<(ArtifactHash, Vec<u8>)>,
}

impl OutputArtifacts {
    /// None yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `bytes` and returns the hash to put in the result. Adding the same bytes twice
    /// (two snapshots that happen to be equal policies) stores them once.
    pub fn add(&mut self, bytes: Vec<u8>) -> ArtifactHash {
        let hash = artifact_hash(&bytes);
        if !self.items.iter().any(|(h, _)| *h == hash) {
            self.items.push((hash.clone(), bytes));
        }
        hash
    }

    /// Serializes `value` as JSON and adds it.
    pub fn add_json<T: serde::Serialize>(&mut self, value: &T) -> Result<ArtifactHash, JobError> {
        let bytes = serde_json::to_vec(value)
            .map_err(|e| JobError::Internal(format!("cannot encode an output artifact: {e}")))?;
        Ok(self.add(bytes))
    }

    /// The artifacts, in the order added.
    pub fn items(&self) -> &[(ArtifactHash, Vec<u8>)] {
        &self.items
    }

    /// The hashes, in the order added.
    pub fn hashes(&self) -> Vec<ArtifactHash> {
        self.items.iter().map(|(h, _)| h.clone()).collect()
    }
}

/// Every artifact a spec names, deduplicated, in a stable order: what the worker fetches
/// before starting the job.
pub fn spec_inputs(spec: &JobSpec) -> Vec<ArtifactHash> {
    let mut hashes: Vec<&ArtifactHash> = Vec::new();
    match spec {
        JobSpec::GenerateDataset(_) => {}
        JobSpec::TrainCandidates(s) => hashes.push(&s.dataset),
        JobSpec::FitBehavior(s) | JobSpec::FitAmModels(s) => {
            hashes.push(&s.dataset);
            hashes.extend(&s.behavior_table);
        }
        JobSpec::Wis(s) => {
            hashes.extend([&s.dataset, &s.behavior_model]);
            hashes.extend(s.candidates.iter().map(|c| &c.policy));
        }
        JobSpec::Am(s) => hashes.extend([&s.dataset, &s.am_model, &s.candidate.policy]),
        JobSpec::Fqe(s) => hashes.extend([&s.dataset, &s.candidate.policy]),
        JobSpec::FqeRefit(s) => hashes.extend([&s.dataset, &s.candidate.policy]),
        JobSpec::WdrFqe(s) => hashes.extend([
            &s.dataset,
            &s.behavior_model,
            &s.q_model,
            &s.candidate.policy,
        ]),
        JobSpec::GroundTruth(s) => {
            hashes.push(&s.dataset);
            hashes.extend(s.candidates.iter().map(|c| &c.policy));
        }
    }
    let mut unique: Vec<ArtifactHash> = Vec::with_capacity(hashes.len());
    for h in hashes {
        if !unique.contains(h) {
            unique.push(h.clone());
        }
    }
    unique
}

#[cfg(test)]
mod tests {
    use super::*;
    use opesel_protocol::jobs::{CandidatePolicy, WisSpec};
    use opesel_protocol::Convention;

    fn hash(byte: char) -> ArtifactHash {
        ArtifactHash::parse(&byte.to_string().repeat(64)).unwrap()
    }

    #[test]
    fn inputs_of_a_wis_job_are_dataset_behaviour_and_each_policy_once() {
        let spec = JobSpec::Wis(WisSpec {
            dataset: hash('a'),
            convention: Convention::Native,
            approximator: None,
            behavior_model: hash('b'),
            epsilon: 0.01,
            candidates: vec![
                CandidatePolicy {
                    candidate: 0,
                    policy: hash('c'),
                },
                CandidatePolicy {
                    candidate: 1,
                    policy: hash('c'),
                },
                CandidatePolicy {
                    candidate: 2,
                    policy: hash('d'),
                },
            ],
            uncertainty: None,
        });
        assert_eq!(
            spec_inputs(&spec),
            vec![hash('a'), hash('b'), hash('c'), hash('d')]
        );
    }

    #[test]
    fn output_artifacts_are_named_by_hash_and_deduplicated() {
        let mut out = OutputArtifacts::new();
        let h1 = out.add(b"abc".to_vec());
        let h2 = out.add(b"abc".to_vec());
        assert_eq!(h1, h2);
        assert_eq!(
            h1.as_str(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(out.items().len(), 1);
    }

    #[test]
    fn undecodable_input_is_invalid_and_missing_input_is_internal() {
        let mut inputs = JobInputs::new();
        inputs.insert(hash('a'), Arc::new(b"{broken".to_vec()));
        let err = inputs
            .json::<serde_json::Value>(&hash('a'), "dataset")
            .unwrap_err();
        assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
        assert!(!err.retryable());
        let err = inputs.bytes(&hash('b')).unwrap_err();
        assert!(err.retryable(), "{err}");
    }
}
