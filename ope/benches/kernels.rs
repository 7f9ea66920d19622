//! Where the training time of the paper-scale fits goes, phase by phase, on one core.
//!
//! - `fqe_epoch`: one per-row FQE fit at the paper's size (1 × 1000, batch 64, the last 10 %
//!   held out) on run 0's 10,000 validation episodes (146,501 rows in the reference's view),
//!   split into shuffle / gather / forward / loss / backward / Adam / hold-out per epoch, plus
//!   the target computation FQE does between fits (the previous network on the distinct
//!   successors, gathered, then `clip(r + γ·Q(x', π(x')))`).
//! - `gemm`: the three 64 × 1000 × 1000 products of a 2 × 1000 network's middle layer
//!   (forward `H·W`, weight gradient `Hᵀ·Δ`, delta `Δ·Wᵀ`) in GFLOP/s against the core's f32
//!   peak (`OPESEL_PEAK_GFLOPS`, default 96: 2 FMA pipes × 8 lanes × 2 × 3 GHz).
//! - `grid`: one epoch of each network shape of the FQI grid ({1, 2} × {100, 200, 500, 1000})
//!   on the first `OPESEL_BENCH_GRID_ROWS` (default 20,000) rows: µs per minibatch by phase,
//!   and GFLOP/s by the 6 × parameters rule (dense-equivalent: the structured step skips zeros).
//!
//! Every fit runs twice, with the current kernels and with `FitConfig::reference_kernels` (the
//! previous row-by-row step, bit-identical results), alternating, and the speed-up is printed.
//!
//! Times are CPU seconds of the single thread (each phase's wall time scaled by the fit's CPU /
//! wall ratio), so other load on the machine inflates them little; print `uptime` beside them. Run: `cargo bench --workspace --bench kernels` (one JSON object;
//! `OPESEL_BENCH_EPOCHS`, default 2, epochs of the FQE fit).

use std::time::Instant;

use ope::dataset::{Convention, Transitions};
use ope::nn::gemm::{matmul, Operand};
use ope::nn::rng::Rng;
use ope::nn::{fit_profiled, FitConfig, FitProfile, Mlp, MlpShape, Targets, TrainSet};
use ope::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};
use serde_json::{json, Value};

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// CPU time of the calling thread, from the kernel's scheduler statistics.
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns / 1e9)
}

fn block(seed: u32, episodes: u64) -> Transitions {
    let conv = Convention::TangWiens2021;
    let ds = sepsis::convert::generate(
        &SepsisMdp::new(),
        &GenerateOptions {
            behavior: Behavior::Uniform,
            episodes,
            seed,
            skip: 0,
            convention: conv,
        },
    )
    .expect("simulate");
    sepsis::convert::nn_transitions(&ds, conv)
}

fn add(total: &mut FitProfile, p: &FitProfile) {
    total.setup += p.setup;
    total.shuffle += p.shuffle;
    total.gather += p.gather;
    total.forward += p.forward;
    total.loss += p.loss;
    total.backward += p.backward;
    total.adam += p.adam;
    total.holdout += p.holdout;
    total.batches += p.batches;
}

fn train_s(p: &FitProfile) -> f64 {
    p.shuffle + p.gather + p.forward + p.loss + p.backward + p.adam + p.holdout
}

/// A profile as JSON, each phase in `unit` seconds per `per` (epochs or batches).
fn phases(p: &FitProfile, per: f64, unit: f64) -> Value {
    let total = train_s(p);
    let f = |s: f64| (s / per * unit * 1e3).round() / 1e3;
    json!({
        "setup": f(p.setup),
        "shuffle": f(p.shuffle),
        "gather": f(p.gather),
        "forward": f(p.forward),
        "loss": f(p.loss),
        "backward": f(p.backward),
        "adam": f(p.adam),
        "holdout": f(p.holdout),
        "total_without_setup": f(total),
    })
}

/// One Q-network fit (selected-output MSE on the taken actions) of `epochs` epochs.
fn q_fit(
    tr: &Transitions,
    rows: usize,
    hidden: &[usize],
    epochs: usize,
    split: f64,
    reference_kernels: bool,
) -> FitProfile {
    let d = tr.feature_dim;
    let y: Vec<f64> = tr.rewards[..rows]
        .iter()
        .map(|r| r.clamp(-1.0, 1.0))
        .collect();
    let mut model = Mlp::glorot(MlpShape::new(d, hidden, 8), 0);
    let cfg = FitConfig {
        max_epochs: epochs,
        validation_split: split,
        patience: epochs + 1,
        reference_kernels,
        ..FitConfig::default()
    };
    let data = TrainSet {
        x: &tr.x[..rows * d],
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&tr.actions[..rows]),
            y: &y,
        },
        weights: None,
    };
    let (cpu, wall) = (thread_cpu_s(), Instant::now());
    let mut p = fit_profiled(&mut model, data, &cfg).expect("fit").1;
    // Wall phases scaled to the thread's CPU time: preemption by other processes lands on
    // the phases in proportion to their length.
    let k = (thread_cpu_s() - cpu) / wall.elapsed().as_secs_f64();
    if k.is_finite() && k > 0.0 {
        for s in [
            &mut p.setup,
            &mut p.shuffle,
            &mut p.gather,
            &mut p.forward,
            &mut p.loss,
            &mut p.backward,
            &mut p.adam,
            &mut p.holdout,
        ] {
            *s *= k;
        }
    }
    p
}

