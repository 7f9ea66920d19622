//! `ground_truth`: the exact value of each candidate in the sepsis MDP.
//!
//! A candidate's action in each of the MDP's 1442 states is read off the policy (by state
//! index for tabular policies, from the state's features for neural ones; an ONNX policy's
//! distribution, greedy or stochastic, from the features too), and `J(π) = μ0 · V^π` is solved
//! exactly with the validation dataset's γ.

use ope::policy::TabularPolicy;
use ope::sepsis::{self, SepsisMdp, FEATURE_DIM, N_ACTIONS, N_STATES};
use opesel_protocol::jobs::{CandidateScore, GroundTruthSpec, JobResult};

use super::common;
use crate::artifacts::Policy;
use crate::runner::{JobInputs, JobOutput, OutputArtifacts};
use crate::{CancelFlag, JobError};

pub(crate) fn run(
    spec: &GroundTruthSpec,
    inputs: &JobInputs,
    cancel: &CancelFlag,
) -> Result<JobOutput, JobError> {
    let data = common::dataset(inputs, &spec.dataset)?;
    if data.n_actions != N_ACTIONS || data.feature_dim != FEATURE_DIM {
        return Err(JobError::InvalidInput(format!(
            "ground truth needs sepsis data ({N_ACTIONS} actions, {FEATURE_DIM} features), \
             got {} actions and {} features",
            data.n_actions, data.feature_dim
        )));
    }
    if let Some(n) = data.n_states {
        if n != N_STATES {
            return Err(JobError::InvalidInput(format!(
                "ground truth needs the sepsis state space ({N_STATES} states), got {n}"
            )));
        }
    }
    let mdp = SepsisMdp::new();
    let states: Vec<u32> = (0..N_STATES as u32).collect();
    let features: Vec<f32> = states.iter().flat_map(|&s| sepsis::features(s)).collect();
    let mut values = Vec::with_capacity(spec.candidates.len());
    for candidate in &spec.candidates {
        cancel.check()?;
        let policy = common::policy(inputs, candidate, spec.approximator, &data)?;
        let bad =
            |e: String| JobError::InvalidInput(format!("candidate {}: {e}", candidate.candidate));
        let table = match &policy {
            // An ONNX policy, greedy or stochastic, as its distribution on every state.
            Policy::Onnx(model) => {
                let mut probs = model
                    .probs(&features, N_ACTIONS)
                    .map_err(|e| bad(format!("ONNX policy: {e}")))?;
                // Probabilities summing to 1 within 1e-6, renormalised for the exact solve.
                for row in probs.chunks_exact_mut(N_ACTIONS) {
                    let sum: f64 = row.iter().sum();
                    row.iter_mut().for_each(|p| *p /= sum);
                }
                TabularPolicy::from_table(N_STATES, N_ACTIONS, probs)
                    .map_err(|e| bad(e.to_string()))?
            }
            _ => {
                let actions = policy.greedy_actions(&states, &features, N_STATES)?;
                TabularPolicy::from_greedy_actions(&actions, N_ACTIONS)
                    .map_err(|e| bad(e.to_string()))?
            }
        };
        let value = mdp.evaluate(&table, data.gamma).map_err(|e| {
            JobError::InvalidInput(format!("candidate {}: {e}", candidate.candidate))
        })?;
        values.push(CandidateScore {
            uncertainty: None,
            candidate: candidate.candidate,
            score: value,
        });
    }
    Ok(JobOutput {
        result: JobResult::GroundTruth { values },
        artifacts: OutputArtifacts::new(),
    })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use ope::dataset::{Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
    use opesel_protocol::jobs::{CandidatePolicy, JobSpec};
    use opesel_protocol::Approximator;

    use super::*;
    use crate::artifacts::TabularGreedyPolicy;
    use crate::cache::artifact_hash;
    use crate::kinds::OpeRunner;
    use crate::JobRunner;

    /// A one-episode sepsis-shaped dataset: only its γ and shape matter to ground truth.
    fn sepsis_dataset(gamma: f64) -> Vec<u8> {
        let step = |action| Step {
            features: sepsis::features(0).to_vec(),
            state: Some(0),
            action,
            reward: 0.0,
            propensity: None,
        };
        Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: FEATURE_DIM,
            n_actions: N_ACTIONS,
            gamma,
            n_states: Some(N_STATES),
            episodes: vec![Episode {
                id: 0,
                end: EpisodeEnd::Truncated,
                steps: vec![step(Some(0)), step(None)],
            }],
            feature_names: Vec::new(),
        }
        .to_json_vec()
    }

    #[test]
    fn exact_values_match_the_mdp_and_the_optimal_policy_wins() {
        let mdp = SepsisMdp::new();
        let optimal = mdp.optimal_policy(sepsis::GAMMA).unwrap();
        let never_treat = vec![0u32; N_STATES];
        let mut inputs = JobInputs::new();
        let data = sepsis_dataset(sepsis::GAMMA);
        let data_hash = artifact_hash(&data);
        inputs.insert(data_hash.clone(), Arc::new(data));
        let mut candidates = Vec::new();
        for (i, actions) in [optimal.clone(), never_treat.clone()]
            .into_iter()
            .enumerate()
        {
            let bytes = TabularGreedyPolicy::new(actions, N_ACTIONS).to_bytes();
            let hash = artifact_hash(&bytes);
            inputs.insert(hash.clone(), Arc::new(bytes));
            candidates.push(CandidatePolicy {
                candidate: i as u32,
                policy: hash,
            });
        }
        let spec = JobSpec::GroundTruth(GroundTruthSpec {
            dataset: data_hash,
            approximator: Approximator::Tabular,
            candidates,
        });
        let out = OpeRunner::new()
            .run(&spec, &inputs, &CancelFlag::new())
            .unwrap();
        let JobResult::GroundTruth { values } = out.result else {
            panic!("wrong result kind");
        };
        assert_eq!(values.len(), 2);
        assert_eq!(values[0].candidate, 0);
        assert_eq!(values[0].score, mdp.evaluate_greedy(&optimal).unwrap());
        assert_eq!(values[1].score, mdp.evaluate_greedy(&never_treat).unwrap());
        assert!(values[0].score > values[1].score);
    }

    #[test]
    fn non_sepsis_data_is_invalid_input() {
        let mut data: Dataset = serde_json::from_slice(&sepsis_dataset(0.9)).unwrap();
        data.n_actions = 4;
        let bytes = data.to_json_vec();
        let hash = artifact_hash(&bytes);
        let mut inputs = JobInputs::new();
        inputs.insert(hash.clone(), Arc::new(bytes));
        let spec = JobSpec::GroundTruth(GroundTruthSpec {
            dataset: hash,
            approximator: Approximator::Tabular,
            candidates: vec![],
        });
        let err = OpeRunner::new()
            .run(&spec, &inputs, &CancelFlag::new())
            .unwrap_err();
        assert!(
            matches!(err, JobError::InvalidInput(ref m) if m.contains("sepsis")),
            "{err}"
        );
    }

    #[test]
    fn a_cancelled_job_stops_before_computing() {
        let mut inputs = JobInputs::new();
        let data = sepsis_dataset(0.9);
        let data_hash = artifact_hash(&data);
        inputs.insert(data_hash.clone(), Arc::new(data));
        let spec = GroundTruthSpec {
            dataset: data_hash,
            approximator: Approximator::Tabular,
            candidates: vec![],
        };
        let cancel = CancelFlag::new();
        cancel.cancel();
        assert_eq!(
            OpeRunner::new()
                .run(&JobSpec::GroundTruth(spec), &inputs, &cancel)
                .unwrap_err(),
            JobError::Cancelled
        );
    }
}
