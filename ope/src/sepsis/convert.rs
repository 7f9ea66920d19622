//! Turning simulator output into datasets, and the reference's row views of them (§2.3).
//!
//! Generation writes one [`Dataset`] in either convention. The views take any sepsis dataset
//! (native or reference-shaped) and build the reference's tabular rows and neural feature
//! matrices, so a native dataset can be fitted with the reference's rules too.

use super::sampler::{Behavior, RawEpisode, Sampler};
use super::state::{features, state_class, StateClass, DEATH, DISCHARGE, FEATURE_DIM, MAX_STEPS};
use super::{SepsisError, SepsisMdp, GAMMA, N_ACTIONS, N_STATES};
use crate::dataset::{
    Convention, Dataset, Episode, EpisodeEnd, Step, TabularRow, Transitions, SCHEMA_VERSION,
};
use crate::nn::CancelToken;

/// What to generate: the behaviour policy, which slice of which seed's stream, and how to
/// record it.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    /// The behaviour policy.
    pub behavior: Behavior,
    /// Number of episodes to keep.
    pub episodes: u64,
    /// `np.random.seed` of the stream.
    pub seed: u32,
    /// Episodes `0..skip` of the stream are simulated and discarded.
    pub skip: u64,
    /// Dataset convention.
    pub convention: Convention,
}

/// Simulates episodes `skip .. skip + episodes` of the seed's stream.
pub fn simulate(
    mdp: &SepsisMdp,
    behavior: &Behavior,
    seed: u32,
    skip: u64,
    episodes: u64,
) -> Result<Vec<RawEpisode>, SepsisError> {
    let table = behavior.table(mdp)?;
    let mut sampler = Sampler::new(seed, &table)?;
    sampler.skip(skip);
    Ok((0..episodes).map(|_| sampler.next_episode()).collect())
}

/// Generates a dataset as the options say.
pub fn generate(mdp: &SepsisMdp, options: &GenerateOptions) -> Result<Dataset, SepsisError> {
    generate_cancellable(mdp, options, &CancelToken::new())
}

/// Episodes simulated between two looks at the cancel token (a few milliseconds).
const CANCEL_CHECK_EPISODES: u64 = 4_096;

/// [`generate`], returning [`SepsisError::Cancelled`] soon after `cancel` is set (it is
/// looked at every few thousand episodes, skipped or kept), so a caller that no longer wants
/// the dataset (its client left) stops paying for it. Same options, same dataset.
pub fn generate_cancellable(
    mdp: &SepsisMdp,
    options: &GenerateOptions,
    cancel: &CancelToken,
) -> Result<Dataset, SepsisError> {
    let table = options.behavior.table(mdp)?;
    let mut sampler = Sampler::new(options.seed, &table)?;
    let check = || {
        if cancel.is_cancelled() {
            Err(SepsisError::Cancelled)
        } else {
            Ok(())
        }
    };
    let mut left = options.skip;
    while left > 0 {
        check()?;
        let n = left.min(CANCEL_CHECK_EPISODES);
        sampler.skip(n);
        left -= n;
    }
    let mut raw = Vec::with_capacity(options.episodes.min(1 << 20) as usize);
    for i in 0..options.episodes {
        if i % CANCEL_CHECK_EPISODES == 0 {
            check()?;
        }
        raw.push(sampler.next_episode());
    }
    check()?;
    Ok(to_dataset(&raw, options.convention))
}

/// The most steps one simulated episode is recorded with: native keeps the 20 simulator
/// steps and the state reached after them (21); tang-wiens-2021 at most 20 (an exit step is
/// written only after at most 19 actions).
pub fn max_episode_steps(convention: Convention) -> usize {
    match convention {
        Convention::Native => MAX_STEPS + 1,
        Convention::TangWiens2021 => MAX_STEPS,
    }
}

