//! The reference study's main experiment (spec §3.1, §4, §5) as a library function: for one
//! replication, train the neural FQI grid on the run's training block, score every candidate
//! with every neural estimator on the validation block, compute the exact true values, and
//! summarise ranking and selection quality.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::fqi::{fqi, CandidateSpec, FqiConfig};
use super::rows::{greedy_actions, EpisodeSlots};
use super::{
    am_score, fit_am, fit_behaviour, fqe, rms_tde, sepsis_feature_rows, sepsis_true_value,
    state_value_score, wdr, wis, FqeConfig, FqeShared, NetSettings, NeuralError, Speedups,
};
use crate::dataset::{Convention, Transitions};
use crate::metrics::{self, MetricError};
use crate::nn::{FitConfig, Mlp};
use crate::sepsis::{self, Behavior, GenerateOptions, SepsisError, SepsisMdp};

pub mod am_sensitivity;

/// Episodes per replication block (spec §2.2).
pub const BLOCK_EPISODES: u64 = 10_000;

/// The estimators of the main experiment, in report order. RMS-TDE's score is `−error`.
pub const METHODS: [&str; 6] = ["FQE", "WIS", "AM", "WDR-FQE", "FQI", "RMS-TDE"];

/// Sizes of one experiment scale.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScaleSizes {
    /// Scale name.
    pub name: &'static str,
    /// Training episodes (first ones of the run's block).
    pub train_episodes: u64,
    /// Validation episodes (first ones of the run's block).
    pub val_episodes: u64,
    /// FQI grid: hidden layers.
    pub layers: Vec<usize>,
    /// FQI grid: units per layer.
    pub units: Vec<usize>,
    /// FQI grid: learning rates.
    pub learning_rates: Vec<f64>,
    /// FQI iterations kept as candidates.
    pub snapshots: Vec<usize>,
    /// Hidden units of the FQE, behaviour and AM networks.
    pub aux_units: usize,
    /// FQE iterations H.
    pub fqe_iterations: usize,
    /// AM rollout horizon.
    pub am_horizon: usize,
    /// Maximum epochs of every fit.
    pub max_epochs: usize,
}

impl ScaleSizes {
    /// The paper's sizes: 10k/10k episodes, K = 96, 1 × 1000 auxiliaries, H = 20, 100 epochs.
    pub fn paper() -> Self {
        ScaleSizes {
            name: "paper",
            train_episodes: BLOCK_EPISODES,
            val_episodes: BLOCK_EPISODES,
            layers: vec![1, 2],
            units: vec![100, 200, 500, 1000],
            learning_rates: vec![1e-3, 1e-4],
            snapshots: super::PAPER_SNAPSHOTS.to_vec(),
            aux_units: 1000,
            fqe_iterations: 20,
            am_horizon: 20,
            max_epochs: 100,
        }
    }

    /// A reduced study that runs in minutes: 2k/2k episodes, K = 16 (layers {1, 2} × units
    /// {100} × lr {1e-3, 1e-4} × k {1, 2, 4, 8}), 1 × 200 auxiliaries, H = 10, 30 epochs.
    pub fn quick() -> Self {
        ScaleSizes {
            name: "quick",
            train_episodes: 2_000,
            val_episodes: 2_000,
            layers: vec![1, 2],
            units: vec![100],
            learning_rates: vec![1e-3, 1e-4],
            snapshots: vec![1, 2, 4, 8],
            aux_units: 200,
            fqe_iterations: 10,
            am_horizon: 10,
            max_epochs: 30,
        }
    }

    /// A seconds-long plumbing check (150/150 episodes, K = 4, 1 × 16 networks, 3 epochs): for
    /// tests of the pipeline and the CLI, not a study.
    pub fn smoke() -> Self {
        ScaleSizes {
            name: "smoke",
            train_episodes: 150,
            val_episodes: 150,
            layers: vec![1],
            units: vec![16],
            learning_rates: vec![1e-3, 1e-4],
            snapshots: vec![1, 2],
            aux_units: 16,
            fqe_iterations: 2,
            am_horizon: 3,
            max_epochs: 3,
        }
    }

