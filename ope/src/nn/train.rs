//! Fitting an [`Mlp`]: the losses the OPE models need, Adam, shuffled minibatches and Keras-style
//! early stopping.
//!
//! The settings reproduce the reference study's `model.fit(batch_size=64, epochs=100,
//! validation_split=0.1, callbacks=[EarlyStopping(patience=10, restore_best_weights=True)])`
//! on TF 2.4 (sepsis spec §3.1):
//! - the hold-out is the **last** 10 % of rows in dataset order (`split = ⌊n · 0.9⌋`), never
//!   shuffled into training;
//! - the training rows are reshuffled every epoch and visited in batches of 64 (the last batch
//!   may be smaller); each batch's loss is the sum of per-row losses divided by the batch size;
//! - early stopping monitors the hold-out loss with `min_delta = 0` (strict improvement) and
//!   patience 10; the best weights are restored **only when the stop triggers** (TF 2.4); a fit
//!   that runs all epochs keeps its last weights. [`RestoreBest`] also offers the other two
//!   behaviours.
//!
//! Adam is TF's: `lr_t = lr · √(1 − β2^t) / (1 − β1^t)`, `w −= lr_t · m / (√v + ε)` with
//! β1 = 0.9, β2 = 0.999, ε = 1e-7 pinned. Moments below the smallest normal `f32` are flushed
//! to zero: a dead unit's first moment decays by 0.9 per step and would otherwise go subnormal
//! after about one epoch, making every later step ~10 % slower (changing the CPU's
//! flush-to-zero mode would need `unsafe`; this explicit flush is portable and deterministic).

use super::aligned::Aligned;
use super::mlp::{Mlp, MlpShape, Tape};
use super::rng::{derive_seed, Rng};
use super::simd::{adam_update, AdamStep};
use super::step::{self, SparseRows, StepPlan, StepScratch};

/// What a network is fitted to.
#[derive(Debug, Clone, Copy)]
pub enum Targets<'a> {
    /// Squared error on one block of `block` outputs per row, averaged over the block.
    ///
    /// - Q-networks: `block = 1`, `select` = the taken actions (the selected-output MSE);
    /// - AM's dynamics net: `block = 21`, `select` = actions (the Δx block of the action);
    /// - plain regression: `select = None`, the whole output is the block.
    ///
    /// `y` holds `rows × block` targets.
    BlockMse {
        /// Outputs per block.
        block: usize,
        /// Block index per row, or `None` for a single block.
        select: Option<&'a [u32]>,
        /// Targets, `rows × block`.
        y: &'a [f64],
    },
    /// Softmax cross-entropy against class labels (the behaviour classifier).
    Classes {
        /// Label of each row, `< outputs`.
        labels: &'a [u32],
    },
}

/// Which weights a fit ends with when early stopping is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RestoreBest {
    /// TF 2.4: restore the best epoch's weights only if the stop triggered (the reference).
    #[default]
    OnStop,
    /// Always end with the best epoch's weights (Keras ≥ 3.x behaviour).
    Always,
    /// Keep the last weights.
    Never,
}

/// Hyperparameters of one fit. Every Adam constant is pinned here rather than inherited.
#[derive(Debug, Clone, PartialEq)]
pub struct FitConfig {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Adam β1.
    pub beta1: f64,
    /// Adam β2.
    pub beta2: f64,
    /// Adam ε (TF form: added to √v).
    pub epsilon: f64,
    /// Rows per minibatch.
    pub batch_size: usize,
    /// Maximum number of epochs.
    pub max_epochs: usize,
    /// Fraction of rows, taken from the end, held out for early stopping (0 disables it).
    pub validation_split: f64,
    /// Epochs without strict improvement before stopping.
    pub patience: usize,
    /// What to restore when stopping.
    pub restore_best: RestoreBest,
    /// Seed of the per-epoch shuffles.
    pub shuffle_seed: u64,
    /// Skip the zero terms of sparse inputs and unread outputs ([`super::step`]): the same
    /// sums in another order, so results agree with the dense step to rounding. Off only to
    /// measure or check against the dense step.
    pub structured_step: bool,
    /// Checked once per minibatch: when set, the fit stops with [`FitError::Cancelled`].
    pub cancel: Option<super::CancelToken>,
    /// Run the structured step's previous, row-by-row loops, and the hold-out loss on every
    /// row rather than once per distinct row: the same operations in the same order (so the
    /// same bits) as the default ones, only slower. Kept as the reference the tests compare
    /// with and the `kernels` bench measures against.
    pub reference_kernels: bool,
}

