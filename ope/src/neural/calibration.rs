//! Calibration of the bootstrap intervals and of the selection rules on the neural path, at a
//! reduced scale: the tabular experiment's question ([`crate::tabular::calibration`]) asked of
//! the estimators the neural studies run.
//!
//! Per dataset (seed `s`): training and validation episodes of the behaviour policy from their
//! own streams (the tabular experiment's), neural FQI of one hidden layer per learning rate
//! (candidates: its snapshots), the behaviour model, AM's models and FQE's networks of one
//! hidden layer of `aux_units`, every candidate scored on the validation data by WIS, AM, FQE
//! and WDR-FQE with the paired bootstrap a study runs (seeded by `s`), and optionally FQE
//! refitted on `fqe_refits` bootstrap resamples of the validation episodes
//! ([`crate::uncertainty::resample_dataset`], the resampling the service's refit jobs use).
//! True values are exact, from the simulator's MDP. The summary (coverage, good picks per rule)
//! is the tabular experiment's.
//!
//! It exists because the neural estimators' errors are not the tabular ones: FQE's fit adds
//! variance that its initial-state bootstrap cannot see, and this is where that is measured.

use serde::Serialize;

use super::experiment::{par_map, ExperimentError};
use super::fqi::{fqi, FqiConfig};
use super::rows::{greedy_actions, EpisodeSlots};
use super::{
    am_score, am_values, fit_am, fit_behaviour, fqe, initial_state_values, sepsis_feature_rows,
    sepsis_true_value, wdr, wdr_terms, wis, wis_episode_terms, FqeConfig, FqeShared, NetSettings,
    NeuralError,
};
use crate::dataset::{Convention, Dataset};
use crate::nn::{FitConfig, Mlp};
use crate::sepsis::{self, Behavior, GenerateOptions, SepsisMdp};
use crate::tabular::calibration::{summarize_estimator, EstimatorResult, Scored, SeedResult};
use crate::uncertainty::{mean_replicates, resample_dataset, summarize, wis_replicates, Resamples};

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NeuralCalibrationOptions {
    /// Independent datasets (seeds `0..seeds`).
    pub seeds: u32,
    /// Training episodes per dataset.
    pub train_episodes: u64,
    /// Validation episodes per dataset.
    pub validation_episodes: u64,
    /// Behaviour policy of both datasets, in the CLI spelling (`random`, `epsilon-greedy:0.2`).
    pub behavior: String,
    /// Units of the candidates' single hidden layer.
    pub units: usize,
    /// FQI learning rates (one FQI run each).
    pub learning_rates: Vec<f64>,
    /// FQI iterations kept as candidates, ascending.
    pub snapshots: Vec<usize>,
    /// Units of the single hidden layer of the behaviour, AM and FQE networks.
    pub aux_units: usize,
    /// Most epochs of every fit.
    pub max_epochs: usize,
    /// FQE iterations.
    pub horizon: usize,
    /// AM rollout length.
    pub am_horizon: usize,
    /// Bootstrap replicates.
    pub replicates: usize,
    /// FQE refits on bootstrap resamples of the validation episodes (0: none).
    pub fqe_refits: usize,
    /// Softening of the greedy candidates in the ratios (a study's `selection.epsilon`).
    pub epsilon: f64,
    /// Nominal interval level.
    pub level: f64,
    /// A pick within this of the best true value counts as good.
    pub tolerance: f64,
    /// Data and estimator conventions.
    pub convention: Convention,
    /// Worker threads (over datasets).
    pub threads: usize,
}

