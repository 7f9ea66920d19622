//! Validated tabular rows with the groupings every estimator shares: rows by `(s, a)` for the
//! sample-mean regressions, and rows by episode for importance sampling.

use std::ops::Range;

use super::{TabularError, TabularOptions, TabularRow};

/// Marker for "no successor" in the flat successor arrays; estimators read its value as 0.
pub(crate) const NO_SUCCESSOR: u32 = u32::MAX;

/// One `(s, a)` group of regression rows; `action = None` for terminal rows, which stand for
/// every action of their state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Group {
    pub state: u32,
    pub action: Option<u32>,
    /// Positions of its rows in the group-ordered arrays.
    pub range: (usize, usize),
}

/// Rows checked against the options, grouped once and reused by every estimator and every
/// candidate.
#[derive(Debug, Clone)]
pub struct TabularData {
    rows: Vec<TabularRow>,
    /// Regression groups, sorted by (state, action) with terminal groups last per state.
    pub(crate) groups: Vec<Group>,
    /// Reward of each regression row, in group order (within a group: data order, as the
    /// reference's stable group-by).
    pub(crate) group_rewards: Vec<f64>,
    /// Successor of each regression row in group order, [`NO_SUCCESSOR`] when none.
    pub(crate) group_next: Vec<u32>,
    /// Row ranges of each episode, in order of first appearance.
    pub(crate) episodes: Vec<Range<usize>>,
    /// Whether each state occurs in a row as state or successor.
    pub(crate) observed_state: Vec<bool>,
}

impl TabularData {
    /// Validates `rows` (states, actions and successors in range, finite rewards, each
    /// episode's rows contiguous and in time order as the row views produce them) and builds
    /// the groupings.
    pub fn new(rows: &[TabularRow], opts: &TabularOptions) -> Result<Self, TabularError> {
        opts.validate()?;
        if rows.is_empty() {
            return Err(TabularError::Empty);
        }
        let check_state = |row: usize, state: u32| {
            if state as usize >= opts.n_states {
                Err(TabularError::StateOutOfRange {
                    row,
                    state,
                    n_states: opts.n_states,
                })
            } else {
                Ok(())
            }
        };
        let mut episodes: Vec<Range<usize>> = Vec::new();
        let mut seen_episodes = std::collections::HashSet::new();
        let mut observed_state = vec![false; opts.n_states];
        for (i, r) in rows.iter().enumerate() {
            check_state(i, r.state)?;
            if let Some(n) = r.next_state {
                check_state(i, n)?;
                observed_state[n as usize] = true;
            }
            observed_state[r.state as usize] = true;
            if let Some(a) = r.action {
                if a as usize >= opts.n_actions {
                    return Err(TabularError::ActionOutOfRange {
                        row: i,
                        action: a,
                        n_actions: opts.n_actions,
                    });
                }
            }
            if !r.reward.is_finite() {
                return Err(TabularError::NonFiniteReward { row: i });
            }
            match episodes.last_mut() {
                Some(range) if rows[range.start].episode == r.episode => range.end = i + 1,
                _ => {
                    if !seen_episodes.insert(r.episode) {
                        return Err(TabularError::SplitEpisode {
                            row: i,
                            episode: r.episode,
                        });
                    }
                    episodes.push(i..i + 1);
                }
            }
        }

        // Regression rows: every row under the reference convention; rows with a successor
        // (or terminal rows, whose successor value is 0 by definition) under the native one.
        let keep = |r: &TabularRow| {
            r.next_state.is_some() || r.action.is_none() || opts.truncated_rows_bootstrap_zero()
        };
        let key = |r: &TabularRow| -> (u32, u32) { (r.state, r.action.map_or(u32::MAX, |a| a)) };
        let mut order: Vec<usize> = (0..rows.len()).filter(|&i| keep(&rows[i])).collect();
        // Stable: rows of a group stay in data order, so sums run in the reference's order.
        order.sort_by_key(|&i| key(&rows[i]));
        let mut groups: Vec<Group> = Vec::new();
        let mut group_rewards = Vec::with_capacity(order.len());
        let mut group_next = Vec::with_capacity(order.len());
        for (pos, &i) in order.iter().enumerate() {
            let r = &rows[i];
            match groups.last_mut() {
                Some(g) if (g.state, g.action) == (r.state, r.action) => g.range.1 = pos + 1,
                _ => groups.push(Group {
                    state: r.state,
                    action: r.action,
                    range: (pos, pos + 1),
                }),
            }
            group_rewards.push(r.reward);
            group_next.push(r.next_state.unwrap_or(NO_SUCCESSOR));
        }
        Ok(TabularData {
            rows: rows.to_vec(),
            groups,
            group_rewards,
            group_next,
            episodes,
            observed_state,
        })
    }

    /// The rows, in input order.
    pub fn rows(&self) -> &[TabularRow] {
        &self.rows
    }

    /// Number of episodes.
    pub fn n_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// The rows of each episode.
    pub fn episode_rows(&self) -> impl Iterator<Item = &[TabularRow]> {
        self.episodes.iter().map(|r| &self.rows[r.clone()])
    }

    /// The state of each episode's first row, in episode order (the initial states FQE's and
    /// AM's bootstrap resamples).
    pub fn initial_states(&self) -> Vec<u32> {
        self.episodes
            .iter()
            .map(|range| self.rows[range.start].state)
            .collect()
    }

    /// The empirical initial-state distribution μ̂0: the frequency of each state as the first
    /// row of an episode.
    pub fn initial_distribution(&self, n_states: usize) -> Vec<f64> {
        let mut mu = vec![0.0; n_states];
        for range in &self.episodes {
            mu[self.rows[range.start].state as usize] += 1.0;
        }
        let n = self.episodes.len() as f64;
        for m in &mut mu {
            *m /= n;
        }
        mu
    }
}

/// Concatenates two row sets into one (the "train+val" validation set), renumbering the second
/// set's episodes after the first's so that episode ids stay unique.
pub fn concat_rows(first: &[TabularRow], second: &[TabularRow]) -> Vec<TabularRow> {
    let offset = first.iter().map(|r| r.episode + 1).max().unwrap_or(0);
    let mut out = Vec::with_capacity(first.len() + second.len());
    out.extend_from_slice(first);
    out.extend(second.iter().map(|r| TabularRow {
        episode: r.episode + offset,
        ..*r
    }));
    out
}