impl Default for FitConfig {
    /// The reference study's common fit settings with Adam lr 1e-3.
    fn default() -> Self {
        FitConfig {
            learning_rate: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-7,
            batch_size: 64,
            max_epochs: 100,
            validation_split: 0.1,
            patience: 10,
            restore_best: RestoreBest::OnStop,
            shuffle_seed: 0,
            structured_step: true,
            cancel: None,
            reference_kernels: false,
        }
    }
}

/// What happened during a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    /// Epochs actually run.
    pub epochs: usize,
    /// Mean training loss of each epoch (mean over batches' losses, like Keras' `loss`).
    pub train_loss: Vec<f64>,
    /// Hold-out loss after each epoch (empty without a hold-out).
    pub val_loss: Vec<f64>,
    /// Index of the epoch with the lowest hold-out loss, if any.
    pub best_epoch: Option<usize>,
    /// True when early stopping ended the fit.
    pub stopped_early: bool,
    /// True when the best epoch's weights were restored.
    pub restored: bool,
}

/// Why a fit could not start. Only shape and label errors: the numerics themselves cannot fail.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// The feature buffer is not `rows × inputs`.
    #[error("features hold {len} values, not a multiple of the network's {inputs} inputs")]
    FeatureShape {
        /// Values supplied.
        len: usize,
        /// Network input width.
        inputs: usize,
    },
    /// A target buffer does not match the rows.
    #[error("{what} holds {len} values, expected {expected}")]
    TargetShape {
        /// Which buffer.
        what: &'static str,
        /// Values supplied.
        len: usize,
        /// Values expected.
        expected: usize,
    },
    /// A selected block or class index is out of range.
    #[error("row {row}: index {index} is outside 0..{limit}")]
    IndexOutOfRange {
        /// Offending row.
        row: usize,
        /// Its index.
        index: u32,
        /// Exclusive bound.
        limit: usize,
    },
    /// A target is NaN or infinite.
    #[error("row {row}: target is not finite")]
    NonFiniteTarget {
        /// Offending row.
        row: usize,
    },
    /// A hyperparameter is unusable.
    #[error("invalid fit setting: {0}")]
    Config(&'static str),
    /// The configuration's [`super::CancelToken`] was set during the fit; the model holds
    /// partly trained weights.
    #[error("the fit was cancelled")]
    Cancelled,
}

/// The loss of one row and its gradient with respect to the row's outputs.
pub(crate) struct RowLoss<'a> {
    targets: Targets<'a>,
    weights: Option<&'a [f64]>,
    outputs: usize,
}

impl<'a> RowLoss<'a> {
    /// The loss of `data`'s targets on a network with `outputs` outputs.
    pub(crate) fn new(data: TrainSet<'a>, outputs: usize) -> Self {
        RowLoss {
            targets: data.targets,
            weights: data.weights,
            outputs,
        }
    }

    fn weight(&self, row: usize) -> f64 {
        self.weights.map_or(1.0, |w| w[row])
    }

