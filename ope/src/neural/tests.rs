//! Tests of the neural estimators on a small chain MDP with known values.
//!
//! States 0..3 of a chain (one-hot features, plus a column for the "dead" exit state): action 0
//! moves right, action 1 ends the episode in death (−1); entering state 3 ends it with +1. The
//! behaviour policy is uniform. From state 0, "always 0" is worth γ³ and "always 1" −γ.

use super::*;
use crate::dataset::{Convention, Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};
use crate::nn::rng::Rng;
use crate::nn::FitConfig;

const D: usize = 5;
const G: f64 = 0.99;

fn onehot(i: usize) -> Vec<f32> {
    (0..D).map(|j| if j == i { 1.0 } else { 0.0 }).collect()
}

fn chain_dataset(n: usize, seed: u64) -> Dataset {
    let mut rng = Rng::new(seed);
    let mut episodes = Vec::new();
    for id in 0..n {
        let mut steps = Vec::new();
        let mut s = 0;
        loop {
            let a = rng.below(2) as u32;
            steps.push(Step {
                features: onehot(s),
                state: None,
                action: Some(a),
                reward: 0.0,
                propensity: None,
            });
            if a == 1 {
                steps.push(Step {
                    features: onehot(4),
                    state: None,
                    action: None,
                    reward: -1.0,
                    propensity: None,
                });
                break;
            }
            s += 1;
            if s == 3 {
                steps.push(Step {
                    features: onehot(3),
                    state: None,
                    action: None,
                    reward: 1.0,
                    propensity: None,
                });
                break;
            }
        }
        episodes.push(Episode {
            id: id as u64,
            end: EpisodeEnd::Terminated,
            steps,
        });
    }
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: D,
        n_actions: 2,
        gamma: G,
        n_states: None,
        episodes,
        feature_names: Vec::new(),
    }
}

/// The reference layout of the same data: decision rows with reward 0 and, per episode, the
/// terminal row replicated once per action with `x' = 0` and no masking.
fn tang_transitions(ds: &Dataset) -> crate::dataset::Transitions {
    let mut tr = crate::dataset::Transitions {
        feature_dim: D,
        ..Default::default()
    };
    for ep in &ds.episodes {
        tr.episode_starts.push(tr.actions.len());
        tr.x_init.extend_from_slice(&ep.steps[0].features);
        for w in ep.steps.windows(2) {
            tr.x.extend_from_slice(&w[0].features);
            tr.x_next.extend_from_slice(&w[1].features);
            tr.actions.push(w[0].action.unwrap());
            tr.rewards.push(0.0);
            tr.done.push(false);
        }
        let exit = ep.steps.last().unwrap();
        for a in 0..2 {
            tr.x.extend_from_slice(&exit.features);
            tr.x_next.extend_from_slice(&[0.0; D]);
            tr.actions.push(a);
            tr.rewards.push(exit.reward);
            tr.done.push(false);
        }
    }
    tr
}

fn small_net() -> NetSettings {
    NetSettings {
        hidden: vec![32],
        fit: FitConfig {
            learning_rate: 1e-2,
            max_epochs: 40,
            patience: 5,
            ..FitConfig::default()
        },
        init_seed: 0,
    }
}

fn fqe_cfg(convention: Convention) -> FqeConfig {
    FqeConfig {
        net: small_net(),
        iterations: 5,
        gamma: G,
        clip: Some(1.0),
        convention,
        n_actions: 2,
        seed: 0,
        speedups: Speedups::exact(),
    }
}

/// A policy's greedy action for each row of a feature matrix.
fn policy_actions(x: &[f32], action: u32) -> Vec<u32> {
    vec![action; x.len() / D]
}

#[test]
fn fqe_recovers_the_chain_values_under_both_conventions() {
    let ds = chain_dataset(600, 1);
    let native = ds.transitions();
    let tang = tang_transitions(&ds);
    for (tr, conv) in [
        (&native, Convention::Native),
        (&tang, Convention::TangWiens2021),
    ] {
        let cfg = fqe_cfg(conv);
        let shared = FqeShared::new(tr, &cfg).unwrap();
        for (action, truth) in [(0u32, G.powi(3)), (1, -G)] {
            let next = policy_actions(&tr.x_next, action);
            let init = policy_actions(&tr.x_init, action);
            let r = fqe(tr, &shared, &next, &init, &cfg).unwrap();
            // Tang-Wiens scores with max_a Q, i.e. the value of the best action at s0 under π
            // afterwards; for the "always 1" policy that is still −γ or better: max(Q(s0,0), −γ).
            let want = match (conv, action) {
                (Convention::TangWiens2021, 1) => r.score.max(-G), // max over actions
                _ => truth,
            };
            if conv == Convention::Native || action == 0 {
                assert!(
                    (r.score - want).abs() < 0.06,
                    "{conv:?} a={action}: {} vs {want}",
                    r.score
                );
            } else {
                // Q(s0, 0) under "always 1 afterwards" is γ·(−γ) > −γ: max_a picks it.
                assert!(
                    (r.score - (-G * G)).abs() < 0.08,
                    "{conv:?} a={action}: {}",
                    r.score
                );
            }
        }
    }
}