/// The longest canonical JSON a step of a simulated dataset can take, with its separating
/// comma: the widest state's features and index, an action and the longest reward (`-1.0`).
fn max_step_json_bytes() -> u64 {
    static BYTES: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *BYTES.get_or_init(|| {
        (0..N_STATES as u32)
            .map(|s| json_len(&step(s, Some(N_ACTIONS as u32 - 1), -1.0)))
            .max()
            .unwrap_or(0)
            + 1
    })
}

/// The longest canonical JSON of an episode's frame (`{"id":…,"end":…,"steps":[]}`, the
/// widest id and end), with its separating comma.
fn max_episode_frame_json_bytes() -> u64 {
    let frame = Episode {
        id: u64::MAX,
        end: EpisodeEnd::Terminated,
        steps: Vec::new(),
    };
    json_len(&frame) + 1
}

fn json_len<T: serde::Serialize>(value: &T) -> u64 {
    // Plain structs of numbers and strings serialize without failing.
    serde_json::to_vec(value).map_or(0, |v| v.len() as u64)
}

/// An upper bound, in bytes, of the canonical JSON ([`Dataset::to_json_vec`]) of any dataset
/// of `episodes` simulated episodes in `convention`, whatever the behaviour, seed and skip:
/// every episode at [`max_episode_steps`] steps, each step as wide as the widest state makes
/// it. The coordinator checks it against its upload limit before simulating anything, so a
/// request too big to store is refused at once instead of after the simulation.
///
/// It is the worst case, not the typical size: sepsis episodes average 5 to 14 steps
/// (constant, uniform and ε-greedy behaviours), so real datasets are 1.5 to 4 times smaller
/// than this (2,935 bytes an episode, native).
pub fn json_size_bound(episodes: u64, convention: Convention) -> u64 {
    json_len(&empty_dataset())
        .saturating_add(episodes.saturating_mul(episode_json_bound(convention)))
}

/// The bound of [`json_size_bound`] for one episode, separator included.
fn episode_json_bound(convention: Convention) -> u64 {
    max_episode_frame_json_bytes() + max_episode_steps(convention) as u64 * max_step_json_bytes()
}

/// The most episodes whose [`json_size_bound`] is within `limit` bytes: that many are sure to
/// fit, whatever the stream gives.
pub fn episodes_within(limit: u64, convention: Convention) -> u64 {
    limit.saturating_sub(json_len(&empty_dataset())) / episode_json_bound(convention)
}

/// An empty dataset with the sepsis header (feature_dim 21, 8 actions, γ 0.99, 1442 states).
pub fn empty_dataset() -> Dataset {
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: FEATURE_DIM,
        n_actions: N_ACTIONS,
        gamma: GAMMA,
        n_states: Some(N_STATES),
        feature_names: Vec::new(),
        episodes: Vec::new(),
    }
}

fn step(state: u32, action: Option<u32>, reward: f64) -> Step {
    Step {
        features: features(state).to_vec(),
        state: Some(state),
        action,
        reward,
        propensity: None,
    }
}

/// Records raw episodes in a convention.
///
/// - Native: every simulator step; a terminal-type state reached is an action-less exit step
///   carrying ±1 (`Terminated`); an episode with no terminal state in 20 steps is `Truncated`
///   and ends with its 21st state as an action-less step with reward 0.
/// - tang-wiens-2021: the §2.3 CSV rows: terminated with `L ≤ 19` → `L` steps plus the exit
///   step; otherwise (a terminal at `L = 20` included, its reward dropped) the first 20 steps
///   with actions, `Truncated`.
pub fn to_dataset(raw: &[RawEpisode], convention: Convention) -> Dataset {
    let mut dataset = empty_dataset();
    dataset.episodes = raw
        .iter()
        .map(|ep| {
            let l = ep.len();
            let mut steps: Vec<Step> = (0..l)
                .map(|t| step(ep.states[t], Some(ep.actions[t]), 0.0))
                .collect();
            let terminated = ep.outcome != 0;
            let end = match convention {
                Convention::Native => {
                    steps.push(step(ep.states[l], None, ep.outcome as f64));
                    if terminated {
                        EpisodeEnd::Terminated
                    } else {
                        EpisodeEnd::Truncated
                    }
                }
                Convention::TangWiens2021 => {
                    if terminated && l < MAX_STEPS {
                        steps.push(step(ep.states[l], None, ep.outcome as f64));
                        EpisodeEnd::Terminated
                    } else {
                        EpisodeEnd::Truncated
                    }
                }
            };
            Episode {
                id: ep.id,
                end,
                steps,
            }
        })
        .collect();
    dataset
}