    /// Loss of `row` given its outputs `out`; when `grad` is given, adds `scale ·
    /// ∂loss/∂out` into it.
    pub(crate) fn eval(&self, row: usize, out: &[f32], grad: Option<(&mut [f32], f64)>) -> f64 {
        let w = self.weight(row);
        match self.targets {
            Targets::BlockMse { block, select, y } => {
                let b = select.map_or(0, |s| s[row] as usize);
                let o = &out[b * block..(b + 1) * block];
                let t = &y[row * block..(row + 1) * block];
                let mut loss = 0.0;
                for (p, q) in o.iter().zip(t) {
                    let d = *p as f64 - q;
                    loss += d * d;
                }
                if let Some((g, scale)) = grad {
                    let c = 2.0 * w * scale / block as f64;
                    for ((gi, p), q) in g[b * block..(b + 1) * block].iter_mut().zip(o).zip(t) {
                        *gi += (c * (*p as f64 - q)) as f32;
                    }
                }
                w * loss / block as f64
            }
            Targets::Classes { labels } => {
                let label = labels[row] as usize;
                let max = out.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v)) as f64;
                let sum: f64 = out.iter().map(|v| (*v as f64 - max).exp()).sum();
                let log_z = max + sum.ln();
                if let Some((g, scale)) = grad {
                    for (j, (gi, v)) in g.iter_mut().zip(out).enumerate() {
                        let p = (*v as f64 - log_z).exp();
                        let onehot = if j == label { 1.0 } else { 0.0 };
                        *gi += (w * scale * (p - onehot)) as f32;
                    }
                }
                w * (log_z - out[label] as f64)
            }
        }
    }

    fn validate(&self, rows: usize) -> Result<(), FitError> {
        if let Some(w) = self.weights {
            if w.len() != rows {
                return Err(FitError::TargetShape {
                    what: "weights",
                    len: w.len(),
                    expected: rows,
                });
            }
            if let Some(row) = w.iter().position(|v| !v.is_finite() || *v < 0.0) {
                return Err(FitError::NonFiniteTarget { row });
            }
        }
        match self.targets {
            Targets::BlockMse { block, select, y } => {
                if block == 0 || !self.outputs.is_multiple_of(block) {
                    return Err(FitError::Config("block must divide the output width"));
                }
                if y.len() != rows * block {
                    return Err(FitError::TargetShape {
                        what: "targets",
                        len: y.len(),
                        expected: rows * block,
                    });
                }
                if let Some(row) = y.iter().position(|v| !v.is_finite()) {
                    return Err(FitError::NonFiniteTarget { row: row / block });
                }
                let n_blocks = self.outputs / block;
                match select {
                    Some(s) => {
                        if s.len() != rows {
                            return Err(FitError::TargetShape {
                                what: "selected blocks",
                                len: s.len(),
                                expected: rows,
                            });
                        }
                        check_indices(s, n_blocks)?;
                    }
                    None if n_blocks != 1 => {
                        return Err(FitError::Config(
                            "without a selection the block is the whole output",
                        ))
                    }
                    None => {}
                }
            }
            Targets::Classes { labels } => {
                if labels.len() != rows {
                    return Err(FitError::TargetShape {
                        what: "labels",
                        len: labels.len(),
                        expected: rows,
                    });
                }
                check_indices(labels, self.outputs)?;
            }
        }
        Ok(())
    }
}

fn check_indices(idx: &[u32], limit: usize) -> Result<(), FitError> {
    match idx.iter().position(|a| *a as usize >= limit) {
        Some(row) => Err(FitError::IndexOutOfRange {
            row,
            index: idx[row],
            limit,
        }),
        None => Ok(()),
    }
}

/// The verdict of [`EarlyStopping`] on one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epoch {
    /// Strictly better than every earlier epoch: remember these weights.
    Improved,
    /// Not better, patience left.
    Worse,
    /// Patience exhausted: stop now.
    Stop,
}

/// TF 2.4's `EarlyStopping(monitor="val_loss", min_delta=0, patience)` decision rule.
#[derive(Debug, Clone)]
pub struct EarlyStopping {
    best: f64,
    wait: usize,
    patience: usize,
}

impl EarlyStopping {
    /// A fresh monitor (best = +∞).
    pub fn new(patience: usize) -> Self {
        EarlyStopping {
            best: f64::INFINITY,
            wait: 0,
            patience,
        }
    }

