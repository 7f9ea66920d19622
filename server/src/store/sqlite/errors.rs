//! SQLite's error codes, read here and nowhere else: busy and full become the store's
//! backend-neutral [`StoreError::Unavailable`] and [`StoreError::Full`] on the way out, and a
//! damaged page is noticed for readiness.

use crate::store::StoreError;

fn sqlite_code(e: &StoreError) -> Option<String> {
    match e {
        StoreError::Database(sqlx::Error::Database(d)) => d.code().map(|c| c.into_owned()),
        _ => None,
    }
}

/// SQLITE_BUSY / SQLITE_LOCKED, which the single-writer design should never see.
pub(super) fn is_busy(e: &StoreError) -> bool {
    matches!(
        sqlite_code(e).as_deref(),
        Some("5") | Some("6") | Some("517") | Some("262")
    )
}

/// SQLITE_FULL (the disk, or the database's size limit), whether it came back as the
/// statement's error or as the message of a failed commit.
pub(super) fn is_full(e: &StoreError) -> bool {
    sqlite_code(e).as_deref() == Some("13") || e.to_string().contains("database or disk is full")
}

/// SQLITE_CORRUPT ("database disk image is malformed"): the file needs attention.
pub(super) fn is_malformed(e: &StoreError) -> bool {
    matches!(sqlite_code(e).as_deref(), Some("11") | Some("267"))
        || e.to_string().contains("database disk image is malformed")
}

/// The backend-neutral error for a SQLite one.
pub(super) fn classify(e: StoreError) -> StoreError {
    if is_full(&e) {
        StoreError::Full(e.to_string())
    } else if is_busy(&e) {
        StoreError::Unavailable(format!("the database is busy ({e})"))
    } else {
        e
    }
}
