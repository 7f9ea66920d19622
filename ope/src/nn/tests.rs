//! Tests of the network code: gradients against finite differences, determinism, early
//! stopping and that fits actually learn known functions.

use super::rng::Rng;
use super::*;

/// Block sizes of the sepsis one-hot features (21 columns).
const BLOCKS: [usize; 8] = [2, 3, 3, 2, 5, 2, 2, 2];

/// `rows` random one-hot sepsis-like feature rows and the block levels that made them.
fn one_hot_rows(rows: usize, seed: u64) -> (Vec<f32>, Vec<Vec<usize>>) {
    let mut rng = Rng::new(seed);
    let mut x = Vec::with_capacity(rows * 21);
    let mut levels = Vec::with_capacity(rows);
    for _ in 0..rows {
        let mut lv = Vec::new();
        for &b in &BLOCKS {
            let l = rng.below(b);
            for j in 0..b {
                x.push(if j == l { 1.0 } else { 0.0 });
            }
            lv.push(l);
        }
        levels.push(lv);
    }
    (x, levels)
}

fn random_vec(n: usize, rng: &mut Rng) -> Vec<f32> {
    (0..n)
        .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32)
        .collect()
}

/// Central finite differences of the mean loss against the analytic gradient.
///
/// Parameters are jittered first so that no pre-activation sits exactly at ReLU's kink (with
/// zero biases a row whose hidden units are all dead has a pre-activation of exactly 0, where
/// a finite difference straddles the kink).
fn check_gradient(model: &Mlp, data: TrainSet<'_>) {
    let mut jittered = model.clone();
    let mut rng = Rng::new(77);
    for p in jittered.params_mut() {
        *p += (rng.next_f64() * 0.2 - 0.1) as f32;
    }
    let model = &jittered;
    let analytic = full_gradient(model, data).unwrap();
    let h = 1e-3f32;
    let mut probe = model.clone();
    let mut rng = Rng::new(99);
    let n = model.params().len();
    // Every parameter of a small net, up to a few hundred random ones of a larger one.
    let picks: Vec<usize> = if n <= 400 {
        (0..n).collect()
    } else {
        (0..400).map(|_| rng.below(n)).collect()
    };
    let mut worst = 0.0f64;
    for i in picks {
        let orig = probe.params()[i];
        probe.params_mut()[i] = orig + h;
        let up = mean_loss(&probe, data).unwrap();
        probe.params_mut()[i] = orig - h;
        let down = mean_loss(&probe, data).unwrap();
        probe.params_mut()[i] = orig;
        let numeric = (up - down) / (2.0 * h as f64);
        let a = analytic[i] as f64;
        let err = (numeric - a).abs() / (1e-3 + a.abs().max(numeric.abs()));
        worst = worst.max(err);
        assert!(
            (numeric - a).abs() <= 2e-3 + 2e-2 * a.abs(),
            "{:?} param {i}: numeric {numeric} vs analytic {a}",
            model.shape()
        );
    }
    assert!(worst.is_finite());
}

#[test]
fn gradients_match_finite_differences_for_every_loss_and_depth() {
    let mut rng = Rng::new(5);
    let rows = 23;
    let x = random_vec(rows * 5, &mut rng);
    let actions: Vec<u32> = (0..rows).map(|_| rng.below(3) as u32).collect();
    let y1: Vec<f64> = (0..rows).map(|_| rng.next_f64() * 2.0 - 1.0).collect();
    let y4: Vec<f64> = (0..rows * 4).map(|_| rng.next_f64() * 2.0 - 1.0).collect();
    let w: Vec<f64> = (0..rows).map(|_| 0.5 + rng.next_f64() * 3.0).collect();
    for hidden in [vec![7], vec![6, 4]] {
        // Selected-output MSE (Q-network), with and without row weights.
        let q = Mlp::glorot(MlpShape::new(5, &hidden, 3), 1);
        let sel = Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y1,
        };
        check_gradient(
            &q,
            TrainSet {
                x: &x,
                targets: sel,
                weights: None,
            },
        );
        check_gradient(
            &q,
            TrainSet {
                x: &x,
                targets: sel,
                weights: Some(&w),
            },
        );
        // Block MSE (AM's Δx net): 3 blocks of 4 outputs.
        let dyn_net = Mlp::glorot(MlpShape::new(5, &hidden, 12), 2);
        let blocks = Targets::BlockMse {
            block: 4,
            select: Some(&actions),
            y: &y4,
        };
        check_gradient(
            &dyn_net,
            TrainSet {
                x: &x,
                targets: blocks,
                weights: None,
            },
        );
        // Plain regression on the whole output.
        let reg = Mlp::glorot(MlpShape::new(5, &hidden, 4), 3);
        let plain = Targets::BlockMse {
            block: 4,
            select: None,
            y: &y4,
        };
        check_gradient(
            &reg,
            TrainSet {
                x: &x,
                targets: plain,
                weights: None,
            },
        );
        // Softmax cross-entropy (behaviour classifier).
        let cls = Targets::Classes { labels: &actions };
        check_gradient(
            &q,
            TrainSet {
                x: &x,
                targets: cls,
                weights: Some(&w),
            },
        );
    }
}

