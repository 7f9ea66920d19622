//! The compact binary form a worker keeps of each dataset it has parsed.
//!
//! The coordinator stores and serves datasets in the canonical JSON, which is slow to parse
//! (a million steps of 48 features is hundreds of megabytes of decimal text). A worker parses
//! that once and keeps this form on disk: fixed-width little-endian columns that decode with
//! no number parsing at all. It is a private cache format of the worker, never sent anywhere,
//! so it carries a layout version and is simply rebuilt from the JSON when the version (or
//! anything else) does not match.
//!
//! # Layout (version 1), all integers and floats little-endian
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `OPDSBIN\0` |
//! | 4 | layout version `u32` (1) |
//! | 32 | SHA-256 of the JSON artifact the file was built from (its name) |
//! | 4 | `schema_version` `u32` |
//! | 8 · 4 | `feature_dim`, `n_actions`, `n_states` (`u64::MAX` when absent), `gamma` (`f64` bits) |
//! | 8 · 3 | number of feature names N, episodes E, steps S (`u64`) |
//! | N × (8 + len) | each feature name: byte length `u64`, UTF-8 bytes |
//! | E × 8 | episode ids `u64` |
//! | E × 8 | episode lengths (steps) `u64` |
//! | E × 1 | episode ends: 0 terminated, 1 truncated |
//! | S × 1 | step flags: bit 0 state, bit 1 action, bit 2 propensity present |
//! | S × 4 | states `u32` (0 when absent) |
//! | S × 4 | actions `u32` (0 when absent) |
//! | S × 8 | rewards `f64` |
//! | S × 8 | propensities `f64` (0 when absent) |
//! | S · feature_dim × 4 | features `f32`, step-major |
//! | 4 | CRC-32 (IEEE) of every byte before it |
//!
//! Floats are stored as their bit patterns, so a decoded dataset is bit-identical to the one
//! encoded. [`decode`] checks the magic, version, name, every length against the file size
//! and the checksum before it builds anything, so a truncated or corrupted file is an error,
//! never a panic or a wrong dataset.

use std::io::{self, Write};

use ope::dataset::{Dataset, Episode, EpisodeEnd, Step};
use opesel_protocol::ArtifactHash;

/// First bytes of every file.
const MAGIC: &[u8; 8] = b"OPDSBIN\0";
/// The layout written and read by this build.
pub const LAYOUT_VERSION: u32 = 1;
/// Fixed header bytes before the feature names.
const HEADER: usize = 8 + 4 + 32 + 4 + 8 * 4 + 8 * 3;

const HAS_STATE: u8 = 1;
const HAS_ACTION: u8 = 2;
const HAS_PROPENSITY: u8 = 4;

/// Why a file is not a usable binary dataset.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cached binary dataset is unusable: {0}")]
pub struct DecodeError(pub String);

fn bad(message: impl Into<String>) -> DecodeError {
    DecodeError(message.into())
}

/// A writer that keeps the CRC-32 of what went through it.
struct Checksummed<W> {
    inner: W,
    crc: crc32fast::Hasher,
}

impl<W: Write> Checksummed<W> {
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.crc.update(bytes);
        self.inner.write_all(bytes)
    }
}

