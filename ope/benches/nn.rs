//! MLP training throughput on one core: seconds per epoch of 50,000 rows at batch 64 through
//! 21 → 1000 → 8 (selected-output MSE, the FQE/FQI shape), against a plain GEMM
//! microbenchmark of exactly the products one such epoch performs, measured in the same run;
//! and the structured step (sparse inputs, the selected output only) against the dense one.
//!
//! Run: `cargo bench -p ope --bench nn` (prints one JSON object).

use std::time::Instant;

use ope::nn::gemm::{matmul, Operand};
use ope::nn::rng::Rng;
use ope::nn::{fit, FitConfig, Mlp, MlpShape, Targets, TrainSet};

const ROWS: usize = 50_000;
const BATCH: usize = 64;
const INPUTS: usize = 21;
const HIDDEN: usize = 1000;
const OUTPUTS: usize = 8;
const BLOCKS: [usize; 8] = [2, 3, 3, 2, 5, 2, 2, 2];
const REPS: usize = 3;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The five products of one training step (forward 2, backward 3), repeated for one epoch.
fn gemm_epoch(bufs: &mut GemmBufs) {
    let steps = ROWS.div_ceil(BATCH);
    for _ in 0..steps {
        let b = BATCH;
        matmul(
            &mut bufs.h,
            b,
            HIDDEN,
            INPUTS,
            Operand::plain(&bufs.x),
            Operand::plain(&bufs.w1),
            false,
        );
        matmul(
            &mut bufs.o,
            b,
            OUTPUTS,
            HIDDEN,
            Operand::plain(&bufs.h),
            Operand::plain(&bufs.w2),
            false,
        );
        matmul(
            &mut bufs.gw2,
            HIDDEN,
            OUTPUTS,
            b,
            Operand::t(&bufs.h),
            Operand::plain(&bufs.o),
            false,
        );
        matmul(
            &mut bufs.dh,
            b,
            HIDDEN,
            OUTPUTS,
            Operand::plain(&bufs.o),
            Operand::t(&bufs.w2),
            false,
        );
        matmul(
            &mut bufs.gw1,
            INPUTS,
            HIDDEN,
            b,
            Operand::t(&bufs.x),
            Operand::plain(&bufs.dh),
            false,
        );
    }
}

struct GemmBufs {
    x: Vec<f32>,
    w1: Vec<f32>,
    w2: Vec<f32>,
    h: Vec<f32>,
    o: Vec<f32>,
    dh: Vec<f32>,
    gw1: Vec<f32>,
    gw2: Vec<f32>,
}

fn main() {
    let mut rng = Rng::new(1);
    let mut x = Vec::with_capacity(ROWS * INPUTS);
    for _ in 0..ROWS {
        for &b in &BLOCKS {
            let l = rng.below(b);
            x.extend((0..b).map(|j| if j == l { 1.0f32 } else { 0.0 }));
        }
    }
    let actions: Vec<u32> = (0..ROWS).map(|_| rng.below(OUTPUTS) as u32).collect();
    let y: Vec<f64> = (0..ROWS)
        .map(|i| {
            if i % 12 == 0 {
                if rng.next_f64() < 0.5 {
                    -1.0
                } else {
                    1.0
                }
            } else {
                0.0
            }
        })
        .collect();
    let shape = MlpShape::new(INPUTS, &[HIDDEN], OUTPUTS);
    let data = TrainSet {
        x: &x,
        targets: Targets::BlockMse {
            block: 1,
            select: Some(&actions),
            y: &y,
        },
        weights: None,
    };
    // Epochs without a hold-out so every row is trained on; each rep is a fresh model.
    let cfg = FitConfig {
        max_epochs: 1,
        validation_split: 0.0,
        ..FitConfig::default()
    };
    // Dense and structured epochs alternate, so both see the same machine conditions.
    let mut epoch_s = Vec::new();
    let mut structured_s = Vec::new();
    let mut model = Mlp::glorot(shape.clone(), 0);
    for rep in 0..REPS + 1 {
        for structured_step in [false, true] {
            let mut m = Mlp::glorot(shape.clone(), 0);
            let t = Instant::now();
            fit(
                &mut m,
                data,
                &FitConfig {
                    shuffle_seed: rep as u64,
                    structured_step,
                    ..cfg.clone()
                },
            )
            .expect("fit");
            if rep > 0 {
                // rep 0 is warm-up
                let s = t.elapsed().as_secs_f64();
                if structured_step {
                    structured_s.push(s);
                } else {
                    epoch_s.push(s);
                }
            }
            model = m;
        }
    }
    // Prediction throughput over the same rows (FQE's per-iteration forward pass).
    let t = Instant::now();
    let q = model.predict(&x);
    let predict_s = t.elapsed().as_secs_f64();
    assert_eq!(q.len(), ROWS * OUTPUTS);

    let mut bufs = GemmBufs {
        x: x[..BATCH * INPUTS].to_vec(),
        w1: model.params()[..INPUTS * HIDDEN].to_vec(),
        w2: vec![0.01; HIDDEN * OUTPUTS],
        h: vec![0.0; BATCH * HIDDEN],
        o: vec![0.0; BATCH * OUTPUTS],
        dh: vec![0.0; BATCH * HIDDEN],
        gw1: vec![0.0; INPUTS * HIDDEN],
        gw2: vec![0.0; HIDDEN * OUTPUTS],
    };
    let mut gemm_s = Vec::new();
    for rep in 0..REPS + 1 {
        let t = Instant::now();
        gemm_epoch(&mut bufs);
        if rep > 0 {
            gemm_s.push(t.elapsed().as_secs_f64());
        }
    }
    let flop = shape.train_flops_per_row() * ROWS as f64;
    // The GEMM-only epoch does 2·m·n·k per product: the weight products of the 6×params rule.
    let gemm_flop = ROWS.div_ceil(BATCH) as f64
        * 2.0
        * BATCH as f64
        * (3.0 * (INPUTS * HIDDEN) as f64 + 3.0 * (HIDDEN * OUTPUTS) as f64
            - (INPUTS * HIDDEN) as f64);
    let epoch = median(epoch_s.clone());
    let gemm = median(gemm_s.clone());
    let structured = median(structured_s.clone());
    println!(
        "{}",
        serde_json::json!({
            "bench": "nn_epoch",
            "shape": "21-1000-8",
            "rows": ROWS,
            "batch": BATCH,
            "epoch_s_median": epoch,
            "epoch_s_all": epoch_s,
            "gflops_6x_params_rule": flop / epoch / 1e9,
            "gemm_only_epoch_s_median": gemm,
            "gemm_only_gflops": gemm_flop / gemm / 1e9,
            "epoch_vs_gemm_only_time_ratio": epoch / gemm,
            "structured_epoch_s_median": structured,
            "structured_epoch_s_all": structured_s,
            "structured_vs_dense_speedup": epoch / structured,
            "structured_vs_gemm_only_time_ratio": structured / gemm,
            "predict_rows_per_s": ROWS as f64 / predict_s,
            "threads": 1,
        })
    );
}