#[test]
fn fqe_is_deterministic_and_distinct_rows_change_nothing() {
    let ds = chain_dataset(200, 2);
    let tr = ds.transitions();
    let mut cfg = fqe_cfg(Convention::Native);
    cfg.iterations = 3;
    let next = policy_actions(&tr.x_next, 0);
    let init = policy_actions(&tr.x_init, 0);
    let shared = FqeShared::new(&tr, &cfg).unwrap();
    let a = fqe(&tr, &shared, &next, &init, &cfg).unwrap();
    let b = fqe(&tr, &FqeShared::new(&tr, &cfg).unwrap(), &next, &init, &cfg).unwrap();
    assert_eq!(a.q, b.q);
    cfg.speedups.distinct_rows = false;
    let c = fqe(&tr, &FqeShared::new(&tr, &cfg).unwrap(), &next, &init, &cfg).unwrap();
    assert_eq!(
        a.q, c.q,
        "predicting once per distinct row must give the same bits"
    );
    // Merged rows: a different but still accurate fit. The chain has only 8 distinct (x, a)
    // rows, i.e. one minibatch per epoch, so it needs many more epochs than per-row training.
    cfg.speedups.merge_rows = true;
    cfg.iterations = 5;
    cfg.net.fit.max_epochs = 400;
    cfg.net.fit.patience = 50;
    let m = fqe(&tr, &FqeShared::new(&tr, &cfg).unwrap(), &next, &init, &cfg).unwrap();
    assert!(
        (m.score - G.powi(3)).abs() < 0.06,
        "merged score {}",
        m.score
    );
}

#[test]
fn fqi_learns_the_optimal_chain_policy() {
    let ds = chain_dataset(400, 3);
    let tr = ds.transitions();
    let cfg = FqiConfig {
        net: small_net(),
        iterations: 4,
        snapshots: vec![1, 4],
        gamma: G,
        clip: Some(1.0),
        convention: Convention::Native,
        n_actions: 2,
        seed: 0,
        speedups: Speedups::exact(),
    };
    let run = fqi(&tr, &cfg).unwrap();
    assert_eq!(
        run.snapshots.iter().map(|s| s.0).collect::<Vec<_>>(),
        vec![1, 4]
    );
    assert_eq!(run.epochs.len(), 5);
    let q4 = &run.snapshots[1].1;
    let states: Vec<f32> = (0..3).flat_map(onehot).collect();
    assert_eq!(greedy_actions(&q4.predict(&states), 2), vec![0, 0, 0]);
    let v = state_value_score(
        q4,
        &tr.x_init,
        &policy_actions(&tr.x_init, 0),
        Convention::Native,
    );
    assert!((v - G.powi(3)).abs() < 0.06, "FQI value {v}");
    assert!(rms_tde(q4, &tr, G, Convention::Native) < 0.1);
    // After one iteration Q(s0, 0) is still ~0 (no reward within one step): greedy is wrong
    // or tied, and its TD error is larger.
    assert!(
        rms_tde(&run.snapshots[0].1, &tr, G, Convention::Native)
            > rms_tde(q4, &tr, G, Convention::Native)
    );
}

