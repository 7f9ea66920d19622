//! The `--db` argument: which database the coordinator opens.
//!
//! A plain path or `sqlite://PATH` is the embedded SQLite file; `postgres://…` or
//! `postgresql://…` is a PostgreSQL server shared by coordinator replicas. Parsing is pure (no
//! store, no I/O), so the CLI can refuse a malformed value with one clear line before it opens
//! anything. Messages and [`std::fmt::Display`] never show a password.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

/// What to open, parsed from `--db`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DbUrl {
    /// A SQLite database file (`PATH` or `sqlite://PATH`).
    Sqlite(PathBuf),
    /// A PostgreSQL connection URL, as given (`postgres://USER@HOST:PORT/DB`).
    Postgres(String),
}

/// Why a `--db` value was refused. Each message names `--db` and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DbUrlError {
    /// Nothing was given.
    #[error(
        "--db is empty: give a SQLite file path, sqlite://PATH or postgres://USER@HOST:PORT/DB"
    )]
    Empty,
    /// A URL scheme other than sqlite, postgres and postgresql.
    #[error(
        "--db {url}: unsupported database `{scheme}` (use a SQLite file path, sqlite://PATH \
         or postgres://USER@HOST:PORT/DB)"
    )]
    UnsupportedScheme {
        /// The value, password hidden.
        url: String,
        /// The scheme before `://`.
        scheme: String,
    },
    /// A sqlite or postgres URL that cannot be used.
    #[error("--db {url}: {what}")]
    Malformed {
        /// The value, password hidden.
        url: String,
        /// What is wrong with it.
        what: String,
    },
}

impl DbUrl {
    /// Parses a `--db` value (see the module documentation).
    pub fn parse(value: &str) -> Result<DbUrl, DbUrlError> {
        if value.trim().is_empty() {
            return Err(DbUrlError::Empty);
        }
        let Some((scheme, rest)) = split_scheme(value) else {
            return Ok(DbUrl::Sqlite(PathBuf::from(value)));
        };
        match scheme.to_ascii_lowercase().as_str() {
            "sqlite" => parse_sqlite(value, rest),
            "postgres" | "postgresql" => parse_postgres(value, rest),
            _ => Err(DbUrlError::UnsupportedScheme {
                url: redact(value),
                scheme: scheme.to_owned(),
            }),
        }
    }

    /// Whether this is a PostgreSQL database.
    pub fn is_postgres(&self) -> bool {
        matches!(self, DbUrl::Postgres(_))
    }
}

impl FromStr for DbUrl {
    type Err = DbUrlError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DbUrl::parse(s)
    }
}

/// The SQLite file's path, or the PostgreSQL URL with its password replaced by `***`.
impl fmt::Display for DbUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DbUrl::Sqlite(path) => write!(f, "{}", path.display()),
            DbUrl::Postgres(url) => f.write_str(&redact(url)),
        }
    }
}

/// `scheme` and what follows `scheme://`, when the value starts like a URL (RFC 3986 scheme
/// characters, then `://`); a value that does not is a file path.
fn split_scheme(value: &str) -> Option<(&str, &str)> {
    let (scheme, rest) = value.split_once("://")?;
    let mut chars = scheme.chars();
    let first = chars.next()?;
    let scheme_like = first.is_ascii_alphabetic()
        && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'));
    scheme_like.then_some((scheme, rest))
}

fn malformed(value: &str, what: impl Into<String>) -> DbUrlError {
    DbUrlError::Malformed {
        url: redact(value),
        what: what.into(),
    }
}

/// `sqlite://PATH`: `sqlite://data/opesel.db` is relative, `sqlite:///var/lib/opesel.db`
/// absolute. Query parameters are refused: the coordinator sets its own connection options.
fn parse_sqlite(value: &str, path: &str) -> Result<DbUrl, DbUrlError> {
    if path.is_empty() {
        return Err(malformed(value, "no file path after sqlite://"));
    }
    if path.contains('?') {
        return Err(malformed(
            value,
            "query parameters are not supported after sqlite://PATH (the coordinator sets its \
             own; give a path containing `?` without the sqlite:// prefix)",
        ));
    }
    Ok(DbUrl::Sqlite(PathBuf::from(path)))
}