impl NeuralCalibrationOptions {
    /// The reduced scale of the published run: 20 seeds × 1,000 validation episodes, K = 6
    /// (1 × 32 units, learning rates {1e-3, 1e-4}, snapshots {1, 2, 4}), 1 × 32 auxiliaries,
    /// 20 epochs, FQE H = 10, 200 replicates, 20 refits.
    pub fn reduced() -> Self {
        NeuralCalibrationOptions {
            seeds: 20,
            train_episodes: 1_000,
            validation_episodes: 1_000,
            behavior: "random".into(),
            units: 32,
            learning_rates: vec![1e-3, 1e-4],
            snapshots: vec![1, 2, 4],
            aux_units: 32,
            max_epochs: 20,
            horizon: 10,
            am_horizon: 10,
            replicates: 200,
            fqe_refits: 20,
            epsilon: 0.01,
            level: 0.9,
            tolerance: 0.05,
            convention: Convention::Native,
            threads: 1,
        }
    }

    /// Candidates per dataset.
    pub fn candidates(&self) -> usize {
        self.learning_rates.len() * self.snapshots.len()
    }
}

/// The experiment's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NeuralCalibrationReport {
    /// What was run.
    pub options: NeuralCalibrationOptions,
    /// Candidates per dataset.
    pub candidates: usize,
    /// Per estimator, in [`crate::tabular::calibration::ESTIMATORS`] order.
    pub estimators: Vec<EstimatorResult>,
}

fn bad(m: &'static str) -> ExperimentError {
    ExperimentError::Neural(NeuralError::Config(m))
}

fn check(o: &NeuralCalibrationOptions) -> Result<Behavior, ExperimentError> {
    if o.seeds == 0 || o.train_episodes == 0 || o.validation_episodes == 0 {
        return Err(bad(
            "calibration needs at least 1 seed and 1 episode of each kind",
        ));
    }
    if o.replicates < 2 || o.fqe_refits == 1 {
        return Err(bad(
            "calibration needs at least 2 replicates (and 0 or at least 2 FQE refits)",
        ));
    }
    if !(o.level > 0.0 && o.level < 1.0) {
        return Err(bad("the level must be in (0, 1)"));
    }
    if o.units == 0 || o.aux_units == 0 || o.max_epochs == 0 || o.horizon == 0 {
        return Err(bad(
            "networks, epochs and the FQE horizon must be at least 1",
        ));
    }
    if o.learning_rates.is_empty()
        || o.snapshots.is_empty()
        || o.snapshots.windows(2).any(|w| w[1] <= w[0])
        || o.snapshots[0] == 0
    {
        return Err(bad(
            "calibration needs learning rates and strictly ascending snapshots ≥ 1",
        ));
    }
    Behavior::parse(&o.behavior).map_err(|_| bad("unknown behaviour policy"))
}

fn scored(score: f64, replicates: Vec<f64>, level: f64) -> Result<Scored, ExperimentError> {
    let i = summarize(&replicates, level).ok_or_else(|| bad("a non-finite bootstrap replicate"))?;
    Ok(Scored {
        score,
        lower: i.lower,
        upper: i.upper,
        replicates,
    })
}

fn net(units: usize, max_epochs: usize) -> NetSettings {
    let mut n = NetSettings::one_layer(units, 1e-3);
    n.fit = FitConfig {
        max_epochs,
        ..n.fit
    };
    n
}

fn dataset(
    mdp: &SepsisMdp,
    behavior: &Behavior,
    seed: u32,
    episodes: u64,
    convention: Convention,
) -> Result<Dataset, ExperimentError> {
    Ok(sepsis::generate(
        mdp,
        &GenerateOptions {
            behavior: behavior.clone(),
            episodes,
            seed,
            skip: 0,
            convention,
        },
    )?)
}