#[test]
fn wis_and_wdr_with_the_true_behaviour_match_hand_computation_and_truth() {
    let ds = chain_dataset(2000, 4);
    for (tr, conv) in [
        (ds.transitions(), Convention::Native),
        (tang_transitions(&ds), Convention::TangWiens2021),
    ] {
        let slots = EpisodeSlots::new(&tr, conv);
        assert_eq!(slots.episodes.len(), 2000);
        // Native: one slot per decision; reference: decisions plus one terminal slot.
        let decisions: usize = ds.episodes.iter().map(|e| e.steps.len() - 1).sum();
        let n_slots: usize = slots.episodes.iter().map(Vec::len).sum();
        match conv {
            Convention::Native => assert_eq!(n_slots, decisions),
            Convention::TangWiens2021 => assert_eq!(n_slots, decisions + 2000),
        }
        let probs = vec![0.5; tr.len() * 2];
        let greedy = vec![0u32; tr.len()];
        let eps = 0.0;
        let est = wis(&tr, &slots, &probs, &greedy, eps, G, 2).unwrap();
        // With ε = 0 only the all-0 episodes (ρ = 2³) survive and each returns γ³.
        let n_good = ds
            .episodes
            .iter()
            .filter(|e| e.steps.len() == 4 && e.steps[3].reward > 0.0)
            .count();
        assert_eq!(est.n_positive, n_good);
        assert!((est.sum_rho - 8.0 * n_good as f64).abs() < 1e-9);
        assert!((est.value - G.powi(3)).abs() < 1e-12);
        // WDR with the exact Q of "always 0" (and a model that is exact) is exact too.
        let cfg = fqe_cfg(conv);
        let shared = FqeShared::new(&tr, &cfg).unwrap();
        let r = fqe(
            &tr,
            &shared,
            &policy_actions(&tr.x_next, 0),
            &policy_actions(&tr.x_init, 0),
            &cfg,
        )
        .unwrap();
        let w = wdr(&r.q, &tr, &slots, &probs, &greedy, 0.01, G, conv).unwrap();
        assert!((w - G.powi(3)).abs() < 0.06, "{conv:?}: WDR {w}");
    }
}

#[test]
fn behaviour_model_and_am_fit_the_chain() {
    let ds = chain_dataset(800, 5);
    let tr = ds.transitions();
    let b = fit_behaviour(&tr, 2, &small_net()).unwrap();
    let p = b.probs(&tr.x);
    let mean0 = p.chunks_exact(2).map(|r| r[0]).sum::<f64>() / tr.len() as f64;
    assert!((mean0 - 0.5).abs() < 0.05, "{mean0}");
    // A Q-network whose greedy action is always 0: bias on action 0.
    let mut good = crate::nn::Mlp::glorot(crate::nn::MlpShape::new(D, &[4], 2), 0);
    let n = good.params().len();
    let mut params = good.params().to_vec();
    params[n - 2] = 10.0;
    good = crate::nn::Mlp::from_params(good.shape().clone(), params).unwrap();
    let mut bad_params = good.params().to_vec();
    bad_params[n - 2] = 0.0;
    bad_params[n - 1] = 10.0;
    let bad = crate::nn::Mlp::from_params(good.shape().clone(), bad_params).unwrap();
    for (tr, conv) in [
        (tr.clone(), Convention::Native),
        (tang_transitions(&ds), Convention::TangWiens2021),
    ] {
        let models = fit_am(&tr, 2, conv, &small_net()).unwrap();
        let g = am_score(&models, &good, &tr.x_init, 10, G);
        let w = am_score(&models, &bad, &tr.x_init, 10, G);
        assert!(g > w + 0.5, "{conv:?}: AM good {g} bad {w}");
        if conv == Convention::Native {
            assert!((g - G.powi(3)).abs() < 0.15, "native AM {g}");
            assert!((w + G).abs() < 0.15, "native AM {w}");
        }
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let ds = chain_dataset(10, 6);
    let tr = ds.transitions();
    let cfg = fqe_cfg(Convention::Native);
    let shared = FqeShared::new(&tr, &cfg).unwrap();
    assert!(matches!(
        fqe(&tr, &shared, &[0], &policy_actions(&tr.x_init, 0), &cfg),
        Err(NeuralError::Length {
            what: "successor actions",
            ..
        })
    ));
    let mut broken = tr.clone();
    broken.actions[0] = 5;
    assert!(matches!(
        FqeShared::new(&broken, &cfg),
        Err(NeuralError::Transitions(_))
    ));
    let empty = crate::dataset::Transitions {
        feature_dim: D,
        ..Default::default()
    };
    assert!(fit_behaviour(&empty, 2, &small_net()).is_err());
    let slots = EpisodeSlots::new(&tr, Convention::Native);
    assert!(wis(&tr, &slots, &[0.5], &vec![0; tr.len()], 0.01, G, 2).is_err());
}

#[test]
fn a_network_fitted_to_pi_star_is_worth_j_star_on_the_simulator() {
    use crate::nn::{fit, Mlp, MlpShape, Targets, TrainSet};
    use crate::sepsis::{SepsisMdp, GAMMA, N_ACTIONS, N_REAL_STATES};
    let mdp = SepsisMdp::new();
    let pi_star = mdp.optimal_policy(GAMMA).unwrap();
    let j_star = mdp.evaluate_greedy(&pi_star).unwrap();
    // Every (state, action) of the real states once, 1 on π*'s action and 0 elsewhere (Q*'s
    // own action gaps are as small as 1e-5, too fine for a quick fit to rank).
    let rows = sepsis_feature_rows();
    let mut x = Vec::new();
    let mut actions = Vec::new();
    let mut y = Vec::new();
    for s in 0..N_REAL_STATES {
        for a in 0..N_ACTIONS {
            x.extend_from_slice(&rows[s * 21..(s + 1) * 21]);
            actions.push(a as u32);
            y.push(if pi_star[s] == a as u32 { 1.0 } else { 0.0 });
        }
    }
    let mut q = Mlp::glorot(MlpShape::new(21, &[256], 8), 0);
    let untrained = sepsis_true_value(&mdp, &q, &rows).unwrap();
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y,
        },
        weights: None,
    };
    fit(
        &mut q,
        data,
        &FitConfig {
            max_epochs: 60,
            validation_split: 0.0,
            ..FitConfig::default()
        },
    )
    .unwrap();
    let v = sepsis_true_value(&mdp, &q, &rows).unwrap();
    let greedy = sepsis_greedy_policy(&q, &rows);
    assert_eq!(greedy.len(), 1442);
    assert_eq!(&greedy[1440..], &[0, 0]);
    let agree = (0..N_REAL_STATES)
        .filter(|s| greedy[*s] == pi_star[*s])
        .count();
    assert!(agree > 1400, "{agree} of 1440 states agree with π*");
    assert!(
        v > j_star - 0.02 && v <= j_star + 1e-9,
        "J = {v}, J* = {j_star}"
    );
    assert!(untrained < j_star - 0.1, "untrained J = {untrained}");
}

