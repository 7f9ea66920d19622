//! `.npz` import in the flat array layout of d3rlpy's `MDPDataset` and Minari: one row per
//! step, episodes cut where `terminals` or `timeouts` is set.
//!
//! # Arrays
//!
//! - `observations`: `(N, d)` (or `(N,)` for one feature), any float or integer dtype;
//! - `actions`: `(N,)` or `(N, 1)` integers (or floats holding integers) in `0..n_actions`;
//! - `rewards`: `(N,)` or `(N, 1)`;
//! - `terminals`: `(N,)` or `(N, 1)`, nonzero where the episode reached a terminal state after
//!   that step;
//! - `timeouts` (optional): nonzero where the episode was cut off after that step;
//! - `propensities` (optional): the logged behaviour probability of each step's action.
//!
//! Step `i` ends its episode when `terminals[i]` (the episode is *terminated*) or
//! `timeouts[i]` (*truncated*); rows after the last such step form a final truncated episode.
//! Episode ids are 0, 1, 2, … in file order. A terminated episode gets an action-less exit
//! step after its last row (reward 0, the last observation repeated; its transition is
//! `done`, so those features are never bootstrapped from). A truncated episode's last row has
//! no recorded successor and so gives no transition, as in every opesel dataset.
//!
//! Errors name the array and the row (`actions.npy, row 17: …`).

use std::io::{Read, Seek};

use npyz::{DType, NpyFile, TypeChar};

use super::validate::validate_facts;
use super::{Dataset, DatasetError, Episode, EpisodeEnd, Step, SCHEMA_VERSION};

/// The dataset facts an `.npz` file does not carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NpzOptions {
    /// Actions are integers in `0..n_actions`.
    pub n_actions: usize,
    /// Discount factor γ in `[0, 1]`.
    pub gamma: f64,
}

fn npz_error(array: &str, message: impl Into<String>) -> DatasetError {
    DatasetError::Npz {
        array: array.to_owned(),
        message: message.into(),
    }
}

/// One array read as f64 with its shape.
struct Array {
    name: &'static str,
    shape: Vec<u64>,
    values: Vec<f64>,
}

impl Array {
    /// The array as one value per step: shape `(n,)` or `(n, 1)`.
    fn per_step(&self, n: usize) -> Result<&[f64], DatasetError> {
        let ok = match self.shape.as_slice() {
            [rows] => *rows as usize == n,
            [rows, 1] => *rows as usize == n,
            _ => false,
        };
        if !ok {
            return Err(npz_error(
                &format!("{}.npy", self.name),
                format!(
                    "shape {:?}, expected ({n},) or ({n}, 1) to match observations",
                    self.shape
                ),
            ));
        }
        Ok(&self.values)
    }
}

fn read_array<R: Read + Seek>(
    archive: &mut zip::ZipArchive<R>,
    name: &'static str,
) -> Result<Option<Array>, DatasetError> {
    let file_name = format!("{name}.npy");
    let fail = |m: String| npz_error(&file_name, m);
    let member = match archive.by_name(&file_name) {
        Ok(member) => member,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(fail(format!("cannot read: {e}"))),
    };
    let file = NpyFile::new(member).map_err(|e| fail(format!("not a .npy array: {e}")))?;
    let shape = file.shape().to_vec();
    let (kind, size) = match file.dtype() {
        DType::Plain(ts) => (ts.type_char(), ts.size_field()),
        other => return Err(fail(format!("unsupported dtype {}", other.descr()))),
    };
    let read_err = |e: std::io::Error| fail(format!("cannot read the data: {e}"));
    let values: Vec<f64> = match (kind, size) {
        (TypeChar::Float, 4) => conv(file.into_vec::<f32>().map_err(read_err)?),
        (TypeChar::Float, 8) => file.into_vec::<f64>().map_err(read_err)?,
        (TypeChar::Int, 1) => conv(file.into_vec::<i8>().map_err(read_err)?),
        (TypeChar::Int, 2) => conv(file.into_vec::<i16>().map_err(read_err)?),
        (TypeChar::Int, 4) => conv(file.into_vec::<i32>().map_err(read_err)?),
        // Integers beyond 2^53 are not valid actions or rewards anyway; the range checks
        // below see the rounded value.
        (TypeChar::Int, 8) => file
            .into_vec::<i64>()
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        (TypeChar::Bool, 1) => file
            .into_vec::<bool>()
            .map_err(read_err)?
            .into_iter()
            .map(|b| if b { 1.0 } else { 0.0 })
            .collect(),
        (TypeChar::Uint, 1) => conv(file.into_vec::<u8>().map_err(read_err)?),
        (TypeChar::Uint, 2) => conv(file.into_vec::<u16>().map_err(read_err)?),
        (TypeChar::Uint, 4) => conv(file.into_vec::<u32>().map_err(read_err)?),
        (TypeChar::Uint, 8) => file
            .into_vec::<u64>()
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        (kind, size) => {
            return Err(fail(format!(
                "unsupported dtype ({kind:?}, {size} bytes): use floats, integers or booleans"
            )))
        }
    };
    let expected: u64 = shape.iter().product();
    if values.len() as u64 != expected {
        return Err(fail(format!("{} values for shape {shape:?}", values.len())));
    }
    Ok(Some(Array {
        name,
        shape,
        values,
    }))
}