#[test]
fn glorot_init_is_seeded_bounded_and_biases_start_at_zero() {
    let shape = MlpShape::new(21, &[1000], 8);
    let a = Mlp::glorot(shape.clone(), 0);
    let b = Mlp::glorot(shape.clone(), 0);
    let c = Mlp::glorot(shape.clone(), 1);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(a.params().len(), 21 * 1000 + 1000 + 1000 * 8 + 8);
    let limit1 = (6.0f64 / 1021.0).sqrt() as f32;
    let w1 = &a.params()[..21_000];
    assert!(w1.iter().all(|w| w.abs() <= limit1));
    // Uniform on [−l, l] has variance l²/3.
    let var = w1.iter().map(|w| (*w as f64).powi(2)).sum::<f64>() / w1.len() as f64;
    assert!(
        (var / (limit1 as f64).powi(2) - 1.0 / 3.0).abs() < 0.02,
        "{var}"
    );
    assert!(a.params()[21_000..22_000].iter().all(|b| *b == 0.0));
    assert!(a.params()[30_000..].iter().all(|b| *b == 0.0));
}

#[test]
fn predict_in_blocks_equals_one_forward_per_row() {
    let model = Mlp::glorot(MlpShape::new(21, &[50, 30], 8), 4);
    let (x, _) = one_hot_rows(2500, 1); // crosses the 1024-row predict blocks
    let all = model.predict(&x);
    assert_eq!(all.len(), 2500 * 8);
    for r in [0, 1023, 1024, 2499] {
        let one = model.predict(&x[r * 21..(r + 1) * 21]);
        for (a, b) in one.iter().zip(&all[r * 8..(r + 1) * 8]) {
            assert!((a - b).abs() < 1e-5, "row {r}: {a} vs {b}");
        }
    }
}

/// A Q-like target: a nonlinear function of the state levels and the action.
fn q_target(levels: &[usize], a: u32) -> f64 {
    let s = levels[1] as f64 - 1.0 + 0.5 * (levels[4] as f64 - 2.0);
    let bump = if (a as usize % 3) == levels[2] {
        0.5
    } else {
        -0.2
    };
    (0.4 * s).tanh() + bump * (a as f64 / 7.0)
}

/// `rows` one-hot rows (seed `x_seed`), uniformly random actions (seed `action_seed`) and the
/// known Q-function's value of each row: the fixture of the Q-network fit tests.
fn known_q_rows(rows: usize, x_seed: u64, action_seed: u64) -> (Vec<f32>, Vec<u32>, Vec<f64>) {
    let (x, levels) = one_hot_rows(rows, x_seed);
    let mut rng = Rng::new(action_seed);
    let actions: Vec<u32> = (0..rows).map(|_| rng.below(8) as u32).collect();
    let y = levels
        .iter()
        .zip(&actions)
        .map(|(l, a)| q_target(l, *a))
        .collect();
    (x, actions, y)
}

