//! What a schema version the binary cannot apply means, said once for every backend.
//!
//! Each backend applies its migrations at start. A database a newer opesel migrated, one whose
//! applied migration was edited afterwards, or one left half-migrated must stop the start with
//! one line saying which and what to do, in the same words on SQLite and PostgreSQL.

use sqlx::migrate::MigrateError;

/// The line for a migration error about schema versions, or `None` for other errors (which
/// the backend words itself). `db` names the database, `latest` is the newest version this
/// binary knows.
pub(crate) fn version_error_line(db: &str, latest: i64, e: &MigrateError) -> Option<String> {
    Some(match e {
        MigrateError::VersionMissing(v) => format!(
            "the database at {db} has schema version {v}, newer than this opesel knows \
             (up to {latest}): run a newer opesel on it"
        ),
        MigrateError::VersionMismatch(v) => format!(
            "the database at {db} has another schema version {v} than this opesel's (the \
             migration was changed after it was applied)"
        ),
        MigrateError::Dirty(v) => format!(
            "the database at {db} has a partly applied schema version {v}: restore it \
             from a backup"
        ),
        _ => return None,
    })
}
