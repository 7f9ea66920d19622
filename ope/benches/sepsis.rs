//! Sepsis simulator throughput: building the exact MDP, exact policy evaluation (one and 96
//! candidate policies) and generating + converting 100,000 episodes, each reported with a
//! ratio to a baseline measured in the same run:
//! - evaluation against one dense partial-pivoting solve over all 1442 states (the obvious
//!   reference implementation);
//! - generation against drawing the same number of MT19937 doubles alone (the least any
//!   bit-exact sampler must do).
//!
//! Run: `cargo bench -p ope --bench sepsis` (prints one JSON object; times are medians of
//! thread CPU seconds, so they hold on a loaded machine).

use std::hint::black_box;
use std::time::Instant;

use ope::dataset::Convention;
use ope::policy::TabularPolicy;
use ope::sepsis::rng::Mt19937;
use ope::sepsis::{
    nn_transitions, simulate, tabular_rows, to_dataset, Behavior, Sampler, SepsisMdp, GAMMA,
    N_ACTIONS, N_STATES,
};

const REPS: usize = 5;
const EPISODES: u64 = 100_000;
const CANDIDATES: usize = 96;

/// CPU seconds this thread has run (`/proc/thread-self/schedstat`), so that figures hold on
/// a shared, loaded machine; `None` where the file is unavailable.
fn thread_cpu() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

/// Median time in seconds of `reps` runs of `f`: thread CPU time where available (the
/// machine may be shared), wall time otherwise.
fn median<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let cpu = thread_cpu();
            let t = Instant::now();
            black_box(f());
            let wall = t.elapsed().as_secs_f64();
            match (cpu, thread_cpu()) {
                (Some(a), Some(b)) => b - a,
                _ => wall,
            }
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[reps / 2]
}

/// Candidate-like greedy policies: π* with a growing fraction of states switched to another
/// action (deterministic), from near-optimal to far from it, like an FQI candidate grid.
fn candidates(pi_star: &[u32]) -> Vec<Vec<u32>> {
    let mut s = 0x1234_5678_9abc_def0u64;
    (0..CANDIDATES)
        .map(|k| {
            let flip = k as f64 / CANDIDATES as f64;
            pi_star
                .iter()
                .map(|&a| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    if ((s >> 11) as f64 / (1u64 << 53) as f64) < flip {
                        ((s >> 3) % N_ACTIONS as u64) as u32
                    } else {
                        a
                    }
                })
                .collect()
        })
        .collect()
}

fn main() {
    let build = median(REPS, || {
        (0..10).map(|_| SepsisMdp::new()).collect::<Vec<_>>()
    }) / 10.0;
    let mdp = SepsisMdp::new();
    let pi_star = mdp.optimal_policy(GAMMA).expect("policy iteration");
    let optimal_policy = median(REPS, || {
        (0..10)
            .map(|_| mdp.optimal_policy(GAMMA).expect("policy iteration"))
            .collect::<Vec<_>>()
    }) / 10.0;
    let policy = TabularPolicy::from_greedy_actions(&pi_star, N_ACTIONS).expect("table");

    let dense = median(3, || mdp.values_dense_reference(&policy, GAMMA));
    // Single evaluations are shorter than the CPU clock's resolution: time 50 and divide.
    let one = median(REPS, || {
        (0..50)
            .map(|_| mdp.evaluate(&policy, GAMMA).expect("evaluation"))
            .sum::<f64>()
    }) / 50.0;
    let uniform = TabularPolicy::uniform(N_STATES, N_ACTIONS).expect("table");
    let one_uniform = median(REPS, || {
        (0..10)
            .map(|_| mdp.evaluate(&uniform, GAMMA).expect("evaluation"))
            .sum::<f64>()
    }) / 10.0;
    let cands = candidates(&pi_star);
    let many = median(3, || {
        cands
            .iter()
            .map(|c| mdp.evaluate_greedy(c).expect("evaluation"))
            .sum::<f64>()
    });
    // Accuracy of the fast path on the hardest candidate, for the record.
    let worst = TabularPolicy::from_greedy_actions(cands.last().expect("candidates"), N_ACTIONS)
        .expect("table");
    let fast_v = mdp.values(&worst, GAMMA).expect("values");
    let dense_v = mdp.values_dense_reference(&worst, GAMMA).expect("values");
    let max_abs_diff = fast_v
        .iter()
        .zip(&dense_v)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);

    let simulate_only = median(3, || {
        simulate(&mdp, &Behavior::Uniform, 1, 0, EPISODES).expect("simulate")
    });
    let raw = simulate(&mdp, &Behavior::Uniform, 1, 0, EPISODES).expect("simulate");
    let generate_convert = median(3, || {
        let raw = simulate(&mdp, &Behavior::Uniform, 1, 0, EPISODES).expect("simulate");
        let ds = to_dataset(&raw, Convention::TangWiens2021);
        let rows = tabular_rows(&ds, Convention::TangWiens2021);
        let nn = nn_transitions(&ds, Convention::TangWiens2021);
        (rows.len(), nn.len())
    });
    let native_convert = median(3, || {
        let ds = to_dataset(&raw, Convention::Native);
        let rows = tabular_rows(&ds, Convention::Native);
        let nn = nn_transitions(&ds, Convention::Native);
        (rows.len(), nn.len())
    });
    // Baseline: drawing the very doubles the sampler consumes, and nothing else.
    let steps: usize = raw.iter().map(|e| e.actions.len()).sum();
    let draws = count_draws(&mdp, EPISODES);
    let rng_only = median(3, || {
        let mut r = Mt19937::new(1);
        let mut acc = 0.0;
        for _ in 0..draws {
            acc += r.next_f64();
        }
        acc
    });

    println!(
        "{}",
        serde_json::json!({
            "bench": "sepsis",
            "clock": if thread_cpu().is_some() { "thread_cpu" } else { "wall" },
            "mdp_build_s": build,
            "optimal_policy_s": optimal_policy,
            "dense_reference_solve_s": dense,
            "evaluate_one_greedy_s": one,
            "evaluate_one_uniform_s": one_uniform,
            "evaluate_96_candidates_s": many,
            "ratio_dense_solve_over_one_eval": dense / one,
            "ratio_96_evals_over_one_dense_solve": many / dense,
            "max_abs_diff_fast_vs_dense": max_abs_diff,
            "episodes": EPISODES,
            "sim_steps": steps,
            "rng_doubles": draws,
            "simulate_s": simulate_only,
            "generate_convert_tang_wiens_s": generate_convert,
            "convert_native_s": native_convert,
            "rng_only_s": rng_only,
            "ratio_simulate_over_rng_only": simulate_only / rng_only,
            "ratio_generate_convert_over_rng_only": generate_convert / rng_only,
        })
    );
}

/// Number of doubles the seed-1 uniform stream consumes for `episodes` episodes.
fn count_draws(mdp: &SepsisMdp, episodes: u64) -> u64 {
    let table = Behavior::Uniform.table(mdp).expect("table");
    let mut sampler = Sampler::new(1, &table).expect("sampler");
    sampler.skip(episodes);
    sampler.doubles_drawn()
}
