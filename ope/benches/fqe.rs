//! One FQE candidate at the paper's size on one core, and the cost of the 96-candidate FQI
//! grid, printed as JSON.
//!
//! - Data: run 0's 10,000 uniform validation episodes (seed 2) in the reference's neural view
//!   (≈147k rows) and its 10,000 training episodes (seed 1).
//! - FQE: 1 × 1000, Adam 1e-3, H = 20, clipping, the common fit settings. The candidate is the
//!   greedy policy of an FQI iteration-2 network (1 × 100).
//! - `merged`: the whole candidate (20 fits after the shared zero fit) on count-weighted
//!   distinct `(x, a)` rows; `merged_warm_start`: the same with each fit starting from the
//!   previous iteration's network. `per_row`: the zero fit and the first iteration on every row,
//!   timed and extrapolated to 20 iterations (set `OPESEL_BENCH_FULL=1` to run all of them).
//! - FQI grid: one epoch of each of the 16 grid points is timed on the training rows, per row
//!   and merged, and the grid (33 fits per grid point: iterations 0..32, the last kept
//!   snapshot) is extrapolated at the FQE fits' measured mean epochs per fit.
//! - Times are thread CPU seconds (robust when other work shares the machine); the FQE parts
//!   also report wall seconds.
//!
//! Run: `cargo bench -p ope --bench fqe` (`OPESEL_BENCH_MERGED_ONLY=1`: the merged FQE
//! candidate alone, about a minute).

use std::time::Instant;

use ope::dataset::Convention;
use ope::neural::{fqe, fqi, greedy_actions, FqeConfig, FqeShared, FqiConfig, Speedups};
use ope::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};

/// CPU time of the calling thread, from the kernel's scheduler statistics: unlike wall time,
/// it does not grow when other processes share the cores.
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns / 1e9)
}

fn block(mdp: &SepsisMdp, seed: u32, conv: Convention) -> ope::dataset::Transitions {
    let ds = sepsis::convert::generate(
        mdp,
        &GenerateOptions {
            behavior: Behavior::Uniform,
            episodes: 10_000,
            seed,
            skip: 0,
            convention: conv,
        },
    )
    .expect("simulate");
    sepsis::convert::nn_transitions(&ds, conv)
}

