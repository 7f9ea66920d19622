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
//!
//! One variant is not the paper's: [`ActionsAt::NearestState`] takes the candidate's action at
//! the real sepsis state nearest each rollout state, the very policy the exact true value
//! evaluates, instead of the network's greedy action at the continuous state. The rollouts
//! leave the data's one-hot states at the first step, where two networks that agree on every
//! real state can act differently; the variant measures how much of AM's ranking error is
//! that, and how much its learned dynamics and reward.

use serde::{Deserialize, Serialize};

use super::{fqi_snapshots, net, par_map, ExperimentError, MainConfig, RunContext};
use crate::metrics;
use crate::neural::{
    am_score, am_values_with, fit_am, sepsis_greedy_policy, sepsis_true_value, AmModels,
};
use crate::nn::Mlp;
use crate::sepsis::{FEATURE_DIM, N_REAL_STATES};

/// Where a rollout asks the candidate for its action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionsAt {
    /// The network's greedy action at the continuous rollout state (spec §4.2, the paper).
    Network,
    /// The greedy action at the real state whose features are nearest (squared distance, first
    /// minimum): the candidate's policy as the true value sees it.
    NearestState,
}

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
    /// Where the rollouts took the candidate's actions.
    pub actions_at: ActionsAt,
    /// Spearman ρ of the scores against the true values (none when the scores are constant).
    pub spearman: Option<f64>,
    /// Regret of AM's pick.
    pub regret1: f64,
    /// Regret@5.
    pub regret5: f64,
    /// AM's score of each candidate, in [`AmSensitivity::candidates`] order.
    pub scores: Vec<f64>,
}

/// The study: every candidate, and one cell per (seed, action variant, horizon).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmSensitivity {
    /// The replication.
    pub run: usize,
    /// The candidates in canonical order.
    pub candidates: Vec<AmCandidate>,
    /// Seed-major, then the action variant, then horizon, each in the order asked for.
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

/// The index of the real state whose features are nearest `x` (squared distance, first
/// minimum), from the 1440 × 21 feature rows.
fn nearest_state(rows: &[f32], x: &[f32]) -> usize {
    let mut best = (f32::INFINITY, 0);
    for (i, r) in rows.chunks_exact(FEATURE_DIM).enumerate() {
        let d: f32 = r.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum();
        if d < best.0 {
            best = (d, i);
        }
    }
    best.1
}

/// AM's mean rollout return of one candidate with its actions taken as `at` says.
fn score(
    ctx: &RunContext,
    models: &AmModels,
    q: &Mlp,
    at: ActionsAt,
    horizon: usize,
) -> Result<f64, ExperimentError> {
    match at {
        ActionsAt::Network => Ok(am_score(models, q, &ctx.val.x_init, horizon, 0.99)),
        ActionsAt::NearestState => {
            let policy = sepsis_greedy_policy(q, &ctx.rows);
            debug_assert!(policy.len() > N_REAL_STATES);
            let act = |x: &[f32]| -> Result<Vec<u32>, String> {
                Ok(x.chunks_exact(FEATURE_DIM)
                    .map(|row| policy[nearest_state(&ctx.rows, row)])
                    .collect())
            };
            let v = am_values_with(models, &ctx.val.x_init, horizon, 0.99, act)
                .map_err(crate::neural::NeuralError::Transitions)?;
            Ok(v.iter().sum::<f64>() / v.len().max(1) as f64)
        }
    }
}

