//! AM re-run on one replication's candidates with other seeds of its own models and other
//! rollout horizons (spec §4.2's sensitivity grid H ∈ {1, 5, 10, 20, 50}).
//!
//! Why it exists: in the reproduction AM ranks the candidates well below the paper's
//! Spearman ρ (0.66 ± 0.08) while FQE and WIS match or beat theirs. The paper fits AM's two
//! networks once per run, with TF seed 0, and reports that AM's regret was the same at every
//! horizon in every run. This measures both on our side: how much of AM's ρ is the luck of
//! one model seed, and whether our rollouts are as insensitive to H as the paper's were.
//! The candidates, data and estimator are the main experiment's own (the default seed at the
//! scale's horizon gives the run file's AM scores bit for bit).

use serde::{Deserialize, Serialize};

use super::{fqi_snapshots, net, par_map, ExperimentError, MainConfig, RunContext};
use crate::metrics;
use crate::neural::{am_score, fit_am, sepsis_true_value, AmModels};
use crate::nn::Mlp;

/// One candidate of the sensitivity study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmCandidate {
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
}

/// AM with the models of one seed, rolled out to one horizon, over every candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmCell {
    /// Seed of the AM models' initialisation and of their fits' shuffles (0 is the main
    /// experiment's).
    pub seed: u64,
    /// Rollout horizon H.
    pub horizon: usize,
    /// Spearman ρ of the scores against the true values (none when the scores are constant).
    pub spearman: Option<f64>,
    /// Regret of AM's pick.
    pub regret1: f64,
    /// Regret@5.
    pub regret5: f64,
    /// AM's score of each candidate, in [`AmSensitivity::candidates`] order.
    pub scores: Vec<f64>,
}

/// The study: every candidate, and one cell per (seed, horizon).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmSensitivity {
    /// The replication.
    pub run: usize,
    /// The candidates in canonical order.
    pub candidates: Vec<AmCandidate>,
    /// Seed-major, then horizon in the order asked for.
    pub cells: Vec<AmCell>,
}

/// AM's models fitted with `seed` on the context's validation block, exactly as the main
/// experiment fits them with seed 0.
fn models_of_seed(
    ctx: &RunContext,
    cfg: &MainConfig,
    seed: u64,
) -> Result<AmModels, ExperimentError> {
    let mut aux = net(cfg.sizes.aux_units, 1e-3, cfg.sizes.max_epochs);
    aux.init_seed = seed;
    aux.fit.shuffle_seed = seed;
    Ok(fit_am(&ctx.val, 8, cfg.convention, &aux)?)
}