fn run_seed(
    mdp: &SepsisMdp,
    behavior: &Behavior,
    s: u32,
    o: &NeuralCalibrationOptions,
) -> Result<SeedResult, ExperimentError> {
    let conv = o.convention;
    let train_ds = dataset(mdp, behavior, 2 * s + 1, o.train_episodes, conv)?;
    let val_ds = dataset(mdp, behavior, 2 * s + 2, o.validation_episodes, conv)?;
    let (gamma, n_actions) = (val_ds.gamma, val_ds.n_actions);
    let train = sepsis::nn_transitions(&train_ds, conv);
    let val = sepsis::nn_transitions(&val_ds, conv);

    // Candidates: the snapshots of one FQI run per learning rate.
    let mut candidates: Vec<Mlp> = Vec::with_capacity(o.candidates());
    for &lr in &o.learning_rates {
        let mut c = FqiConfig::paper(vec![o.units], lr, conv);
        c.net.fit.max_epochs = o.max_epochs;
        c.iterations = o.snapshots.iter().copied().max().unwrap_or(0);
        c.snapshots = o.snapshots.clone();
        c.gamma = gamma;
        c.n_actions = n_actions;
        c.seed = u64::from(s);
        candidates.extend(fqi(&train, &c)?.snapshots.into_iter().map(|(_, q)| q));
    }

    let aux = net(o.aux_units, o.max_epochs);
    let behaviour = fit_behaviour(&val, n_actions, &aux)?;
    let probs = behaviour.probs(&val.x);
    let slots = EpisodeSlots::new(&val, conv);
    let am = fit_am(&val, n_actions, conv, &aux)?;
    let mut fqe_cfg = FqeConfig::paper(conv);
    fqe_cfg.net = aux;
    fqe_cfg.iterations = o.horizon;
    fqe_cfg.gamma = gamma;
    fqe_cfg.n_actions = n_actions;
    fqe_cfg.seed = u64::from(s);
    let f0 = FqeShared::new(&val, &fqe_cfg)?;
    let res = Resamples::new(slots.episodes.len(), o.replicates, u64::from(s));
    let feature_rows = sepsis_feature_rows();

    let mut truth = Vec::with_capacity(candidates.len());
    let mut per_estimator: Vec<Vec<Scored>> = (0..5).map(|_| Vec::new()).collect();
    for q in &candidates {
        truth.push(sepsis_true_value(mdp, q, &feature_rows)?);
        let greedy_x = greedy_actions(&q.predict(&val.x), n_actions);
        let greedy_next = greedy_actions(&q.predict(&val.x_next), n_actions);
        let greedy_init = greedy_actions(&q.predict(&val.x_init), n_actions);
        // WIS; an undefined replicate is 0, as the worker scores it.
        let w = wis(&val, &slots, &probs, &greedy_x, o.epsilon, gamma, n_actions)?;
        let (weights, returns) =
            wis_episode_terms(&val, &slots, &probs, &greedy_x, o.epsilon, gamma, n_actions)?;
        let reps = wis_replicates(&weights, &returns, &res, 0.0);
        per_estimator[0].push(scored(w.value, reps, o.level)?);
        // AM and FQE: the bootstrap over initial states, the fitted model held fixed.
        let am_point = am_score(&am, q, &val.x_init, o.am_horizon, gamma);
        let am_vals = am_values(&am, q, &val.x_init, o.am_horizon, gamma);
        per_estimator[1].push(scored(am_point, mean_replicates(&am_vals, &res), o.level)?);
        let r = fqe(&val, &f0, &greedy_next, &greedy_init, &fqe_cfg)?;
        let v0 = initial_state_values(&r.q, &val.x_init, &greedy_init, conv);
        per_estimator[2].push(scored(r.score, mean_replicates(&v0, &res), o.level)?);
        // WDR-FQE: the episode bootstrap.
        let point = wdr(
            &r.q, &val, &slots, &probs, &greedy_x, o.epsilon, gamma, conv,
        )?;
        let terms = wdr_terms(
            &r.q, &val, &slots, &probs, &greedy_x, o.epsilon, gamma, conv,
        )?;
        per_estimator[3].push(scored(point, terms.replicates(&res), o.level)?);
        if o.fqe_refits > 0 {
            per_estimator[4].push(Scored {
                score: r.score,
                lower: 0.0,
                upper: 0.0,
                replicates: Vec::with_capacity(o.fqe_refits),
            });
        }
    }
    if o.fqe_refits > 0 {
        // Refits: FQE fitted again on each of the first `fqe_refits` paired resamples, every
        // candidate on the same resample (what a study's refit jobs compute).
        let refit_res = Resamples::new(slots.episodes.len(), o.fqe_refits, u64::from(s));
        for counts in refit_res.rows() {
            let tr = sepsis::nn_transitions(&resample_dataset(&val_ds, counts), conv);
            let shared = FqeShared::new(&tr, &fqe_cfg)?;
            for (q, est) in candidates.iter().zip(per_estimator[4].iter_mut()) {
                let next = greedy_actions(&q.predict(&tr.x_next), n_actions);
                let init = greedy_actions(&q.predict(&tr.x_init), n_actions);
                est.replicates
                    .push(fqe(&tr, &shared, &next, &init, &fqe_cfg)?.score);
            }
        }
        for est in &mut per_estimator[4] {
            let i =
                summarize(&est.replicates, o.level).ok_or_else(|| bad("a non-finite FQE refit"))?;
            (est.lower, est.upper) = (i.lower, i.upper);
        }
    } else {
        per_estimator.truncate(4);
    }
    Ok(SeedResult {
        truth,
        per_estimator,
    })
}

