//! The estimators on the drift environment: ranking (near and far candidates), WIS's
//! unbiasedness with logged propensities, and one policy in two forms scored alike (the ONNX
//! and opesel-format forms are scored beside the table in the worker's tests).

use super::*;
use crate::dataset::Convention;
use crate::metrics::spearman;
use crate::neural::{
    fqe_of, logged_behaviour_probs, wis, wis_stochastic, EpisodeSlots, FqeConfig, FqeShared,
    NetSettings, PolicyRows, Speedups,
};
use crate::nn::{FitConfig, MlpShape};

fn env() -> DriftEnv {
    DriftEnv::new(4, 3, 1)
}

fn behaviour(env: &DriftEnv) -> DriftPolicy {
    DriftPolicy::behaviour(env)
}

/// Logged behaviour probabilities of every transition row.
fn logged(data: &Dataset) -> Vec<f64> {
    let tr = data.transitions();
    logged_behaviour_probs(
        &tr.actions,
        &data.transition_propensities().unwrap(),
        data.n_actions,
    )
}

/// WIS of an action table with the logged propensities.
fn wis_of(data: &Dataset, table: &ActionTable) -> f64 {
    let tr = data.transitions();
    let slots = EpisodeSlots::new(&tr, Convention::Native);
    let target = table.gather(&data.transition_step_rows().x);
    wis_stochastic(
        &tr,
        &slots,
        &logged(data),
        &target,
        data.gamma,
        data.n_actions,
    )
    .unwrap()
    .value
}

fn fqe_config(data: &Dataset) -> FqeConfig {
    FqeConfig {
        net: NetSettings {
            hidden: vec![32],
            fit: FitConfig {
                max_epochs: 40,
                patience: 5,
                ..FitConfig::default()
            },
            init_seed: 0,
        },
        iterations: 12,
        gamma: data.gamma,
        clip: None,
        convention: Convention::Native,
        n_actions: data.n_actions,
        seed: 3,
        speedups: Speedups::exact(),
    }
}

/// FQE of an action table (π at x' is the successor step's row).
fn fqe_of_table(data: &Dataset, shared: &FqeShared, table: &ActionTable) -> f64 {
    let tr = data.transitions();
    let steps = data.transition_step_rows();
    let next = table.gather(&steps.x_next);
    let init = table.gather(&steps.init);
    fqe_of(
        &tr,
        shared,
        PolicyRows::Probs(&next),
        PolicyRows::Probs(&init),
        &fqe_config(data),
    )
    .unwrap()
    .score
}

/// Candidates: six softmax policies along the merit direction (β from −4 to 8) and the greedy
/// policies of two random Q networks, all given as action tables of the validation data.
fn candidates(env: &DriftEnv) -> Vec<DriftPolicy> {
    let mut out: Vec<DriftPolicy> = [-4.0, -2.0, 0.0, 2.0, 4.0, 8.0]
        .iter()
        .enumerate()
        .map(|(k, &beta)| DriftPolicy::softmax_along_merit(env, beta, 200 + k as u64))
        .collect();
    for seed in [1, 2] {
        let net = Mlp::glorot(MlpShape::new(env.feature_dim, &[8], env.n_actions), seed);
        out.push(DriftPolicy::Greedy(net));
    }
    out
}

