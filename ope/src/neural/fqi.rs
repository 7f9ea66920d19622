//! Neural fitted Q-iteration (spec §3.1) and the paper's candidate grid.

use super::rows::{predict_rows, row_max, MergedRows};
use super::{check_transitions, clip, NetSettings, NeuralError, Speedups};
use crate::dataset::{Convention, Transitions};
use crate::nn::rng::derive_seed;
use crate::nn::{fit, FitReport, Mlp, MlpShape, Targets, TrainSet};

/// FQI iterations per grid point in the paper.
pub const PAPER_GRID_ITERATIONS: usize = 50;
/// The iterations whose networks are the paper's candidates.
pub const PAPER_SNAPSHOTS: [usize; 6] = [1, 2, 4, 8, 16, 32];

/// Fits a Q-network (`inputs → hidden → n_actions`) to targets `y` on the taken actions,
/// starting from Glorot weights or, when warm-starting, from a copy of `warm`.
pub(crate) fn fit_q_net(
    tr: &Transitions,
    y: &[f64],
    n_actions: usize,
    net: &NetSettings,
    shuffle_seed: u64,
    merged: Option<&MergedRows>,
    warm: Option<&Mlp>,
) -> Result<(Mlp, FitReport), NeuralError> {
    let mut model = match warm {
        Some(m) => m.clone(),
        None => Mlp::glorot(
            MlpShape::new(tr.feature_dim, &net.hidden, n_actions),
            net.init_seed,
        ),
    };
    let cfg = crate::nn::FitConfig {
        shuffle_seed,
        ..net.fit.clone()
    };
    let report = match merged {
        Some(m) => {
            let ym = m.mean_targets(tr, y);
            // The merged hold-out is the groups built from the last 10 % of rows; express it
            // as the fraction of groups after the training groups.
            let n_train_groups = m.group[..split_at(tr.len(), cfg.validation_split)]
                .iter()
                .map(|g| *g as usize + 1)
                .max()
                .unwrap_or(0);
            let groups = m.actions.len();
            let frac = if cfg.validation_split > 0.0 && groups > n_train_groups {
                // fit() splits at ⌊groups · (1 − f)⌋; choose f so that lands on n_train_groups.
                1.0 - (n_train_groups as f64 + 0.5) / groups as f64
            } else {
                0.0
            };
            fit(
                &mut model,
                TrainSet {
                    x: &m.x,
                    targets: Targets::BlockMse {
                        block: 1,
                        select: Some(&m.actions),
                        y: &ym,
                    },
                    weights: Some(&m.weights),
                },
                &crate::nn::FitConfig {
                    validation_split: frac,
                    ..cfg
                },
            )?
        }
        None => fit(
            &mut model,
            TrainSet {
                x: &tr.x,
                targets: Targets::BlockMse {
                    block: 1,
                    select: Some(&tr.actions),
                    y,
                },
                weights: if tr.weights.is_empty() {
                    None
                } else {
                    Some(&tr.weights)
                },
            },
            &cfg,
        )?,
    };
    Ok((model, report))
}

/// Keras' split point `⌊n · (1 − f)⌋`.
pub(crate) fn split_at(n: usize, f: f64) -> usize {
    if f > 0.0 {
        (n as f64 * (1.0 - f)) as usize
    } else {
        n
    }
}

/// Settings of one FQI run.
#[derive(Debug, Clone, PartialEq)]
pub struct FqiConfig {
    /// Network and fit settings.
    pub net: NetSettings,
    /// Iterations after the zero fit.
    pub iterations: usize,
    /// Iterations whose networks are kept.
    pub snapshots: Vec<usize>,
    /// Discount.
    pub gamma: f64,
    /// Target clipping bound (the paper clips to [−1, 1]).
    pub clip: Option<f64>,
    /// Data convention: native masks `done` bootstraps, the reference does not.
    pub convention: Convention,
    /// Actions.
    pub n_actions: usize,
    /// Base seed of the shuffles.
    pub seed: u64,
    /// Optional speed-ups.
    pub speedups: Speedups,
}