#[test]
fn fit_learns_a_known_q_function_and_is_bit_deterministic() {
    let rows = 4000;
    let (x, actions, y) = known_q_rows(rows, 2, 3);
    let mean = y.iter().sum::<f64>() / rows as f64;
    let var = y.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / rows as f64;
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y,
        },
        weights: None,
    };
    let cfg = FitConfig {
        max_epochs: 30,
        ..FitConfig::default()
    };
    let mut a = Mlp::glorot(MlpShape::new(21, &[64], 8), 0);
    let before = mean_loss(&a, data).unwrap();
    let report = fit(&mut a, data, &cfg).unwrap();
    let after = mean_loss(&a, data).unwrap();
    assert!(
        before > 0.5 * var,
        "untrained loss {before} vs variance {var}"
    );
    assert!(after < 0.05 * var, "fitted loss {after} vs variance {var}");
    assert_eq!(report.val_loss.len(), report.epochs);
    // Same seeds, same bits.
    let mut b = Mlp::glorot(MlpShape::new(21, &[64], 8), 0);
    let report_b = fit(&mut b, data, &cfg).unwrap();
    assert_eq!(a.params(), b.params());
    assert_eq!(report, report_b);
    // A different shuffle seed gives a different (but also good) fit.
    let mut c = Mlp::glorot(MlpShape::new(21, &[64], 8), 0);
    fit(
        &mut c,
        data,
        &FitConfig {
            shuffle_seed: 1,
            ..cfg.clone()
        },
    )
    .unwrap();
    assert_ne!(a.params(), c.params());
    assert!(mean_loss(&c, data).unwrap() < 0.05 * var);
}

#[test]
fn classifier_recovers_a_known_behaviour_policy() {
    // Action = a fixed function of the state w.p. 0.9, uniform otherwise: the fitted softmax
    // must put about 0.9 + 0.1/8 on the favoured action.
    let rows = 6000;
    let (x, levels) = one_hot_rows(rows, 4);
    let mut rng = Rng::new(5);
    let favoured = |l: &[usize]| ((l[1] * 3 + l[2]) % 8) as u32;
    let labels: Vec<u32> = levels
        .iter()
        .map(|l| {
            if rng.next_f64() < 0.9 {
                favoured(l)
            } else {
                rng.below(8) as u32
            }
        })
        .collect();
    let data = TrainSet {
        x: &x,
        targets: Targets::Classes { labels: &labels },
        weights: None,
    };
    let mut model = Mlp::glorot(MlpShape::new(21, &[64], 8), 0);
    fit(
        &mut model,
        data,
        &FitConfig {
            max_epochs: 20,
            ..FitConfig::default()
        },
    )
    .unwrap();
    let logits = model.predict(&x);
    let mut p_fav = 0.0;
    for (row, l) in logits.chunks_exact(8).zip(&levels) {
        let max = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let z: f64 = row.iter().map(|v| (*v as f64 - max).exp()).sum();
        p_fav += (row[favoured(l) as usize] as f64 - max).exp() / z;
    }
    p_fav /= rows as f64;
    assert!((p_fav - 0.9125).abs() < 0.03, "mean p(favoured) = {p_fav}");
}

#[test]
fn early_stopping_follows_tf_2_4_rules() {
    let mut es = EarlyStopping::new(3);
    let seq = [1.0, 0.5, 0.5, 0.7, 0.4, 0.6, 0.6, 0.6];
    let got: Vec<Epoch> = seq.iter().map(|v| es.on_epoch_end(*v)).collect();
    use Epoch::*;
    // Equal is not an improvement (min_delta 0, strict); the third non-improvement stops.
    assert_eq!(
        got,
        [Improved, Improved, Worse, Worse, Improved, Worse, Worse, Stop]
    );
    let mut nan = EarlyStopping::new(1);
    assert_eq!(nan.on_epoch_end(f64::NAN), Stop);
}

