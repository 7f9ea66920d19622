//! Dataset throughput at the simulator's scale (100,000 episodes, about 1.4M steps, 21
//! binary features drawn from 1,440 discrete states): validation, the native transitions,
//! (x, a) grouping, distinct successors, and the JSON and CSV round trips, each reported as a
//! ratio to a baseline measured in the same run — one plain pass that sums every feature and
//! reward of the dataset (the least any full validation must do).
//!
//! Run: `cargo bench --workspace --bench dataset` (prints one JSON object).

use std::hint::black_box;
use std::time::Instant;

use ope::dataset::{CsvOptions, Dataset, Episode, EpisodeEnd, Step, SCHEMA_VERSION};

const EPISODES: usize = 100_000;
const D: usize = 21;
const STATES: u64 = 1440;
const REPS: usize = 3;

/// SplitMix64, so the bench data are the same in every run.
fn next(s: &mut u64) -> u64 {
    *s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *s;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn features(state: u64) -> Vec<f32> {
    // A fixed injective binary code of the state, like the sepsis one-hot features.
    let code = state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 43;
    (0..D).map(|j| ((code >> j) & 1) as f32).collect()
}

fn build() -> Dataset {
    let mut s = 1u64;
    let episodes = (0..EPISODES)
        .map(|e| {
            let len = 1 + (next(&mut s) % 20) as usize;
            let terminated = !next(&mut s).is_multiple_of(3);
            let mut steps: Vec<Step> = (0..len)
                .map(|_| Step {
                    features: features(next(&mut s) % STATES),
                    state: None,
                    action: Some((next(&mut s) % 8) as u32),
                    reward: 0.0,
                    propensity: None,
                })
                .collect();
            if terminated {
                steps.push(Step {
                    features: features(next(&mut s) % STATES),
                    state: None,
                    action: None,
                    reward: if next(&mut s).is_multiple_of(2) {
                        1.0
                    } else {
                        -1.0
                    },
                    propensity: None,
                });
            }
            Episode {
                id: 100_000 + e as u64,
                end: if terminated {
                    EpisodeEnd::Terminated
                } else {
                    EpisodeEnd::Truncated
                },
                steps,
            }
        })
        .collect();
    Dataset {
        schema_version: SCHEMA_VERSION,
        feature_dim: D,
        n_actions: 8,
        gamma: 0.99,
        n_states: None,
        episodes,
        feature_names: Vec::new(),
    }
}

/// Median wall time in seconds of `reps` runs of `f`.
fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let dataset = build();
    let steps = dataset.n_steps();
    let baseline = time(REPS, || {
        let mut acc = 0.0f64;
        for e in &dataset.episodes {
            for s in &e.steps {
                acc += s.reward + s.features.iter().map(|&v| f64::from(v)).sum::<f64>();
            }
        }
        acc
    });
    let validate = time(REPS, || dataset.validate().is_ok());
    let transitions = time(REPS, || dataset.transitions());
    let tr = dataset.transitions();
    let group = time(REPS, || tr.group_state_actions());
    let groups = tr.group_state_actions();
    let distinct = time(REPS, || tr.distinct_successors());
    let n_distinct = tr.distinct_successors().len();
    let json_write = time(1, || dataset.to_json_vec());
    let json = dataset.to_json_vec();
    let json_read = time(1, || Dataset::from_json_slice(&json).map(|d| d.n_steps()));
    // An upload is parsed from the file its body was streamed to: through a buffered reader
    // (what the coordinator does), or read whole first (the speed a memory map would give,
    // since the parse is then the same slice parse, but at the cost of the whole body).
    let path = std::env::temp_dir().join(format!("opesel-bench-{}.json", std::process::id()));
    std::fs::write(&path, &json).expect("a temporary file");
    let open = || std::fs::File::open(&path).map(|f| std::io::BufReader::with_capacity(1 << 20, f));
    let json_file_buffered = time(REPS, || {
        Dataset::from_json_reader(open).map(|d| d.map(|d| d.n_steps()).ok())
    });
    let json_file_whole = time(REPS, || {
        let bytes = std::fs::read(&path).expect("the file");
        Dataset::from_json_slice(&bytes).map(|d| d.n_steps())
    });
    let _ = std::fs::remove_file(&path);
    let csv_write = time(1, || dataset.to_csv_vec());
    let csv = dataset.to_csv_vec();
    let options = CsvOptions {
        n_actions: 8,
        gamma: 0.99,
        n_states: None,
    };
    let csv_read = time(1, || {
        Dataset::from_csv_reader(csv.as_slice(), options).map(|d| d.n_steps())
    });
    let ratio = |t: f64| (t / baseline * 100.0).round() / 100.0;
    println!(
        "{}",
        serde_json::json!({
            "bench": "dataset",
            "episodes": EPISODES,
            "steps": steps,
            "rows": tr.len(),
            "groups": groups.len(),
            "distinct_successors": n_distinct,
            "baseline_sum_pass_s": baseline,
            "seconds": {
                "validate": validate,
                "transitions": transitions,
                "group_state_actions": group,
                "distinct_successors": distinct,
                "json_write": json_write,
                "json_read_validate": json_read,
                "json_file_buffered_read_validate": json_file_buffered,
                "json_file_whole_read_validate": json_file_whole,
                "csv_write": csv_write,
                "csv_read_validate": csv_read,
            },
            "ratio_to_baseline": {
                "validate": ratio(validate),
                "transitions": ratio(transitions),
                "group_state_actions": ratio(group),
                "distinct_successors": ratio(distinct),
                "json_write": ratio(json_write),
                "json_read_validate": ratio(json_read),
                "json_file_buffered_read_validate": ratio(json_file_buffered),
                "json_file_whole_read_validate": ratio(json_file_whole),
                "csv_write": ratio(csv_write),
                "csv_read_validate": ratio(csv_read),
            },
            "json_mb": json.len() as f64 / 1e6,
            "csv_mb": csv.len() as f64 / 1e6,
        })
    );
}