/// Offset added to the episode ids of the `p`-th part of a concatenation, so that blocks
/// drawn from the same seed and range (same `pt_id`s) stay distinguishable.
pub const PART_ID_OFFSET: u64 = 1_000_000_000_000;

/// Concatenates datasets in order (the reference's "mixed" validation set is the first 5000
/// uniform episodes followed by the first 5000 ε-greedy ones). All must share the header.
/// Episode ids of part `p` are shifted by `p ·` [`PART_ID_OFFSET`] so they stay unique.
pub fn concatenate(parts: Vec<Dataset>) -> Result<Dataset, SepsisError> {
    let mut iter = parts.into_iter();
    let Some(mut out) = iter.next() else {
        return Ok(empty_dataset());
    };
    for (p, mut part) in iter.enumerate() {
        for ep in &mut part.episodes {
            ep.id += (p as u64 + 1) * PART_ID_OFFSET;
        }
        if part.feature_dim != out.feature_dim
            || part.n_actions != out.n_actions
            || part.gamma != out.gamma
            || part.n_states != out.n_states
        {
            return Err(SepsisError::IncompatibleDatasets);
        }
        out.episodes.extend(part.episodes);
    }
    Ok(out)
}

/// The reference's reading of one episode: the steps it keeps as rows and whether it counts
/// as terminated (only with an exit step after at most 19 actions).
struct ReferenceEpisode<'a> {
    /// Steps with an action, at most 20.
    acted: &'a [Step],
    /// The exit step of a terminated episode.
    exit: Option<&'a Step>,
}

fn acted_len(ep: &Episode) -> usize {
    ep.steps.iter().take_while(|s| s.action.is_some()).count()
}

fn reference_episode(ep: &Episode) -> ReferenceEpisode<'_> {
    let l = acted_len(ep);
    let exit = ep.steps.get(l);
    if ep.end == EpisodeEnd::Terminated && l < MAX_STEPS && exit.is_some() {
        ReferenceEpisode {
            acted: &ep.steps[..l],
            exit,
        }
    } else {
        ReferenceEpisode {
            acted: &ep.steps[..l.min(MAX_STEPS)],
            exit: None,
        }
    }
}

/// The absorbing state a terminal row leads to: by the class of its state when known, else
/// by the sign of its reward.
fn absorbing_after(step: &Step) -> u32 {
    match step.state.and_then(state_class) {
        Some(StateClass::DischargeType) => DISCHARGE,
        Some(StateClass::DeathType) => DEATH,
        _ if step.reward > 0.0 => DISCHARGE,
        _ => DEATH,
    }
}