    /// Feeds one epoch's monitored loss. Improvement is strict (`min_delta = 0`); a NaN never
    /// improves.
    pub fn on_epoch_end(&mut self, loss: f64) -> Epoch {
        if loss < self.best {
            self.best = loss;
            self.wait = 0;
            Epoch::Improved
        } else {
            self.wait += 1;
            if self.wait >= self.patience {
                Epoch::Stop
            } else {
                Epoch::Worse
            }
        }
    }
}

/// Adam state for one parameter buffer.
struct Adam {
    m: Aligned,
    v: Aligned,
    t: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    epsilon: f64,
}

impl Adam {
    fn new(n: usize, cfg: &FitConfig) -> Self {
        Adam {
            m: Aligned::zeros(n),
            v: Aligned::zeros(n),
            t: 0,
            lr: cfg.learning_rate,
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            epsilon: cfg.epsilon,
        }
    }

    fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        self.t += 1;
        let t = self.t as i32;
        let lr_t =
            (self.lr * (1.0 - self.beta2.powi(t)).sqrt() / (1.0 - self.beta1.powi(t))) as f32;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let k = AdamStep {
            b1,
            c1: 1.0 - b1,
            b2,
            c2: 1.0 - b2,
            lr_t,
            eps: self.epsilon as f32,
        };
        // Flushes would-be subnormal moments to zero (see the module docs).
        adam_update(params, grad, &mut self.m, &mut self.v, k);
    }
}

/// A fit's inputs: `x` is `rows × inputs` row-major.
#[derive(Debug, Clone, Copy)]
pub struct TrainSet<'a> {
    /// Features.
    pub x: &'a [f32],
    /// What to fit.
    pub targets: Targets<'a>,
    /// Optional per-row loss weights (merged duplicate rows); `None` means 1.
    pub weights: Option<&'a [f64]>,
}

/// Fits `model` in place and reports the loss curves.
pub fn fit(model: &mut Mlp, data: TrainSet<'_>, cfg: &FitConfig) -> Result<FitReport, FitError> {
    fit_with(model, data, cfg, &mut NoLaps)
}

/// Where a fit's wall time went, summed over its minibatches and epochs (see [`fit_profiled`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FitProfile {
    /// Validation, the structured step's row index, buffers (once per fit).
    pub setup: f64,
    /// Reshuffling the training rows each epoch.
    pub shuffle: f64,
    /// Copying the batch's dense input rows (only when the step needs them).
    pub gather: f64,
    /// The forward pass.
    pub forward: f64,
    /// Zeroing the output delta and the per-row losses and their gradients.
    pub loss: f64,
    /// Backpropagation.
    pub backward: f64,
    /// The Adam update.
    pub adam: f64,
    /// The hold-out loss and keeping the best weights.
    pub holdout: f64,
    /// Minibatches run.
    pub batches: usize,
}

/// A phase of the training loop, for [`FitProfile`].
#[derive(Debug, Clone, Copy)]
enum Phase {
    Setup,
    Shuffle,
    Gather,
    Forward,
    Loss,
    Backward,
    Adam,
    Holdout,
}

/// The training loop's stopwatch: a no-op in [`fit`], so both run the same code.
trait Laps {
    /// Charges the time since the previous lap to `phase`.
    fn lap(&mut self, phase: Phase);
}

struct NoLaps;

impl Laps for NoLaps {
    #[inline(always)]
    fn lap(&mut self, _: Phase) {}
}

struct Stopwatch {
    last: std::time::Instant,
    profile: FitProfile,
}

impl Laps for Stopwatch {
    fn lap(&mut self, phase: Phase) {
        let now = std::time::Instant::now();
        let s = (now - self.last).as_secs_f64();
        self.last = now;
        let p = &mut self.profile;
        match phase {
            Phase::Setup => p.setup += s,
            Phase::Shuffle => p.shuffle += s,
            Phase::Gather => p.gather += s,
            Phase::Forward => p.forward += s,
            Phase::Loss => p.loss += s,
            Phase::Backward => {
                p.backward += s;
                p.batches += 1;
            }
            Phase::Adam => p.adam += s,
            Phase::Holdout => p.holdout += s,
        }
    }
}

