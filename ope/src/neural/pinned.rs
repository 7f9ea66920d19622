//! Bit-for-bit pins of whole fits: the paper's experiment is produced over several sittings,
//! possibly by different builds, and its runs are one experiment only if every build computes
//! the same floating-point operations in the same order. These tests hash the trained weights
//! and the estimates of small but complete fits (per row and merged, 1 and 2 hidden layers, a
//! 2 × 600 network whose products need several cache blocks, every estimator of the main
//! experiment) and compare them with the digests recorded before the training kernels were
//! last optimised. A kernel change that alters a single rounding fails here.
//!
//! The digests are those of an x86-64 CPU with AVX2 and FMA but without AVX-512 (the worker
//! machines): the `gemm` crate picks its microkernels and cache blocking from the CPU, so on
//! another CPU the digests may differ without any change in the code; there the tests only
//! check that two identical fits agree.

use super::experiment::{run_main, MainConfig, ScaleSizes};
use super::*;
use crate::dataset::{Convention, Transitions};
use crate::nn::{FitConfig, Mlp};
use crate::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};

/// FNV-1a over 64-bit words.
fn fnv(hash: u64, words: impl IntoIterator<Item = u64>) -> u64 {
    words.into_iter().fold(hash, |h, w| {
        w.to_le_bytes()
            .iter()
            .fold(h, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3))
    })
}

const FNV0: u64 = 0xcbf2_9ce4_8422_2325;

fn weights_hash(h: u64, m: &Mlp) -> u64 {
    fnv(h, m.params().iter().map(|p| u64::from(p.to_bits())))
}

/// True on the CPUs the digests were recorded on.
fn reference_cpu() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && !std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Asserts `got` equals the pinned digest on the reference CPU; elsewhere that a second
/// computation agrees.
fn check(what: &str, got: u64, pinned: u64, again: impl FnOnce() -> u64) {
    if reference_cpu() {
        assert_eq!(
            got, pinned,
            "{what}: digest {got:#018x} differs from the pinned {pinned:#018x}: a kernel \
             changed the arithmetic"
        );
    } else {
        assert_eq!(got, again(), "{what}: two identical fits differ");
    }
}

