//! One coordinator per database file: an exclusive advisory lock on a file beside it.
//!
//! SQLite lets several processes open one file, and two coordinators on it would both lease
//! the same jobs. So [`serve`](crate::serve) first takes an exclusive `flock` on
//! `<db>.lock`, held for as long as it serves; a second coordinator refuses to start with a
//! message naming the file. The lock is a separate file on purpose: SQLite's own POSIX locks
//! on the database are released when *any* descriptor of that file is closed by the process,
//! so the database file itself must not be opened behind SQLite's back. The kernel drops the
//! lock when the process dies, so a crash never leaves a stale lock behind.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};

/// Why the lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another process (or another coordinator in this one) holds it.
    #[error(
        "another coordinator is already serving {db} (it holds the lock {lock}); stop it \
         first: two coordinators on one database would lease the same jobs"
    )]
    Held {
        /// The database.
        db: String,
        /// The lock file.
        lock: String,
    },
    /// The lock file cannot be opened or locked.
    #[error("cannot lock {lock}: {source}")]
    Io {
        /// The lock file.
        lock: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Holds the exclusive lock of one database file until dropped.
#[derive(Debug)]
pub struct DbLock {
    _file: File,
    path: PathBuf,
}

impl DbLock {
    /// The lock file of `db`: `<db>.lock`.
    pub fn path_of(db: &Path) -> PathBuf {
        let mut p = db.as_os_str().to_owned();
        p.push(".lock");
        PathBuf::from(p)
    }

    /// Takes the lock of `db` without waiting.
    pub fn acquire(db: &Path) -> Result<DbLock, LockError> {
        let path = Self::path_of(db);
        let io = |source| LockError::Io {
            lock: path.display().to_string(),
            source,
        };
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => Ok(DbLock { _file: file, path }),
            Err(TryLockError::WouldBlock) => Err(LockError::Held {
                db: db.display().to_string(),
                lock: path.display().to_string(),
            }),
            Err(TryLockError::Error(e)) => Err(io(e)),
        }
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_one_database_is_refused_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("c.db");
        let first = DbLock::acquire(&db).unwrap();
        let e = DbLock::acquire(&db).unwrap_err();
        assert!(matches!(e, LockError::Held { .. }), "{e}");
        assert!(e.to_string().contains("another coordinator"), "{e}");
        drop(first);
        DbLock::acquire(&db).unwrap();
    }
}