fn gemm_bench(peak: f64) -> Value {
    let (b, n) = (64usize, 1000usize);
    let mut rng = Rng::new(3);
    let mut r = |len: usize| -> Vec<f32> {
        (0..len)
            .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32)
            .collect()
    };
    let (h, w, delta) = (r(b * n), r(n * n), r(b * n));
    let mut out = vec![0.0f32; b * n];
    let mut dw = vec![0.0f32; n * n];
    let reps = 200;
    let flop = 2.0 * (b * n * n) as f64 * reps as f64;
    let time = |f: &mut dyn FnMut()| {
        f();
        let t = thread_cpu_s();
        for _ in 0..reps {
            f();
        }
        let g = flop / (thread_cpu_s() - t) / 1e9;
        json!({"gflops": (g * 10.0).round() / 10.0, "of_peak": (g / peak * 1e3).round() / 1e3})
    };
    let fwd = time(&mut || {
        matmul(
            &mut out,
            b,
            n,
            n,
            Operand::plain(&h),
            Operand::plain(&w),
            false,
        );
    });
    let grad = time(&mut || {
        matmul(
            &mut dw,
            n,
            n,
            b,
            Operand::t(&h),
            Operand::plain(&delta),
            false,
        );
    });
    let back = time(&mut || {
        matmul(
            &mut out,
            b,
            n,
            n,
            Operand::plain(&delta),
            Operand::t(&w),
            false,
        );
    });
    json!({
        "shape": "64x1000 · 1000x1000",
        "peak_gflops": peak,
        "forward_h_w": fwd,
        "weight_grad_ht_delta": grad,
        "delta_delta_wt": back,
    })
}

fn main() {
    let epochs = env("OPESEL_BENCH_EPOCHS", 2.0) as usize;
    let peak = env("OPESEL_PEAK_GFLOPS", 96.0);
    let grid_rows = env("OPESEL_BENCH_GRID_ROWS", 20_000.0) as usize;
    let val = block(2, 10_000);
    let rows = val.len();

    // FQE's per-row fit at the paper's size, with the reference (previous) step and the
    // current one, alternating so both see the same machine conditions.
    let mut before = FitProfile::default();
    let mut p = FitProfile::default();
    for _ in 0..epochs {
        add(&mut before, &q_fit(&val, rows, &[1000], 1, 0.1, true));
        add(&mut p, &q_fit(&val, rows, &[1000], 1, 0.1, false));
    }
    let batches_per_epoch = p.batches as f64 / epochs as f64;
    // The targets of the next iteration from a fitted network.
    let q = Mlp::glorot(MlpShape::new(val.feature_dim, &[1000], 8), 0);
    let t = Instant::now();
    let distinct = val.distinct_successors();
    let distinct_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let u = q.predict(&distinct.x);
    let mut next = Vec::with_capacity(rows * 8);
    for &i in &distinct.row_index {
        next.extend_from_slice(&u[i as usize * 8..(i as usize + 1) * 8]);
    }
    let y: Vec<f64> = (0..rows)
        .map(|i| (val.rewards[i] + 0.99 * next[i * 8] as f64).clamp(-1.0, 1.0))
        .collect();
    let targets_s = t.elapsed().as_secs_f64();
    assert_eq!(y.len(), rows);

    let gemm = gemm_bench(peak);

    let mut grid = Vec::new();
    let grid_rows = grid_rows.min(rows);
    for layers in [1usize, 2] {
        for units in [100usize, 200, 500, 1000] {
            let hidden = vec![units; layers];
            let before = q_fit(&val, grid_rows, &hidden, 1, 0.0, true);
            let p = q_fit(&val, grid_rows, &hidden, 1, 0.0, false);
            let shape = MlpShape::new(val.feature_dim, &hidden, 8);
            let gflops = shape.train_flops_per_row() * grid_rows as f64 / train_s(&p) / 1e9;
            grid.push(json!({
                "hidden": hidden,
                "us_per_batch": phases(&p, p.batches as f64, 1e6),
                "reference_us_per_batch": phases(&before, before.batches as f64, 1e6),
                "speedup": (train_s(&before) / train_s(&p) * 1e3).round() / 1e3,
                "gflops_6x_params": (gflops * 10.0).round() / 10.0,
            }));
        }
    }

    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "bench": "kernels",
            "fqe_epoch": {
                "rows": rows,
                "shape": "21-1000-8",
                "epochs": epochs,
                "batches_per_epoch": batches_per_epoch,
                "s_per_epoch": phases(&p, epochs as f64, 1.0),
                "reference_s_per_epoch": phases(&before, epochs as f64, 1.0),
                "speedup": (train_s(&before) / train_s(&p) * 1e3).round() / 1e3,
                "us_per_batch": phases(&p, p.batches as f64, 1e6),
                "distinct_successors_s": distinct_s,
                "targets_s_per_iteration": targets_s,
            },
            "gemm": gemm,
            "grid": { "rows": grid_rows, "shapes": grid },
        }))
        .expect("json")
    );
}
