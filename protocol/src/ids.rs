//! Identifiers on the wire. Newtypes keep a study id from being passed where a job id is
//! expected, and [`ArtifactHash`] can only hold a well-formed SHA-256.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// A study, named by a random UUID the coordinator assigns at creation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(transparent)]
pub struct StudyId(pub Uuid);

impl fmt::Display for StudyId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl FromStr for StudyId {
    type Err = uuid::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Uuid::parse_str(s).map(StudyId)
    }
}

/// A job, numbered by the coordinator's store (monotonically increasing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(transparent)]
pub struct JobId(pub i64);

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

/// Lowercase hex SHA-256 of an artifact's exact bytes (64 characters). Datasets, policies and
/// fitted models are all addressed this way, so equal content is stored and fetched once.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(try_from = "String", into = "String")]
pub struct ArtifactHash(String);

/// Why a string is not an [`ArtifactHash`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidHash(pub String);

impl fmt::Display for InvalidHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "expected 64 lowercase hex characters (a SHA-256), got {:?}",
            self.0
        )
    }
}

impl std::error::Error for InvalidHash {}

impl ArtifactHash {
    /// Parses a hash, accepting only 64 lowercase hex digits (the one canonical spelling, so
    /// string equality is hash equality).
    pub fn parse(s: &str) -> Result<Self, InvalidHash> {
        let ok = s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
        if ok {
            Ok(ArtifactHash(s.to_owned()))
        } else {
            let shown: String = s.chars().take(80).collect();
            Err(InvalidHash(shown))
        }
    }

    /// The hash of a SHA-256 digest (the 32 raw bytes), spelled canonically.
    pub fn from_digest(digest: &[u8; 32]) -> Self {
        const HEX: &[u8; 16] = b"0123456789abcdef";
        let mut s = String::with_capacity(64);
        for b in digest {
            s.push(HEX[(b >> 4) as usize] as char);
            s.push(HEX[(b & 15) as usize] as char);
        }
        ArtifactHash(s)
    }

    /// The hex string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for ArtifactHash {
    type Error = InvalidHash;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        ArtifactHash::parse(&s)
    }
}

impl From<ArtifactHash> for String {
    fn from(h: ArtifactHash) -> String {
        h.0
    }
}

impl FromStr for ArtifactHash {
    type Err = InvalidHash;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ArtifactHash::parse(s)
    }
}

impl fmt::Display for ArtifactHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_accepts_only_canonical_hex() {
        let good = "a".repeat(64);
        assert!(ArtifactHash::parse(&good).is_ok());
        assert!(ArtifactHash::parse(&"A".repeat(64)).is_err());
        assert!(ArtifactHash::parse(&"a".repeat(63)).is_err());
        assert!(ArtifactHash::parse(&format!("{}g", "a".repeat(63))).is_err());
        let json = format!("\"{good}\"");
        let h: ArtifactHash = serde_json::from_str(&json).unwrap();
        assert_eq!(serde_json::to_string(&h).unwrap(), json);
        assert!(serde_json::from_str::<ArtifactHash>("\"xyz\"").is_err());
        let mut d = [0u8; 32];
        d[0] = 0xab;
        d[31] = 0x0f;
        let h = ArtifactHash::from_digest(&d);
        assert!(ArtifactHash::parse(h.as_str()).is_ok());
        assert!(h.as_str().starts_with("ab00") && h.as_str().ends_with("0f"));
    }
}
