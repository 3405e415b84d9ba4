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
                "{what} needs an estimated {}, above the memory limit of {} \
                 (raise `memory_limit` or use a coarser grid)",
                human_bytes(*estimate_bytes),
                human_bytes(*limit_bytes)
            ),
            CoreError::Interrupted => write!(f, "interrupted"),
        }
    }
}

impl std::error::Error for CoreError {}

/// Bytes in the largest binary unit that keeps the number at or above 1, so small limits
/// in tests and huge kernels both read clearly.
fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["bytes", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut k = 0;
    while v >= 1024.0 && k + 1 < UNITS.len() {
        v /= 1024.0;
        k += 1;
    }
    if k == 0 {
        format!("{b} bytes")
    } else {
        format!("{v:.3} {} ({b} bytes)", UNITS[k])
    }
}

#[cfg(test)]
mod tests {
    use super::human_bytes;

    #[test]
    fn byte_counts_read_in_the_right_unit() {
        assert_eq!(human_bytes(100), "100 bytes");
        assert_eq!(human_bytes(3 << 20), "3.000 MiB (3145728 bytes)");
        assert_eq!(human_bytes(5 << 30), "5.000 GiB (5368709120 bytes)");
    }
}