    /// One line stating the sizes, for reports.
    pub fn describe(&self) -> String {
        format!(
            "scale {}: {} training / {} validation episodes per run; K = {} candidates \
             (layers {:?} × units {:?} × lr {:?} × FQI iteration {:?}); FQE/behaviour/AM nets \
             1 × {}; FQE H = {}; AM horizon {}; at most {} epochs per fit",
            self.name,
            self.train_episodes,
            self.val_episodes,
            self.grid().len(),
            self.layers,
            self.units,
            self.learning_rates,
            self.snapshots,
            self.aux_units,
            self.fqe_iterations,
            self.am_horizon,
            self.max_epochs
        )
    }

    /// The candidate grid in canonical order.
    pub fn grid(&self) -> Vec<CandidateSpec> {
        CandidateSpec::grid(
            &self.layers,
            &self.units,
            &self.learning_rates,
            &self.snapshots,
        )
    }

    /// The same sizes with the FQI grid restricted to `layers` (each one of this scale's; the
    /// canonical order is kept), so a costly path can be computed for part of the grid: the
    /// per-row comparison of the paper-scale runs covers the one-layer configurations. Seeds do
    /// not depend on a setting's position, so each kept candidate is the one the whole grid
    /// trains; a candidate is matched across runs by its hyperparameters, not by its index.
    pub fn restricted_to_layers(mut self, layers: &[usize]) -> Result<Self, String> {
        if layers.is_empty() {
            return Err("no layer count given".into());
        }
        if let Some(l) = layers.iter().find(|l| !self.layers.contains(l)) {
            return Err(format!(
                "the {} scale's grid has layers {:?}; {l} is not one of them",
                self.name, self.layers
            ));
        }
        self.layers.retain(|l| layers.contains(l));
        Ok(self)
    }

    /// α values of the two-stage rule: the paper's {1, 6, 12, 24, 48, 96} scaled to K.
    pub fn alphas(&self) -> Vec<usize> {
        let k = self.grid().len();
        let mut a: Vec<usize> = [96usize, 16, 8, 4, 2, 1]
            .iter()
            .map(|d| if *d == 96 { 1 } else { (k / d).max(1) })
            .collect();
        a.sort_unstable();
        a.dedup();
        a
    }
}

/// Settings of one run of the main experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct MainConfig {
    /// Sizes.
    pub sizes: ScaleSizes,
    /// Data and estimator convention.
    pub convention: Convention,
    /// Optional speed-ups.
    pub speedups: Speedups,
    /// Worker threads (one model per thread, every product single-threaded).
    pub threads: usize,
    /// ε of the softened evaluation policy (WIS, WDR).
    pub eps: f64,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// Simulation failed.
    #[error(transparent)]
    Sepsis(#[from] SepsisError),
    /// A fit or estimator failed.
    #[error(transparent)]
    Neural(#[from] NeuralError),
    /// A metric failed.
    #[error(transparent)]
    Metric(#[from] MetricError),
}

/// Ranking and selection quality of one estimator on one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodMetrics {
    /// Estimator name.
    pub method: &'static str,
    /// Spearman ρ with the true values (`None` for a constant score).
    pub spearman: Option<f64>,
    /// Regret@1 (the regret of the argmax).
    pub regret1: f64,
    /// Regret@5.
    pub regret5: f64,
    /// Regret@10.
    pub regret10: f64,
}

/// One run's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// Replication index.
    pub run: usize,
    /// Candidates K.
    pub k: usize,
    /// True value of each candidate, canonical order.
    pub true_values: Vec<f64>,
    /// Score of each candidate per method (same order as [`METHODS`]).
    pub scores: Vec<Vec<f64>>,
    /// Per-method metrics, [`METHODS`] order.
    pub methods: Vec<MethodMetrics>,
    /// `(α, regret)` of two-stage WIS → FQE.
    pub two_stage: Vec<(usize, f64)>,
    /// Regret of the argmax of (WIS + FQE)/2.
    pub average_score_regret: f64,
    /// Regret of the argmax of the summed WIS and FQE ranks.
    pub average_rank_regret: f64,
    /// Wall seconds per phase.
    pub seconds: PhaseSeconds,
}

