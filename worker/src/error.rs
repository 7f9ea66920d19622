//! How a job can fail, classified by what the coordinator should do about it.

/// The failure of one job attempt.
///
/// The classification is the point: the coordinator sends a non-retryable failure straight to
/// `dead` (retrying bad input only burns attempts), and retries the rest with backoff.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// The job's spec or inputs are wrong (invalid dataset or policy, an artifact that does
    /// not decode, parameters out of range): running it again cannot succeed.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// This worker build has no kernel for the job kind.
    #[error("unsupported job kind: {0}")]
    Unsupported(String),
    /// The job noticed its cancel flag and stopped; nothing is reported as a result.
    #[error("cancelled")]
    Cancelled,
    /// The kernel panicked. Kernels are deterministic, so this is a bug; it is still reported
    /// as retryable so that a fixed worker build can pick the job up, with the coordinator's
    /// attempt limit bounding the cost.
    #[error("kernel panicked: {0}")]
    Panicked(String),
    /// This worker's own machine failed the job (its cache directory unwritable or full):
    /// worth another attempt, preferably elsewhere. Counted by the worker's circuit breaker
    /// ([`crate::breaker`]), which stops claiming when it keeps happening.
    #[error("worker infrastructure: {0}")]
    Infrastructure(String),
    /// Anything else (I/O, a fetch that kept failing): worth another attempt.
    #[error("{0}")]
    Internal(String),
}

impl JobError {
    /// Whether another attempt could succeed.
    pub fn retryable(&self) -> bool {
        match self {
            JobError::InvalidInput(_) | JobError::Unsupported(_) => false,
            JobError::Cancelled
            | JobError::Panicked(_)
            | JobError::Infrastructure(_)
            | JobError::Internal(_) => true,
        }
    }

    /// A short stable code for the coordinator's error history.
    pub fn code(&self) -> &'static str {
        match self {
            JobError::InvalidInput(_) => "invalid_input",
            JobError::Unsupported(_) => "unsupported_job_kind",
            JobError::Cancelled => "cancelled",
            JobError::Panicked(_) => "panic",
            JobError::Infrastructure(_) => "infrastructure",
            JobError::Internal(_) => "internal",
        }
    }

    /// Turns the payload of a caught panic into a message.
    pub fn from_panic(payload: &(dyn std::any::Any + Send)) -> Self {
        let message = if let Some(s) = payload.downcast_ref::<&str>() {
            (*s).to_owned()
        } else if let Some(s) = payload.downcast_ref::<String>() {
            s.clone()
        } else {
            "non-string panic payload".to_owned()
        };
        JobError::Panicked(message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classification() {
        assert!(!JobError::InvalidInput("x".into()).retryable());
        assert!(!JobError::Unsupported("am".into()).retryable());
        assert!(JobError::Internal("io".into()).retryable());
        assert!(JobError::Panicked("boom".into()).retryable());
        assert!(JobError::Infrastructure("enospc".into()).retryable());
        assert_eq!(
            JobError::Infrastructure("enospc".into()).code(),
            "infrastructure"
        );
        assert_eq!(
            JobError::Unsupported("fqe".into()).to_string(),
            "unsupported job kind: fqe"
        );
    }

    #[test]
    fn panic_payloads_become_messages() {
        let caught = std::panic::catch_unwind(|| panic!("index {} out of range", 3)).unwrap_err();
        assert_eq!(
            JobError::from_panic(caught.as_ref()),
            JobError::Panicked("index 3 out of range".into())
        );
        let caught = std::panic::catch_unwind(|| panic!("plain")).unwrap_err();
        assert_eq!(
            JobError::from_panic(caught.as_ref()),
            JobError::Panicked("plain".into())
        );
    }
}
