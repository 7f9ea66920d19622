//! The seam between the claim loop and the computation: a [`JobRunner`] turns a job spec and
//! its fetched inputs into a result, on a blocking thread, polling a cancel flag.
//!
//! The claim loop knows nothing of estimators and the runner nothing of HTTP, leases or
//! retries; [`crate::kinds::OpeRunner`] is the runner that dispatches to the `ope` kernels.

use std::collections::HashMap;
use std::sync::Arc;

use ope::dataset::Dataset;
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

/// The artifacts a job's spec names, fetched and hash-verified before the job starts; its
/// datasets already parsed when the worker's dataset cache loaded them
/// ([`crate::datasets`]).
#[derive(Debug, Clone, Default)]
pub struct JobInputs {
    artifacts: HashMap<ArtifactHash, Arc<Vec<u8>>>,
    datasets: HashMap<ArtifactHash, Arc<Dataset>>,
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

    /// Adds the parsed, validated dataset artifact `hash`.
    pub fn insert_dataset(&mut self, hash: ArtifactHash, dataset: Arc<Dataset>) {
        self.datasets.insert(hash, dataset);
    }

    /// Number of distinct artifacts (bytes and parsed datasets).
    pub fn len(&self) -> usize {
        self.artifacts.len()
            + self
                .datasets
                .keys()
                .filter(|h| !self.artifacts.contains_key(*h))
                .count()
    }

    /// True when there are no inputs.
    pub fn is_empty(&self) -> bool {
        self.artifacts.is_empty() && self.datasets.is_empty()
    }

    /// The dataset artifact `hash`: the parsed copy the worker inserted, else its bytes
    /// parsed and validated now. A dataset that does not parse is invalid input.
    pub fn dataset(&self, hash: &ArtifactHash) -> Result<Arc<Dataset>, JobError> {
        if let Some(dataset) = self.datasets.get(hash) {
            return Ok(Arc::clone(dataset));
        }
        Dataset::from_json_slice(self.bytes(hash)?)
            .map(Arc::new)
            .map_err(|e| JobError::InvalidInput(format!("dataset {hash}: {e}")))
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
    let (dataset, others) = spec_roles(spec);
    unique(dataset.into_iter().chain(others))
}

/// The dataset a spec names (every kind but `generate_dataset` has one): the worker loads it
/// through its dataset cache, parsed, rather than as bytes.
pub fn spec_dataset(spec: &JobSpec) -> Option<ArtifactHash> {
    spec_roles(spec).0.cloned()
}

/// The artifacts other than the dataset a spec names, deduplicated, in a stable order: what
/// the worker fetches as bytes (a hash named both as the dataset and otherwise is here too).
pub fn spec_byte_inputs(spec: &JobSpec) -> Vec<ArtifactHash> {
    unique(spec_roles(spec).1)
}

/// The spec's dataset, and every other artifact it names.
fn spec_roles(spec: &JobSpec) -> (Option<&ArtifactHash>, Vec<&ArtifactHash>) {
    let mut others: Vec<&ArtifactHash> = Vec::new();
    let dataset = match spec {
        JobSpec::GenerateDataset(_) => None,
        JobSpec::TrainCandidates(s) => Some(&s.dataset),
        JobSpec::FitBehavior(s) | JobSpec::FitAmModels(s) => {
            others.extend(&s.behavior_table);
            Some(&s.dataset)
        }
        JobSpec::Wis(s) => {
            others.push(&s.behavior_model);
            others.extend(s.candidates.iter().map(|c| &c.policy));
            Some(&s.dataset)
        }
        JobSpec::Am(s) => {
            others.extend([&s.am_model, &s.candidate.policy]);
            Some(&s.dataset)
        }
        JobSpec::Fqe(s) => {
            others.push(&s.candidate.policy);
            Some(&s.dataset)
        }
        JobSpec::FqeRefit(s) => {
            others.push(&s.candidate.policy);
            Some(&s.dataset)
        }
        JobSpec::WdrFqe(s) => {
            others.extend([&s.behavior_model, &s.q_model, &s.candidate.policy]);
            Some(&s.dataset)
        }
        JobSpec::GroundTruth(s) => {
            others.extend(s.candidates.iter().map(|c| &c.policy));
            Some(&s.dataset)
        }
    };
    (dataset, others)
}

fn unique<'a>(hashes: impl IntoIterator<Item = &'a ArtifactHash>) -> Vec<ArtifactHash> {
    let mut unique: Vec<ArtifactHash> = Vec::new();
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
        assert_eq!(spec_dataset(&spec), Some(hash('a')));
        assert_eq!(
            spec_byte_inputs(&spec),
            vec![hash('b'), hash('c'), hash('d')]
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