/// The tabular rows (the reference's `*-features.csv` with `NextState`).
///
/// tang-wiens-2021: §2.3 exactly (a terminal at step 20 and any final observation of a
/// truncated episode dropped; its last row has no successor). Native: every acted step is a
/// row; a truncated episode's final observation supplies its last row's successor and is not
/// itself a row; exit steps are terminal rows leading to 1440 / 1441. Steps without a state
/// index give no row.
pub fn tabular_rows(dataset: &Dataset, convention: Convention) -> Vec<TabularRow> {
    let mut rows = Vec::new();
    for (e, ep) in dataset.episodes.iter().enumerate() {
        let (acted, exit, final_obs) = match convention {
            Convention::TangWiens2021 => {
                let r = reference_episode(ep);
                (r.acted, r.exit, None)
            }
            Convention::Native => {
                let l = acted_len(ep);
                let last = ep.steps.get(l);
                match ep.end {
                    EpisodeEnd::Terminated => (&ep.steps[..l], last, None),
                    EpisodeEnd::Truncated => (&ep.steps[..l], None, last),
                }
            }
        };
        let n = acted.len();
        for (t, s) in acted.iter().enumerate() {
            let Some(state) = s.state else { continue };
            let next = if t + 1 < n {
                acted[t + 1].state
            } else {
                exit.or(final_obs).and_then(|x| x.state)
            };
            rows.push(TabularRow {
                episode: e as u32,
                time: t as u32,
                state,
                action: s.action,
                reward: s.reward,
                next_state: next,
            });
        }
        if let Some(x) = exit {
            if let Some(state) = x.state {
                rows.push(TabularRow {
                    episode: e as u32,
                    time: n as u32,
                    state,
                    action: None,
                    reward: x.reward,
                    next_state: Some(absorbing_after(x)),
                });
            }
        }
    }
    rows
}

fn push_features(buf: &mut Vec<f32>, x: &[f32], d: usize) {
    let k = x.len().min(d);
    buf.extend_from_slice(&x[..k]);
    buf.resize(buf.len() + (d - k), 0.0);
}

/// The neural feature matrices.
///
/// tang-wiens-2021 (§2.3): a terminated episode gives its `L` real transitions plus 8 rows
/// `(x(s_L), a, ±1, 0)`, one per action; any other episode only its first 19 transitions;
/// `done = false` everywhere (the reference never masks). Native: the dataset's own
/// [`Dataset::transitions`].
pub fn nn_transitions(dataset: &Dataset, convention: Convention) -> Transitions {
    if convention == Convention::Native {
        return dataset.transitions();
    }
    let d = dataset.feature_dim;
    let mut out = Transitions {
        feature_dim: d,
        ..Transitions::default()
    };
    for ep in &dataset.episodes {
        out.episode_starts.push(out.actions.len());
        match ep.steps.first() {
            Some(first) => push_features(&mut out.x_init, &first.features, d),
            None => out.x_init.resize(out.x_init.len() + d, 0.0),
        }
        let r = reference_episode(ep);
        let n = r.acted.len();
        let real = if r.exit.is_some() {
            n
        } else {
            n.saturating_sub(1)
        };
        for t in 0..real {
            let s = &r.acted[t];
            let next = if t + 1 < n {
                &r.acted[t + 1]
            } else {
                r.exit
                    .expect("only terminated episodes use their exit step")
            };
            push_features(&mut out.x, &s.features, d);
            out.actions.push(s.action.unwrap_or(0));
            out.rewards.push(s.reward);
            push_features(&mut out.x_next, &next.features, d);
            out.done.push(false);
        }
        if let Some(x) = r.exit {
            for a in 0..dataset.n_actions as u32 {
                push_features(&mut out.x, &x.features, d);
                out.actions.push(a);
                out.rewards.push(x.reward);
                out.x_next.resize(out.x_next.len() + d, 0.0);
                out.done.push(false);
            }
        }
    }
    out
}

/// Counts a dataset is summarised by (`opesel sim generate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GenerationSummary {
    /// Episodes.
    pub episodes: usize,
    /// Simulator transitions taken (actions).
    pub sim_steps: usize,
    /// Rows of the reference tabular view.
    pub tabular_rows: usize,
    /// Rows of the reference neural view.
    pub nn_rows: usize,
    /// Episodes that reached a death-type state.
    pub deaths: usize,
    /// Episodes that reached a discharge-type state.
    pub discharges: usize,
    /// Episodes that reached neither in 20 steps.
    pub truncated: usize,
}