/// Runs the experiment (datasets spread over `threads`; the figures do not depend on it).
pub fn run(o: &NeuralCalibrationOptions) -> Result<NeuralCalibrationReport, ExperimentError> {
    let behavior = check(o)?;
    let mdp = SepsisMdp::new();
    let seeds: Vec<u32> = (0..o.seeds).collect();
    let results = par_map(&seeds, o.threads, |&s| run_seed(&mdp, &behavior, s, o))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let n_estimators = if o.fqe_refits > 0 { 5 } else { 4 };
    let estimators = crate::tabular::calibration::ESTIMATORS[..n_estimators]
        .iter()
        .enumerate()
        .map(|(e, &name)| summarize_estimator(e, name, &results, o.tolerance))
        .collect();
    Ok(NeuralCalibrationReport {
        options: o.clone(),
        candidates: o.candidates(),
        estimators,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> NeuralCalibrationOptions {
        NeuralCalibrationOptions {
            seeds: 2,
            train_episodes: 60,
            validation_episodes: 60,
            units: 8,
            learning_rates: vec![1e-3],
            snapshots: vec![1, 2],
            aux_units: 8,
            max_epochs: 2,
            horizon: 2,
            am_horizon: 2,
            replicates: 20,
            fqe_refits: 3,
            threads: 2,
            ..NeuralCalibrationOptions::reduced()
        }
    }

    #[test]
    fn counts_add_up_and_the_run_is_seeded() {
        let o = tiny();
        let r = run(&o).unwrap();
        assert_eq!(r.candidates, 2);
        let names: Vec<_> = r.estimators.iter().map(|e| e.estimator).collect();
        assert_eq!(names, crate::tabular::calibration::ESTIMATORS);
        for e in &r.estimators {
            assert_eq!(e.intervals, 2 * 2, "{}", e.estimator);
            assert!(e.covered <= e.intervals && e.mean_width >= 0.0);
            assert_eq!(e.rules.len(), 3);
        }
        // The refits move FQE's fit, the initial-state bootstrap holds it fixed.
        let width = |n| r.estimators.iter().find(|e| e.estimator == n).unwrap();
        assert!(width("fqe_refit").mean_width > 0.0);
        let again = run(&NeuralCalibrationOptions { threads: 1, ..o }).unwrap();
        assert_eq!(again.estimators, r.estimators);
        assert!(run(&NeuralCalibrationOptions {
            snapshots: vec![2, 1],
            ..tiny()
        })
        .is_err());
    }
}