/// WIS with the logged propensities ranks the nine [`DriftPolicy::near_candidates`] (action
/// tables of the data; true values apart by more than 4 Monte Carlo standard errors, 100,000
/// rollouts each) with Spearman > 0.8 at 10,000 episodes (about 40,000 transitions) on each
/// of five seeded datasets; neural FQE does at 2,000 episodes. Measured over 20 datasets of
/// 10,000 episodes: WIS Spearman min 0.883, median 0.983 (0.717 min at 5,000 episodes, 19 of
/// 20 above 0.8); FQE 0.983–1.000 at 2,000.
#[test]
fn wis_ranks_softmax_candidates_at_10k_episodes_and_fqe_at_2k() {
    let env = env();
    let b = behaviour(&env);
    let candidates: Vec<DriftPolicy> = DriftPolicy::near_candidates(&env)
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    let truth: Vec<MonteCarlo> = candidates
        .iter()
        .enumerate()
        .map(|(k, p)| env.value(p, 100_000, 1_000 + k as u64))
        .collect();
    // The ranking tested is a real one: every pair of neighbours in true value is apart by
    // more than 4 of their combined Monte Carlo standard errors.
    let mut sorted = truth.clone();
    sorted.sort_by(|a, b| a.mean.total_cmp(&b.mean));
    for w in sorted.windows(2) {
        let se = (w[0].standard_error.powi(2) + w[1].standard_error.powi(2)).sqrt();
        assert!(w[1].mean - w[0].mean > 4.0 * se, "too close: {w:?}");
    }
    let truth: Vec<f64> = truth.iter().map(|m| m.mean).collect();
    for seed in 7..12 {
        let data = env.sample(&b, 10_000, seed);
        let scores: Vec<f64> = candidates
            .iter()
            .map(|p| wis_of(&data, &p.action_table(&data).unwrap()))
            .collect();
        let rho = spearman(&truth, &scores).unwrap();
        eprintln!("dataset {seed}: WIS Spearman {rho:.3}");
        assert!(
            rho > 0.8,
            "dataset {seed}: WIS Spearman {rho}, scores {scores:?}"
        );
    }
    let data = env.sample(&b, 2_000, 7);
    let shared = FqeShared::new(&data.transitions(), &fqe_config(&data)).unwrap();
    let scores: Vec<f64> = candidates
        .iter()
        .map(|p| fqe_of_table(&data, &shared, &p.action_table(&data).unwrap()))
        .collect();
    let rho = spearman(&truth, &scores).unwrap();
    eprintln!("FQE Spearman {rho:.3} at 2,000 episodes");
    assert!(rho > 0.8, "FQE Spearman {rho}, scores {scores:?}");
}

/// Candidates far from the behaviour: at 10,000 validation episodes of a softmax behaviour
/// (about 40,000 transitions), neural FQE ranks eight candidates (six stochastic softmax
/// policies with logits of their own, two deterministic Q-network policies, all as action
/// tables) with Spearman > 0.8 against Monte Carlo values of 20,000 rollouts each (measured:
/// 1.000). WIS with the logged propensities does not reach 0.8 on these (0.548 at 2,000
/// episodes, 0.714 at 10,000): the candidates far from the behaviour get weights that explode
/// over episodes of up to 20 steps. Its floor of 0.5 is asserted here; WIS's ranking at 0.8 is
/// [`wis_ranks_softmax_candidates_at_10k_episodes_and_fqe_at_2k`], on candidates nearer the
/// behaviour.
#[test]
fn fqe_ranks_far_and_greedy_candidates_at_10k_episodes() {
    let env = env();
    let data = env.sample(&behaviour(&env), 10_000, 7);
    data.validate().unwrap();
    let shared = FqeShared::new(&data.transitions(), &fqe_config(&data)).unwrap();
    let (mut truth, mut wis_scores, mut fqe_scores) = (Vec::new(), Vec::new(), Vec::new());
    for (k, policy) in candidates(&env).iter().enumerate() {
        let mc = env.value(policy, 20_000, 1_000 + k as u64);
        let table = policy.action_table(&data).unwrap();
        truth.push(mc.mean);
        wis_scores.push(wis_of(&data, &table));
        fqe_scores.push(fqe_of_table(&data, &shared, &table));
        eprintln!(
            "candidate {k}: true {:.4} ± {:.4}, WIS {:.4}, FQE {:.4}",
            mc.mean, mc.standard_error, wis_scores[k], fqe_scores[k]
        );
    }
    let rho_wis = spearman(&truth, &wis_scores).unwrap();
    let rho_fqe = spearman(&truth, &fqe_scores).unwrap();
    eprintln!("Spearman: WIS {rho_wis:.3}, FQE {rho_fqe:.3}");
    assert!(rho_wis > 0.5, "WIS Spearman {rho_wis}");
    assert!(rho_fqe > 0.8, "FQE Spearman {rho_fqe}");
    // The true values are apart by more than their Monte Carlo error, so the ranking tested
    // is a real one.
    let mut sorted = truth.clone();
    sorted.sort_by(f64::total_cmp);
    let min_gap = sorted
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::MAX, f64::min);
    assert!(min_gap > 0.02, "true values too close: {sorted:?}");
}

