//! The tabular job kinds chained as a study chains them, checked number for number against
//! `ope::tabular::experiment`, which scores the same candidates in one process.

use std::sync::Arc;

use ope::sepsis::{tabular_rows, SepsisMdp};
use ope::tabular::experiment::{run as experiment, ExperimentInputs};
use ope::tabular::{TabularData, TabularError, TabularOptions};
use opesel_protocol::datasets::{SimBehavior, SimulateRequest};
use opesel_protocol::jobs::{
    AmSpec, CandidatePolicy, FitModelSpec, FqeSpec, GenerateDatasetSpec, GroundTruthSpec,
    JobResult, JobSpec, TrainCandidatesSpec, WdrFqeSpec, WisSpec,
};
use opesel_protocol::uncertainty::{BootstrapSpec, ScoreUncertainty, UncertaintyMethod};
use opesel_protocol::{Approximator, ArtifactHash, Convention};

use super::OpeRunner;
use crate::runner::{JobInputs, JobOutput, JobRunner};
use crate::{CancelFlag, JobError};

/// Runs `spec` with every artifact produced so far as its inputs, and stores its outputs.
fn run(store: &mut JobInputs, spec: JobSpec) -> Result<JobResult, JobError> {
    let JobOutput { result, artifacts } = OpeRunner::new().run(&spec, store, &CancelFlag::new())?;
    for (hash, bytes) in artifacts.items() {
        store.insert(hash.clone(), Arc::new(bytes.clone()));
    }
    Ok(result)
}

/// The bootstrap a study with seed 3 and 50 replicates asks its estimator jobs for.
fn boot() -> Option<BootstrapSpec> {
    Some(BootstrapSpec {
        replicates: 50,
        level: 0.9,
        tau: 0.01,
        seed: 3,
    })
}

/// Checks the shape of a score's uncertainty: 50 finite replicates, an ordered interval that
/// the point estimate lies in or near, and diagnostics exactly for the weighted estimators.
fn check_uncertainty(
    what: &str,
    score: f64,
    u: Option<&ScoreUncertainty>,
    method: UncertaintyMethod,
) {
    let u = u.unwrap_or_else(|| panic!("{what}: no uncertainty"));
    assert_eq!(u.method, method, "{what}");
    assert_eq!(u.replicates.len(), 50, "{what}");
    assert!(u.validate(Some(50)).is_ok(), "{what}: {u:?}");
    assert!(u.se >= 0.0 && u.lower <= u.upper, "{what}: {u:?}");
    let slack = 4.0 * u.se + 1e-9;
    assert!(
        u.lower - slack <= score && score <= u.upper + slack,
        "{what}: {score} far outside [{}, {}]",
        u.lower,
        u.upper
    );
    let weighted = method == UncertaintyMethod::EpisodeBootstrap;
    assert_eq!(u.diagnostics.is_some(), weighted, "{what}");
    if let Some(d) = &u.diagnostics {
        assert!(d.ess <= d.nonzero_episodes as f64 + 1e-9, "{what}: {d:?}");
        assert!(
            (0.0..=1.0).contains(&d.support) && d.tau == 0.01,
            "{what}: {d:?}"
        );
        assert!((0.0..=1.0).contains(&d.max_weight_share), "{what}: {d:?}");
    }
}

fn simulate(store: &mut JobInputs, seed: u32, episodes: u32) -> ArtifactHash {
    let spec = JobSpec::GenerateDataset(GenerateDatasetSpec {
        simulate: SimulateRequest {
            behavior: SimBehavior::Uniform,
            episodes,
            seed,
            skip: 0,
            convention: Convention::Native,
        },
    });
    match run(store, spec).unwrap() {
        JobResult::GenerateDataset { dataset, .. } => dataset,
        other => panic!("unexpected {other:?}"),
    }
}