/// [`fit`] with a stopwatch on each phase of the loop (for the benches): the same arithmetic,
/// plus about 25 ns per phase and minibatch.
pub fn fit_profiled(
    model: &mut Mlp,
    data: TrainSet<'_>,
    cfg: &FitConfig,
) -> Result<(FitReport, FitProfile), FitError> {
    let mut watch = Stopwatch {
        last: std::time::Instant::now(),
        profile: FitProfile::default(),
    };
    let report = fit_with(model, data, cfg, &mut watch)?;
    Ok((report, watch.profile))
}

fn fit_with(
    model: &mut Mlp,
    data: TrainSet<'_>,
    cfg: &FitConfig,
    laps: &mut impl Laps,
) -> Result<FitReport, FitError> {
    let shape: MlpShape = model.shape().clone();
    let inputs = shape.inputs;
    if inputs == 0 || !data.x.len().is_multiple_of(inputs) {
        return Err(FitError::FeatureShape {
            len: data.x.len(),
            inputs,
        });
    }
    if cfg.batch_size == 0 {
        return Err(FitError::Config("batch size must be positive"));
    }
    if !(0.0..1.0).contains(&cfg.validation_split) {
        return Err(FitError::Config("validation split must be in [0, 1)"));
    }
    if !(cfg.learning_rate.is_finite() && cfg.learning_rate > 0.0) {
        return Err(FitError::Config("learning rate must be positive"));
    }
    let rows = data.x.len() / inputs;
    let loss = RowLoss::new(data, shape.outputs);
    loss.validate(rows)?;

    // Keras: split_at = int(n · (1 − validation_split)); the hold-out is rows[split_at..].
    let split = if cfg.validation_split > 0.0 {
        (rows as f64 * (1.0 - cfg.validation_split)) as usize
    } else {
        rows
    };
    let has_val = split < rows;
    let batch = cfg.batch_size;
    let outputs = shape.outputs;

    let sparse_rows = cfg
        .structured_step
        .then(|| SparseRows::if_sparse(data.x, inputs))
        .flatten();
    let select = match data.targets {
        Targets::BlockMse {
            block,
            select: Some(select),
            ..
        } if cfg.structured_step => Some((select, block)),
        _ => None,
    };
    let plan = StepPlan {
        reference: cfg.reference_kernels,
        ..StepPlan::new(&shape, sparse_rows.as_ref(), select)
    };
    let mut scratch = StepScratch::default();

    let mut tape = Tape::new(&shape, batch);
    let mut val_tape = Tape::new(&shape, 0);
    let mut distinct = if has_val && !cfg.reference_kernels {
        DistinctRows::of(data.x, inputs, split, rows)
    } else {
        None
    };
    let mut xb = vec![0.0f32; batch * inputs];
    let mut grad = Aligned::zeros(shape.n_params());
    let mut adam = Adam::new(shape.n_params(), cfg);
    let mut order: Vec<usize> = (0..split).collect();
    let mut rng = Rng::new(derive_seed(cfg.shuffle_seed, 0x5348_5546));

    let mut report = FitReport {
        epochs: 0,
        train_loss: Vec::new(),
        val_loss: Vec::new(),
        best_epoch: None,
        stopped_early: false,
        restored: false,
    };
    let mut stopper = EarlyStopping::new(cfg.patience);
    let mut best_params: Option<Vec<f32>> = None;

    laps.lap(Phase::Setup);
    for epoch in 0..cfg.max_epochs {
        laps.lap(Phase::Holdout);
        rng.shuffle(&mut order);
        laps.lap(Phase::Shuffle);
        let mut loss_sum = 0.0;
        let mut n_batches = 0usize;
        for idx in order.chunks(batch) {
            if cfg.cancel.as_ref().is_some_and(|c| c.is_cancelled()) {
                return Err(FitError::Cancelled);
            }
            let n = idx.len();
            if plan.needs_dense_input() {
                for (dst, &r) in xb.chunks_exact_mut(inputs).zip(idx) {
                    dst.copy_from_slice(&data.x[r * inputs..(r + 1) * inputs]);
                }
            }
            let xb = &xb[..n * inputs];
            laps.lap(Phase::Gather);
            step::forward(model, &plan, idx, xb, &mut tape, &mut scratch);
            laps.lap(Phase::Forward);
            let (out, delta) = tape.output_and_delta(n);
            delta.fill(0.0);
            let scale = 1.0 / n as f64;
            let mut batch_loss = 0.0;
            for (k, &r) in idx.iter().enumerate() {
                let o = &out[k * outputs..(k + 1) * outputs];
                let g = &mut delta[k * outputs..(k + 1) * outputs];
                batch_loss += loss.eval(r, o, Some((g, scale)));
            }
            loss_sum += batch_loss * scale;
            n_batches += 1;
            laps.lap(Phase::Loss);
            step::backward(model, &plan, idx, xb, &mut tape, &mut grad, &mut scratch);
            laps.lap(Phase::Backward);
            adam.step(model.params_mut(), &grad);
            laps.lap(Phase::Adam);
        }
        report.epochs = epoch + 1;
        report.train_loss.push(if n_batches > 0 {
            loss_sum / n_batches as f64
        } else {
            0.0
        });

        if !has_val {
            continue;
        }
        let val = holdout_loss(
            model,
            &data,
            &loss,
            split,
            rows,
            &mut val_tape,
            distinct.as_mut(),
        );
        report.val_loss.push(val);
        match stopper.on_epoch_end(val) {
            Epoch::Improved => {
                report.best_epoch = Some(epoch);
                if cfg.restore_best != RestoreBest::Never {
                    match &mut best_params {
                        Some(b) => b.copy_from_slice(model.params()),
                        None => best_params = Some(model.params().to_vec()),
                    }
                }
            }
            Epoch::Worse => {}
            Epoch::Stop => {
                report.stopped_early = true;
                break;
            }
        }
    }
    laps.lap(Phase::Holdout);
    let restore = match cfg.restore_best {
        RestoreBest::OnStop => report.stopped_early,
        RestoreBest::Always => true,
        RestoreBest::Never => false,
    };
    if restore {
        if let Some(b) = best_params {
            model.params_mut().copy_from_slice(&b);
            report.restored = true;
        }
    }
    Ok(report)
}

