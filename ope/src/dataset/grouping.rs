//! Structure-exploiting views of [`Transitions`]: the sepsis data (and any data with discrete
//! underlying states) repeat the same feature vectors over and over, so fitters can work on
//! the distinct rows instead of every row without changing their objective.
//!
//! - [`RowGroups`]: the distinct `(x, a)` pairs. For any model `f`, the weighted squared error
//!   `Σ_i w_i (f(x_i, a_i) − y_i)²` equals `Σ_g W_g (f(x_g, a_g) − ȳ_g)² + C`, with `W_g` the
//!   total weight of group `g`, `ȳ_g` its weighted mean target and `C = Σ_i w_i (y_i − ȳ_g(i))²`
//!   independent of `f`; so training on one row per group with weight `W_g` and target `ȳ_g`
//!   has the same minimiser and the same gradients.
//! - [`DistinctRows`]: the distinct successor vectors `x'`, so greedy actions and `Q(x', ·)`
//!   are computed once per distinct vector and gathered back per row.
//!
//! Rows are compared by the bit patterns of their f32 values (so `0.0` and `−0.0` are distinct;
//! validated data has no NaN). Groups are numbered in order of first occurrence, which makes
//! every result independent of the hash function.

use std::collections::HashMap;
use std::hash::{Hash, Hasher};

use super::Transitions;

/// A feature row (and optionally an action) hashed and compared by bit pattern.
struct RowKey<'a> {
    x: &'a [f32],
    action: u32,
}

impl Hash for RowKey<'_> {
    fn hash<H: Hasher>(&self, state: &mut H) {
        // Two values per write halves the hasher's per-call overhead.
        let mut pairs = self.x.chunks_exact(2);
        for pair in &mut pairs {
            state.write_u64(u64::from(pair[0].to_bits()) << 32 | u64::from(pair[1].to_bits()));
        }
        let tail = pairs.remainder().first().map_or(0, |v| v.to_bits());
        state.write_u64(u64::from(tail) << 32 | u64::from(self.action));
    }
}

impl PartialEq for RowKey<'_> {
    fn eq(&self, other: &Self) -> bool {
        self.action == other.action
            && self.x.len() == other.x.len()
            && self
                .x
                .iter()
                .zip(other.x)
                .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

impl Eq for RowKey<'_> {}

/// The distinct `(x, a)` pairs of a [`Transitions`] buffer (see the module docs for why a
/// fitter may train on these instead of the rows).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RowGroups {
    /// Columns of every feature row.
    pub feature_dim: usize,
    /// `len() × feature_dim` features of each group, in order of first occurrence.
    pub x: Vec<f32>,
    /// Action of each group.
    pub actions: Vec<u32>,
    /// Number of rows in each group.
    pub counts: Vec<u32>,
    /// Total row weight of each group (its count when the rows are unweighted): the weight of
    /// the group's row in the grouped objective.
    pub weights: Vec<f64>,
    /// Group of each row of the source buffer.
    pub row_group: Vec<u32>,
    /// The source rows' weights (empty: all 1), kept to average targets correctly.
    row_weights: Vec<f64>,
}

impl RowGroups {
    /// Number of groups.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True when there are no groups (the source had no rows).
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The features of group `g` (panics if `g >= len()`, like slice indexing).
    pub fn x_row(&self, g: usize) -> &[f32] {
        &self.x[g * self.feature_dim..(g + 1) * self.feature_dim]
    }

    /// The weighted mean target `ȳ_g` of each group, from one target per source row.
    ///
    /// Panics if `targets` does not have one value per source row (a caller bug, not an input
    /// error).
    pub fn mean_targets(&self, targets: &[f64]) -> Vec<f64> {
        let mut out = Vec::new();
        self.mean_targets_into(targets, &mut out);
        out
    }

    /// [`RowGroups::mean_targets`] into a reused buffer, for fitters that recompute targets
    /// every iteration.
    pub fn mean_targets_into(&self, targets: &[f64], out: &mut Vec<f64>) {
        assert_eq!(
            targets.len(),
            self.row_group.len(),
            "one target per source row"
        );
        out.clear();
        out.resize(self.len(), 0.0);
        if self.row_weights.is_empty() {
            for (&g, &y) in self.row_group.iter().zip(targets) {
                out[g as usize] += y;
            }
        } else {
            for ((&g, &y), &w) in self.row_group.iter().zip(targets).zip(&self.row_weights) {
                out[g as usize] += w * y;
            }
        }
        for (mean, &total) in out.iter_mut().zip(&self.weights) {
            // A group whose rows all have weight 0 has no say in the objective: target 0.
            *mean = if total != 0.0 { *mean / total } else { 0.0 };
        }
    }
}

