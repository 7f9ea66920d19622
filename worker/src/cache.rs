//! A content-addressed artifact cache on local disk.
//!
//! Artifacts (datasets, policies, fitted models) are immutable and named by the SHA-256 of
//! their bytes, so a worker can keep every one it has fetched or produced and never ask the
//! coordinator twice. Two rules keep the cache trustworthy across crashes and disk faults:
//!
//! - **Atomic writes.** Bytes go to a temporary file in the same directory tree, are flushed
//!   to disk, and are renamed into place; a reader sees either the whole artifact or nothing.
//! - **Verified reads.** Every read re-hashes the bytes. A file whose hash no longer matches
//!   its name (bit rot, a truncated copy made by hand) is deleted and reported as a miss, so
//!   the caller fetches a good copy instead of computing on corrupt input.
//!
//! Names are [`ArtifactHash`]es, which can only hold 64 lowercase hex digits, so no caller can
//! build a path out of an arbitrary string.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use opesel_protocol::ArtifactHash;
use sha2::{Digest, Sha256};

/// Failure of a cache operation.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// Bytes offered under a hash they do not have.
    #[error("artifact bytes hash to {actual}, not the expected {expected}")]
    HashMismatch {
        /// The hash the caller claimed.
        expected: String,
        /// The hash of the bytes.
        actual: String,
    },
    /// The file system refused an operation.
    #[error("artifact cache I/O error at {path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Lowercase hex SHA-256 of `bytes`: the name of an artifact everywhere in opesel.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// The [`ArtifactHash`] of `bytes`.
pub fn artifact_hash(bytes: &[u8]) -> ArtifactHash {
    ArtifactHash::parse(&sha256_hex(bytes))
        .unwrap_or_else(|_| unreachable!("lowercase hex SHA-256 is a canonical artifact hash"))
}

/// The artifact cache rooted at one directory.
///
/// Layout: `artifacts/<sha256>` holds verified artifacts, `tmp/` holds files being written.
/// Several workers may share a directory: writes of one hash race only to rename identical
/// bytes onto the same name.
#[derive(Debug, Clone)]
pub struct ArtifactCache {
    artifacts: PathBuf,
    tmp: PathBuf,
}

impl ArtifactCache {
    /// Opens (creating if needed) the cache under `root`.
    pub fn open(root: &Path) -> Result<Self, CacheError> {
        let artifacts = root.join("artifacts");
        let tmp = root.join("tmp");
        for dir in [&artifacts, &tmp] {
            fs::create_dir_all(dir).map_err(|source| io_error(dir, source))?;
        }
        Ok(Self { artifacts, tmp })
    }

    /// Returns the verified bytes of `hash`, or `None` when it is not cached (a corrupt copy
    /// is removed and counts as not cached).
    pub fn get(&self, hash: &ArtifactHash) -> Result<Option<Vec<u8>>, CacheError> {
        let path = self.artifacts.join(hash.as_str());
        let bytes = match fs::read(&path) {
            Ok(bytes) => bytes,
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(io_error(&path, source)),
        };
        let actual = sha256_hex(&bytes);
        if actual != hash.as_str() {
            tracing::warn!(%hash, %actual, "removing corrupt cached artifact");
            match fs::remove_file(&path) {
                Ok(()) => {}
                Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(io_error(&path, source)),
            }
            return Ok(None);
        }
        Ok(Some(bytes))
    }

    /// Stores `bytes` under their hash and returns it.
    pub fn put(&self, bytes: &[u8]) -> Result<ArtifactHash, CacheError> {
        let hash = artifact_hash(bytes);
        self.write_atomically(&hash, bytes)?;
        Ok(hash)
    }

    /// Stores `bytes` that must hash to `expected` (e.g. bytes just downloaded under that
    /// name); a mismatch stores nothing.
    pub fn put_verified(&self, expected: &ArtifactHash, bytes: &[u8]) -> Result<(), CacheError> {
        let actual = sha256_hex(bytes);
        if actual != expected.as_str() {
            return Err(CacheError::HashMismatch {
                expected: expected.to_string(),
                actual,
            });
        }
        self.write_atomically(expected, bytes)
    }

    /// Checks that the cache can take a result again: writes a small file the way an artifact
    /// is written (temporary file, fsync, rename), reads it back and removes it.
    pub fn probe(&self) -> Result<(), CacheError> {
        let dest = self
            .artifacts
            .join(format!("probe-{}", uuid::Uuid::new_v4()));
        let bytes = b"opesel cache probe";
        write_file_atomically(&self.tmp, &dest, bytes)?;
        let read = fs::read(&dest).map_err(|source| io_error(&dest, source));
        let removed = fs::remove_file(&dest).map_err(|source| io_error(&dest, source));
        if read? != bytes {
            return Err(io_error(
                &dest,
                std::io::Error::other("the probe file read back different bytes"),
            ));
        }
        removed
    }