/// Seconds of the phases of a run (see [`PhaseSeconds::of`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PhaseSeconds {
    /// Simulation and views.
    pub data: f64,
    /// The FQI grid.
    pub fqi: f64,
    /// Behaviour model, AM models, FQE's zero fit.
    pub shared_models: f64,
    /// Every estimator on every candidate (FQE dominates).
    pub estimators: f64,
    /// Ground truth.
    pub truth: f64,
}

/// Runs `f` on every item with `threads` workers; results keep the items' order, so the output
/// does not depend on the thread count.
pub fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1).min(items.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                out.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(r);
            });
        }
    });
    out.into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every item was processed"))
        .collect()
}

fn net(units: usize, lr: f64, max_epochs: usize) -> NetSettings {
    let mut n = NetSettings::one_layer(units, lr);
    n.fit = FitConfig {
        max_epochs,
        ..n.fit
    };
    n
}

fn method_metrics(
    method: &'static str,
    truth: &[f64],
    scores: &[f64],
) -> Result<MethodMetrics, MetricError> {
    let k = truth.len();
    let spearman = match metrics::spearman(truth, scores) {
        Ok(r) => Some(r),
        Err(MetricError::Constant) => None,
        Err(e) => return Err(e),
    };
    Ok(MethodMetrics {
        method,
        spearman,
        regret1: metrics::regret_at(truth, scores, 1)?,
        regret5: metrics::regret_at(truth, scores, 5.min(k))?,
        regret10: metrics::regret_at(truth, scores, 10.min(k))?,
    })
}

/// One FQI run of the grid, `(layers, units, learning rate)`: its snapshots are candidates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FqiSetting {
    /// Hidden layers.
    pub layers: usize,
    /// Units per hidden layer.
    pub units: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
}

impl ScaleSizes {
    /// The FQI runs of the grid in canonical order (layers, then units, then learning rate),
    /// so concatenating their snapshots gives [`ScaleSizes::grid`]'s order.
    pub fn fqi_settings(&self) -> Vec<FqiSetting> {
        let mut out = Vec::new();
        for &layers in &self.layers {
            for &units in &self.units {
                for &learning_rate in &self.learning_rates {
                    out.push(FqiSetting {
                        layers,
                        units,
                        learning_rate,
                    });
                }
            }
        }
        out
    }
}

/// The candidate-independent part of one run: its data and the models every candidate shares
/// (behaviour policy, AM models, FQE's zero fit). Every FQI setting is scored against the same
/// context, so a run can be computed one setting at a time, over several sittings.
pub struct RunContext {
    run: usize,
    mdp: SepsisMdp,
    rows: Vec<f32>,
    train: Transitions,
    val: Transitions,
    am: super::AmModels,
    f0: FqeShared,
    fqe_cfg: FqeConfig,
    probs: Vec<f64>,
    slots: EpisodeSlots,
    fingerprint: u64,
    /// Wall seconds of the data and of the shared models.
    pub data_seconds: f64,
    /// Wall seconds of the shared models.
    pub shared_seconds: f64,
}

impl RunContext {
    /// A digest of the shared models' parameters and behaviour probabilities: results computed
    /// in another sitting may be combined with this context's only when the digests agree.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// The replication index.
    pub fn run(&self) -> usize {
        self.run
    }
}