fn conv<T: Into<f64>>(values: Vec<T>) -> Vec<f64> {
    values.into_iter().map(Into::into).collect()
}

impl Dataset {
    /// Imports the arrays of an `.npz` file (see the module docs) and validates the dataset.
    pub fn from_npz_reader<R: Read + Seek>(
        reader: R,
        options: NpzOptions,
    ) -> Result<Dataset, DatasetError> {
        let mut archive = zip::ZipArchive::new(reader)
            .map_err(|e| npz_error("archive", format!("not an .npz (zip) archive: {e}")))?;
        let required = |a: Option<Array>, name: &str| {
            a.ok_or_else(|| npz_error(&format!("{name}.npy"), "missing array"))
        };
        let obs = required(read_array(&mut archive, "observations")?, "observations")?;
        let actions = required(read_array(&mut archive, "actions")?, "actions")?;
        let rewards = required(read_array(&mut archive, "rewards")?, "rewards")?;
        let terminals = required(read_array(&mut archive, "terminals")?, "terminals")?;
        let timeouts = read_array(&mut archive, "timeouts")?;
        let propensities = read_array(&mut archive, "propensities")?;

        let (n, d) = match obs.shape.as_slice() {
            [n] => (*n as usize, 1),
            [n, d] => (*n as usize, *d as usize),
            other => {
                return Err(npz_error(
                    "observations.npy",
                    format!("shape {other:?}, expected (N, d)"),
                ))
            }
        };
        validate_facts(options.gamma, d, options.n_actions, None)?;
        if n == 0 {
            return Err(DatasetError::NoEpisodes);
        }
        let actions = actions.per_step(n)?;
        let rewards = rewards.per_step(n)?;
        let terminals = terminals.per_step(n)?;
        let timeouts = timeouts.as_ref().map(|a| a.per_step(n)).transpose()?;
        let propensities = propensities.as_ref().map(|a| a.per_step(n)).transpose()?;

        let mut episodes = Vec::new();
        let mut steps: Vec<Step> = Vec::new();
        // The file row of each episode's first step, to locate validation errors.
        let mut first_rows = Vec::new();
        let mut first_row = 0;
        for i in 0..n {
            let a = actions[i];
            if !(a.fract() == 0.0 && a >= 0.0 && a <= f64::from(u32::MAX)) {
                return Err(npz_error(
                    "actions.npy",
                    format!("row {i}: {a} is not a non-negative integer"),
                ));
            }
            steps.push(Step {
                features: obs.values[i * d..(i + 1) * d]
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
                state: None,
                action: Some(a as u32),
                reward: rewards[i],
                propensity: propensities.map(|p| p[i]),
            });
            let terminal = terminals[i] != 0.0;
            let timeout = timeouts.is_some_and(|t| t[i] != 0.0);
            if terminal || timeout || i + 1 == n {
                if terminal {
                    // The action-less exit step after the terminal action, so that the last
                    // transition exists (`done`, never bootstrapped from its features).
                    let last = &steps[steps.len() - 1];
                    let exit = Step {
                        features: last.features.clone(),
                        state: None,
                        action: None,
                        reward: 0.0,
                        propensity: None,
                    };
                    steps.push(exit);
                }
                first_rows.push(first_row);
                first_row = i + 1;
                episodes.push(Episode {
                    id: episodes.len() as u64,
                    end: if terminal {
                        EpisodeEnd::Terminated
                    } else {
                        EpisodeEnd::Truncated
                    },
                    steps: std::mem::take(&mut steps),
                });
            }
        }
        let dataset = Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: d,
            n_actions: options.n_actions,
            gamma: options.gamma,
            n_states: None,
            feature_names: Vec::new(),
            episodes,
        };
        if let Err(err) = dataset.validate() {
            // Point at the array and row the problem comes from.
            let Some((episode, step, field)) = err.location() else {
                return Err(err);
            };
            let row = first_rows.get(episode).copied().unwrap_or(0) + step.unwrap_or(0);
            use super::error::StepField;
            let array = match field {
                StepField::Action => "actions.npy",
                StepField::Reward => "rewards.npy",
                StepField::Propensity => "propensities.npy",
                _ => "observations.npy",
            };
            return Err(npz_error(array, format!("row {row}: {err}")));
        }
        Ok(dataset)
    }
}

#[cfg(test)]
mod tests {
    use std::io::Cursor;

    use npyz::WriterBuilder;

    use super::*;

