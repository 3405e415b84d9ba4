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
    /// The allocator refused a buffer that the estimate admitted (the machine has less
    /// free memory than the limit assumes).
    AllocationFailed { bytes: u64, what: String },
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

    /// `Err(MemoryLimit)` when `estimate_bytes > limit_bytes`.
    pub fn check_limit(
        estimate_bytes: u64,
        limit_bytes: u64,
        what: impl FnOnce() -> String,
    ) -> CoreResult<()> {
        if estimate_bytes > limit_bytes {
            return Err(CoreError::MemoryLimit {
                estimate_bytes,
                limit_bytes,
                what: what(),
            });
        }
        Ok(())
    }
}

/// Element types whose all-zero bit pattern is the value 0 ([`try_zeroed`]).
pub trait ZeroBits: Copy {}
impl ZeroBits for f64 {}
impl ZeroBits for u8 {}
impl ZeroBits for u16 {}
impl ZeroBits for u32 {}
impl ZeroBits for usize {}

/// `n` zeros, or `AllocationFailed`. Zeroed memory from the allocator (`calloc`): a
/// large block is fresh pages that the kernel zeroes when they are first written, by
/// the threads that write them, instead of a fill here on one thread (on the 2-core VM
/// faulting in 4 KiB pages runs at about 2.5 GB/s; the value array of a 50-step call on
/// 2·10^5 states is 86 MB).
pub fn try_zeroed<T: ZeroBits>(n: usize, what: &str) -> CoreResult<Vec<T>> {
    let err = || CoreError::AllocationFailed {
        bytes: (n as u64).saturating_mul(std::mem::size_of::<T>() as u64),
        what: what.to_string(),
    };
    if n == 0 {
        return Ok(Vec::new());
    }
    let layout = std::alloc::Layout::array::<T>(n).map_err(|_| err())?;
    // SAFETY: the layout has a non-zero size (n > 0, and every ZeroBits type is sized > 0).
    let p = unsafe { std::alloc::alloc_zeroed(layout) } as *mut T;
    if p.is_null() {
        return Err(err());
    }
    // SAFETY: allocated by the global allocator with the layout of n elements of T, all
    // of them zero bits, which is a valid T (ZeroBits).
    Ok(unsafe { Vec::from_raw_parts(p, n, n) })
}

/// A vector of `n` copies of `v`, or `AllocationFailed` instead of an abort when the
/// allocator refuses (or `n` elements overflow the address space).
pub fn try_filled<T: Clone>(n: usize, v: T, what: &str) -> CoreResult<Vec<T>> {
    let mut out = try_with_capacity(n, what)?;
    out.resize(n, v);
    Ok(out)
}

/// An empty vector with room for `n` elements, or `AllocationFailed`.
pub fn try_with_capacity<T>(n: usize, what: &str) -> CoreResult<Vec<T>> {
    let mut out: Vec<T> = Vec::new();
    out.try_reserve_exact(n)
        .map_err(|_| CoreError::AllocationFailed {
            bytes: (n as u64).saturating_mul(std::mem::size_of::<T>() as u64),
            what: what.to_string(),
        })?;
    Ok(out)
}

/// Pushes onto `v`, growing it fallibly (doubling), so a huge table fails with
/// `AllocationFailed` rather than aborting.
#[inline]
pub fn try_push<T>(v: &mut Vec<T>, x: T, what: &str) -> CoreResult<()> {
    if v.len() == v.capacity() {
        let extra = v.len().max(16);
        v.try_reserve(extra)
            .map_err(|_| CoreError::AllocationFailed {
                bytes: ((v.len() + extra) as u64).saturating_mul(std::mem::size_of::<T>() as u64),
                what: what.to_string(),
            })?;
    }
    v.push(x);
    Ok(())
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
            CoreError::AllocationFailed { bytes, what } => write!(
                f,
                "could not allocate {} for {what}: the machine has less free memory than \
                 that (lower `memory_limit` to what is free, or use a coarser grid)",
                human_bytes(*bytes)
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
    use super::*;

    #[test]
    fn byte_counts_read_in_the_right_unit() {
        assert_eq!(human_bytes(100), "100 bytes");
        assert_eq!(human_bytes(3 << 20), "3.000 MiB (3145728 bytes)");
        assert_eq!(human_bytes(5 << 30), "5.000 GiB (5368709120 bytes)");
    }

    #[test]
    fn impossible_allocations_are_errors_not_aborts() {
        // 2^61 f64 = 2^64 bytes: beyond any address space, so the allocator must refuse.
        let e = try_filled(1usize << 61, 0.0f64, "a test buffer").unwrap_err();
        assert!(matches!(e, CoreError::AllocationFailed { bytes, .. } if bytes == u64::MAX));
        assert!(e.to_string().contains("a test buffer"));
        let e = try_with_capacity::<u64>(usize::MAX, "x").unwrap_err();
        assert!(matches!(e, CoreError::AllocationFailed { .. }));
        let mut v = Vec::new();
        for k in 0..100 {
            try_push(&mut v, k, "v").unwrap();
        }
        assert_eq!(v, (0..100).collect::<Vec<_>>());
        assert_eq!(
            CoreError::check_limit(11, 10, || "w".into()),
            Err(CoreError::MemoryLimit {
                estimate_bytes: 11,
                limit_bytes: 10,
                what: "w".into()
            })
        );
        assert!(CoreError::check_limit(10, 10, || "w".into()).is_ok());
    }

    /// Zeroed vectors read as zeros of every type, small and large (a large block comes
    /// from fresh pages), and an impossible size is an error naming the buffer.
    #[test]
    fn zeroed_vectors_are_zeros_or_an_error() {
        for n in [0usize, 1, 7, 1 << 22] {
            let f: Vec<f64> = try_zeroed(n, "f").unwrap();
            assert_eq!(f.len(), n);
            assert!(f.iter().all(|&x| x.to_bits() == 0));
            let u: Vec<u16> = try_zeroed(n, "u").unwrap();
            assert!(u.len() == n && u.iter().all(|&x| x == 0));
            let w: Vec<usize> = try_zeroed(n, "w").unwrap();
            assert!(w.len() == n && w.iter().all(|&x| x == 0));
        }
        // Writable and growable like any vector of the global allocator.
        let mut v: Vec<u32> = try_zeroed(3, "v").unwrap();
        v[1] = 5;
        v.push(9);
        assert_eq!(v, [0, 5, 0, 9]);
        for n in [1usize << 61, usize::MAX] {
            let e = try_zeroed::<f64>(n, "a zeroed buffer").unwrap_err();
            assert!(
                matches!(e, CoreError::AllocationFailed { ref what, .. } if what == "a zeroed buffer")
            );
        }
    }
}