fn block(seed: u32, episodes: u64) -> Transitions {
    let conv = Convention::TangWiens2021;
    let mdp = SepsisMdp::new();
    let ds = sepsis::convert::generate(
        &mdp,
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

fn net(hidden: Vec<usize>, lr: f64, max_epochs: usize) -> NetSettings {
    NetSettings {
        hidden,
        fit: FitConfig {
            learning_rate: lr,
            max_epochs,
            patience: 2,
            ..FitConfig::default()
        },
        init_seed: 0,
    }
}

/// FQI snapshots and FQE of their greedy policy, per row or merged, as one digest.
fn fqi_fqe_digest(
    train: &Transitions,
    val: &Transitions,
    hidden: Vec<usize>,
    speedups: Speedups,
) -> u64 {
    let conv = Convention::TangWiens2021;
    let mut c = FqiConfig::paper(hidden, 1e-3, conv);
    c.net.fit.max_epochs = 3;
    c.net.fit.patience = 2;
    c.iterations = 2;
    c.snapshots = vec![1, 2];
    c.speedups = speedups;
    let run = fqi(train, &c).expect("fqi");
    let mut h = fnv(FNV0, run.epochs.iter().map(|e| *e as u64));
    for (_, q) in &run.snapshots {
        h = weights_hash(h, q);
    }
    let q = &run.snapshots[1].1;
    let next = greedy_actions(&q.predict(&val.x_next), 8);
    let init = greedy_actions(&q.predict(&val.x_init), 8);
    let mut f = FqeConfig::paper(conv);
    f.net = net(vec![130], 1e-3, 3);
    f.iterations = 2;
    f.speedups = speedups;
    let shared = FqeShared::new(val, &f).expect("zero fit");
    h = weights_hash(h, shared.zero_fit());
    let r = fqe(val, &shared, &next, &init, &f).expect("fqe");
    h = weights_hash(h, &r.q);
    fnv(h, [r.score.to_bits()])
}

#[test]
fn per_row_fits_and_fqe_equal_the_pinned_digest() {
    let (train, val) = (block(1, 300), block(2, 300));
    let d = || fqi_fqe_digest(&train, &val, vec![72], Speedups::exact());
    check("1 × 72 per row", d(), 0xb746c66bd3addb58, d);
    let d = || fqi_fqe_digest(&train, &val, vec![72, 72], Speedups::exact());
    check("2 × 72 per row", d(), 0xe102c1f0f479bb74, d);
}

#[test]
fn merged_and_warm_started_fits_equal_the_pinned_digest() {
    let (train, val) = (block(1, 300), block(2, 300));
    let s = Speedups {
        distinct_rows: true,
        merge_rows: true,
        warm_start: true,
    };
    let d = || fqi_fqe_digest(&train, &val, vec![72], s);
    check("1 × 72 merged, warm", d(), 0x4f09218aa1d53f8a, d);
    let d = || fqi_fqe_digest(&train, &val, vec![72, 72], s);
    check("2 × 72 merged, warm", d(), 0x5b5951809d127bf3, d);
}

#[test]
fn a_wide_two_layer_fit_equals_the_pinned_digest() {
    // 600 × 600: the dense middle layer's products span several of gemm's cache blocks.
    let train = block(1, 120);
    let d = || {
        let mut c = FqiConfig::paper(vec![600, 600], 1e-3, Convention::TangWiens2021);
        c.net.fit.max_epochs = 2;
        c.iterations = 1;
        c.snapshots = vec![1];
        let run = fqi(&train, &c).expect("fqi");
        weights_hash(FNV0, &run.snapshots[0].1)
    };
    check("2 × 600 per row", d(), 0xe47ce7e7ce50f6c9, d);
}

#[test]
fn auxiliary_models_and_a_dense_step_fit_equal_the_pinned_digest() {
    let val = block(2, 300);
    let conv = Convention::TangWiens2021;
    let d = || {
        let aux = net(vec![130], 1e-3, 3);
        let b = fit_behaviour(&val, 8, &aux).expect("behaviour");
        let am = fit_am(&val, 8, conv, &aux).expect("am");
        let mut h = weights_hash(FNV0, &b.net);
        h = weights_hash(h, &am.dynamics);
        h = weights_hash(h, &am.reward);
        // The dense step (no structure exploited) on the same Q-network fit.
        let mut dense = net(vec![72, 40], 1e-3, 3);
        dense.fit.structured_step = false;
        let (q, _) = super::fqi::fit_q_net(&val, &vec![0.5; val.len()], 8, &dense, 7, None, None)
            .expect("dense fit");
        weights_hash(h, &q)
    };
    check("behaviour, AM, dense step", d(), 0x4c67502073a98c55, d);
}

#[test]
fn a_small_main_experiment_equals_the_pinned_digest() {
    let sizes = ScaleSizes {
        name: "pinned",
        train_episodes: 200,
        val_episodes: 200,
        layers: vec![1, 2],
        units: vec![40],
        learning_rates: vec![1e-3],
        snapshots: vec![1, 2],
        aux_units: 72,
        fqe_iterations: 2,
        am_horizon: 3,
        max_epochs: 3,
    };
    let digest = |speedups: Speedups| {
        let cfg = MainConfig {
            sizes: sizes.clone(),
            convention: Convention::TangWiens2021,
            speedups,
            threads: 2,
            eps: 0.01,
        };
        let r = run_main(0, &cfg).expect("run");
        let h = fnv(FNV0, r.true_values.iter().map(|v| v.to_bits()));
        fnv(h, r.scores.iter().flatten().map(|v| v.to_bits()))
    };
    let exact = Speedups::exact();
    check("main, per row", digest(exact), 0x63a9b556b5bad3b4, || {
        digest(exact)
    });
    let merged = Speedups {
        merge_rows: true,
        ..exact
    };
    check("main, merged", digest(merged), 0x56d9391f3f93e78c, || {
        digest(merged)
    });
}