/// WIS with logged propensities over 200 seeded datasets of 200 episodes: the mean estimate
/// lies within 3 standard errors (of the 200 estimates' mean, combined with the truth's Monte
/// Carlo error over 200,000 rollouts) of the true value.
#[test]
fn wis_with_logged_propensities_is_unbiased() {
    let env = env();
    let b = behaviour(&env);
    let target = DriftPolicy::softmax_along_merit(&env, 2.0, 300);
    let truth = env.value(&target, 200_000, 9);
    let estimates: Vec<f64> = (0..200)
        .map(|seed| {
            let data = env.sample(&b, 200, 10_000 + seed);
            wis_of(&data, &target.action_table(&data).unwrap())
        })
        .collect();
    let n = estimates.len() as f64;
    let mean = estimates.iter().sum::<f64>() / n;
    let var = estimates.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let se = (var / n + truth.standard_error.powi(2)).sqrt();
    let z = (mean - truth.mean) / se;
    eprintln!(
        "WIS mean {mean:.4}, truth {:.4} ± {:.4}, SE {se:.4}, {z:.2} SEs",
        truth.mean, truth.standard_error
    );
    assert!(z.abs() < 3.0, "bias of {z} standard errors");
    // The behaviour's own value differs, so the check is not passed by the raw returns.
    let on_policy = env.value(&b, 200_000, 9);
    assert!(
        (on_policy.mean - truth.mean).abs() > 10.0 * se,
        "{on_policy:?}"
    );
}

/// A Q network's greedy policy scored as the network (greedy actions, unsoftened) and as its
/// one-hot action table gives the same WIS and the same FQE.
#[test]
fn a_network_and_its_action_table_score_alike() {
    let env = env();
    let data = env.sample(&behaviour(&env), 300, 11);
    let net = Mlp::glorot(MlpShape::new(env.feature_dim, &[8], env.n_actions), 1);
    let table = DriftPolicy::Greedy(net.clone())
        .action_table(&data)
        .unwrap();
    let tr = data.transitions();
    let slots = EpisodeSlots::new(&tr, Convention::Native);
    let greedy_on = |x: &[f32]| crate::neural::greedy_actions(&net.predict(x), env.n_actions);
    let as_net = wis(
        &tr,
        &slots,
        &logged(&data),
        &greedy_on(&tr.x),
        0.0,
        data.gamma,
        data.n_actions,
    )
    .unwrap()
    .value;
    assert_eq!(as_net, wis_of(&data, &table));
    assert!(as_net != 0.0);

    let cfg = fqe_config(&data);
    let shared = FqeShared::new(&tr, &cfg).unwrap();
    let next = greedy_on(&tr.x_next);
    let init = greedy_on(&tr.x_init);
    let as_net = fqe_of(
        &tr,
        &shared,
        PolicyRows::Actions(&next),
        PolicyRows::Actions(&init),
        &cfg,
    )
    .unwrap()
    .score;
    assert_eq!(as_net, fqe_of_table(&data, &shared, &table));
}

#[test]
fn episodes_are_seeded_and_log_the_behaviour_probability() {
    let env = env();
    let b = behaviour(&env);
    let d = env.sample(&b, 50, 4);
    d.validate().unwrap();
    assert_eq!(d, env.sample(&b, 50, 4));
    assert_ne!(d, env.sample(&b, 50, 5));
    for e in &d.episodes {
        let (last, acted) = e.steps.split_last().unwrap();
        assert!(last.action.is_none());
        assert!(acted.len() <= env.max_steps);
        for s in acted {
            let p = b.probs(&s.features)[s.action.unwrap() as usize];
            assert_eq!(s.propensity, Some(p));
        }
    }
    let v = env.value(&b, 1_000, 1);
    assert_eq!(v, env.value(&b, 1_000, 1));
    assert!(v.standard_error > 0.0 && v.standard_error < 0.2, "{v:?}");
}

