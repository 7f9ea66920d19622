//! Compact, versioned bytes for a fitted [`Mlp`], so the service can store, hash and ship
//! policies and auxiliary models.
//!
//! Layout (all integers little-endian):
//!
//! | bytes | content |
//! |---|---|
//! | 4 | magic `OPNN` |
//! | 4 | format version, `u32` = [`MODEL_FORMAT_VERSION`] |
//! | 4 | number of layer widths `w` (≥ 2), `u32` |
//! | 4·w | the widths, input first, `u32` each |
//! | 4·P | the P parameters in layout order, `f32` each |
//! | 8 | FNV-1a 64 checksum of everything before it |
//!
//! Loading checks each of these and fails with a [`ModelBytesError`] naming what is wrong; it
//! never panics on arbitrary input.

use super::mlp::{Mlp, MlpShape};

/// The version written by [`Mlp::to_bytes`]; readers reject any other.
pub const MODEL_FORMAT_VERSION: u32 = 1;

const MAGIC: &[u8; 4] = b"OPNN";
/// Widest layer and deepest network accepted, so a corrupt header cannot request a huge
/// allocation.
const MAX_WIDTH: u32 = 1 << 20;
const MAX_WIDTHS: u32 = 64;

/// Why bytes could not be read back as a network.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ModelBytesError {
    /// Shorter than any valid blob, or cut off inside a field.
    #[error("model bytes truncated: need {needed} bytes, have {have}")]
    Truncated {
        /// Bytes the header says are needed.
        needed: usize,
        /// Bytes present.
        have: usize,
    },
    /// Not a network blob at all.
    #[error("not an opesel network (bad magic)")]
    BadMagic,
    /// Written by an unknown format version.
    #[error("unsupported network format version {0} (this build reads {MODEL_FORMAT_VERSION})")]
    UnsupportedVersion(u32),
    /// The header's shape is impossible.
    #[error("invalid network shape in header: {0}")]
    BadShape(&'static str),
    /// Extra bytes after the checksum.
    #[error("{0} unexpected bytes after the network")]
    TrailingBytes(usize),
    /// The content does not match its checksum.
    #[error("network checksum mismatch: the bytes are corrupt")]
    Checksum,
    /// A parameter is NaN or infinite.
    #[error("parameter {0} is not finite")]
    NonFinite(usize),
    /// A valid network of another shape than the caller expects.
    #[error("network shape {found:?} does not match the expected {expected:?}")]
    ShapeMismatch {
        /// Widths the caller expects.
        expected: Vec<usize>,
        /// Widths in the blob.
        found: Vec<usize>,
    },
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], ModelBytesError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        match end {
            Some(end) => {
                let s = &self.bytes[self.at..end];
                self.at = end;
                Ok(s)
            }
            None => Err(ModelBytesError::Truncated {
                needed: self.at.saturating_add(n),
                have: self.bytes.len(),
            }),
        }
    }

    fn u32(&mut self) -> Result<u32, ModelBytesError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
}

impl Mlp {
    /// The network as compact versioned bytes (see the module docs for the layout).
    pub fn to_bytes(&self) -> Vec<u8> {
        let widths = self.shape().widths();
        let mut out = Vec::with_capacity(16 + 4 * widths.len() + 4 * self.params().len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&MODEL_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(widths.len() as u32).to_le_bytes());
        for w in &widths {
            out.extend_from_slice(&(*w as u32).to_le_bytes());
        }
        for p in self.params() {
            out.extend_from_slice(&p.to_le_bytes());
        }
        let sum = fnv1a64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Reads bytes written by [`Mlp::to_bytes`], rejecting anything corrupt, truncated or of
    /// another format version.
    pub fn from_bytes(bytes: &[u8]) -> Result<Mlp, ModelBytesError> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(4)? != MAGIC {
            return Err(ModelBytesError::BadMagic);
        }
        let version = r.u32()?;
        if version != MODEL_FORMAT_VERSION {
            return Err(ModelBytesError::UnsupportedVersion(version));
        }
        let n = r.u32()?;
        if !(2..=MAX_WIDTHS).contains(&n) {
            return Err(ModelBytesError::BadShape("needs 2 to 64 layer widths"));
        }
        let mut widths = Vec::with_capacity(n as usize);
        for _ in 0..n {
            let w = r.u32()?;
            if w == 0 || w > MAX_WIDTH {
                return Err(ModelBytesError::BadShape(
                    "layer widths must be in 1..=2^20",
                ));
            }
            widths.push(w as usize);
        }
        let shape = MlpShape::new(
            widths[0],
            &widths[1..widths.len() - 1],
            widths[widths.len() - 1],
        );
        let n_params = shape.n_params();
        let raw = r.take(n_params * 4)?;
        let params: Vec<f32> = raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let body_end = r.at;
        let sum = r.take(8)?;
        let mut s = [0u8; 8];
        s.copy_from_slice(sum);
        if u64::from_le_bytes(s) != fnv1a64(&bytes[..body_end]) {
            return Err(ModelBytesError::Checksum);
        }
        if r.at != bytes.len() {
            return Err(ModelBytesError::TrailingBytes(bytes.len() - r.at));
        }
        if let Some(i) = params.iter().position(|p| !p.is_finite()) {
            return Err(ModelBytesError::NonFinite(i));
        }
        Mlp::from_params(shape, params).ok_or(ModelBytesError::BadShape("parameter count"))
    }