#[test]
fn main_experiment_runs_end_to_end_and_does_not_depend_on_the_thread_count() {
    use super::experiment::{run_main, MainConfig, ScaleSizes, METHODS};
    let sizes = ScaleSizes::smoke();
    let mut cfg = MainConfig {
        sizes,
        convention: Convention::TangWiens2021,
        speedups: Speedups::exact(),
        threads: 2,
        eps: 0.01,
    };
    let a = run_main(1, &cfg).unwrap();
    assert_eq!(a.k, 4);
    assert_eq!(a.true_values.len(), 4);
    assert!(a.true_values.iter().all(|v| (-1.0..=1.0).contains(v)));
    assert_eq!(a.scores.len(), METHODS.len());
    assert!(a.scores.iter().flatten().all(|s| s.is_finite()));
    for m in &a.methods {
        assert!(m.regret1 >= 0.0 && m.regret5 <= m.regret1 + 1e-12, "{m:?}");
    }
    assert_eq!(
        a.two_stage.iter().map(|t| t.0).collect::<Vec<_>>(),
        vec![1, 2, 4]
    );
    assert_eq!(ScaleSizes::paper().alphas(), vec![1, 6, 12, 24, 48, 96]);
    assert_eq!(ScaleSizes::paper().grid().len(), 96);
    cfg.threads = 1;
    let b = run_main(1, &cfg).unwrap();
    assert_eq!(a.scores, b.scores);
    assert_eq!(a.true_values, b.true_values);
}

#[test]
fn a_grid_restricted_to_one_layer_keeps_the_full_grids_first_candidates() {
    use super::experiment::ScaleSizes;
    let full = ScaleSizes::paper();
    let one = ScaleSizes::paper().restricted_to_layers(&[1]).unwrap();
    assert_eq!(one.grid().len(), 48);
    assert_eq!(one.grid()[..], full.grid()[..48]);
    assert_eq!(one.fqi_settings()[..], full.fqi_settings()[..8]);
    assert!(one.describe().contains("K = 48 candidates (layers [1] ×"));
    let two = ScaleSizes::paper().restricted_to_layers(&[2, 1]).unwrap();
    assert_eq!(two, full, "order of the request is not the grid's order");
    let err = ScaleSizes::paper().restricted_to_layers(&[3]).unwrap_err();
    assert_eq!(
        err,
        "the paper scale's grid has layers [1, 2]; 3 is not one of them"
    );
    assert!(ScaleSizes::paper().restricted_to_layers(&[]).is_err());
}

/// One-hot rows of `actions`.
fn one_hot(actions: &[u32], n_actions: usize) -> Vec<f64> {
    let mut p = vec![0.0; actions.len() * n_actions];
    for (i, &a) in actions.iter().enumerate() {
        p[i * n_actions + a as usize] = 1.0;
    }
    p
}

