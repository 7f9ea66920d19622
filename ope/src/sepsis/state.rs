//! States, actions and features of the sepsis simulator (spec §1.1–1.4, §1.6).
//!
//! A state is stored as its "full" index (mixed radix, diab most significant) so that tables
//! can be indexed directly; [`State`] is the decoded form the dynamics work on.

/// Number of real (non-absorbing) states: 2 · 3 · 3 · 2 · 5 · 2 · 2 · 2.
pub const N_REAL_STATES: usize = 1440;
/// Real states plus the two absorbing states.
pub const N_STATES: usize = 1442;
/// Number of treatment combinations.
pub const N_ACTIONS: usize = 8;
/// Absorbing state entered after a death-type state.
pub const DEATH: u32 = 1440;
/// Absorbing state entered after a discharge-type state.
pub const DISCHARGE: u32 = 1441;
/// Length of the one-hot feature vector of §1.3.
pub const FEATURE_DIM: usize = 21;
/// The discount factor of the benchmark.
pub const GAMMA: f64 = 0.99;
/// Maximum number of simulator transitions per episode (§1.7).
pub const MAX_STEPS: usize = 20;
/// Number of real states with the same diabetes indicator.
pub const HALF: usize = 720;

/// The decoded variables of a real state (0-based levels, §1.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct State {
    /// Diabetes indicator (never changes within an episode).
    pub diab: u8,
    /// Heart rate: 0 low, 1 normal, 2 high.
    pub hr: u8,
    /// Systolic blood pressure: 0 low, 1 normal, 2 high.
    pub sbp: u8,
    /// Percent oxygen: 0 low, 1 normal.
    pub o2: u8,
    /// Glucose: 0 very low … 2 normal … 4 very high.
    pub glu: u8,
    /// Antibiotics on.
    pub abx: u8,
    /// Vasopressors on.
    pub vaso: u8,
    /// Mechanical ventilation on.
    pub vent: u8,
}

/// What reaching a real state means (§1.6): the reward is a function of the state alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StateClass {
    /// Three or more abnormal vitals: the patient dies (reward −1).
    DeathType,
    /// All vitals normal and no treatment: the patient is discharged (reward +1).
    DischargeType,
    /// Anything else: the episode continues.
    NonTerminating,
    /// One of the two absorbing states 1440 / 1441.
    Absorbing,
}

impl State {
    /// Decodes a full index `0..1440`; `None` for absorbing or out-of-range indices.
    pub fn decode(index: u32) -> Option<State> {
        if index as usize >= N_REAL_STATES {
            return None;
        }
        let mut i = index;
        let vent = (i % 2) as u8;
        i /= 2;
        let vaso = (i % 2) as u8;
        i /= 2;
        let abx = (i % 2) as u8;
        i /= 2;
        let glu = (i % 5) as u8;
        i /= 5;
        let o2 = (i % 2) as u8;
        i /= 2;
        let sbp = (i % 3) as u8;
        i /= 3;
        let hr = (i % 3) as u8;
        i /= 3;
        let diab = i as u8;
        Some(State {
            diab,
            hr,
            sbp,
            o2,
            glu,
            abx,
            vaso,
            vent,
        })
    }

    /// The full index (§1.2): vaso before vent, unlike the action bits.
    pub fn index(&self) -> u32 {
        self.diab as u32 * 720
            + self.hr as u32 * 240
            + self.sbp as u32 * 80
            + self.o2 as u32 * 40
            + self.glu as u32 * 8
            + self.abx as u32 * 4
            + self.vaso as u32 * 2
            + self.vent as u32
    }

    /// How many of the four vitals are not at their normal level.
    pub fn num_abnormal(&self) -> u32 {
        (self.hr != 1) as u32
            + (self.sbp != 1) as u32
            + (self.o2 != 1) as u32
            + (self.glu != 2) as u32
    }

    /// True when any treatment is on.
    pub fn on_treatment(&self) -> bool {
        self.abx == 1 || self.vaso == 1 || self.vent == 1
    }

    /// The class of the state (§1.6).
    pub fn class(&self) -> StateClass {
        let abnormal = self.num_abnormal();
        if abnormal >= 3 {
            StateClass::DeathType
        } else if abnormal == 0 && !self.on_treatment() {
            StateClass::DischargeType
        } else {
            StateClass::NonTerminating
        }
    }

    /// The 21-dimensional one-hot features of §1.3.
    pub fn features(&self) -> [f32; FEATURE_DIM] {
        let mut x = [0.0f32; FEATURE_DIM];
        x[self.diab as usize] = 1.0;
        x[2 + self.hr as usize] = 1.0;
        x[5 + self.sbp as usize] = 1.0;
        x[8 + self.o2 as usize] = 1.0;
        x[10 + self.glu as usize] = 1.0;
        x[15 + self.abx as usize] = 1.0;
        x[17 + self.vaso as usize] = 1.0;
        x[19 + self.vent as usize] = 1.0;
        x
    }
}