/// FNV-1a over the bit patterns of some numbers.
fn fnv1a(hash: u64, bits: impl Iterator<Item = u64>) -> u64 {
    bits.fold(hash, |h, b| {
        b.to_le_bytes().iter().fold(h, |h, byte| {
            (h ^ u64::from(*byte)).wrapping_mul(0x0100_0000_01b3)
        })
    })
}

/// Simulates run `run`'s blocks and fits the models every candidate shares.
pub fn prepare_run(run: usize, cfg: &MainConfig) -> Result<RunContext, ExperimentError> {
    let sizes = &cfg.sizes;
    let conv = cfg.convention;
    let t0 = Instant::now();
    let mdp = SepsisMdp::new();
    let block = |seed: u32, episodes: u64| -> Result<_, SepsisError> {
        let ds = sepsis::convert::generate(
            &mdp,
            &GenerateOptions {
                behavior: Behavior::Uniform,
                episodes,
                seed,
                skip: BLOCK_EPISODES * run as u64,
                convention: conv,
            },
        )?;
        Ok(sepsis::convert::nn_transitions(&ds, conv))
    };
    let train = block(1, sizes.train_episodes)?;
    let val = block(2, sizes.val_episodes)?;
    let data_seconds = t0.elapsed().as_secs_f64();

    let t = Instant::now();
    let aux = net(sizes.aux_units, 1e-3, sizes.max_epochs);
    let mut fqe_cfg = FqeConfig::paper(conv);
    fqe_cfg.net = aux.clone();
    fqe_cfg.iterations = sizes.fqe_iterations;
    fqe_cfg.speedups = cfg.speedups;
    enum Shared {
        B(Result<super::BehaviourModel, NeuralError>),
        A(Result<super::AmModels, NeuralError>),
        F(Result<FqeShared, NeuralError>),
    }
    let jobs = [0, 1, 2];
    let mut shared = par_map(&jobs, cfg.threads, |j| match j {
        0 => Shared::B(fit_behaviour(&val, 8, &aux)),
        1 => Shared::A(fit_am(&val, 8, conv, &aux)),
        _ => Shared::F(FqeShared::new(&val, &fqe_cfg)),
    })
    .into_iter();
    let (Some(Shared::B(b)), Some(Shared::A(am)), Some(Shared::F(f0))) =
        (shared.next(), shared.next(), shared.next())
    else {
        unreachable!("par_map keeps the job order")
    };
    let (behaviour, am, f0) = (b?, am?, f0?);
    let probs = behaviour.probs(&val.x);
    let slots = EpisodeSlots::new(&val, conv);
    let mut fingerprint = fnv1a(0xcbf2_9ce4_8422_2325, probs.iter().map(|p| p.to_bits()));
    for m in [&behaviour.net, &am.dynamics, &am.reward, f0.zero_fit()] {
        fingerprint = fnv1a(
            fingerprint,
            m.params().iter().map(|p| u64::from(p.to_bits())),
        );
    }
    Ok(RunContext {
        run,
        mdp,
        rows: sepsis_feature_rows(),
        train,
        val,
        am,
        f0,
        fqe_cfg,
        probs,
        slots,
        fingerprint,
        data_seconds,
        shared_seconds: t.elapsed().as_secs_f64(),
    })
}

/// One candidate's true value, every estimator's score and what each cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateResult {
    /// Canonical grid index.
    pub index: usize,
    /// Hidden layers of the Q-network.
    pub layers: usize,
    /// Units per hidden layer.
    pub units: usize,
    /// Adam learning rate of FQI.
    pub learning_rate: f64,
    /// FQI iteration of the snapshot.
    pub iteration: usize,
    /// Exact value of the greedy policy.
    pub true_value: f64,
    /// Score of each estimator, [`METHODS`] order.
    pub scores: Vec<f64>,
    /// Seconds of each estimator on this candidate (by the caller's clock), [`METHODS`] order.
    pub seconds: Vec<f64>,
}