#[test]
fn best_weights_are_restored_only_when_the_stop_triggers() {
    // Hold-out targets contradict the training targets, so the hold-out loss gets worse as
    // training proceeds and the stop triggers early.
    let rows = 1000;
    let (x, levels) = one_hot_rows(rows, 6);
    let split = 900;
    let y: Vec<f64> = levels
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let t = (l[1] as f64 - 1.0) * 0.8;
            if i < split {
                t
            } else {
                -t
            }
        })
        .collect();
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: None,
            y: &y,
        },
        weights: None,
    };
    let holdout = TrainSet {
        x: &x[split * 21..],
        targets: Targets::BlockMse {
            block: 1,
            select: None,
            y: &y[split..],
        },
        weights: None,
    };
    let shape = MlpShape::new(21, &[16], 1);
    let cfg = FitConfig {
        max_epochs: 100,
        patience: 3,
        ..FitConfig::default()
    };
    let mut m = Mlp::glorot(shape.clone(), 0);
    let r = fit(&mut m, data, &cfg).unwrap();
    assert!(r.stopped_early && r.restored, "{r:?}");
    let best = r.val_loss.iter().cloned().fold(f64::INFINITY, f64::min);
    assert_eq!(r.val_loss[r.best_epoch.unwrap()], best);
    assert!((mean_loss(&m, holdout).unwrap() - best).abs() < 1e-9);
    assert_eq!(r.epochs, r.best_epoch.unwrap() + 1 + 3);

    // Never: same run, last weights kept.
    let mut n = Mlp::glorot(shape.clone(), 0);
    let rn = fit(
        &mut n,
        data,
        &FitConfig {
            restore_best: RestoreBest::Never,
            ..cfg.clone()
        },
    )
    .unwrap();
    assert!(rn.stopped_early && !rn.restored);
    let last = *rn.val_loss.last().unwrap();
    assert!((mean_loss(&n, holdout).unwrap() - last).abs() < 1e-9);

    // TF 2.4 with no stop: all epochs run, last weights kept even if an earlier one was better.
    let mut k = Mlp::glorot(shape, 0);
    let rk = fit(
        &mut k,
        data,
        &FitConfig {
            max_epochs: 4,
            patience: 10,
            ..cfg
        },
    )
    .unwrap();
    assert_eq!(rk.epochs, 4);
    assert!(!rk.stopped_early && !rk.restored);
    let last = *rk.val_loss.last().unwrap();
    assert!((mean_loss(&k, holdout).unwrap() - last).abs() < 1e-9);
}

#[test]
fn bad_shapes_and_labels_are_typed_errors() {
    let mut m = Mlp::glorot(MlpShape::new(3, &[4], 2), 0);
    let x = [0.0f32; 7];
    let y = [0.0f64; 2];
    let err = fit(
        &mut m,
        TrainSet {
            x: &x,
            targets: Targets::BlockMse {
                block: 1,
                select: None,
                y: &y,
            },
            weights: None,
        },
        &FitConfig::default(),
    );
    assert!(matches!(
        err,
        Err(FitError::FeatureShape { len: 7, inputs: 3 })
    ));
    let x = [0.0f32; 6];
    let labels = [0u32, 2];
    let err = fit(
        &mut m,
        TrainSet {
            x: &x,
            targets: Targets::Classes { labels: &labels },
            weights: None,
        },
        &FitConfig::default(),
    );
    assert!(matches!(
        err,
        Err(FitError::IndexOutOfRange {
            row: 1,
            index: 2,
            limit: 2
        })
    ));
    let nan = [0.0, f64::NAN];
    let sel = [0u32, 1];
    let err = fit(
        &mut m,
        TrainSet {
            x: &x,
            targets: Targets::BlockMse {
                block: 1,
                select: Some(&sel),
                y: &nan,
            },
            weights: None,
        },
        &FitConfig::default(),
    );
    assert!(matches!(err, Err(FitError::NonFiniteTarget { row: 1 })));
}

/// ∂(mean loss)/∂params of one batch over every row through the structured step.
fn structured_gradient(model: &Mlp, data: TrainSet<'_>) -> Vec<f32> {
    use super::step::{self, SparseRows, StepPlan, StepScratch};
    let shape = model.shape().clone();
    let rows = data.x.len() / shape.inputs;
    let sparse = SparseRows::if_sparse(data.x, shape.inputs);
    assert!(sparse.is_some(), "one-hot rows are sparse");
    let select = match data.targets {
        Targets::BlockMse {
            block,
            select: Some(s),
            ..
        } => Some((s, block)),
        _ => None,
    };
    let plan = StepPlan::new(&shape, sparse.as_ref(), select);
    let idx: Vec<usize> = (0..rows).collect();
    let mut tape = super::mlp::Tape::new(&shape, rows);
    let mut scratch = StepScratch::default();
    step::forward(model, &plan, &idx, data.x, &mut tape, &mut scratch);
    let (out, delta) = tape.output_and_delta(rows);
    delta.fill(0.0);
    let loss = super::train::RowLoss::new(data, shape.outputs);
    for r in 0..rows {
        let o = &out[r * shape.outputs..(r + 1) * shape.outputs];
        let g = &mut delta[r * shape.outputs..(r + 1) * shape.outputs];
        loss.eval(r, o, Some((g, 1.0 / rows as f64)));
    }
    let mut grad = vec![0.0f32; shape.n_params()];
    step::backward(
        model,
        &plan,
        &idx,
        data.x,
        &mut tape,
        &mut grad,
        &mut scratch,
    );
    grad
}