/// The class of any of the 1442 states; `None` out of range.
pub fn state_class(index: u32) -> Option<StateClass> {
    match index {
        DEATH | DISCHARGE => Some(StateClass::Absorbing),
        _ => State::decode(index).map(|s| s.class()),
    }
}

/// Features of any of the 1442 states: absorbing (and out-of-range) states are all zeros, as
/// the reference represents them.
pub fn features(index: u32) -> [f32; FEATURE_DIM] {
    State::decode(index).map_or([0.0; FEATURE_DIM], |s| s.features())
}

/// The treatments an action switches on (§1.4): `a = 4·abx + 2·vent + vaso`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Action {
    /// Antibiotics on after the step.
    pub abx: u8,
    /// Ventilation on after the step.
    pub vent: u8,
    /// Vasopressors on after the step.
    pub vaso: u8,
}

impl Action {
    /// Decodes an action index `0..8`; `None` out of range.
    pub fn decode(index: u32) -> Option<Action> {
        if index as usize >= N_ACTIONS {
            return None;
        }
        Some(Action {
            abx: ((index >> 2) & 1) as u8,
            vent: ((index >> 1) & 1) as u8,
            vaso: (index & 1) as u8,
        })
    }

    /// The action index.
    pub fn index(&self) -> u32 {
        4 * self.abx as u32 + 2 * self.vent as u32 + self.vaso as u32
    }
}

/// The non-terminating states of one diabetes half in index order: the support of μ0 and
/// the table the initial-state draw indexes (§1.8, §2.4).
pub fn non_terminating_states(diab: u8) -> Vec<u32> {
    let base = diab as u32 * HALF as u32;
    (base..base + HALF as u32)
        .filter(|&i| state_class(i) == Some(StateClass::NonTerminating))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_decode_round_trip_and_examples() {
        for i in 0..N_REAL_STATES as u32 {
            assert_eq!(State::decode(i).unwrap().index(), i);
        }
        assert!(State::decode(DEATH).is_none());
        let s = State::decode(376).unwrap();
        assert_eq!(
            (s.diab, s.hr, s.sbp, s.o2, s.glu, s.abx, s.vaso, s.vent),
            (0, 1, 1, 1, 2, 0, 0, 0)
        );
        let s = State::decode(299).unwrap();
        assert_eq!(
            (s.diab, s.hr, s.sbp, s.o2, s.glu, s.abx, s.vaso, s.vent),
            (0, 1, 0, 1, 2, 0, 1, 1)
        );
        let s = State::decode(662).unwrap();
        assert_eq!(
            (s.diab, s.hr, s.sbp, s.o2, s.glu, s.abx, s.vaso, s.vent),
            (0, 2, 2, 0, 2, 1, 1, 0)
        );
        for a in 0..8 {
            assert_eq!(Action::decode(a).unwrap().index(), a);
        }
        let a = Action::decode(6).unwrap();
        assert_eq!((a.abx, a.vent, a.vaso), (1, 1, 0));
    }

    #[test]
    fn class_counts_match_the_spec() {
        let count = |c| {
            (0..N_STATES as u32)
                .filter(|&i| state_class(i) == Some(c))
                .count()
        };
        assert_eq!(count(StateClass::DeathType), 832);
        assert_eq!(count(StateClass::DischargeType), 2);
        assert_eq!(count(StateClass::NonTerminating), 606);
        assert_eq!(count(StateClass::Absorbing), 2);
        assert_eq!(state_class(376), Some(StateClass::DischargeType));
        assert_eq!(state_class(1096), Some(StateClass::DischargeType));
        let nt: Vec<u32> = (0..1440)
            .filter(|&i| state_class(i) == Some(StateClass::NonTerminating))
            .collect();
        assert_eq!(nt.iter().map(|&i| i as u64).sum::<u64>(), 442_384);
        assert_eq!(&nt[..10], &[56, 57, 58, 59, 60, 61, 62, 63, 96, 97]);
        assert_eq!(non_terminating_states(0).len(), 303);
        assert_eq!(non_terminating_states(1).len(), 303);
    }

    #[test]
    fn feature_row_i_of_the_cartesian_enumeration_is_state_i() {
        // Enumerate the one-hot blocks in order, last block fastest, as the reference does.
        let sizes = [2usize, 3, 3, 2, 5, 2, 2, 2];
        let mut i = 0u32;
        let mut digits = [0usize; 8];
        loop {
            let mut x = [0.0f32; FEATURE_DIM];
            let mut off = 0;
            for (d, &n) in digits.iter().zip(&sizes) {
                x[off + d] = 1.0;
                off += n;
            }
            assert_eq!(features(i), x, "state {i}");
            i += 1;
            let mut k = 7;
            loop {
                digits[k] += 1;
                if digits[k] < sizes[k] {
                    break;
                }
                digits[k] = 0;
                if k == 0 {
                    assert_eq!(i, 1440);
                    assert_eq!(features(DEATH), [0.0; FEATURE_DIM]);
                    assert_eq!(features(DISCHARGE), [0.0; FEATURE_DIM]);
                    return;
                }
                k -= 1;
            }
        }
    }
}
