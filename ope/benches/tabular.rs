//! Times one `experiment tabular` run (run 9, separate validation, tang-wiens-2021, 100 FQI
//! iterations) and each of its parts, and prints a JSON summary.
//!
//! Parts are timed over the distinct candidate policies (identical FQI iterates share their
//! scores), single-threaded, so that their sum is comparable with the whole run at 1 thread.

use std::collections::HashSet;
use std::time::Instant;

use ope::dataset::Convention;
use ope::sepsis::SepsisMdp;
use ope::tabular::am::ApproximateModel;
use ope::tabular::behavior::{behaviour_policy, softened_policy};
use ope::tabular::fitted::{fqe, fqi, policy_values};
use ope::tabular::importance::{wdr, wis};
use ope::tabular::sepsis_study::{run_data, run_experiment, Validation};
use ope::tabular::{greedy_policy, TabularData, TabularOptions};

fn seconds<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let clock = Instant::now();
    let out = f();
    (out, clock.elapsed().as_secs_f64())
}

fn main() {
    let convention = Convention::TangWiens2021;
    let opts = TabularOptions::sepsis(convention);
    let (mdp, t_mdp) = seconds(SepsisMdp::new);
    let (data, t_data) =
        seconds(|| run_data(&mdp, 9, Validation::Separate, convention).expect("data"));
    let (train, t_rows) = seconds(|| TabularData::new(&data.train, &opts).expect("rows"));
    let val = TabularData::new(&data.validation, &opts).expect("rows");
    let (tables, t_fqi) = seconds(|| fqi(&train, &opts, 100));
    let mut seen = HashSet::new();
    let policies: Vec<Vec<u32>> = tables
        .iter()
        .map(|q| greedy_policy(q, &opts))
        .filter(|p| seen.insert(p.clone()))
        .collect();
    let (pi_b, t_behaviour) = seconds(|| behaviour_policy(&val, &opts).expect("pi_b"));
    let (am, t_am_fit) = seconds(|| ApproximateModel::fit(&val, &opts).expect("am"));
    let (mut t_wis, mut t_am, mut t_wdr, mut t_fqe, mut t_truth) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in &policies {
        let e = softened_policy(p, &opts).expect("pi_e");
        t_wis += seconds(|| wis(&val, &pi_b, &e, &opts).expect("wis")).1;
        let (v_am, t) = seconds(|| am.values(p, opts.gamma).expect("am"));
        t_am += t;
        let q_am = am.model.q_values(&v_am, opts.gamma);
        let (q_fqe, t) = seconds(|| fqe(&val, &opts, p).expect("fqe"));
        t_fqe += t;
        let v_fqe = policy_values(&q_fqe, p, opts.n_actions);
        t_wdr += seconds(|| {
            wdr(&val, &pi_b, &e, &q_am, &v_am, &opts).expect("wdr");
            wdr(&val, &pi_b, &e, &q_fqe, &v_fqe, &opts).expect("wdr")
        })
        .1;
        t_truth += seconds(|| mdp.evaluate_greedy(p).expect("truth")).1;
    }
    let (_, t_total_1) =
        seconds(|| run_experiment(9, Validation::Separate, convention, 100, 1).expect("run"));
    let (_, t_total_2) =
        seconds(|| run_experiment(9, Validation::Separate, convention, 100, 2).expect("run"));
    let summary = serde_json::json!({
        "bench": "tabular_experiment_run9_separate",
        "candidates": tables.len(),
        "distinct_policies": policies.len(),
        "train_rows": data.train.len(),
        "validation_rows": data.validation.len(),
        "seconds": {
            "mdp": t_mdp,
            "generate_rows": t_data,
            "index_rows": t_rows,
            "fqi_100_iterations": t_fqi,
            "behaviour": t_behaviour,
            "am_fit": t_am_fit,
            "wis_all": t_wis,
            "am_solve_all": t_am,
            "wdr_all": t_wdr,
            "fqe_all": t_fqe,
            "ground_truth_all": t_truth,
            "whole_run_1_thread": t_total_1,
            "whole_run_2_threads": t_total_2,
        },
        "ratios": {
            "fqe_share_of_whole_run": t_fqe / t_total_1,
            "two_threads_speedup": t_total_1 / t_total_2,
        },
    });
    println!("{}", serde_json::to_string_pretty(&summary).expect("json"));
}