#[test]
fn structured_step_gradient_equals_the_dense_gradient() {
    let rows = 300;
    let (x, _) = one_hot_rows(rows, 11);
    let mut rng = Rng::new(12);
    let actions: Vec<u32> = (0..rows).map(|_| rng.below(8) as u32).collect();
    let y1: Vec<f64> = (0..rows).map(|_| rng.next_f64()).collect();
    let y3: Vec<f64> = (0..rows * 3).map(|_| rng.next_f64()).collect();
    let w: Vec<f64> = (0..rows).map(|_| 1.0 + rng.below(5) as f64).collect();
    let cases = [
        // Q-network: one selected output of eight, weighted rows; one and two hidden layers.
        (vec![40], 8, 1, Some(&actions[..]), &y1, Some(&w[..])),
        (vec![24, 16], 8, 1, Some(&actions[..]), &y1, None),
        // AM-like: a selected 3-wide block of 24.
        (vec![32], 24, 3, Some(&actions[..]), &y3, None),
        // Sparse input only: plain regression on a 3-wide output.
        (vec![32], 3, 3, None, &y3, None),
    ];
    for (hidden, outputs, block, select, y, weights) in cases {
        let mut model = Mlp::glorot(MlpShape::new(21, &hidden, outputs), 5);
        for p in model.params_mut() {
            *p += (rng.next_f64() * 0.2 - 0.1) as f32;
        }
        let data = TrainSet {
            x: &x,
            targets: Targets::BlockMse { block, select, y },
            weights,
        };
        let dense = full_gradient(&model, data).unwrap();
        let fast = structured_gradient(&model, data);
        let scale = dense.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0);
        for (i, (a, b)) in dense.iter().zip(&fast).enumerate() {
            assert!(
                (a - b).abs() <= 1e-5 * scale,
                "{hidden:?}→{outputs} param {i}: dense {a} vs structured {b}"
            );
        }
    }
}

#[test]
fn structured_fit_tracks_the_dense_fit() {
    let rows = 2000;
    let (x, actions, y) = known_q_rows(rows, 21, 22);
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y,
        },
        weights: None,
    };
    let run = |structured_step: bool| {
        let mut m = Mlp::glorot(MlpShape::new(21, &[64], 8), 0);
        let cfg = FitConfig {
            max_epochs: 5,
            structured_step,
            ..FitConfig::default()
        };
        let report = fit(&mut m, data, &cfg).unwrap();
        (m, report)
    };
    let (dense, dr) = run(false);
    let (fast, fr) = run(true);
    assert_eq!(dr.epochs, fr.epochs);
    for (a, b) in dr.val_loss.iter().zip(&fr.val_loss) {
        assert!((a - b).abs() <= 1e-4 * a.abs(), "hold-out loss {a} vs {b}");
    }
    let worst = dense
        .params()
        .iter()
        .zip(fast.params())
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst < 1e-3, "parameters drifted by {worst}");
    // The structured fit is deterministic on its own.
    let (again, _) = run(true);
    assert_eq!(fast.params(), again.params());
}

#[test]
fn a_cancelled_fit_stops_within_a_minibatch() {
    let rows = 4000;
    let (x, actions, y) = known_q_rows(rows, 2, 5);
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y,
        },
        weights: None,
    };
    // A token set before the fit: nothing is trained.
    let token = CancelToken::new();
    token.cancel();
    let shape = MlpShape::new(21, &[256, 256], 8);
    let mut net = Mlp::glorot(shape.clone(), 0);
    let untouched = net.clone();
    let cfg = FitConfig {
        // Tens of seconds of work: without the check the fit would end Ok, failing the test.
        max_epochs: 2_000,
        validation_split: 0.0,
        cancel: Some(token),
        ..FitConfig::default()
    };
    assert_eq!(fit(&mut net, data, &cfg), Err(FitError::Cancelled));
    assert_eq!(net.params(), untouched.params());

    // Set from another thread mid-fit: the fit returns promptly.
    let token = CancelToken::new();
    let cfg = FitConfig {
        cancel: Some(token.clone()),
        ..cfg
    };
    let setter = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(200));
        token.cancel();
        std::time::Instant::now()
    });
    let result = fit(&mut net, data, &cfg);
    let stopped = std::time::Instant::now();
    let cancelled_at = setter.join().unwrap();
    assert_eq!(result, Err(FitError::Cancelled));
    // One minibatch of 64 rows through 21 → 256 → 256 → 8 takes well under a millisecond;
    // the bound only guards against a missing check on a heavily loaded machine.
    let latency = stopped.saturating_duration_since(cancelled_at);
    assert!(
        latency.as_secs_f64() < 5.0,
        "stopped {latency:?} after the request"
    );
    assert_ne!(
        net.params(),
        untouched.params(),
        "it trained before the request"
    );
}