/// The candidates of one FQI setting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SettingResult {
    /// The setting.
    pub setting: FqiSetting,
    /// Seconds of its FQI run (by the caller's clock).
    pub fqi_seconds: f64,
    /// Seconds of the exact true values of its snapshots.
    pub truth_seconds: f64,
    /// Its snapshots, in iteration order.
    pub candidates: Vec<CandidateResult>,
}

/// Trains FQI setting `index` of the grid on the context's training block: its snapshots
/// `(iteration, Q-network)`, the candidates of that setting.
pub fn fqi_snapshots(
    ctx: &RunContext,
    cfg: &MainConfig,
    index: usize,
) -> Result<Vec<(usize, Mlp)>, ExperimentError> {
    let sizes = &cfg.sizes;
    let setting = sizes.fqi_settings()[index];
    let mut c = FqiConfig::paper(
        vec![setting.units; setting.layers],
        setting.learning_rate,
        cfg.convention,
    );
    c.net.fit.max_epochs = sizes.max_epochs;
    c.iterations = sizes.snapshots.iter().copied().max().unwrap_or(0);
    c.snapshots = sizes.snapshots.clone();
    c.speedups = cfg.speedups;
    Ok(fqi(&ctx.train, &c)?.snapshots)
}

/// Trains FQI setting `index` of the grid on the context's training block and scores each
/// snapshot with every estimator on one thread. `clock` gives the seconds the caller wants
/// costs in (thread CPU time in the CLI; wall time in [`run_main`]).
pub fn run_setting(
    ctx: &RunContext,
    cfg: &MainConfig,
    index: usize,
    clock: &dyn Fn() -> f64,
) -> Result<SettingResult, ExperimentError> {
    let sizes = &cfg.sizes;
    let conv = cfg.convention;
    let setting = sizes.fqi_settings()[index];
    let t = clock();
    let snapshots = fqi_snapshots(ctx, cfg, index)?;
    let fqi_seconds = clock() - t;
    let val = &ctx.val;
    let mut truth_seconds = 0.0;
    let mut candidates = Vec::with_capacity(snapshots.len());
    for (k, (iteration, q)) in snapshots.iter().enumerate() {
        let t = clock();
        let true_value = sepsis_true_value(&ctx.mdp, q, &ctx.rows)?;
        truth_seconds += clock() - t;
        let mut seconds = Vec::with_capacity(METHODS.len());
        let mut timed = |f: &mut dyn FnMut() -> Result<f64, NeuralError>| {
            let t = clock();
            let v = f();
            seconds.push(clock() - t);
            v
        };
        let t = clock();
        let greedy_x = greedy_actions(&q.predict(&val.x), 8);
        let greedy_next = greedy_actions(&q.predict(&val.x_next), 8);
        let greedy_init = greedy_actions(&q.predict(&val.x_init), 8);
        let greedy_seconds = clock() - t;
        let mut fqe_q = None;
        let f = timed(&mut || {
            let r = fqe(val, &ctx.f0, &greedy_next, &greedy_init, &ctx.fqe_cfg)?;
            let score = r.score;
            fqe_q = Some(r.q);
            Ok(score)
        })?;
        let w = timed(&mut || {
            Ok(wis(val, &ctx.slots, &ctx.probs, &greedy_x, cfg.eps, 0.99, 8)?.value)
        })?;
        let a = timed(&mut || Ok(am_score(&ctx.am, q, &val.x_init, sizes.am_horizon, 0.99)))?;
        let fq = fqe_q.expect("the FQE closure ran");
        let d = timed(&mut || {
            wdr(
                &fq, val, &ctx.slots, &ctx.probs, &greedy_x, cfg.eps, 0.99, conv,
            )
        })?;
        let v = timed(&mut || Ok(state_value_score(q, &val.x_init, &greedy_init, conv)))?;
        let e = timed(&mut || Ok(rms_tde(q, val, 0.99, conv)))?;
        // The greedy actions serve FQE, WIS and WDR alike: their cost is FQE's.
        seconds[0] += greedy_seconds;
        let spec = &sizes.grid()[index * sizes.snapshots.len() + k];
        debug_assert_eq!(spec.iteration, *iteration);
        candidates.push(CandidateResult {
            index: spec.index,
            layers: setting.layers,
            units: setting.units,
            learning_rate: setting.learning_rate,
            iteration: *iteration,
            true_value,
            scores: vec![f, w, a, d, v, -e],
            seconds,
        });
    }
    Ok(SettingResult {
        setting,
        fqi_seconds,
        truth_seconds,
        candidates,
    })
}

