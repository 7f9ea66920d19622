//! Time and ranking quality of FQE's speed-ups on one fixed run, like for like: the candidates
//! are trained once (per-row FQI), then FQE runs on the same candidates and the same
//! validation data per row, on merged `(x, a)` rows, and on merged rows with warm starts.
//! For each variant: Spearman ρ and regret@1/@5 against the exact true values, thread CPU
//! seconds per candidate, mean epochs per fit, and agreement with the per-row scores.
//!
//! - Data: run `RUN` (default 0) of the reference protocol, `TRAIN_EPISODES` / `VAL_EPISODES`
//!   (default 2,000 each) uniform episodes, tang-wiens-2021 convention.
//! - Candidates: the quick grid (layers {1, 2} × 100 units × lr {1e-3, 1e-4} × FQI
//!   iterations {1, 2, 4, 8}, K = 16, at most 30 epochs per fit).
//! - FQE: the paper's settings (1 × 1000, Adam 1e-3, H = 20, clipping, up to 100 epochs).
//!
//! Run: `cargo bench -p ope --bench fqe_speedups` (one JSON object; ~20 CPU-minutes, most of
//! it the per-row variant).

use ope::dataset::{Convention, Transitions};
use ope::metrics;
use ope::neural::{
    fqe, fqi, greedy_actions, sepsis_feature_rows, sepsis_true_value, FqeConfig, FqeShared,
    FqiConfig, Speedups,
};
use ope::nn::Mlp;
use ope::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};

/// CPU time of the calling thread, from the kernel's scheduler statistics.
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns / 1e9)
}

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn block(mdp: &SepsisMdp, seed: u32, episodes: u64, run: u64, conv: Convention) -> Transitions {
    let ds = sepsis::convert::generate(
        mdp,
        &GenerateOptions {
            behavior: Behavior::Uniform,
            episodes,
            seed,
            skip: 10_000 * run,
            convention: conv,
        },
    )
    .expect("simulate");
    sepsis::convert::nn_transitions(&ds, conv)
}

fn main() {
    let conv = Convention::TangWiens2021;
    let run = env("RUN", 0);
    let mdp = SepsisMdp::new();
    let train = block(&mdp, 1, env("TRAIN_EPISODES", 2_000), run, conv);
    let val = block(&mdp, 2, env("VAL_EPISODES", 2_000), run, conv);

    let mut candidates: Vec<Mlp> = Vec::new();
    for layers in [1usize, 2] {
        for lr in [1e-3, 1e-4] {
            let mut c = FqiConfig::paper(vec![100; layers], lr, conv);
            c.net.fit.max_epochs = 30;
            c.iterations = 8;
            c.snapshots = vec![1, 2, 4, 8];
            candidates.extend(
                fqi(&train, &c)
                    .expect("fqi")
                    .snapshots
                    .into_iter()
                    .map(|s| s.1),
            );
        }
    }
    let rows = sepsis_feature_rows();
    let truth: Vec<f64> = candidates
        .iter()
        .map(|q| sepsis_true_value(&mdp, q, &rows).expect("truth"))
        .collect();
    let policies: Vec<(Vec<u32>, Vec<u32>)> = candidates
        .iter()
        .map(|q| {
            (
                greedy_actions(&q.predict(&val.x_next), 8),
                greedy_actions(&q.predict(&val.x_init), 8),
            )
        })
        .collect();

    let variants = [
        ("per_row", Speedups::exact()),
        (
            "merged",
            Speedups {
                merge_rows: true,
                ..Speedups::exact()
            },
        ),
        (
            "merged_warm_start",
            Speedups {
                merge_rows: true,
                warm_start: true,
                ..Speedups::exact()
            },
        ),
    ];
    let mut out = Vec::new();
    let mut per_row_scores: Option<Vec<f64>> = None;
    for (name, speedups) in variants {
        let mut cfg = FqeConfig::paper(conv);
        cfg.speedups = speedups;
        let t = thread_cpu_s();
        let shared = FqeShared::new(&val, &cfg).expect("zero fit");
        let zero_fit_cpu_s = thread_cpu_s() - t;
        let t = thread_cpu_s();
        let mut scores = Vec::new();
        let mut epochs = Vec::new();
        for (next, init) in &policies {
            let r = fqe(&val, &shared, next, init, &cfg).expect("fqe");
            scores.push(r.score);
            epochs.extend(r.epochs);
        }
        let cpu_per_candidate = (thread_cpu_s() - t) / policies.len() as f64;
        let vs_per_row = per_row_scores.as_ref().map(|p| {
            serde_json::json!({
                "spearman_with_per_row_scores": metrics::spearman(p, &scores).ok(),
                "max_abs_score_difference": p.iter().zip(&scores).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max),
            })
        });
        out.push(serde_json::json!({
            "variant": name,
            "spearman": metrics::spearman(&truth, &scores).ok(),
            "regret1": metrics::regret_at(&truth, &scores, 1).expect("regret"),
            "regret5": metrics::regret_at(&truth, &scores, 5).expect("regret"),
            "cpu_s_per_candidate": cpu_per_candidate,
            "zero_fit_cpu_s": zero_fit_cpu_s,
            "mean_epochs_per_fit": epochs.iter().sum::<usize>() as f64 / epochs.len() as f64,
            "vs_per_row": vs_per_row,
            "scores": scores,
        }));
        if name == "per_row" {
            per_row_scores = Some(
                out[0]["scores"]
                    .as_array()
                    .expect("scores")
                    .iter()
                    .filter_map(|v| v.as_f64())
                    .collect(),
            );
        }
    }
    let base = out[0]["cpu_s_per_candidate"].as_f64().unwrap_or(f64::NAN);
    for v in &mut out {
        let c = v["cpu_s_per_candidate"].as_f64().unwrap_or(f64::NAN);
        v["speedup_vs_per_row"] = serde_json::json!(base / c);
    }
    println!(
        "{}",
        serde_json::json!({
            "bench": "fqe_speedups_like_for_like",
            "run": run,
            "train_rows": train.len(),
            "val_rows": val.len(),
            "candidates": candidates.len(),
            "true_values": truth,
            "variants": out,
            "threads": 1,
        })
    );
}