/// Distinct feature rows of a row-major buffer and the map from each row to its distinct
/// index (see the module docs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DistinctRows {
    /// Columns of every feature row.
    pub feature_dim: usize,
    /// `len() × feature_dim` distinct rows, in order of first occurrence.
    pub x: Vec<f32>,
    /// Distinct index of each source row.
    pub row_index: Vec<u32>,
}

impl DistinctRows {
    /// The distinct rows of `x`, read as rows of `feature_dim` values (a trailing partial row
    /// is ignored; `feature_dim = 0` gives no rows).
    pub fn from_rows(x: &[f32], feature_dim: usize) -> DistinctRows {
        let mut out = DistinctRows {
            feature_dim,
            ..DistinctRows::default()
        };
        if feature_dim == 0 {
            return out;
        }
        let n_rows = x.len() / feature_dim;
        let mut index: HashMap<RowKey<'_>, u32> = HashMap::new();
        out.row_index.reserve_exact(n_rows);
        for row in x.chunks_exact(feature_dim) {
            let next = index.len() as u32;
            let i = *index
                .entry(RowKey { x: row, action: 0 })
                .or_insert_with(|| {
                    out.x.extend_from_slice(row);
                    next
                });
            out.row_index.push(i);
        }
        out.x.shrink_to_fit();
        out
    }

    /// Number of distinct rows.
    pub fn len(&self) -> usize {
        self.x.len().checked_div(self.feature_dim).unwrap_or(0)
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The distinct row `i` (panics if `i >= len()`, like slice indexing).
    pub fn x_row(&self, i: usize) -> &[f32] {
        &self.x[i * self.feature_dim..(i + 1) * self.feature_dim]
    }

    /// Spreads one value per distinct row back to one value per source row.
    pub fn gather<T: Copy>(&self, per_distinct: &[T]) -> Vec<T> {
        self.row_index
            .iter()
            .map(|&i| per_distinct[i as usize])
            .collect()
    }
}

impl Transitions {
    /// Groups the rows by identical `(x, a)` (see [`RowGroups`]). Linear time.
    pub fn group_state_actions(&self) -> RowGroups {
        let d = self.feature_dim;
        let n = self.len();
        let mut groups = RowGroups {
            feature_dim: d,
            row_weights: self.weights.clone(),
            ..RowGroups::default()
        };
        groups.row_group.reserve_exact(n);
        let mut index: HashMap<RowKey<'_>, u32> = HashMap::new();
        for (i, &action) in self.actions.iter().enumerate() {
            let x = self.x.get(i * d..(i + 1) * d).unwrap_or(&[]);
            let w = self.weight(i);
            let next = index.len() as u32;
            let g = *index.entry(RowKey { x, action }).or_insert(next) as usize;
            if g == groups.actions.len() {
                groups.x.extend_from_slice(x);
                groups.actions.push(action);
                groups.counts.push(0);
                groups.weights.push(0.0);
            }
            groups.counts[g] += 1;
            groups.weights[g] += w;
            groups.row_group.push(g as u32);
        }
        groups
    }