#[test]
fn tabular_kinds_reproduce_the_in_process_experiment() {
    let mut store = JobInputs::new();
    let train = simulate(&mut store, 1, 300);
    let val = simulate(&mut store, 2, 300);
    let snapshots = vec![0u32, 2, 5, 10];
    let candidates: Vec<u32> = (0..snapshots.len() as u32).collect();

    let JobResult::TrainCandidates { policies } = run(
        &mut store,
        JobSpec::TrainCandidates(TrainCandidatesSpec {
            dataset: train.clone(),
            convention: Convention::Native,
            approximator: Approximator::Tabular,
            layers: 0,
            units: 0,
            learning_rate: 0.0,
            iterations: 10,
            snapshots: snapshots.clone(),
            candidates: candidates.clone(),
            seed: 0,
            networks: Default::default(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let cands: Vec<CandidatePolicy> = policies
        .iter()
        .map(|p| CandidatePolicy {
            candidate: p.candidate,
            policy: p.policy.clone(),
        })
        .collect();
    let fit = FitModelSpec {
        dataset: val.clone(),
        convention: Convention::Native,
        approximator: Approximator::Tabular,
        seed: 0,
        networks: Default::default(),
        behavior: Default::default(),
        behavior_table: None,
    };
    let JobResult::FitBehavior { model: pi_b } =
        run(&mut store, JobSpec::FitBehavior(fit.clone())).unwrap()
    else {
        panic!("wrong result")
    };
    let JobResult::FitAmModels { model: am_model } =
        run(&mut store, JobSpec::FitAmModels(fit)).unwrap()
    else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores: wis, .. } = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: None,
            behavior_model: pi_b.clone(),
            epsilon: 0.01,
            candidates: cands.clone(),
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    // Paired: a job scoring one candidate resamples the same episodes as one scoring all.
    let JobResult::Wis { scores: alone, .. } = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: None,
            behavior_model: pi_b.clone(),
            epsilon: 0.01,
            candidates: vec![cands[2].clone()],
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    assert_eq!(alone[0].uncertainty, wis[2].uncertainty);
    assert_ne!(
        wis[1].uncertainty.as_ref().map(|u| &u.replicates),
        wis[2].uncertainty.as_ref().map(|u| &u.replicates)
    );
    let JobResult::GroundTruth { values: truth } = run(
        &mut store,
        JobSpec::GroundTruth(GroundTruthSpec {
            dataset: val.clone(),
            approximator: Approximator::Tabular,
            candidates: cands.clone(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };

    // The same experiment in one process.
    let mdp = SepsisMdp::new();
    let opts = TabularOptions::sepsis(ope::dataset::Convention::Native);
    let data_of = |hash: &ArtifactHash| {
        let ds = ope::dataset::Dataset::from_json_slice(store.bytes(hash).unwrap()).unwrap();
        TabularData::new(&tabular_rows(&ds, ope::dataset::Convention::Native), &opts).unwrap()
    };
    let true_value = |a: &[u32]| {
        mdp.evaluate_greedy(a)
            .map_err(|e| TabularError::InvalidOption(e.to_string()))
    };
    let report = experiment(
        &data_of(&train),
        &data_of(&val),
        &ExperimentInputs {
            options: &opts,
            iterations: 10,
            true_initial: mdp.initial_distribution(),
            true_value: &true_value,
            threads: 1,
        },
    )
    .unwrap();

    for (i, c) in cands.iter().enumerate() {
        let expected = &report.candidates[snapshots[i] as usize];
        assert_eq!(wis[i].candidate, c.candidate);
        // The bootstrap leaves every point estimate bit for bit as it was.
        assert_eq!(
            Some(wis[i].score),
            expected.scores.wis,
            "WIS of candidate {i}"
        );
        check_uncertainty(
            "WIS",
            wis[i].score,
            wis[i].uncertainty.as_ref(),
            UncertaintyMethod::EpisodeBootstrap,
        );
        assert_eq!(
            truth[i].score, expected.true_value,
            "truth of candidate {i}"
        );

        let JobResult::Am {
            score: Some(am),
            uncertainty,
            ..
        } = run(
            &mut store,
            JobSpec::Am(AmSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Tabular,
                am_model: am_model.clone(),
                horizon: 20,
                candidate: c.clone(),
                uncertainty: boot(),
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        assert_eq!(Some(am), expected.scores.am, "AM of candidate {i}");
        let initial = UncertaintyMethod::InitialStateBootstrap;
        check_uncertainty("AM", am, uncertainty.as_ref(), initial);

        let JobResult::Fqe {
            score: Some(fqe),
            q_model,
            uncertainty,
            ..
        } = run(
            &mut store,
            JobSpec::Fqe(FqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Tabular,
                horizon: opts.fqe_iterations as u32,
                seed: 0,
                candidate: c.clone(),
                networks: Default::default(),
                uncertainty: boot(),
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        assert_eq!(Some(fqe), expected.scores.fqe, "FQE of candidate {i}");
        check_uncertainty("FQE", fqe, uncertainty.as_ref(), initial);

        let JobResult::WdrFqe {
            score: wdr,
            uncertainty,
            undefined,
        } = run(
            &mut store,
            JobSpec::WdrFqe(WdrFqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Tabular,
                behavior_model: pi_b.clone(),
                q_model,
                epsilon: 0.01,
                candidate: c.clone(),
                uncertainty: boot(),
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        assert_eq!(wdr, expected.scores.wdr_fqe, "WDR-FQE of candidate {i}");
        let method = UncertaintyMethod::EpisodeBootstrap;
        match wdr {
            Some(wdr) => check_uncertainty("WDR-FQE", wdr, uncertainty.as_ref(), method),
            // Undefined where the experiment leaves it out: no score, no interval, a reason.
            None => {
                assert!(uncertainty.is_none());
                let u = undefined.expect("an undefined WDR says why");
                assert!(u.reason.contains("no support"), "{}", u.reason);
            }
        }
    }
}

#[test]
fn bad_specs_are_invalid_input_not_panics() {
    let mut store = JobInputs::new();
    let val = simulate(&mut store, 2, 20);
    let spec = |snapshots: Vec<u32>, candidates: Vec<u32>, iterations| {
        JobSpec::TrainCandidates(TrainCandidatesSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Tabular,
            layers: 0,
            units: 0,
            learning_rate: 0.0,
            iterations,
            snapshots,
            candidates,
            seed: 0,
            networks: Default::default(),
        })
    };
    for bad in [
        spec(vec![1, 2], vec![0], 5),
        spec(vec![3, 2], vec![0, 1], 5),
        spec(vec![9], vec![0], 5),
    ] {
        let err = run(&mut store, bad).unwrap_err();
        assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
    }
    // A dataset that is not an artifact the worker holds is a worker fault (retryable).
    let missing = ArtifactHash::parse(&"0".repeat(64)).unwrap();
    let err = run(
        &mut store,
        JobSpec::FitBehavior(FitModelSpec {
            dataset: missing,
            convention: Convention::Native,
            approximator: Approximator::Tabular,
            seed: 0,
            networks: Default::default(),
            behavior: Default::default(),
            behavior_table: None,
        }),
    )
    .unwrap_err();
    assert!(err.retryable(), "{err}");
    // Zero generated episodes is invalid input.
    let err = run(
        &mut store,
        JobSpec::GenerateDataset(GenerateDatasetSpec {
            simulate: SimulateRequest {
                behavior: SimBehavior::Uniform,
                episodes: 0,
                seed: 1,
                skip: 0,
                convention: Convention::Native,
            },
        }),
    )
    .unwrap_err();
    assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
}

#[test]
fn neural_candidates_flow_through_behaviour_wis_and_ground_truth() {
    let mut store = JobInputs::new();
    let train = simulate(&mut store, 1, 40);
    let val = simulate(&mut store, 2, 40);
    let JobResult::TrainCandidates { policies } = run(
        &mut store,
        JobSpec::TrainCandidates(TrainCandidatesSpec {
            dataset: train,
            convention: Convention::Native,
            approximator: Approximator::Neural,
            layers: 1,
            units: 16,
            learning_rate: 1e-3,
            iterations: 2,
            snapshots: vec![1, 2],
            candidates: vec![0, 1],
            seed: 3,
            networks: Default::default(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    assert_eq!(policies.len(), 2);
    let cands: Vec<CandidatePolicy> = policies
        .iter()
        .map(|p| CandidatePolicy {
            candidate: p.candidate,
            policy: p.policy.clone(),
        })
        .collect();
    let JobResult::FitBehavior { model: pi_b } = run(
        &mut store,
        JobSpec::FitBehavior(FitModelSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: Default::default(),
            behavior: Default::default(),
            behavior_table: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores, .. } = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: None,
            behavior_model: pi_b,
            epsilon: 0.01,
            candidates: cands.clone(),
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    assert_eq!(scores.len(), 2);
    for s in &scores {
        let method = UncertaintyMethod::EpisodeBootstrap;
        check_uncertainty("neural WIS", s.score, s.uncertainty.as_ref(), method);
    }
    assert!(
        scores.iter().all(|s| (-1.0..=1.0).contains(&s.score)),
        "{scores:?}"
    );

    let JobResult::GroundTruth { values } = run(
        &mut store,
        JobSpec::GroundTruth(GroundTruthSpec {
            dataset: val.clone(),
            approximator: Approximator::Neural,
            candidates: cands.clone(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    // The truth of a neural candidate is the exact value of its greedy policy on the 1442
    // states' features.
    let mdp = SepsisMdp::new();
    for (c, v) in cands.iter().zip(&values) {
        let net = ope::nn::Mlp::from_bytes(store.bytes(&c.policy).unwrap()).unwrap();
        let x: Vec<f32> = (0..ope::sepsis::N_STATES as u32)
            .flat_map(ope::sepsis::features)
            .collect();
        let actions = ope::neural::greedy_actions(&net.predict(&x), 8);
        assert_eq!(v.score, mdp.evaluate_greedy(&actions).unwrap());
    }
    // A tabular reading of a neural policy is invalid input, not a crash.
    let err = run(
        &mut store,
        JobSpec::GroundTruth(GroundTruthSpec {
            dataset: val,
            approximator: Approximator::Tabular,
            candidates: cands,
        }),
    )
    .unwrap_err();
    assert!(!err.retryable(), "{err}");
}

#[test]
fn neural_networks_take_the_sizes_the_spec_asks_for() {
    use opesel_protocol::networks::NetworkSettings;
    let mut store = JobInputs::new();
    let train = simulate(&mut store, 1, 30);
    let val = simulate(&mut store, 2, 30);
    let small = NetworkSettings {
        auxiliary_hidden: vec![12, 6],
        auxiliary_learning_rate: 3e-3,
        fqi_max_epochs: 2,
        auxiliary_max_epochs: 2,
        patience: 1,
        batch_size: 32,
        merge_rows: true,
        warm_start: true,
    };
    let JobResult::TrainCandidates { policies } = run(
        &mut store,
        JobSpec::TrainCandidates(TrainCandidatesSpec {
            dataset: train,
            convention: Convention::Native,
            approximator: Approximator::Neural,
            layers: 2,
            units: 9,
            learning_rate: 1e-3,
            iterations: 2,
            snapshots: vec![2],
            candidates: vec![0],
            seed: 3,
            networks: small.clone(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let hidden_of = |store: &JobInputs, h: &ArtifactHash| {
        ope::nn::Mlp::from_bytes(store.bytes(h).unwrap())
            .unwrap()
            .shape()
            .hidden
            .clone()
    };
    // The candidate's architecture is the grid's, not the auxiliary one.
    assert_eq!(hidden_of(&store, &policies[0].policy), vec![9, 9]);
    let candidate = CandidatePolicy {
        candidate: 0,
        policy: policies[0].policy.clone(),
    };
    let fit = FitModelSpec {
        dataset: val.clone(),
        convention: Convention::Native,
        approximator: Approximator::Neural,
        seed: 0,
        networks: small.clone(),
        behavior: Default::default(),
        behavior_table: None,
    };
    let JobResult::FitBehavior { model } =
        run(&mut store, JobSpec::FitBehavior(fit.clone())).unwrap()
    else {
        panic!("wrong result")
    };
    assert_eq!(hidden_of(&store, &model), vec![12, 6]);
    let JobResult::FitAmModels { model } = run(&mut store, JobSpec::FitAmModels(fit)).unwrap()
    else {
        panic!("wrong result")
    };
    let am = crate::artifacts::decode_neural_am(store.bytes(&model).unwrap()).unwrap();
    assert_eq!(am.dynamics.shape().hidden, vec![12, 6]);
    assert_eq!(am.reward.shape().hidden, vec![12, 6]);
    let fqe_spec = |networks: NetworkSettings| {
        JobSpec::Fqe(FqeSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            horizon: 2,
            seed: 0,
            candidate: candidate.clone(),
            networks,
            uncertainty: boot(),
        })
    };
    let JobResult::Fqe {
        q_model,
        score: Some(score),
        uncertainty,
        ..
    } = run(&mut store, fqe_spec(small.clone())).unwrap()
    else {
        panic!("wrong result")
    };
    assert!(score.is_finite());
    let initial = UncertaintyMethod::InitialStateBootstrap;
    check_uncertainty("neural FQE", score, uncertainty.as_ref(), initial);
    assert_eq!(hidden_of(&store, &q_model), vec![12, 6]);

    // Settings that bypassed the coordinator's validation are invalid input naming the field.
    let err = run(
        &mut store,
        fqe_spec(NetworkSettings {
            auxiliary_max_epochs: 0,
            ..small
        }),
    )
    .unwrap_err();
    match err {
        JobError::InvalidInput(m) => assert!(m.contains("networks.auxiliary_max_epochs"), "{m}"),
        other => panic!("{other}"),
    }
}

#[test]
fn a_cancelled_neural_job_stops_inside_its_network_fits() {
    use opesel_protocol::networks::NetworkSettings;
    let mut store = JobInputs::new();
    let train = simulate(&mut store, 1, 300);
    // 2 × 500 units on every one of ~4,000 rows, 50 epochs per fit, 5 fits: about 20 s of one
    // core, nearly all of it inside `ope`'s fit loop (without the check the job runs to its
    // end and returns a result).
    let spec = JobSpec::TrainCandidates(TrainCandidatesSpec {
        dataset: train,
        convention: Convention::Native,
        approximator: Approximator::Neural,
        layers: 2,
        units: 500,
        learning_rate: 1e-3,
        iterations: 4,
        snapshots: vec![4],
        candidates: vec![0],
        seed: 0,
        networks: NetworkSettings {
            fqi_max_epochs: 50,
            patience: 50,
            ..NetworkSettings::default()
        },
    });
    let cancel = CancelFlag::new();
    let job = {
        let cancel = cancel.clone();
        std::thread::spawn(move || {
            let out = OpeRunner::new().run(&spec, &store, &cancel);
            (out.map(|o| o.result), std::time::Instant::now())
        })
    };
    // Well past the data preparation: the job is inside a fit when the request comes.
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let requested = std::time::Instant::now();
    cancel.cancel();
    let (result, stopped) = job.join().unwrap();
    let latency = stopped.saturating_duration_since(requested);
    assert!(
        matches!(result, Err(JobError::Cancelled)),
        "the job ran to its end instead of stopping: {result:?}"
    );
    // A minibatch takes milliseconds; the bound is generous for a loaded machine.
    assert!(
        latency.as_secs_f64() < 5.0,
        "stopped {latency:?} after the request"
    );
    eprintln!("neural job stopped {latency:?} after the cancel request");
}

#[test]
fn a_network_too_big_to_allocate_is_a_job_error_not_an_abort() {
    use opesel_protocol::networks::NetworkSettings;
    let mut store = JobInputs::new();
    let val = simulate(&mut store, 2, 20);
    // Within every bound of the spec (16,384 units, 16 layers) but 805M parameters: the
    // worker would otherwise try to allocate gigabytes and be killed.
    let huge = NetworkSettings {
        auxiliary_hidden: vec![16_384; 4],
        ..NetworkSettings::default()
    };
    assert!(huge.validate().is_ok());
    let spec = FitModelSpec {
        dataset: val.clone(),
        convention: Convention::Native,
        approximator: Approximator::Neural,
        seed: 0,
        networks: huge,
        behavior: Default::default(),
        behavior_table: None,
    };
    for job in [
        JobSpec::FitBehavior(spec.clone()),
        JobSpec::FitAmModels(spec.clone()),
    ] {
        match run(&mut store, job) {
            Err(JobError::InvalidInput(m)) => {
                assert!(m.contains("the worker builds at most"), "{m}")
            }
            other => panic!("expected an input error, got {other:?}"),
        }
    }
    let candidates = JobSpec::TrainCandidates(TrainCandidatesSpec {
        dataset: val,
        convention: Convention::Native,
        approximator: Approximator::Neural,
        layers: 16,
        units: 16_384,
        learning_rate: 1e-3,
        iterations: 1,
        snapshots: vec![1],
        candidates: vec![0],
        seed: 0,
        networks: Default::default(),
    });
    match run(&mut store, candidates) {
        Err(JobError::InvalidInput(m)) => assert!(m.contains("the worker builds at most"), "{m}"),
        other => panic!("expected an input error, got {other:?}"),
    }
}

/// Stores `bytes` as an artifact and returns its hash.
fn put(store: &mut JobInputs, bytes: Vec<u8>) -> ArtifactHash {
    let hash = crate::runner::OutputArtifacts::new().add(bytes.clone());
    store.insert(hash.clone(), Arc::new(bytes));
    hash
}

#[test]
fn logged_propensities_replace_the_fitted_behaviour_model() {
    use ope::dataset::Dataset;
    use ope::neural::{greedy_actions, wis, EpisodeSlots};
    use ope::nn::{Mlp, MlpShape};
    use opesel_protocol::studies::BehaviorSource;

    let mut store = JobInputs::new();
    let plain = simulate(&mut store, 2, 60);
    let mut data = Dataset::from_json_slice(store.bytes(&plain).unwrap()).unwrap();
    // The simulator's behaviour is uniform: every logged action had probability 1/8.
    for step in data.episodes.iter_mut().flat_map(|e| &mut e.steps) {
        step.propensity = step.action.map(|_| 0.125);
    }
    let logged = put(&mut store, data.to_json_vec());
    let net = Mlp::glorot(MlpShape::new(data.feature_dim, &[6], 8), 11);
    let candidate = CandidatePolicy {
        candidate: 0,
        policy: put(&mut store, net.to_bytes()),
    };
    let fit = |dataset: &ArtifactHash| {
        JobSpec::FitBehavior(FitModelSpec {
            dataset: dataset.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: Default::default(),
            behavior: BehaviorSource::Logged,
            behavior_table: None,
        })
    };
    // Without propensities the logged "fit" is refused, naming the first step.
    let err = run(&mut store, fit(&plain)).unwrap_err();
    assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
    assert!(
        err.to_string().contains("episodes[0].steps[0].propensity"),
        "{err}"
    );
    let JobResult::FitBehavior { model } = run(&mut store, fit(&logged)).unwrap() else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores, .. } = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: logged.clone(),
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model,
            epsilon: 0.05,
            candidates: vec![candidate],
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let method = UncertaintyMethod::EpisodeBootstrap;
    check_uncertainty(
        "logged WIS",
        scores[0].score,
        scores[0].uncertainty.as_ref(),
        method,
    );
    // The same estimate computed directly with π_b = 1/8 on every row.
    let tr = data.transitions();
    let greedy = greedy_actions(&net.predict(&tr.x), 8);
    let slots = EpisodeSlots::new(&tr, ope::dataset::Convention::Native);
    let probs = vec![0.125; tr.len() * 8];
    let expected = wis(&tr, &slots, &probs, &greedy, 0.05, data.gamma, 8).unwrap();
    assert_eq!(scores[0].score, expected.value);
    assert!(expected.n_positive > 0);
}

#[test]
fn an_action_table_scores_as_the_network_it_was_read_off() {
    use ope::dataset::Dataset;
    use ope::nn::{Mlp, MlpShape};
    use ope::policy::ActionTable;
    use opesel_protocol::studies::BehaviorSource;

    let mut store = JobInputs::new();
    let val = simulate(&mut store, 3, 80);
    let data = Dataset::from_json_slice(store.bytes(&val).unwrap()).unwrap();
    let net = Mlp::glorot(MlpShape::new(data.feature_dim, &[6], 8), 5);
    // The network's greedy action on every step, as one-hot rows: the same policy.
    let x: Vec<f32> = data
        .episodes
        .iter()
        .flat_map(|e| &e.steps)
        .flat_map(|s| s.features.clone())
        .collect();
    let greedy = ope::neural::greedy_actions(&net.predict(&x), 8);
    let mut probs = vec![0.0; greedy.len() * 8];
    for (i, &a) in greedy.iter().enumerate() {
        probs[i * 8 + a as usize] = 1.0;
    }
    let table = ActionTable::new(8, probs).unwrap();
    let as_net = CandidatePolicy {
        candidate: 0,
        policy: put(&mut store, net.to_bytes()),
    };
    let as_table = CandidatePolicy {
        candidate: 1,
        policy: put(&mut store, table.to_bytes()),
    };
    let JobResult::FitBehavior { model } = run(
        &mut store,
        JobSpec::FitBehavior(FitModelSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: opesel_protocol::networks::NetworkSettings {
                auxiliary_hidden: vec![8],
                auxiliary_max_epochs: 2,
                ..Default::default()
            },
            behavior: BehaviorSource::Fitted,
            behavior_table: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    // WIS with ε = 0: the network's ratios are its greedy indicator, as the table's are.
    let JobResult::Wis { scores, undefined } = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model.clone(),
            epsilon: 0.0,
            candidates: vec![as_net.clone(), as_table.clone()],
            uncertainty: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    // Alike: the same score, or (no episode follows the greedy policy on this small dataset)
    // undefined for the same reason.
    match (scores.as_slice(), undefined.as_slice()) {
        ([a, b], []) => assert_eq!(a.score, b.score),
        ([], [a, b]) => assert_eq!(a.undefined, b.undefined),
        other => panic!("the two forms disagree: {other:?}"),
    }
    let fqe = |store: &mut JobInputs, c: &CandidatePolicy| {
        let JobResult::Fqe {
            score: Some(score),
            q_model,
            ..
        } = run(
            store,
            JobSpec::Fqe(FqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                horizon: 2,
                seed: 1,
                candidate: c.clone(),
                networks: opesel_protocol::networks::NetworkSettings {
                    auxiliary_hidden: vec![8],
                    auxiliary_max_epochs: 2,
                    ..Default::default()
                },
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        (score, q_model)
    };
    let (net_fqe, net_q) = fqe(&mut store, &as_net);
    let (table_fqe, table_q) = fqe(&mut store, &as_table);
    assert_eq!(net_fqe, table_fqe);
    assert_eq!(net_q, table_q, "the same fitted Q network, byte for byte");
    let wdr = |store: &mut JobInputs, c: &CandidatePolicy, q: &ArtifactHash| {
        let JobResult::WdrFqe {
            score: Some(score), ..
        } = run(
            store,
            JobSpec::WdrFqe(WdrFqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                behavior_model: model.clone(),
                q_model: q.clone(),
                epsilon: 0.0,
                candidate: c.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        score
    };
    assert_eq!(
        wdr(&mut store, &as_net, &net_q),
        wdr(&mut store, &as_table, &table_q)
    );
    // AM cannot roll a table out; a table of the wrong length is refused.
    let JobResult::FitAmModels { model: am_model } = run(
        &mut store,
        JobSpec::FitAmModels(FitModelSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: opesel_protocol::networks::NetworkSettings {
                auxiliary_hidden: vec![8],
                auxiliary_max_epochs: 1,
                ..Default::default()
            },
            behavior: BehaviorSource::Fitted,
            behavior_table: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let err = run(
        &mut store,
        JobSpec::Am(AmSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            am_model,
            horizon: 3,
            candidate: as_table.clone(),
            uncertainty: None,
        }),
    )
    .unwrap_err();
    assert!(err.to_string().contains("does not cover"), "{err}");
    let short = ActionTable::new(8, vec![0.125; 8 * 3]).unwrap();
    let short = CandidatePolicy {
        candidate: 2,
        policy: put(&mut store, short.to_bytes()),
    };
    let err = run(
        &mut store,
        JobSpec::Wis(WisSpec {
            dataset: val,
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model,
            epsilon: 0.0,
            candidates: vec![short],
            uncertainty: None,
        }),
    )
    .unwrap_err();
    assert!(err.to_string().contains("3 rows, the dataset"), "{err}");
}

#[test]
fn a_behaviour_table_gives_the_ratios_its_logged_probabilities_give() {
    use ope::dataset::Dataset;
    use ope::nn::{Mlp, MlpShape};
    use ope::policy::ActionTable;
    use opesel_protocol::studies::BehaviorSource;

    let mut store = JobInputs::new();
    let plain = simulate(&mut store, 4, 50);
    let mut data = Dataset::from_json_slice(store.bytes(&plain).unwrap()).unwrap();
    // A behaviour table whose taken-action column is 1/8 and whose other columns differ
    // (only the taken action's probability enters the ratios).
    let mut rows = Vec::new();
    for step in data.episodes.iter().flat_map(|e| &e.steps) {
        let mut row = vec![0.875 / 7.0; 8];
        if let Some(a) = step.action {
            row = vec![0.0; 8];
            row[a as usize] = 0.125;
            row[(a as usize + 1) % 8] = 0.875;
        }
        rows.extend(row);
    }
    let table = put(&mut store, ActionTable::new(8, rows).unwrap().to_bytes());
    for step in data.episodes.iter_mut().flat_map(|e| &mut e.steps) {
        step.propensity = step.action.map(|_| 0.125);
    }
    let logged = put(&mut store, data.to_json_vec());
    let net = Mlp::glorot(MlpShape::new(data.feature_dim, &[6], 8), 3);
    let candidate = CandidatePolicy {
        candidate: 0,
        policy: put(&mut store, net.to_bytes()),
    };
    let wis_with = |store: &mut JobInputs, dataset: &ArtifactHash, t: Option<ArtifactHash>| {
        let JobResult::FitBehavior { model } = run(
            store,
            JobSpec::FitBehavior(FitModelSpec {
                dataset: dataset.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                seed: 0,
                networks: Default::default(),
                behavior: BehaviorSource::Logged,
                behavior_table: t,
            }),
        )
        .unwrap() else {
            panic!("wrong result")
        };
        let JobResult::Wis { scores, .. } = run(
            store,
            JobSpec::Wis(WisSpec {
                dataset: dataset.clone(),
                convention: Convention::Native,
                approximator: Some(Approximator::Neural),
                behavior_model: model,
                epsilon: 0.1,
                candidates: vec![candidate.clone()],
                uncertainty: None,
            }),
        )
        .unwrap() else {
            panic!("wrong result")
        };
        scores[0].score
    };
    let from_table = wis_with(&mut store, &plain, Some(table));
    let from_propensities = wis_with(&mut store, &logged, None);
    assert_eq!(from_table, from_propensities);
}

/// A committed ONNX fixture (`tools/make_onnx_fixtures.py`: sepsis's 21 features, 8 actions).
fn onnx_fixture(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/../ope/tests/fixtures/onnx/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The neural estimator jobs of one candidate set, in study order: π̂_b and AM's models fitted
/// once, then WIS of all, and FQE, WDR, AM and ground truth of each.
struct Scores {
    wis: Vec<f64>,
    wis_se: Vec<Option<f64>>,
    fqe: Vec<f64>,
    wdr: Vec<f64>,
    am: Vec<f64>,
    truth: Vec<f64>,
}

fn neural_scores(store: &mut JobInputs, val: &ArtifactHash, cands: &[CandidatePolicy]) -> Scores {
    use opesel_protocol::networks::NetworkSettings;
    use opesel_protocol::studies::BehaviorSource;
    let networks = NetworkSettings {
        auxiliary_hidden: vec![8],
        auxiliary_max_epochs: 2,
        ..Default::default()
    };
    let fit = FitModelSpec {
        dataset: val.clone(),
        convention: Convention::Native,
        approximator: Approximator::Neural,
        seed: 0,
        networks: networks.clone(),
        behavior: BehaviorSource::Fitted,
        behavior_table: None,
    };
    let JobResult::FitBehavior { model } = run(store, JobSpec::FitBehavior(fit.clone())).unwrap()
    else {
        panic!("wrong result")
    };
    let JobResult::FitAmModels { model: am_model } = run(store, JobSpec::FitAmModels(fit)).unwrap()
    else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores, .. } = run(
        store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model.clone(),
            epsilon: 0.05,
            candidates: cands.to_vec(),
            uncertainty: boot(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let mut out = Scores {
        wis: scores.iter().map(|s| s.score).collect(),
        wis_se: scores
            .iter()
            .map(|s| s.uncertainty.as_ref().map(|u| u.se))
            .collect(),
        fqe: Vec::new(),
        wdr: Vec::new(),
        am: Vec::new(),
        truth: Vec::new(),
    };
    for c in cands {
        let JobResult::Fqe {
            score: Some(score),
            q_model,
            ..
        } = run(
            store,
            JobSpec::Fqe(FqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                horizon: 2,
                seed: 1,
                candidate: c.clone(),
                networks: networks.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        out.fqe.push(score);
        let JobResult::WdrFqe {
            score: Some(score), ..
        } = run(
            store,
            JobSpec::WdrFqe(WdrFqeSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                behavior_model: model.clone(),
                q_model,
                epsilon: 0.05,
                candidate: c.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        out.wdr.push(score);
        let JobResult::Am {
            score: Some(score), ..
        } = run(
            store,
            JobSpec::Am(AmSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator: Approximator::Neural,
                am_model: am_model.clone(),
                horizon: 3,
                candidate: c.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        out.am.push(score);
    }
    let JobResult::GroundTruth { values } = run(
        store,
        JobSpec::GroundTruth(GroundTruthSpec {
            dataset: val.clone(),
            approximator: Approximator::Neural,
            candidates: cands.to_vec(),
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    out.truth = values.iter().map(|v| v.score).collect();
    out
}

#[test]
fn an_onnx_q_network_scores_as_the_same_network_in_opesel_format() {
    use ope::dataset::Dataset;
    use ope::nn::Mlp;
    use ope::onnx::{artifact, OnnxOutput, OnnxPolicy};

    let mut store = JobInputs::new();
    let val = simulate(&mut store, 3, 80);
    let data = Dataset::from_json_slice(store.bytes(&val).unwrap()).unwrap();
    let q_onnx = onnx_fixture("q.onnx");
    let net = Mlp::from_bytes(&onnx_fixture("q.opesel")).unwrap();
    // The two forms take the same greedy action on every state of the data.
    let x: Vec<f32> = data
        .episodes
        .iter()
        .flat_map(|e| &e.steps)
        .flat_map(|s| s.features.clone())
        .collect();
    let model = OnnxPolicy::from_model(&q_onnx, OnnxOutput::Q).unwrap();
    assert_eq!(
        model.greedy_actions(&x, 8).unwrap(),
        ope::neural::greedy_actions(&net.predict(&x), 8)
    );
    let cands = [
        put(&mut store, net.to_bytes()),
        put(&mut store, artifact(OnnxOutput::Q, &q_onnx)),
    ]
    .into_iter()
    .enumerate()
    .map(|(i, policy)| CandidatePolicy {
        candidate: i as u32,
        policy,
    })
    .collect::<Vec<_>>();
    let s = neural_scores(&mut store, &val, &cands);
    // Both greedy, both ε-softened the same way: every score is the same number, and the
    // bootstrap covers both.
    assert_eq!(s.wis[0], s.wis[1]);
    assert!(s.wis_se[0].is_some());
    assert_eq!(s.wis_se[0], s.wis_se[1]);
    assert_eq!(s.fqe[0], s.fqe[1]);
    assert_eq!(s.wdr[0], s.wdr[1]);
    assert_eq!(s.am[0], s.am[1]);
    assert_eq!(s.truth[0], s.truth[1]);
    assert!(s.am[0].is_finite() && s.truth[0].is_finite());
}

#[test]
fn a_stochastic_onnx_policy_scores_as_its_action_table_and_am_samples_it() {
    use ope::dataset::Dataset;
    use ope::onnx::{artifact, OnnxOutput, OnnxPolicy};
    use ope::policy::ActionTable;

    let mut store = JobInputs::new();
    let val = simulate(&mut store, 4, 80);
    let data = Dataset::from_json_slice(store.bytes(&val).unwrap()).unwrap();
    let logits = onnx_fixture("logits.onnx");
    let model = OnnxPolicy::from_model(&logits, OnnxOutput::Logits).unwrap();
    let x: Vec<f32> = data
        .episodes
        .iter()
        .flat_map(|e| &e.steps)
        .flat_map(|s| s.features.clone())
        .collect();
    // The model's softmax on every step: the same policy as an action table.
    let table = ActionTable::new(8, model.probs(&x, 8).unwrap()).unwrap();
    assert!(
        table.probs.iter().any(|p| *p > 0.05 && *p < 0.95),
        "stochastic"
    );
    let cands = [
        put(&mut store, artifact(OnnxOutput::Logits, &logits)),
        put(
            &mut store,
            artifact(OnnxOutput::Probs, &onnx_fixture("probs.onnx")),
        ),
        put(&mut store, table.to_bytes()),
    ]
    .into_iter()
    .enumerate()
    .map(|(i, policy)| CandidatePolicy {
        candidate: i as u32,
        policy,
    })
    .collect::<Vec<_>>();
    // Every estimator on the two models; WIS and FQE of the table (AM and ground truth refuse it).
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs());
    let s = neural_scores(&mut store, &val, &cands[..2]);
    let t = wis_fqe_of(&mut store, &val, &cands[2]);
    for (what, onnx, table) in [("WIS", s.wis[0], t.0), ("FQE", s.fqe[0], t.1)] {
        assert!(close(onnx, table), "{what}: ONNX {onnx}, table {table}");
    }
    // logits → softmax (in f64 here) and the probs network (its Softmax in float32) are one
    // policy, to float32 precision.
    let near = |a: f64, b: f64| (a - b).abs() <= 1e-5 * (1.0 + a.abs());
    for (what, a, b) in [
        ("WIS", s.wis[0], s.wis[1]),
        ("FQE", s.fqe[0], s.fqe[1]),
        ("WDR", s.wdr[0], s.wdr[1]),
        ("AM", s.am[0], s.am[1]),
        ("truth", s.truth[0], s.truth[1]),
    ] {
        assert!(a.is_finite() && near(a, b), "{what}: logits {a}, probs {b}");
    }
    // Stochastic: no ε, no bootstrap.
    assert_eq!(s.wis_se, vec![None, None]);
}

/// WIS (fitted π̂_b, as [`neural_scores`]) and FQE of one candidate.
fn wis_fqe_of(store: &mut JobInputs, val: &ArtifactHash, c: &CandidatePolicy) -> (f64, f64) {
    use opesel_protocol::networks::NetworkSettings;
    use opesel_protocol::studies::BehaviorSource;
    let networks = NetworkSettings {
        auxiliary_hidden: vec![8],
        auxiliary_max_epochs: 2,
        ..Default::default()
    };
    let JobResult::FitBehavior { model } = run(
        store,
        JobSpec::FitBehavior(FitModelSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            seed: 0,
            networks: networks.clone(),
            behavior: BehaviorSource::Fitted,
            behavior_table: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let JobResult::Wis { scores, .. } = run(
        store,
        JobSpec::Wis(WisSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Some(Approximator::Neural),
            behavior_model: model,
            epsilon: 0.05,
            candidates: vec![c.clone()],
            uncertainty: None,
        }),
    )
    .unwrap() else {
        panic!("wrong result")
    };
    let JobResult::Fqe {
        score: Some(score), ..
    } = run(
        store,
        JobSpec::Fqe(FqeSpec {
            dataset: val.clone(),
            convention: Convention::Native,
            approximator: Approximator::Neural,
            horizon: 2,
            seed: 1,
            candidate: c.clone(),
            networks,
            uncertainty: None,
        }),
    )
    .unwrap()
    else {
        panic!("wrong result")
    };
    (scores[0].score, score)
}

/// An FQE refit is FQE on the dataset of its resample: the study's replicate `b`, drawn from
/// the seed and the number of episodes as every estimator's replicate `b` is.
#[test]
fn a_refit_is_fqe_on_the_resample_of_its_replicate() {
    use ope::uncertainty::{resample_dataset, Resamples};
    use opesel_protocol::jobs::FqeRefitSpec;
    use opesel_protocol::networks::NetworkSettings;
    let small = NetworkSettings {
        auxiliary_hidden: vec![6],
        fqi_max_epochs: 2,
        auxiliary_max_epochs: 2,
        patience: 1,
        ..NetworkSettings::default()
    };
    for (approximator, layers, units, networks) in [
        (Approximator::Tabular, 0, 0, NetworkSettings::default()),
        (Approximator::Neural, 1, 5, small),
    ] {
        let mut store = JobInputs::new();
        let train = simulate(&mut store, 1, 60);
        let val = simulate(&mut store, 2, 60);
        let JobResult::TrainCandidates { policies } = run(
            &mut store,
            JobSpec::TrainCandidates(TrainCandidatesSpec {
                dataset: train,
                convention: Convention::Native,
                approximator,
                layers,
                units,
                learning_rate: if layers > 0 { 1e-3 } else { 0.0 },
                iterations: 2,
                snapshots: vec![2],
                candidates: vec![0],
                seed: 0,
                networks: networks.clone(),
            }),
        )
        .unwrap() else {
            panic!("wrong result")
        };
        let candidate = CandidatePolicy {
            candidate: 0,
            policy: policies[0].policy.clone(),
        };
        let refit = |store: &mut JobInputs, replicate: u32| {
            let spec = JobSpec::FqeRefit(FqeRefitSpec {
                dataset: val.clone(),
                convention: Convention::Native,
                approximator,
                horizon: 3,
                seed: 7,
                replicate,
                candidate: candidate.clone(),
                networks: networks.clone(),
            });
            match run(store, spec).unwrap() {
                JobResult::FqeRefit {
                    replicate: r,
                    score,
                } => {
                    assert_eq!(r, replicate);
                    score
                }
                other => panic!("unexpected {other:?}"),
            }
        };
        let (r3, r4) = (refit(&mut store, 3), refit(&mut store, 4));
        assert_ne!(r3, r4, "{approximator:?}: another resample, another fit");
        // The same FQE, as an `fqe` job, on the resampled dataset uploaded as a dataset.
        let ds = ope::dataset::Dataset::from_json_slice(store.bytes(&val).unwrap()).unwrap();
        let counts = Resamples::replicate(ds.episodes.len(), 7, 3);
        let resampled = put(&mut store, resample_dataset(&ds, &counts).to_json_vec());
        let JobResult::Fqe {
            score: Some(score), ..
        } = run(
            &mut store,
            JobSpec::Fqe(FqeSpec {
                dataset: resampled,
                convention: Convention::Native,
                approximator,
                horizon: 3,
                seed: 7,
                candidate: candidate.clone(),
                networks: networks.clone(),
                uncertainty: None,
            }),
        )
        .unwrap()
        else {
            panic!("wrong result")
        };
        assert_eq!(r3, score, "{approximator:?}");
    }
}

mod drift;
