use std::fmt;

/// Errors of the numeric core. The binding maps each variant to one Python exception
/// class of the `ctabs.CtabsError` hierarchy.
#[derive(Debug, Clone, PartialEq)]
pub enum CoreError {
    /// An argument is malformed; `arg` names it as the user spelled it.
    InvalidArgument { arg: String, reason: String },
    /// A kernel would need more memory than allowed.
    MemoryLimit {
        estimate_bytes: u64,
        limit_bytes: u64,
        what: String,
    },
    /// The user interrupted a long computation (Ctrl-C).
    Interrupted,
}

pub type CoreResult<T> = Result<T, CoreError>;

impl CoreError {
    pub fn invalid(arg: impl Into<String>, reason: impl Into<String>) -> Self {
        CoreError::InvalidArgument {
            arg: arg.into(),
            reason: reason.into(),
        }
    }
}

impl fmt::Display for CoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CoreError::InvalidArgument { arg, reason } => write!(f, "argument `{arg}`: {reason}"),
            CoreError::MemoryLimit {
                estimate_bytes,
                limit_bytes,
                what,
            } => write!(
                f,
                "{what} needs an estimated {:.3} GiB, above the memory limit of {:.3} GiB \
                 (raise `memory_limit` or use a coarser grid)",
                *estimate_bytes as f64 / (1u64 << 30) as f64,
                *limit_bytes as f64 / (1u64 << 30) as f64
            ),
            CoreError::Interrupted => write!(f, "interrupted"),
        }
    }
}

impl std::error::Error for CoreError {}