    /// The distinct successor vectors `x'` and each row's index among them (see
    /// [`DistinctRows`]). Rows with `done = true` are included: their `x'` is simply unused.
    pub fn distinct_successors(&self) -> DistinctRows {
        DistinctRows::from_rows(&self.x_next, self.feature_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::super::testutil::SplitMix;
    use super::*;

    /// Rows drawn from a few distinct states and actions, like the sepsis data.
    fn repetitive(seed: u64, n: usize, weighted: bool) -> Transitions {
        let mut rng = SplitMix(seed);
        let d = 3;
        let states: Vec<[f32; 3]> = vec![
            [0.0, 1.0, 0.5],
            [0.0, -0.0, 0.5],
            [0.0, 0.0, 0.5],
            [1.0, 1.0, 1.0],
            [0.25, 0.0, -2.0],
        ];
        let mut tr = Transitions {
            feature_dim: d,
            ..Transitions::default()
        };
        for _ in 0..n {
            let s = states[(rng.next() % 5) as usize];
            let s2 = states[(rng.next() % 5) as usize];
            tr.x.extend_from_slice(&s);
            tr.x_next.extend_from_slice(&s2);
            tr.actions.push((rng.next() % 3) as u32);
            tr.rewards.push((rng.next() % 100) as f64 / 10.0 - 5.0);
            tr.done.push(rng.next().is_multiple_of(4));
            if weighted {
                tr.weights.push((rng.next() % 4) as f64 * 0.5);
            }
        }
        tr
    }

    /// An arbitrary model of (x, a): any function of the row works for the identity.
    fn model(x: &[f32], a: u32, k: f64) -> f64 {
        x.iter()
            .enumerate()
            .map(|(j, &v)| f64::from(v) * (j as f64 + k))
            .sum::<f64>()
            + f64::from(a) * k.sin()
    }

    fn check_objective_identity(tr: &Transitions) {
        let groups = tr.group_state_actions();
        // Structure: every row maps to a group with its own (x, a); counts add up.
        assert_eq!(groups.row_group.len(), tr.len());
        assert_eq!(
            groups.counts.iter().map(|&c| c as usize).sum::<usize>(),
            tr.len()
        );
        for i in 0..tr.len() {
            let g = groups.row_group[i] as usize;
            assert_eq!(groups.actions[g], tr.actions[i]);
            let (a, b) = (groups.x_row(g), tr.x_row(i));
            assert!(a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits()));
        }
        // Targets of one FQI-like iteration.
        let targets: Vec<f64> = (0..tr.len())
            .map(|i| {
                tr.rewards[i]
                    + if tr.done[i] {
                        0.0
                    } else {
                        0.9 * tr.x_next_row(i)[2] as f64
                    }
            })
            .collect();
        let means = groups.mean_targets(&targets);
        let constant: f64 = (0..tr.len())
            .map(|i| tr.weight(i) * (targets[i] - means[groups.row_group[i] as usize]).powi(2))
            .sum();
        for k in [0.0, 0.7, 3.0, -11.5] {
            let per_row: f64 = (0..tr.len())
                .map(|i| tr.weight(i) * (model(tr.x_row(i), tr.actions[i], k) - targets[i]).powi(2))
                .sum();
            let grouped: f64 = (0..groups.len())
                .map(|g| {
                    groups.weights[g]
                        * (model(groups.x_row(g), groups.actions[g], k) - means[g]).powi(2)
                })
                .sum();
            let diff = per_row - (grouped + constant);
            assert!(
                diff.abs() <= 1e-9 * per_row.max(1.0),
                "k = {k}: per-row {per_row} vs grouped {grouped} + {constant}"
            );
        }
    }

    #[test]
    fn grouped_objective_equals_per_row_objective_up_to_a_constant() {
        let tr = repetitive(5, 2_000, false);
        let groups = tr.group_state_actions();
        // 5 states (0.0 and −0.0 kept apart) × 3 actions.
        assert_eq!(groups.len(), 15);
        assert_eq!(
            groups.weights,
            groups
                .counts
                .iter()
                .map(|&c| f64::from(c))
                .collect::<Vec<_>>()
        );
        check_objective_identity(&tr);
        check_objective_identity(&repetitive(6, 2_000, true));
    }

    #[test]
    fn groups_are_numbered_by_first_occurrence() {
        let tr = Transitions {
            feature_dim: 1,
            x: vec![2.0, 1.0, 2.0, 2.0, 1.0],
            actions: vec![0, 0, 0, 1, 0],
            rewards: vec![0.0; 5],
            x_next: vec![5.0, 5.0, 6.0, 5.0, 7.0],
            done: vec![false; 5],
            ..Transitions::default()
        };
        let groups = tr.group_state_actions();
        assert_eq!(groups.row_group, vec![0, 1, 0, 2, 1]);
        assert_eq!(groups.x, vec![2.0, 1.0, 2.0]);
        assert_eq!(groups.actions, vec![0, 0, 1]);
        assert_eq!(groups.counts, vec![2, 2, 1]);
        assert_eq!(
            groups.mean_targets(&[1.0, 2.0, 3.0, 4.0, 6.0]),
            vec![2.0, 4.0, 4.0]
        );
        let next = tr.distinct_successors();
        assert_eq!(next.x, vec![5.0, 6.0, 7.0]);
        assert_eq!(next.row_index, vec![0, 0, 1, 0, 2]);
        assert_eq!(next.gather(&[10, 20, 30]), vec![10, 10, 20, 10, 30]);
    }

    #[test]
    fn distinct_successors_cover_every_row() {
        let tr = repetitive(9, 1_000, false);
        let next = tr.distinct_successors();
        assert_eq!(next.len(), 5);
        for i in 0..tr.len() {
            let a = next.x_row(next.row_index[i] as usize);
            assert!(a
                .iter()
                .zip(tr.x_next_row(i))
                .all(|(p, q)| p.to_bits() == q.to_bits()));
        }
        assert!(DistinctRows::from_rows(&[1.0, 2.0], 0).is_empty());
        assert!(Transitions::default().group_state_actions().is_empty());
    }
}