    fn write_atomically(&self, hash: &ArtifactHash, bytes: &[u8]) -> Result<(), CacheError> {
        let dest = self.artifacts.join(hash.as_str());
        if dest.exists() {
            // Content addressing: an existing file with this name is either these very bytes
            // or corrupt, and `get` detects and removes the latter.
            return Ok(());
        }
        write_file_atomically(&self.tmp, &dest, bytes)
    }
}

/// Writes `bytes` to `dest` through a uniquely named temporary file in `tmp_dir` (which must be
/// on the same file system), flushing file and directory so the rename survives a crash.
pub(crate) fn write_file_atomically(
    tmp_dir: &Path,
    dest: &Path,
    bytes: &[u8],
) -> Result<(), CacheError> {
    write_atomically_with(tmp_dir, dest, |file| file.write_all(bytes))
}

/// [`write_file_atomically`] of whatever `write` writes into the temporary file.
pub(crate) fn write_atomically_with(
    tmp_dir: &Path,
    dest: &Path,
    write: impl FnOnce(&mut fs::File) -> std::io::Result<()>,
) -> Result<(), CacheError> {
    let tmp = tmp_dir.join(format!("{}.tmp", uuid::Uuid::new_v4()));
    let result = (|| {
        let mut file = fs::File::create(&tmp).map_err(|source| io_error(&tmp, source))?;
        write(&mut file).map_err(|source| io_error(&tmp, source))?;
        file.sync_all().map_err(|source| io_error(&tmp, source))?;
        fs::rename(&tmp, dest).map_err(|source| io_error(dest, source))?;
        if let Some(parent) = dest.parent() {
            // Persist the directory entry of the rename; a failure here is not fatal to the
            // data already written, but report it like any other I/O error.
            fs::File::open(parent)
                .and_then(|dir| dir.sync_all())
                .map_err(|source| io_error(parent, source))?;
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

pub(crate) fn io_error(path: &Path, source: std::io::Error) -> CacheError {
    CacheError::Io {
        path: path.to_owned(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn put_then_get_round_trips_and_names_by_sha256() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ArtifactCache::open(dir.path()).unwrap();
        let hash = cache.put(b"abc").unwrap();
        // The standard SHA-256 test vector of "abc".
        assert_eq!(
            hash.as_str(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(cache.get(&hash).unwrap().as_deref(), Some(&b"abc"[..]));
        // No temporary file is left behind.
        assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
    }

    #[test]
    fn probe_succeeds_on_a_healthy_cache_and_fails_when_the_directory_is_gone() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ArtifactCache::open(dir.path()).unwrap();
        cache.probe().unwrap();
        assert_eq!(
            fs::read_dir(dir.path().join("artifacts")).unwrap().count(),
            0
        );
        // A regular file where the directory was: writes fail even for root.
        fs::remove_dir_all(dir.path().join("artifacts")).unwrap();
        fs::write(dir.path().join("artifacts"), b"not a directory").unwrap();
        assert!(cache.probe().is_err());
    }

    #[test]
    fn missing_artifact_is_a_miss() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ArtifactCache::open(dir.path()).unwrap();
        assert_eq!(cache.get(&artifact_hash(b"never stored")).unwrap(), None);
    }

    #[test]
    fn corrupt_file_is_removed_and_reported_as_a_miss() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ArtifactCache::open(dir.path()).unwrap();
        let hash = cache.put(b"original bytes").unwrap();
        let path = dir.path().join("artifacts").join(hash.as_str());
        fs::write(&path, b"flipped bytes").unwrap();
        assert_eq!(cache.get(&hash).unwrap(), None);
        assert!(!path.exists());
        // A good copy can then be stored again.
        cache.put_verified(&hash, b"original bytes").unwrap();
        assert_eq!(
            cache.get(&hash).unwrap().as_deref(),
            Some(&b"original bytes"[..])
        );
    }

    #[test]
    fn put_verified_rejects_bytes_under_the_wrong_name() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ArtifactCache::open(dir.path()).unwrap();
        let wrong = artifact_hash(b"other");
        let err = cache.put_verified(&wrong, b"payload").unwrap_err();
        assert!(matches!(err, CacheError::HashMismatch { .. }), "{err}");
        assert_eq!(cache.get(&wrong).unwrap(), None);
    }
}