/// `postgres://[USER[:PASSWORD]@]HOST[:PORT][/DB][?PARAMS]`. The host may be left out only
/// when a `host=` parameter names it (a unix socket directory, as libpq allows).
fn parse_postgres(value: &str, rest: &str) -> Result<DbUrl, DbUrlError> {
    if rest.contains('#') {
        return Err(malformed(
            value,
            "a `#` (write one in a password as %23; a fragment has no meaning here)",
        ));
    }
    let end = rest.find(['/', '?']).unwrap_or(rest.len());
    let (authority, tail) = rest.split_at(end);
    let query = tail.split_once('?').map_or("", |(_, q)| q);
    let host_port = match authority.rsplit_once('@') {
        Some((userinfo, host_port)) => {
            let user = userinfo.split_once(':').map_or(userinfo, |(u, _)| u);
            if user.is_empty() {
                return Err(malformed(value, "an empty user name before `@`"));
            }
            check_escapes(value, userinfo, "the user or password")?;
            host_port
        }
        None => authority,
    };
    let (host, port) = split_host_port(value, host_port)?;
    if host.is_empty() {
        let host_param = query.split('&').any(|kv| kv.starts_with("host="));
        if !host_param {
            return Err(malformed(
                value,
                "no host: write postgres://USER@HOST:PORT/DB (for example \
                 postgres://opesel@127.0.0.1:5432/opesel)",
            ));
        }
    } else if host.contains(',') {
        return Err(malformed(
            value,
            "several hosts are not supported: give one host (for HA, the address of the \
             primary or of a proxy in front of it)",
        ));
    } else if !host.starts_with('[')
        && !host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | '_' | '%'))
    {
        return Err(malformed(
            value,
            format!("`{host}` is not a host name or address"),
        ));
    }
    if let Some(port) = port {
        match port.parse::<u16>() {
            Ok(p) if p > 0 => {}
            _ => {
                return Err(malformed(
                    value,
                    format!("port `{port}` is not a number from 1 to 65535"),
                ))
            }
        }
    }
    let path = tail.split_once('?').map_or(tail, |(p, _)| p);
    let database = path.strip_prefix('/').unwrap_or(path);
    if database.contains('/') {
        return Err(malformed(
            value,
            format!("`{database}` is not a database name (one path segment after the host)"),
        ));
    }
    check_escapes(value, database, "the database name")?;
    // Whatever passed the checks above must also be a URL the PostgreSQL driver accepts, so
    // that opening never fails on the syntax.
    sqlx::postgres::PgConnectOptions::from_str(value)
        .map_err(|e| malformed(value, format!("not a PostgreSQL URL: {e}")))?;
    Ok(DbUrl::Postgres(value.to_owned()))
}

/// `HOST[:PORT]` with `[v6]` literals: the host and the port text, if any.
fn split_host_port<'a>(
    value: &str,
    host_port: &'a str,
) -> Result<(&'a str, Option<&'a str>), DbUrlError> {
    if host_port.starts_with('[') {
        let Some(close) = host_port.find(']') else {
            return Err(malformed(value, "an IPv6 address without its closing `]`"));
        };
        let (host, after) = host_port.split_at(close + 1);
        return match after {
            "" => Ok((host, None)),
            _ => match after.strip_prefix(':') {
                Some(port) => Ok((host, Some(port))),
                None => Err(malformed(
                    value,
                    format!("`{after}` after the IPv6 address"),
                )),
            },
        };
    }
    Ok(match host_port.rsplit_once(':') {
        Some((host, port)) => (host, Some(port)),
        None => (host_port, None),
    })
}

/// Every `%` starts a two-digit hex escape.
fn check_escapes(value: &str, part: &str, what: &str) -> Result<(), DbUrlError> {
    let bytes = part.as_bytes();
    for (i, &b) in bytes.iter().enumerate() {
        if b == b'%'
            && !(bytes.get(i + 1).is_some_and(u8::is_ascii_hexdigit)
                && bytes.get(i + 2).is_some_and(u8::is_ascii_hexdigit))
        {
            return Err(malformed(
                value,
                format!("a `%` in {what} that is not a %XX escape (write a literal % as %25)"),
            ));
        }
    }
    Ok(())
}

