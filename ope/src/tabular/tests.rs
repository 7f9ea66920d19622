//! Golden tests on tiny hand-made MDPs: every estimator against values computed by hand or by
//! exact evaluation.

use super::am::ApproximateModel;
use super::baselines::{fqi_value, rms_tde};
use super::behavior::{behaviour_policy, softened_policy};
use super::data::concat_rows;
use super::experiment::{self, ExperimentInputs};
use super::fitted::{fqe, fqe_value, fqi, initial_q, policy_values};
use super::importance::{wdr, wis};
use super::*;

/// States of the tiny MDP: 0 and 1 non-terminating, 2 death-type (−1), 3 discharge-type (+1),
/// 4 death (absorbing), 5 discharge (absorbing). Two actions.
const DEATH_T: u32 = 2;
const DISCH_T: u32 = 3;
const DEATH: u32 = 4;
const DISCH: u32 = 5;

fn opts(convention: Convention) -> TabularOptions {
    TabularOptions {
        convention,
        n_states: 6,
        n_actions: 2,
        gamma: 0.9,
        absorbing: vec![DEATH, DISCH],
        unseen_pair_state: DEATH,
        truncation_state: DISCH,
        g_min: -1.0,
        epsilon: 0.1,
        fqe_iterations: 50,
    }
}

fn row(
    episode: u32,
    time: u32,
    state: u32,
    action: Option<u32>,
    reward: f64,
    next: Option<u32>,
) -> TabularRow {
    TabularRow {
        episode,
        time,
        state,
        action,
        reward,
        next_state: next,
    }
}