/// Ranking and selection metrics of a run from its settings' results (every setting of the
/// grid, in canonical order).
pub fn assemble(
    run: usize,
    sizes: &ScaleSizes,
    settings: &[SettingResult],
    seconds: PhaseSeconds,
) -> Result<RunReport, ExperimentError> {
    let cands: Vec<&CandidateResult> = settings.iter().flat_map(|s| &s.candidates).collect();
    let truth: Vec<f64> = cands.iter().map(|c| c.true_value).collect();
    let scores: Vec<Vec<f64>> = (0..METHODS.len())
        .map(|m| cands.iter().map(|c| c.scores[m]).collect())
        .collect();
    let methods = METHODS
        .iter()
        .zip(&scores)
        .map(|(m, s)| method_metrics(m, &truth, s))
        .collect::<Result<Vec<_>, _>>()?;
    let (fqe_s, wis_s) = (&scores[0], &scores[1]);
    let two_stage = sizes
        .alphas()
        .into_iter()
        .map(|a| {
            Ok((
                a,
                metrics::regret_of(&truth, metrics::two_stage(wis_s, fqe_s, a)?)?,
            ))
        })
        .collect::<Result<Vec<_>, MetricError>>()?;
    Ok(RunReport {
        run,
        k: cands.len(),
        average_score_regret: metrics::regret_of(&truth, metrics::average_score(wis_s, fqe_s)?)?,
        average_rank_regret: metrics::regret_of(&truth, metrics::average_rank(wis_s, fqe_s)?)?,
        true_values: truth,
        scores,
        methods,
        two_stage,
        seconds,
    })
}

/// Runs replication `run` of the main experiment in one go, the FQI settings spread over
/// `cfg.threads` threads; costs are wall seconds of each thread.
pub fn run_main(run: usize, cfg: &MainConfig) -> Result<RunReport, ExperimentError> {
    let ctx = prepare_run(run, cfg)?;
    let t = Instant::now();
    let wall = || t.elapsed().as_secs_f64();
    let indices: Vec<usize> = (0..cfg.sizes.fqi_settings().len()).collect();
    let settings = par_map(&indices, cfg.threads, |&i| run_setting(&ctx, cfg, i, &wall))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let seconds = PhaseSeconds::of(&ctx, &settings);
    assemble(run, &cfg.sizes, &settings, seconds)
}

impl PhaseSeconds {
    /// The phases of a run: data and shared models in wall seconds, the rest summed over the
    /// settings (by the clock they were measured with).
    pub fn of(ctx: &RunContext, settings: &[SettingResult]) -> Self {
        PhaseSeconds {
            data: ctx.data_seconds,
            shared_models: ctx.shared_seconds,
            fqi: settings.iter().map(|s| s.fqi_seconds).sum(),
            truth: settings.iter().map(|s| s.truth_seconds).sum(),
            estimators: settings
                .iter()
                .flat_map(|s| &s.candidates)
                .flat_map(|c| &c.seconds)
                .sum(),
        }
    }
}

/// Mean and population standard deviation (numpy's default, ddof = 0) of some values.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let m = values.iter().sum::<f64>() / n;
    let v = values.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, v.sqrt())
}