fn main() {
    let conv = Convention::TangWiens2021;
    let full = std::env::var("OPESEL_BENCH_FULL").is_ok_and(|v| v == "1");
    let grid_only = std::env::var("OPESEL_BENCH_SKIP_FQE").is_ok_and(|v| v == "1");
    // Only the merged FQE candidate: the headline figure, in seconds.
    let merged_only = std::env::var("OPESEL_BENCH_MERGED_ONLY").is_ok_and(|v| v == "1");
    let mdp = SepsisMdp::new();
    let train = block(&mdp, 1, conv);
    let val = block(&mdp, 2, conv);

    // The candidate: FQI iteration 2 of a 1 × 100 network.
    let mut c = FqiConfig::paper(vec![100], 1e-3, conv);
    c.iterations = 2;
    c.snapshots = vec![2];
    let t = Instant::now();
    let cand = fqi(&train, &c).expect("fqi").snapshots.remove(0).1;
    let candidate_fqi_s = t.elapsed().as_secs_f64();
    let next = greedy_actions(&cand.predict(&val.x_next), 8);
    let init = greedy_actions(&cand.predict(&val.x_init), 8);

    let mut report = serde_json::json!({
        "bench": "fqe_candidate_and_fqi_grid",
        "threads": 1,
        "val_rows": val.len(),
        "train_rows": train.len(),
        "candidate_fqi_3_fits_s": candidate_fqi_s,
    });

    if !grid_only {
        // Merged rows, without and with warm starts: a whole candidate each (the zero fit is
        // shared by every candidate of a study, so it is reported apart).
        for (key, warm_start) in [("merged", false), ("merged_warm_start", true)] {
            let mut cfg = FqeConfig::paper(conv);
            cfg.speedups = Speedups {
                distinct_rows: true,
                merge_rows: true,
                warm_start,
            };
            let t = Instant::now();
            let c = thread_cpu_s();
            let shared = FqeShared::new(&val, &cfg).expect("zero fit");
            let zero_s = t.elapsed().as_secs_f64();
            let zero_cpu_s = thread_cpu_s() - c;
            let t = Instant::now();
            let c = thread_cpu_s();
            let r = fqe(&val, &shared, &next, &init, &cfg).expect("fqe");
            let cand_s = t.elapsed().as_secs_f64();
            let cand_cpu_s = thread_cpu_s() - c;
            report[key] = serde_json::json!({
                "merged_rows": val.group_state_actions().len(),
                "candidate_cpu_s": cand_cpu_s,
                "candidate_plus_zero_fit_cpu_s": cand_cpu_s + zero_cpu_s,
                "shared_zero_fit_s": zero_s,
                "candidate_s": cand_s,
                "candidate_plus_zero_fit_s": cand_s + zero_s,
                "epochs_per_fit": r.epochs,
                "score": r.score,
            });
        }

        if merged_only {
            println!("{report}");
            return;
        }
        // Per-row training.
        let mut cfg = FqeConfig::paper(conv);
        cfg.speedups = Speedups::exact();
        if !full {
            cfg.iterations = 1;
        }
        let t = Instant::now();
        let shared = FqeShared::new(&val, &cfg).expect("zero fit");
        let zero_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let c = thread_cpu_s();
        let r = fqe(&val, &shared, &next, &init, &cfg).expect("fqe");
        let fits_s = t.elapsed().as_secs_f64();
        let fits_cpu_s = thread_cpu_s() - c;
        let per_fit = fits_s / r.epochs.len() as f64;
        let epochs: usize = r.epochs.iter().sum::<usize>() + shared.q0_epochs;
        report["per_row"] = serde_json::json!({
            "shared_zero_fit_s": zero_s,
            "zero_fit_epochs": shared.q0_epochs,
            "fits_timed": r.epochs.len(),
            "epochs_per_fit": r.epochs,
            "s_per_epoch": (fits_s + zero_s) / epochs as f64,
            "candidate_s": if full { fits_s } else { per_fit * 20.0 },
            "candidate_cpu_s": fits_cpu_s / r.epochs.len() as f64 * 20.0,
            "candidate_s_is_extrapolated": !full,
            "score": if full { Some(r.score) } else { None },
        });
    }

    // FQI grid: one epoch per grid point, extrapolated to 33 fits of the measured mean epochs.
    let epochs_per_fit = report["per_row"]["epochs_per_fit"]
        .as_array()
        .map(|e| e.iter().filter_map(|v| v.as_f64()).sum::<f64>() / e.len().max(1) as f64)
        .unwrap_or(15.0);
    let merged_epochs_per_fit = report["merged"]["epochs_per_fit"]
        .as_array()
        .map(|e| e.iter().filter_map(|v| v.as_f64()).sum::<f64>() / e.len().max(1) as f64)
        .unwrap_or(epochs_per_fit);
    let mut grid = Vec::new();
    let (mut total, mut total_merged) = (0.0, 0.0);
    for layers in [1usize, 2] {
        for units in [100usize, 200, 500, 1000] {
            for lr in [1e-3, 1e-4] {
                let mut per_epoch = [0.0; 2];
                for (slot, merge_rows) in [false, true].into_iter().enumerate() {
                    let mut c = FqiConfig::paper(vec![units; layers], lr, conv);
                    c.iterations = 0;
                    c.snapshots = vec![0];
                    c.net.fit.max_epochs = 1;
                    c.speedups.merge_rows = merge_rows;
                    let t = thread_cpu_s();
                    fqi(&train, &c).expect("fqi");
                    per_epoch[slot] = thread_cpu_s() - t;
                }
                total += per_epoch[0] * epochs_per_fit * 33.0;
                total_merged += per_epoch[1] * merged_epochs_per_fit * 33.0;
                grid.push(serde_json::json!({
                    "layers": layers, "units": units, "lr": lr,
                    "cpu_s_per_epoch": per_epoch[0],
                    "merged_cpu_s_per_epoch": per_epoch[1],
                }));
            }
        }
    }
    report["fqi_grid"] = serde_json::json!({
        "points": grid,
        "merged_train_rows": train.group_state_actions().len(),
        "epochs_per_fit_assumed": epochs_per_fit,
        "merged_epochs_per_fit_assumed": merged_epochs_per_fit,
        "grid_cpu_s_extrapolated": total,
        "merged_grid_cpu_s_extrapolated": total_merged,
        "merged_speedup": total / total_merged,
        "note": "33 fits per grid point (iterations 0..32) × measured CPU s/epoch × mean epochs per fit of the FQE fits of the same row treatment",
    });
    println!("{report}");
}