/// Rows of the forward passes over the hold-out.
const HOLDOUT_BLOCK: usize = 1024;

/// Blocks of at most this many rows take another path inside `gemm`, whose sums differ in the
/// last bits from the path of larger blocks; above it, a row's outputs do not depend on the
/// other rows of its block or on its place there. (A property of the `gemm` crate that the
/// bit-for-bit tests below check, not a documented promise.)
const GEMM_SMALL_ROWS: usize = 64;

/// The hold-out's distinct feature rows, when they are few enough to pay: per-row data repeat
/// the same states (run 0's 14,650 hold-out rows of the sepsis study have about 1,000 distinct
/// feature rows), and every epoch's hold-out loss would otherwise run the network on each copy.
///
/// The loss must stay the same bit for bit, so the distinct rows reproduce exactly the blocks
/// the plain pass computes by the large-block path: they are run in blocks of more than
/// [`GEMM_SMALL_ROWS`] rows (padded with copies of the first row when fewer), and a last
/// hold-out block small enough for the other path (`tail` rows) is run as the plain pass runs
/// it. The tests compare the loss curves with the plain pass.
struct DistinctRows {
    /// The distinct rows' features, in order of first appearance, then the padding.
    x: Vec<f32>,
    /// For each hold-out row before the tail, the index of its distinct row.
    of_row: Vec<u32>,
    /// The network's outputs on `x`, refilled each epoch.
    out: Vec<f32>,
}

