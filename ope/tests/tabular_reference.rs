//! The reference study's printed tables for the tabular early-stopping experiment (run 9, 101
//! candidates, tang-wiens-2021): every cell to 6 decimals. The separate-validation table is the
//! spec's §5.1; the other two are the reference notebook's printed outputs for the same run
//! (validation on the training data, and on training and validation pooled).

use ope::dataset::Convention;
use ope::tabular::experiment::{MethodMetrics, TabularReport};
use ope::tabular::sepsis_study::{run_data, run_experiment, Validation};

/// Rows of a printed table: MSE, Spearman, Performance, Regret, one column per method in the
/// order FQI, WIS, AM, WDR-AM, FQE, WDR-FQE.
type Table = [[f64; 6]; 4];

fn check(report: &TabularReport, expected: &Table) {
    let methods = report.methods.as_array();
    let cell = |m: &MethodMetrics, r: usize| match r {
        0 => m.mse,
        1 => m.spearman,
        2 => m.performance,
        _ => m.regret,
    };
    let mut wrong = Vec::new();
    for (r, name) in ["MSE", "Spearman", "Performance", "Regret"]
        .iter()
        .enumerate()
    {
        for (c, m) in methods.iter().enumerate() {
            let got = cell(m, r).expect("defined");
            // The table prints 6 decimals: agree after rounding.
            if (got * 1e6).round() != (expected[r][c] * 1e6).round() {
                wrong.push(format!(
                    "{name}/{}: {got:.6} vs {:.6}",
                    ["FQI", "WIS", "AM", "WDR-AM", "FQE", "WDR-FQE"][c],
                    expected[r][c]
                ));
            }
        }
    }
    assert!(wrong.is_empty(), "cells differ: {wrong:#?}");
}

#[test]
fn run9_row_counts_match_the_reference() {
    let mdp = ope::sepsis::SepsisMdp::new();
    let data = run_data(&mdp, 9, Validation::Train, Convention::TangWiens2021).unwrap();
    assert_eq!(data.train.len(), 86_859);
    let first = &data.train[0];
    assert_eq!(
        (first.state, first.action, first.next_state),
        (155, Some(3), Some(155))
    );
}

#[test]
fn run9_separate_validation_matches_the_spec_table() {
    let (report, _) =
        run_experiment(9, Validation::Separate, Convention::TangWiens2021, 100, 2).unwrap();
    assert_eq!(report.candidates.len(), 101);
    check(
        &report,
        &[
            [0.073124, 0.028640, 0.024457, 0.010033, 0.033752, 0.014044],
            [0.393291, -0.340165, 0.661318, 0.653887, 0.603490, 0.590845],
            [0.401115, 0.205780, 0.435968, 0.434260, 0.434260, 0.434260],
            [0.034916, 0.230251, 0.000063, 0.001771, 0.001771, 0.001771],
        ],
    );
}

#[test]
fn run9_validation_on_the_training_data_matches_the_reference_notebook() {
    let (report, _) =
        run_experiment(9, Validation::Train, Convention::TangWiens2021, 100, 2).unwrap();
    check(
        &report,
        &[
            [0.073124, 0.092255, 0.092867, 0.104624, 0.075700, 0.093778],
            [0.393291, 0.256160, 0.390974, 0.243262, 0.467479, 0.400855],
            [0.401115, 0.413909, 0.401115, 0.407988, 0.413909, 0.388739],
            [0.034916, 0.022122, 0.034916, 0.028043, 0.022122, 0.047292],
        ],
    );
}

#[test]
fn run9_train_plus_validation_matches_the_reference_notebook() {
    let (report, _) =
        run_experiment(9, Validation::TrainVal, Convention::TangWiens2021, 100, 2).unwrap();
    check(
        &report,
        &[
            [0.036197, 0.114663, 0.022696, 0.036689, 0.013321, 0.027065],
            [
                -0.751723, -0.750398, -0.752838, 0.384553, -0.149323, 0.769405,
            ],
            [0.473851, 0.473851, 0.473851, 0.541160, 0.490829, 0.541160],
            [0.070518, 0.070518, 0.070518, 0.003209, 0.053540, 0.003209],
        ],
    );
}