/// Summarises raw episodes; the row counts are those of the tang-wiens-2021 views (§2.3),
/// computed from the lengths without building the views.
pub fn summarize(raw: &[RawEpisode]) -> GenerationSummary {
    let mut s = GenerationSummary {
        episodes: raw.len(),
        ..Default::default()
    };
    for ep in raw {
        let l = ep.len();
        s.sim_steps += l;
        match ep.outcome {
            -1 => s.deaths += 1,
            1 => s.discharges += 1,
            _ => s.truncated += 1,
        }
        if ep.outcome != 0 && l < MAX_STEPS {
            s.tabular_rows += l + 1;
            s.nn_rows += l + N_ACTIONS;
        } else {
            s.tabular_rows += l.min(MAX_STEPS);
            s.nn_rows += l.min(MAX_STEPS).saturating_sub(1);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cancellable_generation_is_the_same_stream_and_stops_when_cancelled() {
        let mdp = SepsisMdp::new();
        let options = GenerateOptions {
            behavior: Behavior::Uniform,
            episodes: 5_000,
            seed: 3,
            skip: 9_000,
            convention: Convention::Native,
        };
        let raw = simulate(&mdp, &Behavior::Uniform, 3, 9_000, 5_000).unwrap();
        let expected = to_dataset(&raw, Convention::Native);
        assert_eq!(
            generate_cancellable(&mdp, &options, &CancelToken::new()).unwrap(),
            expected
        );
        let cancel = CancelToken::new();
        cancel.cancel();
        assert!(matches!(
            generate_cancellable(&mdp, &options, &cancel),
            Err(SepsisError::Cancelled)
        ));
    }

    #[test]
    fn the_size_bound_holds_for_real_simulated_datasets() {
        let mdp = SepsisMdp::new();
        let behaviors = [
            Behavior::Uniform,
            Behavior::EpsilonGreedy(0.1),
            Behavior::Constant(0),
            Behavior::Constant(7),
        ];
        for convention in [Convention::Native, Convention::TangWiens2021] {
            for behavior in &behaviors {
                for (episodes, seed, skip) in
                    [(1, 1, 0), (37, 2, 5), (1_000, 3, 0), (20_000, 4, 123_456)]
                {
                    let options = GenerateOptions {
                        behavior: behavior.clone(),
                        episodes,
                        seed,
                        skip,
                        convention,
                    };
                    let size = generate(&mdp, &options).unwrap().to_json_vec().len() as u64;
                    let bound = json_size_bound(episodes, convention);
                    assert!(
                        size <= bound,
                        "{options:?}: {size} bytes over the bound {bound}"
                    );
                    // Worst-case, yet within a small factor of real data of some size.
                    if episodes >= 1_000 {
                        assert!(
                            bound < 8 * size,
                            "{options:?}: bound {bound} for {size} bytes"
                        );
                    }
                }
            }
        }
        // 0 episodes is the header alone.
        assert_eq!(
            json_size_bound(0, Convention::Native),
            empty_dataset().to_json_vec().len() as u64
        );
    }

    #[test]
    fn the_size_bound_is_reached_by_the_longest_widest_episodes() {
        // Every episode at its most steps, every step in the widest state: the bound is at
        // most a few bytes a step above it (ids, rewards and the exit step's missing action
        // are written shorter than the bound assumes).
        let widest = (0..N_STATES as u32)
            .max_by_key(|&s| json_len(&step(s, Some(7), -1.0)))
            .unwrap();
        let n = 500u64;
        for convention in [Convention::Native, Convention::TangWiens2021] {
            let outcome = if convention == Convention::Native {
                -1
            } else {
                0
            };
            let eps: Vec<RawEpisode> = (0..n)
                .map(|_| raw(&[widest; 21], &[7; 20], outcome))
                .collect();
            let d = to_dataset(&eps, convention);
            assert!(d
                .episodes
                .iter()
                .all(|e| e.steps.len() == max_episode_steps(convention)));
            let size = d.to_json_vec().len() as u64;
            let bound = json_size_bound(n, convention);
            assert!(size <= bound);
            assert!(bound - size <= n * 64, "{convention:?}: {size} of {bound}");
        }
        // What is sure to fit does, and one episode more may not.
        let limit = 8 << 20;
        let k = episodes_within(limit, Convention::Native);
        assert!(json_size_bound(k, Convention::Native) <= limit);
        assert!(json_size_bound(k + 1, Convention::Native) > limit);
    }

    fn raw(states: &[u32], actions: &[u32], outcome: i8) -> RawEpisode {
        RawEpisode {
            id: states.len() as u64 * 10 + outcome.unsigned_abs() as u64,
            states: states.to_vec(),
            actions: actions.to_vec(),
            outcome,
        }
    }

    /// A 20-step episode that never terminates (states alternate between two
    /// non-terminating ones) and, optionally, ends on a terminal-type state at step 20.
    fn long(outcome: i8) -> RawEpisode {
        let mut states: Vec<u32> = (0..=20).map(|t| if t % 2 == 0 { 56 } else { 57 }).collect();
        if outcome == -1 {
            states[20] = 662;
        }
        raw(&states, &[1; 20], outcome)
    }

    #[test]
    fn hand_made_episodes_in_both_conventions() {
        let short = raw(&[299, 338, 662], &[1, 3], -1);
        let eps = [short, long(0), long(-1)];

        let native = to_dataset(&eps, Convention::Native);
        native.validate().unwrap();
        let lens: Vec<usize> = native.episodes.iter().map(|e| e.steps.len()).collect();
        assert_eq!(lens, [3, 21, 21]);
        let ends: Vec<EpisodeEnd> = native.episodes.iter().map(|e| e.end).collect();
        assert_eq!(
            ends,
            [
                EpisodeEnd::Terminated,
                EpisodeEnd::Truncated,
                EpisodeEnd::Terminated
            ]
        );
        assert_eq!(native.episodes[2].steps[20].reward, -1.0);
        assert_eq!(native.episodes[0].steps[2].action, None);
        assert_eq!(native.episodes[0].steps[1].features, features(338).to_vec());

        let reference = to_dataset(&eps, Convention::TangWiens2021);
        reference.validate().unwrap();
        let lens: Vec<usize> = reference.episodes.iter().map(|e| e.steps.len()).collect();
        assert_eq!(lens, [3, 20, 20]);
        assert_eq!(reference.episodes[2].end, EpisodeEnd::Truncated);
        assert!(reference.episodes[2].steps.iter().all(|s| s.reward == 0.0));

        // Tabular rows: the same under both datasets when read with the reference rules.
        for ds in [&native, &reference] {
            let rows = tabular_rows(ds, Convention::TangWiens2021);
            assert_eq!(rows.len(), 3 + 20 + 20);
            assert_eq!(rows[1].next_state, Some(662));
            assert_eq!(
                (
                    rows[2].state,
                    rows[2].action,
                    rows[2].reward,
                    rows[2].next_state
                ),
                (662, None, -1.0, Some(DEATH))
            );
            assert_eq!(rows[3 + 19].next_state, None);
            assert_eq!(rows[3 + 20 + 19].next_state, None);
            let nn = nn_transitions(ds, Convention::TangWiens2021);
            // 2 real + 8 terminal rows; 19 and 19 for the truncated-like ones.
            assert_eq!(nn.len(), 10 + 19 + 19);
            assert_eq!(nn.episode_starts, [0, 10, 29]);
            assert!(nn.done.iter().all(|d| !d));
            assert_eq!(&nn.actions[2..10], &[0, 1, 2, 3, 4, 5, 6, 7]);
            assert_eq!(&nn.x[2 * 21..3 * 21], &features(662));
            assert!(nn.x_next[2 * 21..10 * 21].iter().all(|&v| v == 0.0));
            assert_eq!(&nn.x_next[21..42], &features(662));
            assert_eq!(nn.rewards[5], -1.0);
            assert_eq!(&nn.x_init[21..42], &features(56));
        }

        // Native rows keep everything: the truncated episode's final observation is the last
        // successor, the terminal at step 20 keeps its row.
        let rows = tabular_rows(&native, Convention::Native);
        assert_eq!(rows.len(), 3 + 20 + 21);
        assert_eq!(rows[3 + 19].next_state, Some(56));
        let last = rows.last().unwrap();
        assert_eq!(
            (last.state, last.time, last.next_state),
            (662, 20, Some(DEATH))
        );
        let nn = nn_transitions(&native, Convention::Native);
        assert_eq!(nn.len(), 2 + 20 + 20);
    }

    #[test]
    fn views_of_generated_data_match_the_summary_and_each_other() {
        let mdp = SepsisMdp::new();
        let raw = simulate(&mdp, &Behavior::Uniform, 1, 90_000, 2_000).unwrap();
        let summary = summarize(&raw);
        for convention in [Convention::Native, Convention::TangWiens2021] {
            let ds = to_dataset(&raw, convention);
            ds.validate().unwrap();
            assert_eq!(
                tabular_rows(&ds, Convention::TangWiens2021).len(),
                summary.tabular_rows
            );
            assert_eq!(
                nn_transitions(&ds, Convention::TangWiens2021).len(),
                summary.nn_rows
            );
        }
        let native = to_dataset(&raw, Convention::Native);
        assert_eq!(native.transitions().len(), summary.sim_steps);
        assert_eq!(
            summary.deaths + summary.discharges + summary.truncated,
            summary.episodes
        );
        // Determinism: same options, same dataset.
        let options = GenerateOptions {
            behavior: Behavior::EpsilonGreedy(0.1),
            episodes: 300,
            seed: 2,
            skip: 5,
            convention: Convention::Native,
        };
        let a = generate(&mdp, &options).unwrap();
        assert_eq!(a, generate(&mdp, &options).unwrap());
        assert_eq!(a.episodes[0].id, 200_005);
        let other = generate(
            &mdp,
            &GenerateOptions {
                seed: 3,
                ..options.clone()
            },
        )
        .unwrap();
        assert_ne!(a, other);
        // Mixed data: the concatenation in order.
        let u = generate(
            &mdp,
            &GenerateOptions {
                behavior: Behavior::Uniform,
                ..options.clone()
            },
        )
        .unwrap();
        let mixed = concatenate(vec![u.clone(), a.clone()]).unwrap();
        mixed.validate().unwrap();
        assert_eq!(mixed.episodes.len(), 600);
        assert_eq!(mixed.episodes[300].steps, a.episodes[0].steps);
        assert_eq!(mixed.episodes[300].id, PART_ID_OFFSET + 200_005);
        assert_eq!(mixed.episodes[0], u.episodes[0]);
    }

    #[test]
    fn behaviour_rows_are_built_as_the_reference_builds_them() {
        let mdp = SepsisMdp::new();
        let pi = mdp.optimal_policy(GAMMA).unwrap();
        let t = Behavior::EpsilonGreedy(0.1).table(&mdp).unwrap();
        let s = 56;
        for a in 0..8 {
            let want = if a == pi[s] as usize { 0.9125 } else { 0.0125 };
            assert_eq!(t.prob(s, a), want);
        }
        let c = Behavior::Constant(5).table(&mdp).unwrap();
        let raw = simulate(&mdp, &Behavior::Constant(5), 4, 0, 50).unwrap();
        assert!(raw.iter().all(|e| e.actions.iter().all(|&a| a == 5)));
        assert_eq!(c.prob(100, 5), 1.0);
        assert_eq!(
            Behavior::parse("epsilon-greedy:0.1").unwrap(),
            Behavior::EpsilonGreedy(0.1)
        );
        assert_eq!(Behavior::parse("random").unwrap(), Behavior::Uniform);
        assert!(matches!(
            Behavior::parse("epsilon-greedy:1.5"),
            Err(SepsisError::BadEpsilon(_))
        ));
        assert!(matches!(
            Behavior::parse("constant:8"),
            Err(SepsisError::ActionOutOfRange(8))
        ));
        assert!(Behavior::parse("greedy").is_err());
    }
}