/// Writes `dataset` (the parsed form of the artifact `hash`) in the binary layout to `out`
/// (buffer it: the columns are written a few bytes at a time).
pub fn encode(dataset: &Dataset, hash: &ArtifactHash, out: impl Write) -> io::Result<()> {
    let mut w = Checksummed {
        inner: out,
        crc: crc32fast::Hasher::new(),
    };
    let hash_bytes = hash_bytes(hash).map_err(|e| io::Error::other(e.0))?;
    let steps = || dataset.episodes.iter().flat_map(|e| e.steps.iter());
    let n_steps = steps().count() as u64;
    w.put(MAGIC)?;
    w.put(&LAYOUT_VERSION.to_le_bytes())?;
    w.put(&hash_bytes)?;
    w.put(&dataset.schema_version.to_le_bytes())?;
    for v in [
        dataset.feature_dim as u64,
        dataset.n_actions as u64,
        dataset.n_states.map_or(u64::MAX, |n| n as u64),
        dataset.gamma.to_bits(),
        dataset.feature_names.len() as u64,
        dataset.episodes.len() as u64,
        n_steps,
    ] {
        w.put(&v.to_le_bytes())?;
    }
    for name in &dataset.feature_names {
        w.put(&(name.len() as u64).to_le_bytes())?;
        w.put(name.as_bytes())?;
    }
    for e in &dataset.episodes {
        w.put(&e.id.to_le_bytes())?;
    }
    for e in &dataset.episodes {
        w.put(&(e.steps.len() as u64).to_le_bytes())?;
    }
    let ends: Vec<u8> = dataset
        .episodes
        .iter()
        .map(|e| match e.end {
            EpisodeEnd::Terminated => 0,
            EpisodeEnd::Truncated => 1,
        })
        .collect();
    w.put(&ends)?;
    let flags: Vec<u8> = steps()
        .map(|s| {
            let mut f = 0;
            if s.state.is_some() {
                f |= HAS_STATE;
            }
            if s.action.is_some() {
                f |= HAS_ACTION;
            }
            if s.propensity.is_some() {
                f |= HAS_PROPENSITY;
            }
            f
        })
        .collect();
    w.put(&flags)?;
    for s in steps() {
        w.put(&s.state.unwrap_or(0).to_le_bytes())?;
    }
    for s in steps() {
        w.put(&s.action.unwrap_or(0).to_le_bytes())?;
    }
    for s in steps() {
        w.put(&s.reward.to_bits().to_le_bytes())?;
    }
    for s in steps() {
        w.put(&s.propensity.unwrap_or(0.0).to_bits().to_le_bytes())?;
    }
    let mut row = Vec::with_capacity(dataset.feature_dim * 4);
    for s in steps() {
        if s.features.len() != dataset.feature_dim {
            return Err(io::Error::other(format!(
                "a step has {} features, the dataset {}",
                s.features.len(),
                dataset.feature_dim
            )));
        }
        row.clear();
        for f in &s.features {
            row.extend_from_slice(&f.to_bits().to_le_bytes());
        }
        w.put(&row)?;
    }
    let crc = w.crc.clone().finalize();
    w.inner.write_all(&crc.to_le_bytes())?;
    w.inner.flush()
}

/// [`encode`] into memory.
pub fn encode_to_vec(dataset: &Dataset, hash: &ArtifactHash) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec fails only on a step of the wrong length, which a validated
    // dataset does not have; the caller then gets an empty (undecodable) buffer.
    if encode(dataset, hash, &mut out).is_err() {
        out.clear();
    }
    out
}

/// The 32 raw bytes of `hash`.
fn hash_bytes(hash: &ArtifactHash) -> Result<[u8; 32], DecodeError> {
    let raw = hex::decode(hash.as_str()).map_err(|e| bad(format!("bad hash: {e}")))?;
    raw.try_into().map_err(|_| bad("a hash is 32 bytes"))
}

/// A bounds-checked cursor over the file's bytes.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], DecodeError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&end| end <= self.bytes.len())
            .ok_or_else(|| bad(format!("truncated in {what}")))?;
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }

    fn u32(&mut self, what: &str) -> Result<u32, DecodeError> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self, what: &str) -> Result<u64, DecodeError> {
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn usize(&mut self, what: &str) -> Result<usize, DecodeError> {
        usize::try_from(self.u64(what)?).map_err(|_| bad(format!("{what} overflows")))
    }

    /// A column of `n` items of `width` bytes.
    fn column(&mut self, n: usize, width: usize, what: &str) -> Result<&'a [u8], DecodeError> {
        let len = n
            .checked_mul(width)
            .ok_or_else(|| bad(format!("{what} overflows")))?;
        self.take(len, what)
    }
}

fn u32_at(col: &[u8], i: usize) -> u32 {
    let b = &col[4 * i..4 * i + 4];
    u32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

fn u64_at(col: &[u8], i: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&col[8 * i..8 * i + 8]);
    u64::from_le_bytes(a)
}