    /// An `.npz` archive holding the given arrays, deflated as `np.savez_compressed` writes.
    pub(crate) fn npz(arrays: &[(&str, Vec<u64>, NpzData)]) -> Vec<u8> {
        fn member<T: npyz::AutoSerialize + Copy>(shape: &[u64], v: &[T]) -> Vec<u8> {
            let mut out = Vec::new();
            let mut w = npyz::WriteOptions::<T>::new()
                .default_dtype()
                .shape(shape)
                .writer(&mut out)
                .begin_nd()
                .unwrap();
            w.extend(v.iter().copied()).unwrap();
            w.finish().unwrap();
            out
        }
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        for (name, shape, data) in arrays {
            let bytes = match data {
                NpzData::F32(v) => member(shape, v),
                NpzData::I64(v) => member(shape, v),
                NpzData::Bool(v) => member(shape, v),
            };
            let options = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Deflated);
            zip.start_file(format!("{name}.npy"), options).unwrap();
            std::io::Write::write_all(&mut zip, &bytes).unwrap();
        }
        zip.finish().unwrap().into_inner()
    }

    pub(crate) enum NpzData {
        F32(Vec<f32>),
        I64(Vec<i64>),
        Bool(Vec<bool>),
    }

    const OPTIONS: NpzOptions = NpzOptions {
        n_actions: 3,
        gamma: 0.9,
    };

    type Arrays = Vec<(&'static str, Vec<u64>, NpzData)>;

    fn d3rlpy_arrays() -> Arrays {
        vec![
            (
                "observations",
                vec![5, 2],
                NpzData::F32(vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]),
            ),
            ("actions", vec![5], NpzData::I64(vec![0, 2, 1, 1, 0])),
            (
                "rewards",
                vec![5, 1],
                NpzData::F32(vec![0.0, 0.0, 1.0, 0.5, -1.0]),
            ),
            (
                "terminals",
                vec![5],
                NpzData::Bool(vec![false, false, true, false, false]),
            ),
            (
                "timeouts",
                vec![5],
                NpzData::Bool(vec![false, false, false, true, false]),
            ),
            (
                "propensities",
                vec![5],
                NpzData::F32(vec![0.5, 0.25, 1.0, 0.125, 0.5]),
            ),
        ]
    }

    #[test]
    fn d3rlpy_layout_cuts_episodes_at_terminals_and_timeouts() {
        let bytes = npz(&d3rlpy_arrays());
        let d = Dataset::from_npz_reader(Cursor::new(bytes), OPTIONS).unwrap();
        assert_eq!(d.feature_dim, 2);
        let shape: Vec<(EpisodeEnd, usize)> =
            d.episodes.iter().map(|e| (e.end, e.steps.len())).collect();
        assert_eq!(
            shape,
            vec![
                (EpisodeEnd::Terminated, 4),
                (EpisodeEnd::Truncated, 1),
                (EpisodeEnd::Truncated, 1)
            ]
        );
        assert_eq!(d.episodes[0].steps[1].features, vec![2.0, 3.0]);
        assert_eq!(d.episodes[0].steps[1].action, Some(2));
        assert_eq!(d.episodes[0].steps[2].reward, 1.0);
        assert_eq!(d.episodes[1].steps[0].propensity, Some(0.125));
        assert_eq!(d.episodes[2].steps[0].reward, -1.0);
        // The terminal action's reward is in the last transition, which is `done`.
        let tr = d.transitions();
        assert_eq!(tr.rewards[..3], [0.0, 0.0, 1.0]);
        assert_eq!(tr.done[..3], [false, false, true]);
    }

    #[test]
    fn bad_arrays_are_named_with_their_row() {
        let err = |edit: &dyn Fn(&mut Arrays)| {
            let mut arrays = d3rlpy_arrays();
            edit(&mut arrays);
            Dataset::from_npz_reader(Cursor::new(npz(&arrays)), OPTIONS).unwrap_err()
        };
        let e = err(&|a| a[1].2 = NpzData::I64(vec![0, 2, 3, 1, 0]));
        assert_eq!(e.field().as_deref(), Some("actions.npy"));
        assert!(e.to_string().contains("row 2"), "{e}");
        assert!(e.to_string().contains("out of range"), "{e}");
        let e = err(&|a| a[1].2 = NpzData::I64(vec![0, 2, -1, 1, 0]));
        assert!(
            e.to_string()
                .contains("row 2: -1 is not a non-negative integer"),
            "{e}"
        );
        let e = err(&|a| a[5].2 = NpzData::F32(vec![0.5, 0.25, 1.0, 0.0, 0.5]));
        assert_eq!(e.field().as_deref(), Some("propensities.npy"));
        assert!(e.to_string().contains("row 3"), "{e}");
        let e = err(&|a| {
            a.remove(2);
        });
        assert_eq!(e.to_string(), "rewards.npy: missing array");
        let e = err(&|a| {
            a[3].1 = vec![4];
            a[3].2 = NpzData::Bool(vec![false; 4]);
        });
        assert_eq!(e.field().as_deref(), Some("terminals.npy"));
        assert!(e.to_string().contains("expected (5,) or (5, 1)"), "{e}");
        let e = err(&|a| {
            a[0].2 = NpzData::F32(vec![0.0, f32::NAN, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
        });
        assert_eq!(e.field().as_deref(), Some("observations.npy"));
        assert!(e.to_string().contains("row 0"), "{e}");
        let e =
            Dataset::from_npz_reader(Cursor::new(b"episode,step\n".to_vec()), OPTIONS).unwrap_err();
        assert_eq!(e.code(), "invalid_npz");
    }
}
