//! `ope`: the mathematics of off-policy evaluation and model selection.
//!
//! This crate knows nothing of HTTP, SQL or async: every function is a pure computation over
//! in-memory data so that the coordinator, the worker and the CLI can share one tested
//! implementation of each estimator.
//!
//! Where to look:
//! - [`dataset`]: episodes, validation, the canonical JSON/CSV formats, transition views;
//! - [`sepsis`]: the sepsis ICU simulator, its exact MDP and ground-truth policy values;
//! - [`nn`]: small MLPs trained on one core (the function approximators of FQI/FQE/WIS/AM);
//! - [`metrics`]: Spearman ρ, regret, regret@n and the selection rules (two-stage, …);
//! - [`tabular`]: the discrete-state OPE pipeline (tabular FQI, WIS, AM, FQE, WDR);
//! - [`neural`]: the function-approximation pipeline (neural FQI, WIS, AM, FQE, WDR-FQE);
//! - [`policy`]: stochastic tabular policy tables, candidate artifacts;
//! - [`onnx`]: ONNX candidate policies (the evaluator with the `onnx` feature);
//! - [`uncertainty`]: the paired episode bootstrap, weight diagnostics, P(best) and rank intervals;
//! - [`undefined`]: estimates that cannot be computed, and why.

pub mod dataset;
pub mod drift;
mod linalg;
pub mod metrics;
pub mod neural;
pub mod nn;
pub mod onnx;
pub mod policy;
pub mod sepsis;
pub mod tabular;
pub mod uncertainty;
pub mod undefined;