/// Trains the grid's FQI settings (in parallel over `cfg.threads`), computes every snapshot's
/// true value, fits AM's models once per seed and scores every candidate at every horizon,
/// its actions taken as each of `actions_at` says.
pub fn am_sensitivity(
    ctx: &RunContext,
    cfg: &MainConfig,
    seeds: &[u64],
    actions_at: &[ActionsAt],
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
    let mut keys = Vec::new();
    for m in 0..seeds.len() {
        for &at in actions_at {
            for (c, _) in policies.iter().enumerate() {
                keys.push((m, at, c));
            }
        }
    }
    // One rollout per (seed, variant, candidate, horizon): the sums of a shorter horizon are a
    // prefix of a longer one's, but recomputing keeps the estimator the main experiment calls.
    let scores = par_map(&keys, cfg.threads, |&(m, at, c)| {
        horizons
            .iter()
            .map(|&h| score(ctx, &models[m], &policies[c], at, h))
            .collect::<Result<Vec<f64>, _>>()
    })
    .into_iter()
    .collect::<Result<Vec<_>, _>>()?;
    let n = policies.len();
    let mut cells = Vec::with_capacity(keys.len() / n.max(1) * horizons.len());
    for (block, chunk) in scores.chunks(n.max(1)).enumerate() {
        let (m, at, _) = keys[block * n];
        for (j, &horizon) in horizons.iter().enumerate() {
            let s: Vec<f64> = chunk.iter().map(|per_h| per_h[j]).collect();
            let k = s.len();
            cells.push(AmCell {
                seed: seeds[m],
                horizon,
                actions_at: at,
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
    fn the_nearest_state_of_a_real_state_is_itself() {
        let rows = crate::neural::sepsis_feature_rows();
        for i in [0, 1, 17, 600, N_REAL_STATES - 1] {
            let x = &rows[i * FEATURE_DIM..(i + 1) * FEATURE_DIM];
            assert_eq!(nearest_state(&rows, x), i);
        }
        let mut off = rows[5 * FEATURE_DIM..6 * FEATURE_DIM].to_vec();
        off[0] += 0.1;
        assert_eq!(
            nearest_state(&rows, &off),
            5,
            "a small step keeps the state"
        );
    }

    #[test]
    fn seed_zero_at_the_scales_horizon_is_the_main_experiments_am() {
        let cfg = smoke();
        let ctx = prepare_run(0, &cfg).unwrap();
        let h = cfg.sizes.am_horizon;
        let both = [ActionsAt::Network, ActionsAt::NearestState];
        let study = am_sensitivity(&ctx, &cfg, &[0, 1], &both, &[1, h]).unwrap();
        let clock = || 0.0;
        let main: Vec<_> = (0..cfg.sizes.fqi_settings().len())
            .flat_map(|i| run_setting(&ctx, &cfg, i, &clock).unwrap().candidates)
            .collect();
        assert_eq!(study.candidates.len(), main.len());
        for (c, m) in study.candidates.iter().zip(&main) {
            assert_eq!((c.index, c.iteration), (m.index, m.iteration));
            assert_eq!(c.true_value.to_bits(), m.true_value.to_bits());
        }
        assert_eq!(study.cells.len(), 8);
        let find = |seed, at, horizon| {
            study
                .cells
                .iter()
                .find(|c| c.seed == seed && c.actions_at == at && c.horizon == horizon)
                .unwrap()
        };
        let cell = |seed, horizon| find(seed, ActionsAt::Network, horizon);
        let am: Vec<u64> = main.iter().map(|m| m.scores[2].to_bits()).collect();
        let seed0: Vec<u64> = cell(0, h).scores.iter().map(|s| s.to_bits()).collect();
        assert_eq!(seed0, am, "seed 0 at H = {h} is the run's AM");
        // Another seed fits other models, so other scores; the metrics are the scores'.
        assert_ne!(cell(1, h).scores, cell(0, h).scores);
        assert_ne!(cell(0, 1).scores, cell(0, h).scores);
        // At a real state the nearest real state is itself: a one-step rollout acts as the
        // network does from the (real) initial states, so only the reward after it counts.
        for seed in [0, 1] {
            let (a, b) = (cell(seed, 1), find(seed, ActionsAt::NearestState, 1));
            assert_eq!(a.scores, b.scores, "H = 1 acts at the initial states");
        }
        assert_ne!(
            find(0, ActionsAt::NearestState, h).scores,
            cell(0, h).scores,
            "off the real states the variants act differently"
        );
        let truth: Vec<f64> = study.candidates.iter().map(|c| c.true_value).collect();
        for c in &study.cells {
            assert_eq!(c.spearman, metrics::spearman(&truth, &c.scores).ok());
            assert_eq!(c.regret1, metrics::regret_at(&truth, &c.scores, 1).unwrap());
        }
    }
}
