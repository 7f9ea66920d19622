//! The step-by-step sampler: the reference's `DataGenerator.simulate` with its exact random
//! stream (§2.4), and the behaviour policies of §2.1.

use super::dynamics::{transition, Chance};
use super::rng::Mt19937;
use super::state::{
    non_terminating_states, state_class, Action, State, StateClass, HALF, MAX_STEPS, N_ACTIONS,
    N_STATES,
};
use super::{SepsisError, SepsisMdp, GAMMA};
use crate::policy::TabularPolicy;

/// Probability of diabetes when a patient is admitted (§2.2).
pub const P_DIABETES: f64 = 0.2;

/// A behaviour policy that generated a dataset.
#[derive(Debug, Clone, PartialEq)]
pub enum Behavior {
    /// Each of the 8 actions w.p. 1/8.
    Uniform,
    /// ε-greedy around π*: `1 − ε + ε/8` on the optimal action, `ε/8` elsewhere.
    EpsilonGreedy(f64),
    /// Always the same action.
    Constant(u32),
    /// Any stochastic 1442 × 8 table.
    Table(TabularPolicy),
}

impl Behavior {
    /// Parses the CLI/API spelling: `random` (or `uniform`), `optimal`, `epsilon-greedy:EPS`,
    /// `constant:A`.
    pub fn parse(text: &str) -> Result<Behavior, SepsisError> {
        let bad = || SepsisError::UnknownPolicy(text.to_string());
        match text {
            "random" | "uniform" => return Ok(Behavior::Uniform),
            "optimal" => return Ok(Behavior::EpsilonGreedy(0.0)),
            _ => {}
        }
        let (kind, arg) = text.split_once(':').ok_or_else(bad)?;
        match kind {
            "epsilon-greedy" => {
                let eps: f64 = arg.parse().map_err(|_| bad())?;
                if !(0.0..=1.0).contains(&eps) {
                    return Err(SepsisError::BadEpsilon(eps));
                }
                Ok(Behavior::EpsilonGreedy(eps))
            }
            "constant" => {
                let a: u64 = arg.parse().map_err(|_| bad())?;
                if a >= N_ACTIONS as u64 {
                    return Err(SepsisError::ActionOutOfRange(a));
                }
                Ok(Behavior::Constant(a as u32))
            }
            _ => Err(bad()),
        }
    }

    /// The policy as a 1442 × 8 table, built in f64 exactly as the reference builds its rows
    /// (ε-greedy: the one-hot π* row with its 1 set to `1 − ε`, plus `ε/8` everywhere).
    pub fn table(&self, mdp: &SepsisMdp) -> Result<TabularPolicy, SepsisError> {
        match self {
            Behavior::Uniform => Ok(TabularPolicy::uniform(N_STATES, N_ACTIONS)?),
            Behavior::Constant(a) => Ok(TabularPolicy::from_greedy_actions(
                &vec![*a; N_STATES],
                N_ACTIONS,
            )?),
            Behavior::EpsilonGreedy(eps) => {
                if !(0.0..=1.0).contains(eps) {
                    return Err(SepsisError::BadEpsilon(*eps));
                }
                let pi = mdp.optimal_policy(GAMMA)?;
                let mut probs = vec![0.0; N_STATES * N_ACTIONS];
                for (s, &a) in pi.iter().enumerate() {
                    probs[s * N_ACTIONS + a as usize] = 1.0 - eps;
                }
                for p in &mut probs {
                    *p += eps / N_ACTIONS as f64;
                }
                Ok(TabularPolicy::from_table(N_STATES, N_ACTIONS, probs)?)
            }
            Behavior::Table(t) => {
                if t.n_states() != N_STATES || t.n_actions() != N_ACTIONS {
                    return Err(SepsisError::PolicyShape {
                        n_states: t.n_states(),
                        n_actions: t.n_actions(),
                    });
                }
                Ok(t.clone())
            }
        }
    }

    /// A short name for reports (`random`, `epsilon-greedy:0.1`, …).
    pub fn name(&self) -> String {
        match self {
            Behavior::Uniform => "random".into(),
            Behavior::EpsilonGreedy(e) => format!("epsilon-greedy:{e}"),
            Behavior::Constant(a) => format!("constant:{a}"),
            Behavior::Table(_) => "table".into(),
        }
    }
}