    /// [`Mlp::from_bytes`] that also requires a given shape (e.g. a policy for 21 features and
    /// 8 actions).
    pub fn from_bytes_with_shape(
        bytes: &[u8],
        expected: &MlpShape,
    ) -> Result<Mlp, ModelBytesError> {
        let m = Mlp::from_bytes(bytes)?;
        if m.shape() != expected {
            return Err(ModelBytesError::ShapeMismatch {
                expected: expected.widths(),
                found: m.shape().widths(),
            });
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Mlp {
        Mlp::glorot(MlpShape::new(21, &[30, 20], 8), 3)
    }

    #[test]
    fn round_trip_is_exact_and_compact() {
        let m = model();
        let b = m.to_bytes();
        assert_eq!(b.len(), 4 + 4 + 4 + 4 * 4 + 4 * m.params().len() + 8);
        let back = Mlp::from_bytes(&b).unwrap();
        assert_eq!(back, m);
        assert_eq!(back.to_bytes(), b);
        assert_eq!(&b[..4], b"OPNN");
    }

    #[test]
    fn every_truncation_is_rejected_with_a_typed_error() {
        let b = model().to_bytes();
        for len in 0..b.len() {
            let err = Mlp::from_bytes(&b[..len]).unwrap_err();
            assert!(
                matches!(err, ModelBytesError::Truncated { .. }),
                "len {len}: {err:?}"
            );
        }
    }

    #[test]
    fn corruption_version_magic_and_trailing_bytes_are_rejected() {
        let b = model().to_bytes();
        // A flipped bit anywhere in the parameters or the checksum fails the checksum.
        for at in [40, b.len() / 2, b.len() - 9, b.len() - 1] {
            let mut c = b.clone();
            c[at] ^= 0x10;
            assert_eq!(
                Mlp::from_bytes(&c),
                Err(ModelBytesError::Checksum),
                "byte {at}"
            );
        }
        let mut c = b.clone();
        c[0] = b'X';
        assert_eq!(Mlp::from_bytes(&c), Err(ModelBytesError::BadMagic));
        let mut c = b.clone();
        c[4] = 2;
        assert_eq!(
            Mlp::from_bytes(&c),
            Err(ModelBytesError::UnsupportedVersion(2))
        );
        let mut c = b.clone();
        c[8] = 1; // one width only
        assert!(matches!(
            Mlp::from_bytes(&c),
            Err(ModelBytesError::BadShape(_))
        ));
        let mut c = b.clone();
        c[12..16].copy_from_slice(&u32::MAX.to_le_bytes()); // absurd width, no huge allocation
        assert!(matches!(
            Mlp::from_bytes(&c),
            Err(ModelBytesError::BadShape(_))
        ));
        let mut c = b.clone();
        c.push(0);
        assert_eq!(Mlp::from_bytes(&c), Err(ModelBytesError::TrailingBytes(1)));
    }

    #[test]
    fn shape_expectation_and_non_finite_parameters() {
        let m = model();
        let b = m.to_bytes();
        assert!(Mlp::from_bytes_with_shape(&b, m.shape()).is_ok());
        let other = MlpShape::new(21, &[1000], 8);
        assert_eq!(
            Mlp::from_bytes_with_shape(&b, &other),
            Err(ModelBytesError::ShapeMismatch {
                expected: vec![21, 1000, 8],
                found: vec![21, 30, 20, 8]
            })
        );
        let mut params = m.params().to_vec();
        params[5] = f32::NAN;
        let nan = Mlp::from_params(m.shape().clone(), params)
            .unwrap()
            .to_bytes();
        assert_eq!(Mlp::from_bytes(&nan), Err(ModelBytesError::NonFinite(5)));
    }
}
