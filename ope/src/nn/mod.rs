//! Small fully connected networks trained on one CPU core: the function approximators behind
//! neural FQI, FQE, the WIS behaviour model and AM's dynamics and reward models.
//!
//! Hand-written forward pass, backpropagation and Adam over `f32` buffers, with the `gemm`
//! crate doing the matrix products single-threaded. On the 2-core worker machines this was
//! measured 1.2–12× faster per epoch than the Rust frameworks at batch 64, and it is
//! bit-identical run to run. Losses, targets and metrics are accumulated in `f64`.
//!
//! - [`Mlp`], [`MlpShape`]: the network (Glorot-uniform weights, zero biases, ReLU hidden
//!   layers, linear output);
//! - [`fit`], [`FitConfig`], [`Targets`]: training with the reference study's Keras settings;
//! - [`Mlp::to_bytes`], [`Mlp::from_bytes`]: compact versioned bytes for storage and shipping;
//! - [`rng`]: the seeded generator used for initialisation and shuffles.

mod aligned;
mod bytes;
mod cancel;
pub mod gemm;
mod mlp;
pub mod rng;
mod simd;
mod step;
mod step_reference;
mod train;

pub use bytes::{ModelBytesError, MODEL_FORMAT_VERSION};
pub use cancel::CancelToken;
pub use mlp::{Mlp, MlpShape};
pub use train::{
    fit, fit_profiled, full_gradient, mean_loss, EarlyStopping, Epoch, FitConfig, FitError,
    FitProfile, FitReport, RestoreBest, Targets, TrainSet,
};

#[cfg(test)]
mod tests;