/// numpy's legacy `choice(n, p=row)`: cumulative sum, divided by its last element, then
/// `searchsorted(cdf, U, side='right')`.
fn cumulative(row: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    let mut cdf: Vec<f64> = row
        .iter()
        .map(|&p| {
            acc += p;
            acc
        })
        .collect();
    let last = acc;
    for c in &mut cdf {
        *c /= last;
    }
    cdf
}

/// Number of cdf entries `≤ u` (numpy's `searchsorted(..., side='right')`).
fn search_right(cdf: &[f64], u: f64) -> usize {
    cdf.partition_point(|&c| c <= u)
}

/// One episode as the simulator produced it, before any dataset convention is applied.
#[derive(Debug, Clone, PartialEq)]
pub struct RawEpisode {
    /// The reference's `pt_id`: `seed · 100000 + i`.
    pub id: u64,
    /// `L + 1` visited full state indices (`s_0 … s_L`).
    pub states: Vec<u32>,
    /// The `L` actions taken.
    pub actions: Vec<u32>,
    /// Reward of the last step: ±1 if a terminal-type state was reached, else 0.
    pub outcome: i8,
}

impl RawEpisode {
    /// Number of simulator steps `L`.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// True when no step was taken (never for simulated episodes).
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// Draws from the stream: one double per decision, `U < t_i` picks outcome `i`.
struct StreamChance<'a>(&'a mut Mt19937);

impl Chance for StreamChance<'_> {
    fn choose(&mut self, thresholds: &[f64], _probs: &[f64]) -> usize {
        let u = self.0.next_f64();
        thresholds
            .iter()
            .position(|&t| u < t)
            .unwrap_or(thresholds.len())
    }
}

/// The reference's episode stream for one seed: `np.random.seed(seed)` followed by
/// `DataGenerator.simulate`, one episode at a time.
#[derive(Debug, Clone)]
pub struct Sampler {
    rng: Mt19937,
    /// Action cdf of every state.
    action_cdf: Vec<[f64; N_ACTIONS]>,
    /// Initial-state cdf of each diabetes half over its 720 states.
    init_cdf: [Vec<f64>; 2],
    /// `exp(log(1 − p))`, numpy's binomial inversion threshold.
    binomial_q: f64,
    seed: u32,
    next_index: u64,
}

impl Sampler {
    /// Seeds the stream and consumes the two warm-up doubles of the simulator's constructor.
    pub fn new(seed: u32, behavior: &TabularPolicy) -> Result<Self, SepsisError> {
        if behavior.n_states() != N_STATES || behavior.n_actions() != N_ACTIONS {
            return Err(SepsisError::PolicyShape {
                n_states: behavior.n_states(),
                n_actions: behavior.n_actions(),
            });
        }
        let action_cdf = (0..N_STATES)
            .map(|s| {
                let c = cumulative(behavior.row(s));
                let mut a = [0.0; N_ACTIONS];
                a.copy_from_slice(&c);
                a
            })
            .collect();
        let init_cdf = [0u8, 1].map(|d| {
            let base = d as u32 * HALF as u32;
            let support = non_terminating_states(d);
            let mut row = vec![0.0; HALF];
            for s in &support {
                row[(s - base) as usize] = 1.0 / support.len() as f64;
            }
            cumulative(&row)
        });
        let mut rng = Mt19937::new(seed);
        rng.next_f64();
        rng.next_f64();
        Ok(Sampler {
            rng,
            action_cdf,
            init_cdf,
            binomial_q: (1.0 - P_DIABETES).ln().exp(),
            seed,
            next_index: 0,
        })
    }

    /// numpy's `binomial(1, p)` by inversion, with its (practically unreachable) redraw.
    fn draw_diabetes(&mut self) -> u8 {
        let q = self.binomial_q;
        let p = P_DIABETES;
        let mut u = self.rng.next_f64();
        loop {
            if u <= q {
                return 0;
            }
            let px = (p * q) / (1.0 - p);
            if u - q <= px {
                return 1;
            }
            u = self.rng.next_f64();
        }
    }

