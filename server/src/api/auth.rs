//! Bearer tokens and their roles.
//!
//! A worker box holds a *worker* token: it may claim jobs, heartbeat, report results and
//! move artifacts, but not create or cancel studies. A client holds a *client* token: it may
//! upload datasets, create, read and cancel studies and upload policies, but not post job
//! results. A plain token (`--token`) grants both, as before roles existed. Several tokens
//! of each kind may be configured at once, for rotation.
//!
//! The presented token is compared with every configured one in time independent of where
//! they differ *and of their lengths*: both sides are hashed (SHA-256) first and the digests
//! compared without an early exit, and every configured token is compared, so response time
//! says nothing about any of them. The scheme is matched case-insensitively (RFC 7235).

use axum::http::{header, HeaderMap};
use sha2::{Digest, Sha256};

use crate::config::Config;

/// Who may call an operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// No token needed (health, readiness, the OpenAPI document).
    Open,
    /// Any valid token.
    Any,
    /// A worker (or plain) token.
    Worker,
    /// A client (or plain) token.
    Client,
}

/// The roles a token grants.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Roles {
    /// May act as a worker.
    pub worker: bool,
    /// May act as a client.
    pub client: bool,
}

impl Roles {
    /// Whether these roles may use an operation of `access`.
    pub fn allow(self, access: Access) -> bool {
        match access {
            Access::Open => true,
            Access::Any => self.worker || self.client,
            Access::Worker => self.worker,
            Access::Client => self.client,
        }
    }
}

/// The configured tokens, kept as digests only.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    known: Vec<([u8; 32], Roles)>,
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

/// Equal in time independent of the contents (the inputs have one fixed length).
fn digests_equal(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Tokens {
    /// The tokens of a configuration.
    pub fn of(config: &Config) -> Tokens {
        let both = Roles {
            worker: true,
            client: true,
        };
        let worker = Roles {
            worker: true,
            client: false,
        };
        let client = Roles {
            worker: false,
            client: true,
        };
        let known = config
            .tokens
            .iter()
            .map(|t| (t, both))
            .chain(config.worker_tokens.iter().map(|t| (t, worker)))
            .chain(config.client_tokens.iter().map(|t| (t, client)))
            .filter(|(t, _)| !t.is_empty())
            .map(|(t, r)| (digest(t.as_bytes()), r))
            .collect();
        Tokens { known }
    }

    /// The roles of the request's `Authorization: Bearer TOKEN` (none when absent or unknown).
    pub fn roles(&self, headers: &HeaderMap) -> Roles {
        let Some(presented) = bearer(headers) else {
            return Roles::default();
        };
        let presented = digest(presented.as_bytes());
        // Every configured token is compared, matched or not.
        self.known
            .iter()
            .fold(Roles::default(), |acc, (known, roles)| {
                let hit = digests_equal(known, &presented);
                Roles {
                    worker: acc.worker | (hit & roles.worker),
                    client: acc.client | (hit & roles.client),
                }
            })
    }
}

/// The token of an `Authorization` header with the `Bearer` scheme in any case.
fn bearer(headers: &HeaderMap) -> Option<&str> {
    let value = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, token) = value.split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn roles_follow_the_token_kind_and_the_scheme_is_case_insensitive() {
        let config = Config {
            tokens: vec!["both".into()],
            worker_tokens: vec!["w".into()],
            client_tokens: vec!["c".into()],
            ..Config::default()
        };
        let t = Tokens::of(&config);
        let r = |v: &str| t.roles(&headers(v));
        for scheme in ["Bearer", "bearer", "BEARER", "bEaReR"] {
            let both = r(&format!("{scheme} both"));
            assert!(both.worker && both.client, "{scheme}");
        }
        assert_eq!(
            r("Bearer w"),
            Roles {
                worker: true,
                client: false
            }
        );
        assert_eq!(
            r("Bearer c"),
            Roles {
                worker: false,
                client: true
            }
        );
        for bad in [
            "Bearer",
            "Basic both",
            "Bearer bot",
            "Bearer both2",
            "both",
            "Bearer  ",
        ] {
            assert_eq!(r(bad), Roles::default(), "{bad:?}");
        }
        assert!(!r("Bearer w").allow(Access::Client));
        assert!(!r("Bearer c").allow(Access::Worker));
        assert!(r("Bearer c").allow(Access::Any));
        assert!(Roles::default().allow(Access::Open));
    }
}