#[test]
fn batch_kernels_fit_bit_for_bit_like_the_reference_kernels() {
    // Widths off the strip and lane multiples (64, 8), one and two hidden layers, a selected
    // output, an AM-like 3-wide block, weighted rows, plain regression and classes; several
    // epochs with a hold-out, so any changed rounding would compound and show.
    // The other data sets repeat 12 feature rows (like the sepsis states), so the hold-out loss
    // runs once per distinct row: 70 hold-out rows (one block, padded), and 1,054 (a full
    // block and a last one of 30 rows, which gemm computes by its small-block path).
    let rows = 700;
    let (x, _) = one_hot_rows(rows, 31);
    let repeat = |n: usize| -> Vec<f32> {
        (0..n)
            .flat_map(|r| {
                let k = (r * 7 + r / 3) % 12;
                x[k * 21..(k + 1) * 21].to_vec()
            })
            .collect()
    };
    let long_rows = 10_540;
    let (repeated, long) = (repeat(rows), repeat(long_rows));
    let mut rng = Rng::new(32);
    let actions: Vec<u32> = (0..long_rows).map(|_| rng.below(8) as u32).collect();
    let y1: Vec<f64> = (0..long_rows).map(|_| rng.next_f64() * 2.0 - 1.0).collect();
    let y3: Vec<f64> = (0..long_rows * 3).map(|_| rng.next_f64()).collect();
    let w: Vec<f64> = (0..long_rows).map(|_| 1.0 + rng.below(5) as f64).collect();
    let labels: Vec<u32> = (0..long_rows).map(|_| rng.below(8) as u32).collect();
    /// Hidden widths, outputs, targets, row weights.
    type Case<'a> = (Vec<usize>, usize, Targets<'a>, Option<&'a [f64]>);
    // The cases on the first `n` rows of the targets.
    let cases = |n: usize| -> Vec<Case<'_>> {
        let q = Targets::BlockMse {
            block: 1,
            select: Some(&actions[..n]),
            y: &y1[..n],
        };
        vec![
            (vec![137], 8, q, Some(&w[..n])),
            (vec![1000], 8, q, None),
            (vec![75, 19], 8, q, None),
            (
                vec![70],
                24,
                Targets::BlockMse {
                    block: 3,
                    select: Some(&actions[..n]),
                    y: &y3[..n * 3],
                },
                None,
            ),
            (
                vec![33],
                3,
                Targets::BlockMse {
                    block: 3,
                    select: None,
                    y: &y3[..n * 3],
                },
                None,
            ),
            (
                vec![65],
                8,
                Targets::Classes {
                    labels: &labels[..n],
                },
                None,
            ),
        ]
    };
    let sets = [(&x, rows), (&repeated, rows), (&long, long_rows)];
    for (x, n) in sets {
        for (hidden, outputs, targets, weights) in cases(n) {
            let data = TrainSet {
                x,
                targets,
                weights,
            };
            let run = |reference_kernels: bool| {
                let mut m = Mlp::glorot(MlpShape::new(21, &hidden, outputs), 3);
                let cfg = FitConfig {
                    max_epochs: 3,
                    reference_kernels,
                    ..FitConfig::default()
                };
                let report = fit(&mut m, data, &cfg).unwrap();
                (m, report)
            };
            let (fast, fr) = run(false);
            let (reference, rr) = run(true);
            assert_eq!(fr, rr, "{hidden:?}→{outputs}, {n} rows: loss curves differ");
            let bits = |m: &Mlp| m.params().iter().map(|p| p.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&fast),
                bits(&reference),
                "{hidden:?}→{outputs}, {n} rows: weights differ"
            );
        }
    }
}
