//! A cooperative stop request for long fits ([`CancelToken`]).
//!
//! A fit of a large network can run for minutes; whoever runs it (a worker whose job was
//! cancelled, a CLI interrupted by the user) sets the token and the fit returns
//! [`super::FitError::Cancelled`] at its next minibatch. The check is one atomic load per
//! minibatch, negligible next to the matrix products.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A shared stop flag; clones observe the same flag.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A token that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every fit holding a clone to stop at its next minibatch.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Release);
    }

    /// True once [`CancelToken::cancel`] was called on any clone.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }
}

/// Tokens are equal when they are the same flag: a token is a handle, not a setting, so two
/// fit configurations with separate tokens differ.
impl PartialEq for CancelToken {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}
