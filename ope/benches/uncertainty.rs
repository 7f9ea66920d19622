//! The cost of WIS's paired bootstrap: 200 replicates over 96 candidates and 10,000
//! validation episodes, on one core, against the same WIS run without it. Prints a JSON
//! summary; the budget for the bootstrap is one second.
//!
//! Candidates are 96 seeded random greedy policies on the sepsis states (their WIS weights
//! have the same shape as any greedy candidate's); the data are 10,000 episodes of the
//! uniform behaviour policy.

use std::time::Instant;

use ope::dataset::Convention;
use ope::nn::rng::Rng;
use ope::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};
use ope::tabular::behavior::{behaviour_policy, softened_policy};
use ope::tabular::importance::{candidate_behaviour_probs, wis, wis_terms};
use ope::tabular::{TabularData, TabularOptions};
use ope::uncertainty::{summarize, support, weight_diagnostics, wis_replicates, Resamples};

const CANDIDATES: usize = 96;
const EPISODES: u64 = 10_000;
const REPLICATES: usize = 200;

fn seconds<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let clock = Instant::now();
    let out = f();
    (out, clock.elapsed().as_secs_f64())
}

fn main() {
    let convention = Convention::Native;
    let opts = TabularOptions::sepsis(convention);
    let mdp = SepsisMdp::new();
    let data = sepsis::generate(
        &mdp,
        &GenerateOptions {
            behavior: Behavior::Uniform,
            episodes: EPISODES,
            seed: 2,
            skip: 0,
            convention,
        },
    )
    .expect("data");
    let val = TabularData::new(&sepsis::tabular_rows(&data, convention), &opts).expect("rows");
    let pi_b = behaviour_policy(&val, &opts).expect("pi_b");
    let mut rng = Rng::new(7);
    let policies: Vec<Vec<u32>> = (0..CANDIDATES)
        .map(|_| {
            let mut p: Vec<u32> = (0..opts.n_states)
                .map(|_| rng.below(opts.n_actions) as u32)
                .collect();
            // Candidates take action 0 in the absorbing states, as greedy ones do.
            for &s in &opts.absorbing {
                p[s as usize] = 0;
            }
            p
        })
        .collect();
    let pi_e: Vec<_> = policies
        .iter()
        .map(|p| softened_policy(p, &opts).expect("pi_e"))
        .collect();

    // Without the bootstrap: the point estimates only, as before uncertainty existed.
    let (points, t_plain) = seconds(|| {
        pi_e.iter()
            .map(|e| wis(&val, &pi_b, e, &opts).map_or(opts.g_min, |w| w.value))
            .collect::<Vec<f64>>()
    });
    // With it: the same point estimates plus each candidate's terms, replicates, interval and
    // diagnostics, the resamples drawn once as a job draws them.
    let (with, t_boot) = seconds(|| {
        let res = Resamples::new(val.n_episodes(), REPLICATES, 0);
        pi_e.iter()
            .zip(&policies)
            .map(|(e, p)| {
                let point = wis(&val, &pi_b, e, &opts).map_or(opts.g_min, |w| w.value);
                let (w, g) = wis_terms(&val, &pi_b, e, &opts).expect("terms");
                let reps = wis_replicates(&w, &g, &res, opts.g_min);
                let i = summarize(&reps, 0.9).expect("interval");
                let d = weight_diagnostics(&w);
                let s = support(candidate_behaviour_probs(&val, &pi_b, p), 0.01);
                (point, i.lower, d.ess, s)
            })
            .collect::<Vec<_>>()
    });
    assert!(with.iter().zip(&points).all(|(a, b)| a.0 == *b));
    let extra = t_boot - t_plain;
    let summary = serde_json::json!({
        "bench": "wis_bootstrap",
        "candidates": CANDIDATES,
        "validation_episodes": val.n_episodes(),
        "replicates": REPLICATES,
        "threads": 1,
        "seconds": {
            "wis_without_bootstrap": t_plain,
            "wis_with_bootstrap": t_boot,
            "bootstrap_extra": extra,
        },
        "bootstrap_extra_under_1s": extra < 1.0,
    });
    println!("{}", serde_json::to_string_pretty(&summary).expect("json"));
}
