//! The transition rules of §1.5, written once and driven by a [`Chance`] source.
//!
//! The same function serves the step-by-step sampler (a chance source that consumes one
//! uniform double per draw, in the reference's order and with its `U < p` comparisons) and the
//! exact transition tensor (a chance source that enumerates every branch with its
//! probability). Sharing the code is what guarantees that the sampled data and the ground
//! truth describe the same process.

use super::state::{Action, State};

/// One random decision of the dynamics.
///
/// `thresholds` are the cumulative cut points a uniform `U` is compared against (`U < t_i`
/// selects outcome `i`, and no match selects the last outcome); `probs` are the exact
/// probabilities of each outcome (one more than there are thresholds), used by the exact
/// enumeration so that it does not depend on subtracting rounded cut points.
pub trait Chance {
    /// Returns the index of the chosen outcome.
    fn choose(&mut self, thresholds: &[f64], probs: &[f64]) -> usize;
}

/// `U < p`: one draw with two outcomes (true w.p. `p`).
fn bernoulli(chance: &mut impl Chance, p: f64, q: f64) -> bool {
    chance.choose(&[p], &[p, q]) == 0
}

/// The spontaneous fluctuation draw of §1.5 step 4: `U < p` → down, `U < 2p` → up.
fn fluctuate(chance: &mut impl Chance, level: u8, top: u8, p: f64, two_p: f64, stay: f64) -> u8 {
    match chance.choose(&[p, two_p], &[p, p, stay]) {
        0 => level.saturating_sub(1),
        1 => (level + 1).min(top),
        _ => level,
    }
}

/// Applies one simulator transition to a real state under an action (§1.5), drawing from
/// `chance` exactly when and in the order the reference simulator draws.
pub fn transition(mut s: State, a: Action, chance: &mut impl Chance) -> State {
    let (mut fl_hr, mut fl_sbp, mut fl_o2, mut fl_glu) = (true, true, true, true);

    // Step 1: antibiotics.
    if a.abx == 1 {
        s.abx = 1;
        if s.hr == 2 && bernoulli(chance, 0.5, 0.5) {
            s.hr = 1;
        }
        if s.sbp == 2 && bernoulli(chance, 0.5, 0.5) {
            s.sbp = 1;
        }
        fl_hr = false;
        fl_sbp = false;
    } else if s.abx == 1 {
        if s.hr == 1 && bernoulli(chance, 0.1, 0.9) {
            s.hr = 2;
        }
        if s.sbp == 1 && bernoulli(chance, 0.1, 0.9) {
            s.sbp = 2;
        }
        s.abx = 0;
        fl_hr = false;
        fl_sbp = false;
    }

    // Step 2: ventilation.
    if a.vent == 1 {
        s.vent = 1;
        if s.o2 == 0 && bernoulli(chance, 0.7, 0.3) {
            s.o2 = 1;
        }
        fl_o2 = false;
    } else if s.vent == 1 {
        if s.o2 == 1 && bernoulli(chance, 0.1, 0.9) {
            s.o2 = 0;
        }
        s.vent = 0;
        fl_o2 = false;
    }

    // Step 3: vasopressors.
    if a.vaso == 1 {
        s.vaso = 1;
        fl_sbp = false;
        fl_glu = false;
        if s.diab == 0 {
            if bernoulli(chance, 0.7, 0.3) {
                s.sbp = (s.sbp + 1).min(2);
            }
        } else {
            if s.sbp == 1 {
                if bernoulli(chance, 0.9, 0.1) {
                    s.sbp = 2;
                }
            } else if s.sbp == 0 {
                match chance.choose(&[0.5, 0.9], &[0.5, 0.4, 0.1]) {
                    0 => s.sbp = 1,
                    1 => s.sbp = 2,
                    _ => {}
                }
            }
            if bernoulli(chance, 0.5, 0.5) {
                s.glu = (s.glu + 1).min(4);
            }
        }
    } else if s.vaso == 1 {
        let (p, q) = if s.diab == 0 {
            (0.1, 0.9)
        } else {
            (0.05, 0.95)
        };
        if bernoulli(chance, p, q) {
            s.sbp = s.sbp.saturating_sub(1);
        }
        s.vaso = 0;
        fl_sbp = false;
    }

    // Step 4: spontaneous fluctuation of the vitals no treatment touched this step.
    if fl_hr {
        s.hr = fluctuate(chance, s.hr, 2, 0.1, 0.2, 0.8);
    }
    if fl_sbp {
        s.sbp = fluctuate(chance, s.sbp, 2, 0.1, 0.2, 0.8);
    }
    if fl_o2 {
        s.o2 = fluctuate(chance, s.o2, 1, 0.1, 0.2, 0.8);
    }
    if fl_glu {
        s.glu = if s.diab == 0 {
            fluctuate(chance, s.glu, 4, 0.1, 0.2, 0.8)
        } else {
            fluctuate(chance, s.glu, 4, 0.3, 0.6, 0.4)
        };
    }
    s
}

/// A chance source that replays a fixed prefix of outcome choices and then takes outcome 0,
/// recording each decision: driving [`transition`] with every choice sequence in odometer
/// order enumerates all branches exactly once.
struct Enumerator {
    /// Chosen outcome of each decision so far.
    choices: Vec<usize>,
    /// Number of outcomes of each decision.
    arity: Vec<usize>,
    /// Next decision position in this run.
    pos: usize,
    /// Probability of the path taken in this run.
    prob: f64,
}

impl Chance for Enumerator {
    fn choose(&mut self, _thresholds: &[f64], probs: &[f64]) -> usize {
        if self.pos == self.choices.len() {
            self.choices.push(0);
            self.arity.push(probs.len());
        }
        let c = self.choices[self.pos];
        self.pos += 1;
        self.prob *= probs[c];
        c
    }
}

/// Every outcome of one transition with its probability, merged by next state and sorted by
/// next-state index (zero-probability outcomes omitted).
pub fn exact_outcomes(s: State, a: Action) -> Vec<(u32, f64)> {
    let mut out: Vec<(u32, f64)> = Vec::new();
    let mut e = Enumerator {
        choices: Vec::new(),
        arity: Vec::new(),
        pos: 0,
        prob: 1.0,
    };
    loop {
        e.pos = 0;
        e.prob = 1.0;
        let next = transition(s, a, &mut e);
        // Decisions after the last one this path visited belong to another branch.
        e.choices.truncate(e.pos);
        e.arity.truncate(e.pos);
        if e.prob > 0.0 {
            out.push((next.index(), e.prob));
        }
        // Advance the odometer: bump the last decision that has outcomes left.
        loop {
            let Some(&c) = e.choices.last() else {
                out.sort_by_key(|&(i, _)| i);
                let mut merged: Vec<(u32, f64)> = Vec::with_capacity(out.len());
                for (i, p) in out {
                    match merged.last_mut() {
                        Some((j, q)) if *j == i => *q += p,
                        _ => merged.push((i, p)),
                    }
                }
                return merged;
            };
            let k = e.choices.len() - 1;
            if c + 1 < e.arity[k] {
                e.choices[k] = c + 1;
                break;
            }
            e.choices.pop();
            e.arity.pop();
        }
    }
}