/// Trains the grid's FQI settings (in parallel over `cfg.threads`), computes every snapshot's
/// true value, fits AM's models once per seed and scores every candidate at every horizon.
pub fn am_sensitivity(
    ctx: &RunContext,
    cfg: &MainConfig,
    seeds: &[u64],
    horizons: &[usize],
) -> Result<AmSensitivity, ExperimentError> {
    let settings = cfg.sizes.fqi_settings();
    let indices: Vec<usize> = (0..settings.len()).collect();
    let trained = par_map(&indices, cfg.threads, |&i| -> Result<_, ExperimentError> {
        let mut out = Vec::new();
        for (iteration, q) in fqi_snapshots(ctx, cfg, i)? {
            let true_value = sepsis_true_value(&ctx.mdp, &q, &ctx.rows)?;
            out.push((iteration, true_value, q));
        }
        Ok(out)
    });
    let grid = cfg.sizes.grid();
    let mut candidates = Vec::new();
    let mut policies: Vec<Mlp> = Vec::new();
    for (i, per_setting) in trained.into_iter().enumerate() {
        let setting = settings[i];
        for (k, (iteration, true_value, q)) in per_setting?.into_iter().enumerate() {
            candidates.push(AmCandidate {
                index: grid[i * cfg.sizes.snapshots.len() + k].index,
                layers: setting.layers,
                units: setting.units,
                learning_rate: setting.learning_rate,
                iteration,
                true_value,
            });
            policies.push(q);
        }
    }
    let models = par_map(seeds, cfg.threads, |&s| models_of_seed(ctx, cfg, s))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let truth: Vec<f64> = candidates.iter().map(|c| c.true_value).collect();
    let pairs: Vec<(usize, usize)> = (0..seeds.len())
        .flat_map(|m| (0..policies.len()).map(move |c| (m, c)))
        .collect();
    // One rollout per (seed, candidate, horizon): the sums of a shorter horizon are a prefix
    // of a longer one's, but recomputing keeps the estimator the main experiment calls.
    let scores = par_map(&pairs, cfg.threads, |&(m, c)| -> Vec<f64> {
        horizons
            .iter()
            .map(|&h| am_score(&models[m], &policies[c], &ctx.val.x_init, h, 0.99))
            .collect()
    });
    let mut cells = Vec::with_capacity(seeds.len() * horizons.len());
    for (m, &seed) in seeds.iter().enumerate() {
        for (j, &horizon) in horizons.iter().enumerate() {
            let s: Vec<f64> = (0..policies.len())
                .map(|c| scores[m * policies.len() + c][j])
                .collect();
            let k = s.len();
            cells.push(AmCell {
                seed,
                horizon,
                spearman: metrics::spearman(&truth, &s).ok().filter(|r| r.is_finite()),
                regret1: metrics::regret_at(&truth, &s, 1)?,
                regret5: metrics::regret_at(&truth, &s, 5.min(k))?,
                scores: s,
            });
        }
    }
    Ok(AmSensitivity {
        run: ctx.run,
        candidates,
        cells,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Convention;
    use crate::neural::experiment::{prepare_run, run_setting, ScaleSizes};
    use crate::neural::Speedups;

    fn smoke() -> MainConfig {
        MainConfig {
            sizes: ScaleSizes::smoke(),
            convention: Convention::TangWiens2021,
            speedups: Speedups::exact(),
            threads: 2,
            eps: 0.01,
        }
    }

    #[test]
    fn seed_zero_at_the_scales_horizon_is_the_main_experiments_am() {
        let cfg = smoke();
        let ctx = prepare_run(0, &cfg).unwrap();
        let h = cfg.sizes.am_horizon;
        let study = am_sensitivity(&ctx, &cfg, &[0, 1], &[1, h]).unwrap();
        let clock = || 0.0;
        let main: Vec<_> = (0..cfg.sizes.fqi_settings().len())
            .flat_map(|i| run_setting(&ctx, &cfg, i, &clock).unwrap().candidates)
            .collect();
        assert_eq!(study.candidates.len(), main.len());
        for (c, m) in study.candidates.iter().zip(&main) {
            assert_eq!((c.index, c.iteration), (m.index, m.iteration));
            assert_eq!(c.true_value.to_bits(), m.true_value.to_bits());
        }
        assert_eq!(study.cells.len(), 4);
        let cell = |seed, horizon| {
            study
                .cells
                .iter()
                .find(|c| c.seed == seed && c.horizon == horizon)
                .unwrap()
        };
        let am: Vec<u64> = main.iter().map(|m| m.scores[2].to_bits()).collect();
        let seed0: Vec<u64> = cell(0, h).scores.iter().map(|s| s.to_bits()).collect();
        assert_eq!(seed0, am, "seed 0 at H = {h} is the run's AM");
        // Another seed fits other models, so other scores; the metrics are the scores'.
        assert_ne!(cell(1, h).scores, cell(0, h).scores);
        assert_ne!(cell(0, 1).scores, cell(0, h).scores);
        let truth: Vec<f64> = study.candidates.iter().map(|c| c.true_value).collect();
        for c in &study.cells {
            assert_eq!(c.spearman, metrics::spearman(&truth, &c.scores).ok());
            assert_eq!(c.regret1, metrics::regret_at(&truth, &c.scores, 1).unwrap());
        }
    }
}