/// The value with the password of `scheme://USER:PASSWORD@…` replaced by `***`. The last `@`
/// ends the password even when the password holds unescaped `/`, `?` or `#`: hiding too much
/// is better than showing a secret.
fn redact(value: &str) -> String {
    let Some((scheme, rest)) = split_scheme(value) else {
        return value.to_owned();
    };
    let Some((userinfo, after)) = rest.rsplit_once('@') else {
        return value.to_owned();
    };
    match userinfo.split_once(':') {
        Some((user, _password)) => format!("{scheme}://{user}:***@{after}"),
        None => value.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(s: &str) -> DbUrl {
        DbUrl::parse(s).unwrap_or_else(|e| panic!("{s:?} refused: {e}"))
    }

    fn err(s: &str) -> String {
        match DbUrl::parse(s) {
            Ok(u) => panic!("{s:?} accepted as {u:?}"),
            Err(e) => {
                let m = e.to_string();
                assert!(m.starts_with("--db"), "{m}");
                m
            }
        }
    }

    #[test]
    fn paths_and_sqlite_urls_are_sqlite_files() {
        assert_eq!(ok("opesel.db"), DbUrl::Sqlite("opesel.db".into()));
        assert_eq!(
            ok("/var/lib/opesel/db.sqlite"),
            DbUrl::Sqlite("/var/lib/opesel/db.sqlite".into())
        );
        assert_eq!(
            ok("./data/my db.sqlite"),
            DbUrl::Sqlite("./data/my db.sqlite".into())
        );
        assert_eq!(
            ok("sqlite://data/opesel.db"),
            DbUrl::Sqlite("data/opesel.db".into())
        );
        assert_eq!(
            ok("sqlite:///var/lib/opesel.db"),
            DbUrl::Sqlite("/var/lib/opesel.db".into())
        );
        assert_eq!(ok("SQLite://x.db"), DbUrl::Sqlite("x.db".into()));
        // A colon without `//` is part of a file name, not a scheme.
        assert_eq!(ok("mysql:x"), DbUrl::Sqlite("mysql:x".into()));
        assert_eq!(ok("a/b://c"), DbUrl::Sqlite("a/b://c".into()));
        assert!(!ok("x.db").is_postgres());
    }

    #[test]
    fn postgres_urls_are_kept_as_given() {
        for url in [
            "postgres://opesel@127.0.0.1:5432/opesel",
            "postgresql://opesel@db.example.com/opesel",
            "postgres://opesel:s%40cret@db-1.internal:6432/opesel?sslmode=disable",
            "postgres://opesel@[::1]:5432/opesel",
            "postgres://db.example.com",
            "postgres://opesel@localhost/",
            "postgres:///opesel?host=/var/run/postgresql",
        ] {
            let parsed = ok(url);
            assert_eq!(parsed, DbUrl::Postgres(url.to_owned()));
            assert!(parsed.is_postgres());
        }
    }

    #[test]
    fn empty_values_are_refused() {
        assert_eq!(DbUrl::parse(""), Err(DbUrlError::Empty));
        assert_eq!(DbUrl::parse("  "), Err(DbUrlError::Empty));
        assert!(err("").contains("SQLite file path"));
    }

    #[test]
    fn other_databases_are_refused_by_name() {
        let m = err("mysql://x");
        assert!(m.contains("unsupported database `mysql`"), "{m}");
        assert!(err("redis://localhost:6379").contains("`redis`"));
        assert!(err("file://x.db").contains("`file`"));
    }

    #[test]
    fn malformed_postgres_urls_say_what_is_wrong() {
        let cases = [
            ("postgres://", "no host"),
            ("postgresql://", "no host"),
            ("postgres:///opesel", "no host"),
            ("postgres://opesel@/opesel", "no host"),
            ("postgres://opesel@:5432/opesel", "no host"),
            ("postgres://opesel@localhost:543x/opesel", "port `543x`"),
            ("postgres://opesel@localhost:0/opesel", "port `0`"),
            ("postgres://opesel@localhost:70000/opesel", "port `70000`"),
            ("postgres://opesel@localhost:/opesel", "port ``"),
            ("postgres://@localhost/opesel", "empty user name"),
            ("postgres://opesel@localhost/a/b", "not a database name"),
            ("postgres://opesel@h1:5432,h2:5432/opesel", "several hosts"),
            ("postgres://opesel@bad host/opesel", "not a host name"),
            ("postgres://opesel@[::1/opesel", "closing `]`"),
            ("postgres://op%zzesel@localhost/opesel", "%XX escape"),
            ("postgres://opesel@localhost/op%2", "%XX escape"),
            ("postgres://opesel@localhost/opesel#x", "a `#`"),
            ("postgres://opesel:a#b@localhost/opesel", "%23"),
            ("sqlite://", "no file path"),
            ("sqlite://x.db?mode=rwc", "query parameters"),
        ];
        for (url, want) in cases {
            let m = err(url);
            assert!(m.contains(want), "{url}: {m}");
        }
    }

    #[test]
    fn passwords_never_show() {
        let url = "postgres://opesel:hunter2@db.example.com:5432/opesel";
        assert_eq!(
            ok(url).to_string(),
            "postgres://opesel:***@db.example.com:5432/opesel"
        );
        let m = err("postgres://opesel:hunter2@db.example.com:99999/opesel");
        assert!(!m.contains("hunter2") && m.contains("opesel:***@"), "{m}");
        let m = err("postgres://opesel:hun#ter/2@db.example.com/opesel");
        assert!(!m.contains("hun") && !m.contains("ter/2"), "{m}");
        let m = err("mysql://root:hunter2@localhost/x");
        assert!(!m.contains("hunter2"), "{m}");
        // No password: nothing to hide.
        assert_eq!(
            ok("postgres://opesel@h/db").to_string(),
            "postgres://opesel@h/db"
        );
        assert_eq!(ok("x.db").to_string(), "x.db");
    }

    #[test]
    fn from_str_is_parse() {
        let parsed: DbUrl = "sqlite://x.db".parse().unwrap();
        assert_eq!(parsed, DbUrl::Sqlite("x.db".into()));
        assert!("mysql://x".parse::<DbUrl>().is_err());
    }
}