#[test]
fn stochastic_estimators_of_one_hot_rows_equal_the_deterministic_ones() {
    let ds = chain_dataset(600, 6);
    let tr = ds.transitions();
    let conv = Convention::Native;
    let slots = EpisodeSlots::new(&tr, conv);
    let probs: Vec<f64> = (0..tr.len())
        .flat_map(|i| [0.3 + 0.4 * (i % 2) as f64, 0.7 - 0.4 * (i % 2) as f64])
        .collect();
    // A policy that takes 1 on odd rows, 0 on even rows.
    let greedy: Vec<u32> = (0..tr.len() as u32).map(|i| i % 2).collect();
    let det = wis(&tr, &slots, &probs, &greedy, 0.0, G, 2).unwrap();
    let sto = wis_stochastic(&tr, &slots, &probs, &one_hot(&greedy, 2), G, 2).unwrap();
    assert_eq!(det, sto);
    // ε-softening is a stochastic policy too: its table gives the softened numbers.
    let eps = 0.2;
    let soft: Vec<f64> = greedy
        .iter()
        .flat_map(|&g| [softened_prob(0, g, eps, 2), softened_prob(1, g, eps, 2)])
        .collect();
    let det = wis(&tr, &slots, &probs, &greedy, eps, G, 2).unwrap();
    assert_eq!(
        det,
        wis_stochastic(&tr, &slots, &probs, &soft, G, 2).unwrap()
    );

    let cfg = fqe_cfg(conv);
    let shared = FqeShared::new(&tr, &cfg).unwrap();
    let next = policy_actions(&tr.x_next, 1);
    let init = policy_actions(&tr.x_init, 1);
    let a = fqe(&tr, &shared, &next, &init, &cfg).unwrap();
    let (next_p, init_p) = (one_hot(&next, 2), one_hot(&init, 2));
    let b = fqe_of(
        &tr,
        &shared,
        PolicyRows::Probs(&next_p),
        PolicyRows::Probs(&init_p),
        &cfg,
    )
    .unwrap();
    assert_eq!(a.score, b.score);
    assert_eq!(a.q.params(), b.q.params(), "bit-identical fits");
    let w_det = wdr(&a.q, &tr, &slots, &probs, &greedy, 0.0, G, conv).unwrap();
    let w_sto = wdr_stochastic(&a.q, &tr, &slots, &probs, &one_hot(&greedy, 2), G).unwrap();
    assert_eq!(w_det, w_sto);
    // A genuinely stochastic policy lies between the two deterministic ones' FQE values.
    let half = vec![0.5; next.len() * 2];
    let half_init = vec![0.5; init.len() * 2];
    let mix = fqe_of(
        &tr,
        &shared,
        PolicyRows::Probs(&half),
        PolicyRows::Probs(&half_init),
        &cfg,
    )
    .unwrap();
    let zero = fqe(
        &tr,
        &shared,
        &policy_actions(&tr.x_next, 0),
        &policy_actions(&tr.x_init, 0),
        &cfg,
    )
    .unwrap();
    let (lo, hi) = (a.score.min(zero.score), a.score.max(zero.score));
    assert!(
        lo - 0.1 <= mix.score && mix.score <= hi + 0.1,
        "{lo} {} {hi}",
        mix.score
    );
    // The reference convention has no stochastic FQE.
    let tang = fqe_cfg(Convention::TangWiens2021);
    assert!(fqe_of(
        &tr,
        &shared,
        PolicyRows::Probs(&next_p),
        PolicyRows::Probs(&init_p),
        &tang
    )
    .is_err());
}

#[test]
fn wis_with_no_supported_episode_keeps_the_reference_zero_and_says_it_is_undefined() {
    let ds = chain_dataset(50, 3);
    let tr = ds.transitions();
    let slots = EpisodeSlots::new(&tr, Convention::Native);
    // Three actions; the behaviour policy never takes action 2, which the candidate always
    // takes: no episode has a non-zero weight.
    let probs: Vec<f64> = (0..tr.len()).flat_map(|_| [0.5, 0.5, 0.0]).collect();
    let target = one_hot(&vec![2; tr.len()], 3);
    let est = wis_stochastic(&tr, &slots, &probs, &target, G, 3).unwrap();
    // The reference study's convention stays: 0, with no positive weight.
    assert_eq!((est.value, est.n_positive), (0.0, 0));
    let n = slots.episodes.len();
    assert_eq!(
        est.outcome(n),
        Err(crate::undefined::Undefined::NoSupport {
            estimator: "WIS",
            episodes: n
        })
    );
    // The behaviour policy itself is supported everywhere: its outcome is its value.
    let est = wis_stochastic(&tr, &slots, &probs, &probs, G, 3).unwrap();
    assert_eq!(est.n_positive, n);
    assert_eq!(est.outcome(n), Ok(est.value));
}
