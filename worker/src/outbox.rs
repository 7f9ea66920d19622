//! Computed results waiting for the coordinator's acknowledgement, kept on disk.
//!
//! A job result can cost minutes of CPU; losing it because the coordinator was restarting at
//! the moment of completion would waste them and, worse, re-run a job whose attempt already
//! produced a result. So a result is written here *before* it is posted, removed only once
//! the coordinator acknowledged it (2xx) or declared it stale (409), and re-posted by a worker
//! that restarts with the same cache directory. Each record is one JSON file, written
//! atomically, named by its job and attempt.

use std::fs;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::cache::{io_error, write_file_atomically, CacheError};

/// Failure of an outbox operation.
#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    /// The record could not be written or removed.
    #[error(transparent)]
    Io(#[from] CacheError),
    /// A record name containing anything but `[A-Za-z0-9_-]`.
    #[error("invalid outbox key {0:?}")]
    InvalidKey(String),
    /// A record that cannot be serialized.
    #[error("cannot encode outbox record: {0}")]
    Encode(#[from] serde_json::Error),
}

/// The directory of pending results.
#[derive(Debug, Clone)]
pub struct Outbox {
    dir: PathBuf,
    tmp: PathBuf,
}

impl Outbox {
    /// Opens (creating if needed) the outbox under `root` (the worker's cache directory).
    pub fn open(root: &Path) -> Result<Self, OutboxError> {
        let dir = root.join("outbox");
        let tmp = root.join("tmp");
        for d in [&dir, &tmp] {
            fs::create_dir_all(d).map_err(|source| io_error(d, source))?;
        }
        Ok(Self { dir, tmp })
    }

    /// Durably stores `record` under `key`, replacing any previous record of that key.
    pub fn save<T: Serialize>(&self, key: &str, record: &T) -> Result<(), OutboxError> {
        let path = self.path_of(key)?;
        let bytes = serde_json::to_vec(record)?;
        write_file_atomically(&self.tmp, &path, &bytes)?;
        Ok(())
    }

    /// Checks that a result can be made durable again: saves and removes a probe record.
    pub fn probe(&self) -> Result<(), OutboxError> {
        let key = format!("probe-{}", uuid::Uuid::new_v4().simple());
        self.save(&key, &"probe")?;
        self.remove(&key)
    }

    /// Forgets the record of `key` (a no-op if there is none).
    pub fn remove(&self, key: &str) -> Result<(), OutboxError> {
        let path = self.path_of(key)?;
        match fs::remove_file(&path) {
            Ok(()) => Ok(()),
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(source) => Err(io_error(&path, source).into()),
        }
    }

    /// Every stored record, sorted by key. A file that does not decode (written by an
    /// incompatible version, or damaged) is logged and skipped, never fatal.
    pub fn load_all<T: DeserializeOwned>(&self) -> Result<Vec<(String, T)>, OutboxError> {
        let entries = fs::read_dir(&self.dir).map_err(|source| io_error(&self.dir, source))?;
        let mut records = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| io_error(&self.dir, source))?;
            let path = entry.path();
            let Some(key) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".json"))
                .map(str::to_owned)
            else {
                continue;
            };
            let decoded = fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|bytes| serde_json::from_slice::<T>(&bytes).map_err(|e| e.to_string()));
            match decoded {
                Ok(record) => records.push((key, record)),
                Err(err) => {
                    tracing::warn!(path = %path.display(), %err, "skipping unreadable outbox record")
                }
            }
        }
        records.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(records)
    }

    fn path_of(&self, key: &str) -> Result<PathBuf, OutboxError> {
        let ok = !key.is_empty()
            && key
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !ok {
            return Err(OutboxError::InvalidKey(key.to_owned()));
        }
        Ok(self.dir.join(format!("{key}.json")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, Serialize, serde::Deserialize)]
    struct Record {
        job: String,
        value: f64,
    }

    #[test]
    fn records_survive_reopening_until_removed() {
        let dir = tempfile::tempdir().unwrap();
        let outbox = Outbox::open(dir.path()).unwrap();
        let a = Record {
            job: "a".into(),
            value: 1.5,
        };
        let b = Record {
            job: "b".into(),
            value: -2.0,
        };
        outbox.save("job-b-1", &b).unwrap();
        outbox.save("job-a-2", &a).unwrap();

        let reopened = Outbox::open(dir.path()).unwrap();
        let all: Vec<(String, Record)> = reopened.load_all().unwrap();
        assert_eq!(
            all,
            vec![("job-a-2".to_owned(), a), ("job-b-1".to_owned(), b)]
        );

        reopened.remove("job-a-2").unwrap();
        reopened.remove("job-a-2").unwrap();
        let left: Vec<(String, Record)> = reopened.load_all().unwrap();
        assert_eq!(left.len(), 1);
        assert_eq!(left[0].0, "job-b-1");
    }

    #[test]
    fn damaged_records_are_skipped_and_bad_keys_refused() {
        let dir = tempfile::tempdir().unwrap();
        let outbox = Outbox::open(dir.path()).unwrap();
        fs::write(dir.path().join("outbox/broken.json"), b"{not json").unwrap();
        let all: Vec<(String, Record)> = outbox.load_all().unwrap();
        assert!(all.is_empty());
        for bad in ["", "../x", "a/b", "a.b"] {
            assert!(matches!(
                outbox.save(bad, &1u32),
                Err(OutboxError::InvalidKey(_))
            ));
        }
    }
}