impl FqiConfig {
    /// The paper's settings for one grid point.
    pub fn paper(hidden: Vec<usize>, learning_rate: f64, convention: Convention) -> Self {
        let mut net = NetSettings::one_layer(1, learning_rate);
        net.hidden = hidden;
        FqiConfig {
            net,
            iterations: PAPER_GRID_ITERATIONS,
            snapshots: PAPER_SNAPSHOTS.to_vec(),
            gamma: 0.99,
            clip: Some(1.0),
            convention,
            n_actions: 8,
            seed: 0,
            speedups: Speedups::exact(),
        }
    }
}

/// The kept networks of one FQI run.
#[derive(Debug, Clone)]
pub struct FqiRun {
    /// `(iteration, network)` for each requested snapshot, in iteration order.
    pub snapshots: Vec<(usize, Mlp)>,
    /// Epochs run by each fit, iteration 0 first.
    pub epochs: Vec<usize>,
}

/// Runs FQI: iteration 0 fits zeros; iteration k fits `clip(r + γ·[1 − done]·max_a Q_{k−1}(x', a))`
/// with a freshly initialised network (no warm start). `done` masking applies under the native
/// convention only.
pub fn fqi(tr: &Transitions, cfg: &FqiConfig) -> Result<FqiRun, NeuralError> {
    check_transitions(tr, cfg.n_actions)?;
    let last = cfg.snapshots.iter().copied().max().unwrap_or(0);
    if last > cfg.iterations {
        return Err(NeuralError::Config(
            "a snapshot lies beyond the last iteration",
        ));
    }
    let distinct = cfg.speedups.distinct_rows.then(|| tr.distinct_successors());
    let merged = cfg
        .speedups
        .merge_rows
        .then(|| MergedRows::new(tr, split_at(tr.len(), cfg.net.fit.validation_split)));
    let mut y = vec![0.0; tr.len()];
    let mut run = FqiRun {
        snapshots: Vec::new(),
        epochs: Vec::new(),
    };
    let mut q = None::<Mlp>;
    for k in 0..=last {
        if let Some(prev) = &q {
            let next = predict_rows(prev, &tr.x_next, distinct.as_ref());
            let v = row_max(&next, cfg.n_actions);
            for i in 0..tr.len() {
                let mask = cfg.convention == Convention::Native && tr.done[i];
                let boot = if mask { 0.0 } else { cfg.gamma * v[i] };
                y[i] = clip(tr.rewards[i] + boot, cfg.clip);
            }
        }
        let (model, report) = fit_q_net(
            tr,
            &y,
            cfg.n_actions,
            &cfg.net,
            derive_seed(cfg.seed, k as u64),
            merged.as_ref(),
            q.as_ref().filter(|_| cfg.speedups.warm_start),
        )?;
        run.epochs.push(report.epochs);
        if cfg.snapshots.contains(&k) {
            run.snapshots.push((k, model.clone()));
        }
        q = Some(model);
    }
    Ok(run)
}

/// One candidate of the paper's grid, with its place in the canonical order (§3.1).
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateSpec {
    /// Canonical index `((layer_i·|units| + units_i)·|lr| + lr_i)·|k| + k_i`.
    pub index: usize,
    /// Hidden layers.
    pub layers: usize,
    /// Units per hidden layer.
    pub units: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// FQI iteration of the snapshot.
    pub iteration: usize,
}

impl CandidateSpec {
    /// The grid in canonical order (k fastest). The paper's grid is
    /// `grid(&[1, 2], &[100, 200, 500, 1000], &[1e-3, 1e-4], &PAPER_SNAPSHOTS)`, K = 96.
    pub fn grid(
        layers: &[usize],
        units: &[usize],
        lrs: &[f64],
        ks: &[usize],
    ) -> Vec<CandidateSpec> {
        let mut out = Vec::new();
        for &l in layers {
            for &u in units {
                for &lr in lrs {
                    for &k in ks {
                        out.push(CandidateSpec {
                            index: out.len(),
                            layers: l,
                            units: u,
                            learning_rate: lr,
                            iteration: k,
                        });
                    }
                }
            }
        }
        out
    }

    /// The paper's 96 candidates.
    pub fn paper_grid() -> Vec<CandidateSpec> {
        Self::grid(
            &[1, 2],
            &[100, 200, 500, 1000],
            &[1e-3, 1e-4],
            &PAPER_SNAPSHOTS,
        )
    }
}