impl DistinctRows {
    /// The distinct rows of `x[split..rows]`, or `None` when more than half of them are distinct
    /// (merged data: nothing to gain).
    fn of(x: &[f32], inputs: usize, split: usize, rows: usize) -> Option<Self> {
        let tail = Self::tail(rows - split);
        let end = rows - tail;
        let bits: &[f32] = &x[split * inputs..end * inputs];
        let keys: Vec<u32> = bits.iter().map(|v| v.to_bits()).collect();
        let mut index: std::collections::HashMap<&[u32], u32> = std::collections::HashMap::new();
        let mut distinct = Vec::new();
        let mut of_row = Vec::with_capacity(end - split);
        for (r, key) in keys.chunks_exact(inputs).enumerate() {
            let next = index.len() as u32;
            let id = *index.entry(key).or_insert_with(|| {
                distinct.extend_from_slice(&bits[r * inputs..(r + 1) * inputs]);
                next
            });
            of_row.push(id);
            if index.len() * 2 > rows - split {
                return None;
            }
        }
        let last = index.len() % HOLDOUT_BLOCK;
        if (1..=GEMM_SMALL_ROWS).contains(&last) {
            for _ in last..=GEMM_SMALL_ROWS {
                distinct.extend_from_slice(&bits[..inputs]);
            }
        }
        Some(DistinctRows {
            x: distinct,
            of_row,
            out: Vec::new(),
        })
    }

    /// Rows of the plain pass's last block when it takes gemm's small-block path (else 0).
    fn tail(holdout: usize) -> usize {
        match holdout % HOLDOUT_BLOCK {
            t if t <= GEMM_SMALL_ROWS => t,
            _ => 0,
        }
    }
}

/// Runs `model` over `x` (`rows × inputs`) block by block, handing each block's outputs to
/// `each(first_row, outputs)`.
fn forward_blocks(model: &Mlp, x: &[f32], tape: &mut Tape, mut each: impl FnMut(usize, &[f32])) {
    let inputs = model.shape().inputs;
    let rows = x.len() / inputs;
    let mut start = 0;
    while start < rows {
        let end = (start + HOLDOUT_BLOCK).min(rows);
        let n = end - start;
        model.forward(&x[start * inputs..end * inputs], n, tape);
        each(start, tape.output(n));
        start = end;
    }
}

/// Mean loss over the hold-out rows `split..rows` (weighted rows count with their weight, the
/// sum divided by the number of rows, as Keras' evaluation does). With `distinct` the network
/// runs once per distinct feature row; the per-row losses are summed in row order either way.
fn holdout_loss(
    model: &Mlp,
    data: &TrainSet<'_>,
    loss: &RowLoss<'_>,
    split: usize,
    rows: usize,
    tape: &mut Tape,
    distinct: Option<&mut DistinctRows>,
) -> f64 {
    let inputs = model.shape().inputs;
    let outputs = model.shape().outputs;
    let mut total = 0.0;
    // The rows from `plain` on run as they are (all of them without `distinct`).
    let plain = match distinct {
        Some(d) => {
            d.out.resize(d.x.len() / inputs * outputs, 0.0);
            let out = &mut d.out;
            forward_blocks(model, &d.x, tape, |start, o| {
                out[start * outputs..start * outputs + o.len()].copy_from_slice(o);
            });
            for (k, &id) in d.of_row.iter().enumerate() {
                let o = &d.out[id as usize * outputs..(id as usize + 1) * outputs];
                total += loss.eval(split + k, o, None);
            }
            split + d.of_row.len()
        }
        None => split,
    };
    let x = &data.x[plain * inputs..rows * inputs];
    forward_blocks(model, x, tape, |start, out| {
        for (k, o) in out.chunks_exact(outputs).enumerate() {
            total += loss.eval(plain + start + k, o, None);
        }
    });
    total / (rows - split) as f64
}

/// The loss of `model` on every row of `data` (mean per row), for tests and diagnostics.
pub fn mean_loss(model: &Mlp, data: TrainSet<'_>) -> Result<f64, FitError> {
    let inputs = model.shape().inputs;
    if inputs == 0 || !data.x.len().is_multiple_of(inputs) {
        return Err(FitError::FeatureShape {
            len: data.x.len(),
            inputs,
        });
    }
    let rows = data.x.len() / inputs;
    let loss = RowLoss::new(data, model.shape().outputs);
    loss.validate(rows)?;
    if rows == 0 {
        return Ok(0.0);
    }
    let mut tape = Tape::new(model.shape(), 0);
    Ok(holdout_loss(model, &data, &loss, 0, rows, &mut tape, None))
}