/// The true tiny MDP (rows sum to 1 with probabilities that are multiples of 1/4).
fn true_model() -> TabularModel {
    let rows = vec![
        vec![(0, 0.5), (1, 0.5)],                         // (0, 0)
        vec![(1, 0.5), (DEATH_T, 0.5)],                   // (0, 1)
        vec![(0, 0.5), (DISCH_T, 0.5)],                   // (1, 0)
        vec![(1, 0.5), (DISCH_T, 0.25), (DEATH_T, 0.25)], // (1, 1)
        vec![(DEATH, 1.0)],
        vec![(DEATH, 1.0)],
        vec![(DISCH, 1.0)],
        vec![(DISCH, 1.0)],
        vec![(DEATH, 1.0)],
        vec![(DEATH, 1.0)],
        vec![(DISCH, 1.0)],
        vec![(DISCH, 1.0)],
    ];
    let rewards = vec![0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
    TabularModel::new(6, 2, rows, rewards).unwrap()
}

/// Rows whose empirical transition frequencies equal the true model's exactly: every (s, a) of
/// the non-terminating states, with successors in proportion, each row its own episode, plus
/// the two terminal rows.
fn covering_rows() -> Vec<TabularRow> {
    let m = true_model();
    let mut rows = Vec::new();
    for s in 0..2u32 {
        for a in 0..2u32 {
            for &(t, p) in m.row(s as usize, a as usize) {
                for _ in 0..(p * 4.0) as usize {
                    rows.push(row(rows.len() as u32, 0, s, Some(a), 0.0, Some(t)));
                }
            }
        }
    }
    let e = rows.len() as u32;
    rows.push(row(e, 0, DEATH_T, None, -1.0, Some(DEATH)));
    rows.push(row(e + 1, 0, DISCH_T, None, 1.0, Some(DISCH)));
    rows
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

const ALL_POLICIES: [[u32; 6]; 4] = [
    [0, 0, 0, 0, 0, 0],
    [0, 1, 0, 0, 0, 0],
    [1, 0, 0, 0, 0, 0],
    [1, 1, 0, 0, 0, 0],
];

#[test]
fn fqe_and_am_equal_exact_evaluation_when_data_cover_every_pair() {
    let mut o = opts(Convention::TangWiens2021);
    o.fqe_iterations = 2000;
    let data = TabularData::new(&covering_rows(), &o).unwrap();
    let am = ApproximateModel::fit(&data, &o).unwrap();
    let truth = true_model();
    for policy in ALL_POLICIES {
        let v = truth.values(&policy, o.gamma).unwrap();
        let q = fqe(&data, &o, &policy).unwrap();
        let v_fqe = policy_values(&q, &policy, 2);
        let v_am = am.values(&policy, o.gamma).unwrap();
        for s in 0..6 {
            assert!(
                close(v_fqe[s], v[s], 1e-12),
                "FQE {policy:?} s{s}: {} vs {}",
                v_fqe[s],
                v[s]
            );
            assert!(
                close(v_am[s], v[s], 1e-12),
                "AM {policy:?} s{s}: {} vs {}",
                v_am[s],
                v[s]
            );
        }
        // Scores use the empirical μ̂0 (the first state of each one-row episode).
        let mu = data.initial_distribution(6);
        let j: f64 = mu.iter().zip(&v).map(|(m, x)| m * x).sum();
        assert!(close(fqe_value(&q, &policy, &mu, 2), j, 1e-12));
        assert!(close(am.value(&policy, o.gamma).unwrap(), j, 1e-12));
    }
}

#[test]
fn fqi_matches_hand_computed_iterates() {
    // Episode 0: 0 -a0-> 1 -a1-> discharge-type (+1). Episode 1: 0 -a0-> death-type (−1).
    let rows = vec![
        row(0, 0, 0, Some(0), 0.0, Some(1)),
        row(0, 1, 1, Some(1), 0.0, Some(DISCH_T)),
        row(0, 2, DISCH_T, None, 1.0, Some(DISCH)),
        row(1, 0, 0, Some(0), 0.0, Some(DEATH_T)),
        row(1, 1, DEATH_T, None, -1.0, Some(DEATH)),
    ];
    let o = opts(Convention::TangWiens2021);
    let data = TabularData::new(&rows, &o).unwrap();
    let q0 = initial_q(&data, &o);
    // Seen pairs and terminal states start at 0, unseen pairs of seen states at G_min.
    assert_eq!(
        q0,
        vec![0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    );
    let tables = fqi(&data, &o, 3);
    // Iteration 1: terminals get ±1; (1, a1) = γ·0; (0, a0) = mean(γ·0, γ·0) = 0.
    assert_eq!(
        tables[1],
        vec![0.0, -1.0, -1.0, 0.0, -1.0, -1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    );
    // Iteration 2: (1, a1) = 0.9; (0, a0) = mean(γ·max Q1[1] = 0, γ·(−1)) = −0.45.
    let t2 = &tables[2];
    assert!(close(t2[3], 0.9, 1e-15) && close(t2[0], -0.45, 1e-15));
    // Iteration 3: (0, a0) = mean(0.81, −0.9) = −0.045.
    assert!(close(tables[3][0], -0.045, 1e-15));
    // Greedy: the unseen (1, a0) starts at G_min, so state 1 takes a1 from the start;
    // terminal and absorbing states take action 0 (first maximum of equal values).
    assert_eq!(greedy_policy(&tables[0], &o), vec![0, 1, 0, 0, 0, 0]);
    assert_eq!(greedy_policy(&tables[2], &o), vec![0, 1, 0, 0, 0, 0]);
    // FQI value with μ = δ_0: max_a Q(0, a).
    let mu = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(close(
        fqi_value(&tables[3], &mu, &o).unwrap(),
        -0.045,
        1e-15
    ));
    // Unseen states start at G_min.
    let rows_small = vec![
        row(0, 0, 0, Some(0), 0.0, Some(DEATH_T)),
        row(0, 1, DEATH_T, None, -1.0, Some(DEATH)),
    ];
    let q = initial_q(&TabularData::new(&rows_small, &o).unwrap(), &o);
    assert_eq!(&q[2..4], &[-1.0, -1.0], "state 1 was never seen");
    assert_eq!(
        &q[10..12],
        &[0.0, 0.0],
        "absorbing rows stay 0 even when unseen"
    );
}

/// Three episodes whose WIS weights are easy by hand (see the test body).
fn wis_rows() -> Vec<TabularRow> {
    vec![
        row(0, 0, 0, Some(0), 0.0, Some(1)),
        row(0, 1, 1, Some(1), 0.0, Some(DISCH_T)),
        row(0, 2, DISCH_T, None, 1.0, Some(DISCH)),
        row(1, 0, 0, Some(1), 0.0, Some(1)),
        row(1, 1, 1, Some(1), 0.0, None),
        row(2, 0, 0, Some(0), 0.0, Some(DISCH_T)),
        row(2, 1, DISCH_T, None, 1.0, Some(DISCH)),
    ]
}

#[test]
fn behaviour_counts_terminal_rows_and_unseen_states() {
    let o = opts(Convention::TangWiens2021);
    let data = TabularData::new(&wis_rows(), &o).unwrap();
    let b = behaviour_policy(&data, &o).unwrap();
    assert!(close(b.prob(0, 0), 2.0 / 3.0, 1e-15) && close(b.prob(0, 1), 1.0 / 3.0, 1e-15));
    assert_eq!(b.row(1), &[0.0, 1.0]);
    assert_eq!(
        b.row(DISCH_T as usize),
        &[0.5, 0.5],
        "terminal rows count for every action"
    );
    assert_eq!(
        b.row(DEATH_T as usize),
        &[0.5, 0.5],
        "unseen states are uniform"
    );
}

#[test]
fn wis_with_known_ratios() {
    let o = opts(Convention::TangWiens2021);
    let data = TabularData::new(&wis_rows(), &o).unwrap();
    let b = behaviour_policy(&data, &o).unwrap();
    let e = softened_policy(&[0, 1, 0, 0, 0, 0], &o).unwrap();
    // π_e(0|0) = 0.9, π_e(1|0) = 0.1, π_e(1|1) = 0.9; π_b(·|0) = (2/3, 1/3), π_b(1|1) = 1.
    let rho = [1.35 * 0.9, 0.3 * 0.9, 1.35];
    let g = [0.81, 0.0, 0.9];
    let sum: f64 = rho.iter().sum();
    let expected = (rho[0] * g[0] + rho[2] * g[2]) / sum;
    let est = wis(&data, &b, &e, &o).unwrap();
    assert!(
        close(est.value, expected, 1e-14),
        "{} vs {expected}",
        est.value
    );
    assert_eq!(est.nonzero_episodes, 3);
    assert!(close(est.weight_sum, sum, 1e-14));
    let kish = sum * sum / rho.iter().map(|r| r * r).sum::<f64>();
    assert!(close(est.effective_sample_size, kish, 1e-12));
    // ε = 0: episode 1 takes a non-greedy action and drops out.
    let mut o0 = o.clone();
    o0.epsilon = 0.0;
    let e0 = softened_policy(&[0, 1, 0, 0, 0, 0], &o0).unwrap();
    let est0 = wis(&data, &b, &e0, &o0).unwrap();
    assert_eq!(est0.nonzero_episodes, 2);
    assert!(close(est0.value, (1.35 * 0.81 + 1.35 * 0.9) / 2.7, 1e-14));
    // Every episode off-policy: undefined.
    let e_off = softened_policy(&[1, 0, 0, 0, 0, 0], &o0).unwrap();
    assert_eq!(wis(&data, &b, &e_off, &o0), Err(TabularError::ZeroWeights));
    // … which the typed outcome names, with the episodes it looked at.
    let r = wis(&data, &b, &e_off, &o0).map(|w| w.value);
    let undefined = crate::tabular::importance::outcome(r, "WIS", &data)
        .unwrap()
        .unwrap_err();
    assert_eq!(
        undefined,
        crate::undefined::Undefined::NoSupport {
            estimator: "WIS",
            episodes: 3
        }
    );
    assert!(undefined.to_string().contains("3 validation episodes"));
    let r = wis(&data, &b, &e0, &o0).map(|w| w.value);
    assert_eq!(
        crate::tabular::importance::outcome(r, "WIS", &data),
        Ok(Ok(est0.value))
    );
}

#[test]
fn wdr_reduces_to_wis_when_q_hat_is_zero_and_episodes_have_equal_length() {
    // With Q̂ = V̂ = 0 WDR is per-decision WIS; with every episode of the same length and the
    // reward on its last row, that is WIS.
    let rows = vec![
        row(0, 0, 0, Some(0), 0.0, Some(1)),
        row(0, 1, 1, Some(1), 0.0, Some(DISCH_T)),
        row(0, 2, DISCH_T, None, 1.0, Some(DISCH)),
        row(1, 0, 0, Some(1), 0.0, Some(1)),
        row(1, 1, 1, Some(0), 0.0, Some(DEATH_T)),
        row(1, 2, DEATH_T, None, -1.0, Some(DEATH)),
        row(2, 0, 0, Some(0), 0.0, Some(0)),
        row(2, 1, 0, Some(1), 0.0, Some(DISCH_T)),
        row(2, 2, DISCH_T, None, 1.0, Some(DISCH)),
    ];
    for convention in [Convention::TangWiens2021, Convention::Native] {
        let o = opts(convention);
        let data = TabularData::new(&rows, &o).unwrap();
        let b = behaviour_policy(&data, &o).unwrap();
        for policy in ALL_POLICIES {
            let e = softened_policy(&policy, &o).unwrap();
            let zeros_q = vec![0.0; 12];
            let zeros_v = vec![0.0; 6];
            let w = wis(&data, &b, &e, &o).unwrap().value;
            let d = wdr(&data, &b, &e, &zeros_q, &zeros_v, &o).unwrap();
            assert!(close(w, d, 1e-14), "{policy:?}: WIS {w} vs WDR {d}");
        }
    }
}

#[test]
fn wdr_is_exact_with_the_true_q_on_deterministic_data() {
    // With the true Q̂, V̂ of π_e the control variates cancel the reward noise: on a
    // deterministic two-step episode WDR equals V(s0) whatever the weights.
    let rows = vec![
        row(0, 0, 1, Some(0), 0.0, Some(DISCH_T)),
        row(0, 1, DISCH_T, None, 1.0, Some(DISCH)),
    ];
    let o = opts(Convention::TangWiens2021);
    let data = TabularData::new(&rows, &o).unwrap();
    let b = behaviour_policy(&data, &o).unwrap();
    let policy = [0, 0, 0, 0, 0, 0];
    let e = softened_policy(&policy, &o).unwrap();
    // A deterministic model of this data: (1, a0) → discharge-type.
    let am = ApproximateModel::fit(&data, &o).unwrap();
    let v = am.values(&policy, o.gamma).unwrap();
    let q = am.model.q_values(&v, o.gamma);
    let d = wdr(&data, &b, &e, &q, &v, &o).unwrap();
    assert!(
        close(d, v[1], 1e-14) && close(v[1], 0.9, 1e-15),
        "{d} {}",
        v[1]
    );
}

#[test]
fn am_sends_unseen_pairs_to_death_and_truncation_to_value_zero() {
    let o = opts(Convention::TangWiens2021);
    let data = TabularData::new(&wis_rows(), &o).unwrap();
    let am = ApproximateModel::fit(&data, &o).unwrap();
    // (1, a0) was never taken: death with G_min.
    assert_eq!(am.model.row(1, 0), &[(DEATH, 1.0)]);
    assert_eq!(am.model.reward(1, 0), -1.0);
    // (1, a1): once to discharge-type, once truncated (→ the discharge sink, value 0).
    assert_eq!(am.model.row(1, 1), &[(DISCH_T, 0.5), (DISCH, 0.5)]);
    // V(1) under a1 = γ · 0.5 · 1; under a0 = −1.
    let v = am.values(&[0, 1, 0, 0, 0, 0], o.gamma).unwrap();
    assert!(close(v[1], 0.45, 1e-15));
    let v = am.values(&[0, 0, 0, 0, 0, 0], o.gamma).unwrap();
    assert!(close(v[1], -1.0, 1e-15));
    // μ̂0: all three episodes start in state 0.
    assert_eq!(am.initial, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    // Native: the truncated row has no successor and leaves the model.
    let on = opts(Convention::Native);
    let am_native =
        ApproximateModel::fit(&TabularData::new(&wis_rows(), &on).unwrap(), &on).unwrap();
    assert_eq!(am_native.model.row(1, 1), &[(DISCH_T, 1.0)]);
}

#[test]
fn conventions_differ_on_rows_without_successor() {
    // (1, a1) once reaches discharge-type and once is truncated.
    let rows = wis_rows();
    let tw = opts(Convention::TangWiens2021);
    let na = opts(Convention::Native);
    let q_tw = &fqi(&TabularData::new(&rows, &tw).unwrap(), &tw, 2)[2];
    let q_na = &fqi(&TabularData::new(&rows, &na).unwrap(), &na, 2)[2];
    // Reference: mean(γ·1, 0) = 0.45. Native: only the row with a successor, γ·1 = 0.9.
    assert!(close(q_tw[3], 0.45, 1e-15));
    assert!(close(q_na[3], 0.9, 1e-15));
}

#[test]
fn rms_tde_by_hand() {
    let o = opts(Convention::TangWiens2021);
    let rows = vec![
        row(0, 0, 0, Some(0), 0.0, Some(DISCH_T)),
        row(0, 1, DISCH_T, None, 1.0, Some(DISCH)),
    ];
    let data = TabularData::new(&rows, &o).unwrap();
    // Q = 0 everywhere: errors 0 − (0 + γ·0) and 0 − 1 → sqrt(1/2).
    let q = vec![0.0; 12];
    assert!(close(rms_tde(&q, &data, &o).unwrap(), 0.5f64.sqrt(), 1e-15));
    // At FQI's fixed point the error vanishes.
    let q = fqi(&data, &o, 5).pop().unwrap();
    assert!(rms_tde(&q, &data, &o).unwrap() < 1e-15);
}

#[test]
fn bad_rows_get_typed_errors() {
    let o = opts(Convention::TangWiens2021);
    assert_eq!(TabularData::new(&[], &o).unwrap_err(), TabularError::Empty);
    let bad_state = [row(0, 0, 9, Some(0), 0.0, None)];
    assert!(matches!(
        TabularData::new(&bad_state, &o),
        Err(TabularError::StateOutOfRange {
            row: 0,
            state: 9,
            ..
        })
    ));
    let bad_action = [row(0, 0, 0, Some(2), 0.0, None)];
    assert!(matches!(
        TabularData::new(&bad_action, &o),
        Err(TabularError::ActionOutOfRange { .. })
    ));
    let bad_reward = [row(0, 0, 0, Some(0), f64::NAN, None)];
    assert!(matches!(
        TabularData::new(&bad_reward, &o),
        Err(TabularError::NonFiniteReward { row: 0 })
    ));
    let split = [
        row(0, 0, 0, Some(0), 0.0, Some(1)),
        row(1, 0, 0, Some(0), 0.0, None),
        row(0, 1, 1, Some(0), 0.0, None),
    ];
    assert!(matches!(
        TabularData::new(&split, &o),
        Err(TabularError::SplitEpisode { row: 2, episode: 0 })
    ));
    let mut bad = o.clone();
    bad.unseen_pair_state = 0;
    assert!(matches!(
        TabularData::new(&wis_rows(), &bad),
        Err(TabularError::InvalidOption(_))
    ));
    let data = TabularData::new(&wis_rows(), &o).unwrap();
    assert!(matches!(
        fqe(&data, &o, &[0, 0]),
        Err(TabularError::PolicyShape { .. })
    ));
    assert!(matches!(
        fqe(&data, &o, &[0, 0, 0, 0, 0, 7]),
        Err(TabularError::ActionOutOfRange { .. })
    ));
}

#[test]
fn concat_renumbers_episodes() {
    let a = wis_rows();
    let joined = concat_rows(&a, &a);
    assert_eq!(joined.len(), 2 * a.len());
    assert_eq!(joined[a.len()].episode, 3);
    let o = opts(Convention::TangWiens2021);
    assert_eq!(TabularData::new(&joined, &o).unwrap().n_episodes(), 6);
}

/// Samples episodes of the tiny MDP under the uniform policy from state 0 (at most
/// `max_len` transitions), in the reference's row layout.
fn simulate(n: usize, max_len: usize, seed: u64) -> Vec<TabularRow> {
    let m = true_model();
    let mut state = seed;
    let mut uniform = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut rows = Vec::new();
    for e in 0..n as u32 {
        let mut s = 0u32;
        for t in 0..=max_len as u32 {
            if s == DEATH_T || s == DISCH_T {
                let (r, next) = if s == DEATH_T {
                    (-1.0, DEATH)
                } else {
                    (1.0, DISCH)
                };
                rows.push(row(e, t, s, None, r, Some(next)));
                break;
            }
            if t == max_len as u32 {
                break;
            }
            let a = (uniform() * 2.0) as u32;
            let u = uniform();
            let mut acc = 0.0;
            let mut next = s;
            for &(t2, p) in m.row(s as usize, a as usize) {
                acc += p;
                if u < acc {
                    next = t2;
                    break;
                }
            }
            let truncated = t + 1 == max_len as u32 && next != DEATH_T && next != DISCH_T;
            rows.push(row(
                e,
                t,
                s,
                Some(a),
                0.0,
                if truncated { None } else { Some(next) },
            ));
            s = next;
        }
    }
    rows
}

#[test]
fn experiment_scores_converge_to_true_values_with_much_data() {
    let o = opts(Convention::TangWiens2021);
    let train = TabularData::new(&simulate(2000, 30, 1), &o).unwrap();
    let val = TabularData::new(&simulate(20_000, 30, 2), &o).unwrap();
    let truth = true_model();
    let mu0 = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let true_value = |p: &[u32]| truth.evaluate(p, o.gamma, &mu0);
    let inputs = ExperimentInputs {
        options: &o,
        iterations: 10,
        true_initial: &mu0,
        true_value: &true_value,
        threads: 2,
    };
    let report = experiment::run(&train, &val, &inputs).unwrap();
    assert_eq!(report.candidates.len(), 11);
    for c in &report.candidates {
        let am = c.scores.am.unwrap();
        let fqe = c.scores.fqe.unwrap();
        // Episodes here rarely reach 30 steps, so the truncation bias is negligible.
        assert!(close(am, c.true_value, 0.03), "AM {am} vs {}", c.true_value);
        assert!(
            close(fqe, c.true_value, 0.03),
            "FQE {fqe} vs {}",
            c.true_value
        );
        assert!(close(c.scores.wdr_fqe.unwrap(), c.true_value, 0.03));
    }
    for m in report.methods.as_array() {
        assert!(m.regret.unwrap() >= 0.0);
        assert!(m.regret_at.at5.unwrap() <= m.regret_at.at1.unwrap());
        assert!(
            m.regret_at.at10.unwrap() == 0.0,
            "10 of 11 candidates include the best"
        );
    }
    // The same inputs give the same numbers (determinism), with one thread or two.
    let one = ExperimentInputs {
        threads: 1,
        ..inputs
    };
    assert_eq!(experiment::run(&train, &val, &one).unwrap(), report);
}