/// Reads a file written by [`encode`] for the artifact `hash`: checks the checksum, magic,
/// version and name, then every length, then builds the dataset.
pub fn decode(bytes: &[u8], hash: &ArtifactHash) -> Result<Dataset, DecodeError> {
    let body_len = bytes
        .len()
        .checked_sub(4)
        .ok_or_else(|| bad("shorter than its checksum"))?;
    let (body, crc) = bytes.split_at(body_len);
    let stored = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if crc32fast::hash(body) != stored {
        return Err(bad("checksum mismatch (corrupt or truncated file)"));
    }
    if body.len() < HEADER {
        return Err(bad("shorter than its header"));
    }
    let mut r = Reader { bytes: body, at: 0 };
    if r.take(8, "magic")? != MAGIC {
        return Err(bad("not a binary dataset (magic)"));
    }
    let version = r.u32("version")?;
    if version != LAYOUT_VERSION {
        return Err(bad(format!(
            "layout version {version}, this worker reads {LAYOUT_VERSION}"
        )));
    }
    if r.take(32, "hash")? != hash_bytes(hash)? {
        return Err(bad(format!("built from another artifact than {hash}")));
    }
    let schema_version = r.u32("schema_version")?;
    let feature_dim = r.usize("feature_dim")?;
    let n_actions = r.usize("n_actions")?;
    let n_states = match r.u64("n_states")? {
        u64::MAX => None,
        n => Some(usize::try_from(n).map_err(|_| bad("n_states overflows"))?),
    };
    let gamma = f64::from_bits(r.u64("gamma")?);
    let n_names = r.usize("feature name count")?;
    let n_episodes = r.usize("episode count")?;
    let n_steps = r.usize("step count")?;
    // Every count is bounded by the bytes left before anything is allocated for it.
    let left = body.len() - r.at;
    if n_names > left / 8 || n_episodes > left / 17 || n_steps > left / 25 {
        return Err(bad("counts exceed the file size"));
    }
    let mut feature_names = Vec::with_capacity(n_names);
    for _ in 0..n_names {
        let len = r.usize("feature name length")?;
        let name = r.take(len, "feature name")?;
        let name = std::str::from_utf8(name).map_err(|_| bad("feature name is not UTF-8"))?;
        feature_names.push(name.to_owned());
    }
    let ids = r.column(n_episodes, 8, "episode ids")?;
    let lengths = r.column(n_episodes, 8, "episode lengths")?;
    let ends = r.column(n_episodes, 1, "episode ends")?;
    let flags = r.column(n_steps, 1, "step flags")?;
    let states = r.column(n_steps, 4, "states")?;
    let actions = r.column(n_steps, 4, "actions")?;
    let rewards = r.column(n_steps, 8, "rewards")?;
    let propensities = r.column(n_steps, 8, "propensities")?;
    let row_bytes = feature_dim
        .checked_mul(4)
        .ok_or_else(|| bad("feature_dim overflows"))?;
    let features = r.column(n_steps, row_bytes, "features")?;
    if r.at != body.len() {
        return Err(bad("trailing bytes"));
    }
    let mut total = 0usize;
    for e in 0..n_episodes {
        total = usize::try_from(u64_at(lengths, e))
            .ok()
            .and_then(|n| total.checked_add(n))
            .ok_or_else(|| bad("episode lengths overflow"))?;
    }
    if total != n_steps {
        return Err(bad(format!(
            "episode lengths add up to {total} steps, the file has {n_steps}"
        )));
    }
    let mut episodes = Vec::with_capacity(n_episodes);
    let mut i = 0usize;
    for (e, &end) in ends.iter().enumerate() {
        let end = match end {
            0 => EpisodeEnd::Terminated,
            1 => EpisodeEnd::Truncated,
            other => return Err(bad(format!("episode end code {other}"))),
        };
        // Bounded above: the lengths add up to n_steps.
        let len = u64_at(lengths, e) as usize;
        let mut steps = Vec::with_capacity(len);
        for _ in 0..len {
            let f = flags[i];
            let row = &features[i * row_bytes..(i + 1) * row_bytes];
            steps.push(Step {
                features: row
                    .chunks_exact(4)
                    .map(|b| f32::from_bits(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                    .collect(),
                state: (f & HAS_STATE != 0).then(|| u32_at(states, i)),
                action: (f & HAS_ACTION != 0).then(|| u32_at(actions, i)),
                reward: f64::from_bits(u64_at(rewards, i)),
                propensity: (f & HAS_PROPENSITY != 0)
                    .then(|| f64::from_bits(u64_at(propensities, i))),
            });
            i += 1;
        }
        episodes.push(Episode {
            id: u64_at(ids, e),
            end,
            steps,
        });
    }
    Ok(Dataset {
        schema_version,
        feature_dim,
        n_actions,
        gamma,
        n_states,
        feature_names,
        episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::artifact_hash;

    /// A small dataset using every optional field both ways, and awkward float bit patterns.
    fn sample() -> Dataset {
        let step = |features: Vec<f32>, state, action, reward, propensity| Step {
            features,
            state,
            action,
            reward,
            propensity,
        };
        Dataset {
            schema_version: ope::dataset::SCHEMA_VERSION,
            feature_dim: 3,
            n_actions: 4,
            gamma: 0.99,
            n_states: Some(7),
            feature_names: vec!["HR".into(), "SysBP".into(), "lactate µmol".into()],
            episodes: vec![
                Episode {
                    id: 17,
                    end: EpisodeEnd::Terminated,
                    steps: vec![
                        step(
                            vec![-0.0, f32::MIN_POSITIVE / 3.0, 1.5],
                            Some(3),
                            Some(2),
                            0.1,
                            Some(0.25),
                        ),
                        step(vec![f32::MAX, 1e-30, -2.0], Some(6), None, -1.0, None),
                    ],
                },
                Episode {
                    id: u64::MAX,
                    end: EpisodeEnd::Truncated,
                    steps: vec![step(vec![0.0, 1.0, 2.0], None, Some(0), 5e-324, None)],
                },
            ],
        }
    }

    fn bits(d: &Dataset) -> Vec<u64> {
        let mut out = vec![d.gamma.to_bits()];
        for s in d.episodes.iter().flat_map(|e| &e.steps) {
            out.extend(s.features.iter().map(|f| u64::from(f.to_bits())));
            out.push(s.reward.to_bits());
            out.push(s.propensity.map_or(u64::MAX, f64::to_bits));
        }
        out
    }

    #[test]
    fn round_trip_is_bit_identical() {
        let d = sample();
        let hash = artifact_hash(&d.to_json_vec());
        let bytes = encode_to_vec(&d, &hash);
        let back = decode(&bytes, &hash).unwrap();
        assert_eq!(back, d);
        // `==` treats -0.0 as 0.0; the bit patterns must match too.
        assert_eq!(bits(&back), bits(&d));
        // Fixed-width columns: the size follows from the counts alone.
        let names: usize = d.feature_names.iter().map(|n| 8 + n.len()).sum();
        assert_eq!(bytes.len(), HEADER + names + 2 * 17 + 3 * (25 + 12) + 4);
    }

    #[test]
    fn every_truncation_and_every_flipped_byte_is_refused() {
        let d = sample();
        let hash = artifact_hash(&d.to_json_vec());
        let bytes = encode_to_vec(&d, &hash);
        for cut in 0..bytes.len() {
            assert!(decode(&bytes[..cut], &hash).is_err(), "cut at {cut}");
        }
        for i in 0..bytes.len() {
            let mut flipped = bytes.clone();
            flipped[i] ^= 0x10;
            assert!(decode(&flipped, &hash).is_err(), "byte {i} flipped");
        }
    }

    #[test]
    fn a_file_of_another_artifact_or_version_is_refused() {
        let d = sample();
        let hash = artifact_hash(&d.to_json_vec());
        let other = artifact_hash(b"another dataset");
        let bytes = encode_to_vec(&d, &hash);
        let e = decode(&bytes, &other).unwrap_err();
        assert!(e.0.contains("another artifact"), "{e}");
        // A future layout with a valid checksum is refused by its version.
        let mut future = bytes[..bytes.len() - 4].to_vec();
        future[8..12].copy_from_slice(&2u32.to_le_bytes());
        let crc = crc32fast::hash(&future);
        future.extend_from_slice(&crc.to_le_bytes());
        let e = decode(&future, &hash).unwrap_err();
        assert!(e.0.contains("layout version 2"), "{e}");
    }

    #[test]
    fn absurd_counts_with_a_valid_checksum_are_refused_without_allocating() {
        let d = sample();
        let hash = artifact_hash(&d.to_json_vec());
        let mut body = encode_to_vec(&d, &hash);
        body.truncate(body.len() - 4);
        // The step count (the last fixed header field) set to u64::MAX / 2.
        body[HEADER - 8..HEADER].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
        let crc = crc32fast::hash(&body);
        body.extend_from_slice(&crc.to_le_bytes());
        assert!(decode(&body, &hash).is_err());
    }
}