/// ∂(mean loss)/∂params over all rows of `data` in one batch: exposed for gradient checks.
pub fn full_gradient(model: &Mlp, data: TrainSet<'_>) -> Result<Vec<f32>, FitError> {
    let shape = model.shape().clone();
    let inputs = shape.inputs;
    if inputs == 0 || !data.x.len().is_multiple_of(inputs) {
        return Err(FitError::FeatureShape {
            len: data.x.len(),
            inputs,
        });
    }
    let rows = data.x.len() / inputs;
    let loss = RowLoss::new(data, shape.outputs);
    loss.validate(rows)?;
    let mut tape = Tape::new(&shape, rows);
    model.forward(data.x, rows, &mut tape);
    let (out, delta) = tape.output_and_delta(rows);
    delta.fill(0.0);
    let scale = 1.0 / rows.max(1) as f64;
    for r in 0..rows {
        let o = &out[r * shape.outputs..(r + 1) * shape.outputs];
        let g = &mut delta[r * shape.outputs..(r + 1) * shape.outputs];
        loss.eval(r, o, Some((g, scale)));
    }
    let mut grad = vec![0.0f32; shape.n_params()];
    model.backward(data.x, rows, &mut tape, &mut grad);
    Ok(grad)
}

#[cfg(test)]
mod tests {
    use super::{DistinctRows, GEMM_SMALL_ROWS};

    #[test]
    fn the_holdout_is_run_once_per_distinct_row_only_when_rows_repeat() {
        // Rows 0..4 are training rows; the hold-out 4..10 holds 2 distinct rows of width 2.
        let x = [
            9.0, 9.0, 8.0, 8.0, 7.0, 7.0, 6.0, 6.0, 1.0, 2.0, 3.0, 4.0, 1.0, 2.0, 1.0, 2.0,
        ]
        .iter()
        .chain(&[3.0, 4.0, 1.0, 2.0])
        .copied()
        .collect::<Vec<f32>>();
        // A hold-out of 6 rows is one block small enough for gemm's other path: run as is.
        let d = DistinctRows::of(&x, 2, 4, 10).expect("nothing to deduplicate");
        assert!(d.of_row.is_empty() && d.x.is_empty());
        assert_eq!(DistinctRows::tail(6), 6);
        assert_eq!(DistinctRows::tail(65), 0);
        assert_eq!(DistinctRows::tail(1024 + 64), 64);
        // 200 hold-out rows of 2 distinct ones: padded to a block of 65 rows.
        let mut big = vec![5.0f32; 4 * 2];
        for r in 0..200 {
            big.extend_from_slice(if r % 3 == 0 { &[1.0, 2.0] } else { &[3.0, 4.0] });
        }
        let d = DistinctRows::of(&big, 2, 4, 204).expect("2 of 200 rows distinct");
        assert_eq!(&d.x[..4], &[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(d.x.len(), 2 * (GEMM_SMALL_ROWS + 1));
        assert_eq!(&d.of_row[..4], &[0, 1, 1, 0]);
        assert_eq!(d.of_row.len(), 200);
        // 100 distinct rows: nothing to gain.
        let all: Vec<f32> = (0..100).map(|r| r as f32).collect();
        assert!(DistinctRows::of(&all, 1, 0, 100).is_none());
        // -0.0 and 0.0 are different rows (bits, not values, are compared).
        let z: Vec<f32> = (0..100).map(|r| if r == 1 { -0.0 } else { 0.0 }).collect();
        let d = DistinctRows::of(&z, 1, 0, 100).expect("2 of 100 distinct");
        assert_eq!(&d.of_row[..3], &[0, 1, 0]);
    }
}
