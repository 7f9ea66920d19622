//! PostgreSQL's SQLSTATEs, read here and nowhere else: a serialization failure or deadlock
//! (the request is run again), a lost or refused connection (the backend-neutral
//! [`StoreError::Unavailable`], so the API answers 503 with `Retry-After` while the pool
//! reconnects), a full disk ([`StoreError::Full`]), and the reasons a database cannot be
//! opened at start, each said in one line.

use sqlx::migrate::MigrateError;

use crate::store::schema::version_error_line;
use crate::store::StoreError;

/// The SQLSTATE of a database error.
fn sqlstate(e: &sqlx::Error) -> Option<String> {
    match e {
        sqlx::Error::Database(d) => d.code().map(|c| c.into_owned()),
        _ => None,
    }
}

fn store_sqlstate(e: &StoreError) -> Option<String> {
    match e {
        StoreError::Database(d) => sqlstate(d),
        _ => None,
    }
}

/// 40001 (serialization_failure) or 40P01 (deadlock_detected): the transaction was rolled
/// back and running it again may succeed.
pub(super) fn is_retryable(e: &StoreError) -> bool {
    matches!(store_sqlstate(e).as_deref(), Some("40001" | "40P01"))
}

/// The connection is gone or the server cannot take requests now: class 08 (connection
/// exception), 57P01-57P03 (the server shutting down, crashed or starting), 53300 (too many
/// connections), 25006 (a read-only server, e.g. a standby during a failover), and the
/// driver's own I/O, TLS, protocol and pool errors.
fn is_connection_loss(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::Protocol(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed => true,
        sqlx::Error::Database(_) => {
            let code = sqlstate(e).unwrap_or_default();
            code.starts_with("08")
                || matches!(
                    code.as_str(),
                    "57P01" | "57P02" | "57P03" | "53300" | "25006"
                )
        }
        _ => false,
    }
}

/// 53100 (disk_full) or 53200 (out_of_memory): writes fail until space frees.
fn is_full(e: &sqlx::Error) -> bool {
    matches!(sqlstate(e).as_deref(), Some("53100" | "53200"))
}

/// The backend-neutral error for a PostgreSQL one met while serving a request.
pub(super) fn classify(e: StoreError) -> StoreError {
    match e {
        StoreError::Database(d) if is_full(&d) => StoreError::Full(d.to_string()),
        StoreError::Database(d) if is_connection_loss(&d) => {
            StoreError::Unavailable(format!("lost the connection to PostgreSQL ({d})"))
        }
        e if is_retryable(&e) => StoreError::Unavailable(format!(
            "the request kept conflicting with concurrent ones ({e})"
        )),
        e => e,
    }
}

/// Why the database at `url` (password hidden) cannot be opened, in one line.
pub(super) fn open_error(url: &str, e: StoreError) -> StoreError {
    let line = match &e {
        StoreError::Database(d) => db_line(url, d),
        StoreError::Migrate(m) => {
            match version_error_line(url, super::latest_schema_version(), m) {
                Some(line) => line,
                None => match m {
                    MigrateError::Execute(d) => db_line(url, d),
                    other => format!("applying the schema to {url}: {other}"),
                },
            }
        }
        other => format!("{url}: {other}"),
    };
    StoreError::Open(line)
}

/// One line for a driver error met while opening `url`.
fn db_line(url: &str, d: &sqlx::Error) -> String {
    match sqlstate(d).as_deref() {
        Some("28P01") => {
            format!("PostgreSQL at {url} refused the credentials (wrong password for the user)")
        }
        Some("28000") => format!(
            "PostgreSQL at {url} refused the user (no such role, or no pg_hba.conf entry for it)"
        ),
        Some("3D000") => {
            format!("the database of {url} does not exist (create it first: CREATE DATABASE)")
        }
        Some("42501") => format!(
            "the user of {url} may not create the coordinator's tables (grant it CREATE on the \
             database's schema)"
        ),
        _ if is_connection_loss(d) => format!("cannot reach PostgreSQL at {url}: {d}"),
        _ => format!("PostgreSQL at {url}: {d}"),
    }
}