/// ONNX candidates ranked beside action tables on a 21-feature, 8-action drift environment
/// (the shape of the committed fixtures, `tools/make_onnx_fixtures.py`): `q.onnx` (its greedy
/// action) and `logits.onnx` (its softmax, stochastic), run on the transitions' states as the
/// worker runs them, and three of the near softmax candidates (β −1.5, −1 and 2.5, whose true
/// values are apart from the models') as action tables. Neural FQE at 2,000 episodes ranks the
/// five with Spearman > 0.8 against Monte Carlo values (20,000 rollouts of each model, run on
/// every rollout step; 50,000 of each table), which are apart by more than 3 of their combined
/// standard errors.
#[cfg(feature = "onnx")]
#[test]
fn fqe_ranks_onnx_and_table_candidates_at_2k_episodes() {
    use crate::onnx::{OnnxOutput, OnnxPolicy};
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/onnx/");
    let load = |name: &str, output| {
        let bytes = std::fs::read(format!("{dir}{name}")).unwrap();
        OnnxPolicy::from_model(&bytes, output).unwrap()
    };
    let q = load("q.onnx", OnnxOutput::Q);
    let logits = load("logits.onnx", OnnxOutput::Logits);
    let env = DriftEnv::new(21, 8, 1);
    let data = env.sample(&DriftPolicy::behaviour(&env), 2_000, 7);
    let tr = data.transitions();
    let cfg = fqe_config(&data);
    let shared = FqeShared::new(&tr, &cfg).unwrap();
    let (mut truth, mut scores) = (Vec::new(), Vec::new());
    let t0 = std::time::Instant::now();
    for (k, model) in [&q, &logits].into_iter().enumerate() {
        let probs = |x: &[f32]| model.probs(x, 8).unwrap();
        truth.push(env.value_of(&probs, 20_000, 1_000 + k as u64));
        let fqe = if model.is_stochastic() {
            let (next, init) = (probs(&tr.x_next), probs(&tr.x_init));
            fqe_of(
                &tr,
                &shared,
                PolicyRows::Probs(&next),
                PolicyRows::Probs(&init),
                &cfg,
            )
        } else {
            let next = model.greedy_actions(&tr.x_next, 8).unwrap();
            let init = model.greedy_actions(&tr.x_init, 8).unwrap();
            fqe_of(
                &tr,
                &shared,
                PolicyRows::Actions(&next),
                PolicyRows::Actions(&init),
                &cfg,
            )
        };
        scores.push(fqe.unwrap().score);
    }
    eprintln!("ONNX truths and FQE in {:?}", t0.elapsed());
    let near = DriftPolicy::near_candidates(&env);
    for k in [0, 1, 8] {
        let policy = &near[k].1;
        truth.push(env.value(policy, 50_000, 2_000 + k as u64));
        scores.push(fqe_of_table(
            &data,
            &shared,
            &policy.action_table(&data).unwrap(),
        ));
    }
    for (t, s) in truth.iter().zip(&scores) {
        eprintln!("true {:.4} ± {:.4}, FQE {s:.4}", t.mean, t.standard_error);
    }
    let mut sorted = truth.clone();
    sorted.sort_by(|a, b| a.mean.total_cmp(&b.mean));
    for w in sorted.windows(2) {
        let se = (w[0].standard_error.powi(2) + w[1].standard_error.powi(2)).sqrt();
        assert!(w[1].mean - w[0].mean > 3.0 * se, "too close: {w:?}");
    }
    let truth: Vec<f64> = truth.iter().map(|m| m.mean).collect();
    let rho = spearman(&truth, &scores).unwrap();
    eprintln!("FQE Spearman {rho:.3}");
    assert!(rho > 0.8, "FQE Spearman {rho}");
}