    /// Simulates the next episode of the stream.
    pub fn next_episode(&mut self) -> RawEpisode {
        let diab = self.draw_diabetes();
        let u = self.rng.next_f64();
        let local = search_right(&self.init_cdf[diab as usize], u);
        let mut s = diab as u32 * HALF as u32 + local as u32;
        let mut states = vec![s];
        let mut actions = Vec::new();
        let mut outcome = 0i8;
        for _ in 0..MAX_STEPS {
            let u = self.rng.next_f64();
            let a = search_right(&self.action_cdf[s as usize], u).min(N_ACTIONS - 1) as u32;
            let state = State::decode(s).expect("the sampler only visits real states");
            let action = Action::decode(a).expect("action in range");
            let next = transition(state, action, &mut StreamChance(&mut self.rng)).index();
            actions.push(a);
            states.push(next);
            s = next;
            match state_class(next) {
                Some(StateClass::DeathType) => {
                    outcome = -1;
                    break;
                }
                Some(StateClass::DischargeType) => {
                    outcome = 1;
                    break;
                }
                _ => {}
            }
        }
        let id = self.seed as u64 * 100_000 + self.next_index;
        self.next_index += 1;
        RawEpisode {
            id,
            states,
            actions,
            outcome,
        }
    }

    /// Number of doubles drawn from the stream so far (warm-up included).
    pub fn doubles_drawn(&self) -> u64 {
        self.rng.outputs() / 2
    }

    /// Simulates and discards `k` episodes: draw counts vary per episode, so this is the only
    /// way to reach episode `k` of the stream.
    pub fn skip(&mut self, k: u64) {
        for _ in 0..k {
            self.next_episode();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::convert::{simulate, summarize};
    use super::*;

    #[test]
    fn first_episode_of_seed_1_matches_the_reference_trace() {
        let mdp = SepsisMdp::new();
        let raw = simulate(&mdp, &Behavior::Uniform, 1, 0, 1).unwrap();
        assert_eq!(raw[0].states, [299, 338, 459, 458, 699, 698, 662]);
        assert_eq!(raw[0].actions, [1, 3, 1, 3, 1, 5]);
        assert_eq!(raw[0].outcome, -1);
        assert_eq!(raw[0].id, 100_000);
    }

    #[test]
    fn seed_1_uniform_stream_matches_the_reference_check_values() {
        let mdp = SepsisMdp::new();
        let raw = simulate(&mdp, &Behavior::Uniform, 1, 0, 100_000).unwrap();
        assert_eq!(summarize(&raw).nn_rows, 1_467_199);
        let run9 = &raw[90_000..];
        let s = summarize(run9);
        assert_eq!((s.nn_rows, s.tabular_rows), (146_571, 86_859));
        let first = &run9[0];
        assert_eq!(first.id, 190_000);
        assert_eq!(first.states, [155, 155, 156, 157, 157, 154, 156, 194]);
        assert_eq!(first.actions, [3, 4, 6, 6, 1, 4, 1]);
        assert_eq!(first.outcome, -1);
        let last = run9.last().unwrap();
        assert_eq!(last.id, 199_999);
        assert_eq!(
            (last.states.as_slice(), last.actions.as_slice()),
            (&[576, 658][..], &[1][..])
        );
        assert_eq!(last.outcome, -1);
        // Skipping gives exactly the tail of the full stream.
        let skipped = simulate(&mdp, &Behavior::Uniform, 1, 90_000, 10_000).unwrap();
        assert_eq!(skipped, run9);
    }

    #[test]
    fn sampled_transitions_agree_with_the_exact_rows() {
        // Each frequency is within 5 standard errors of its exact probability (a false alarm
        // has probability below 1e-6 per entry), and nothing outside the support is drawn.
        let mdp = SepsisMdp::new();
        let n = 100_000usize;
        let mut rng = Mt19937::new(12345);
        // Non-diabetic and diabetic states, with and without treatments, all 8 actions.
        for &s in &[56u32, 299, 338, 856, 1000, 1097] {
            for a in [0u32, 1, 3, 5, 6, 7] {
                let row = mdp.transition_row(s, a);
                let mut counts = vec![0usize; N_STATES];
                let state = State::decode(s).unwrap();
                let action = Action::decode(a).unwrap();
                for _ in 0..n {
                    counts[transition(state, action, &mut StreamChance(&mut rng)).index()
                        as usize] += 1;
                }
                let mut covered = 0;
                for &(t, p) in row {
                    let freq = counts[t as usize] as f64 / n as f64;
                    let se = (p * (1.0 - p) / n as f64).sqrt();
                    assert!(
                        (freq - p).abs() <= 5.0 * se + 1e-12,
                        "({s}, {a}) → {t}: {freq} vs {p}"
                    );
                    covered += counts[t as usize];
                }
                assert_eq!(covered, n, "({s}, {a}) drew outside the exact support");
            }
        }
    }
}
