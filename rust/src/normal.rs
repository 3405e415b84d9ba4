//! Exact 1-D Gaussian interval probabilities, accurate in both tails.
//!
//! The transition kernel of `Eq:1` with a diagonal covariance is a product over axes of
//! `Φ((hi − m)/σ) − Φ((lo − m)/σ)`. Written as a difference of CDFs this loses every
//! digit in the tails (both terms round to 1); written with `erfc` of the side the
//! interval lies on, both terms are small and the difference keeps its relative accuracy.

const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// Standard normal CDF `Φ(z) = ½ erfc(−z/√2)`.
#[inline]
pub fn phi(z: f64) -> f64 {
    0.5 * libm::erfc(-z * FRAC_1_SQRT_2)
}

/// Upper tail `Q(z) = 1 − Φ(z) = ½ erfc(z/√2)`.
#[inline]
pub fn q(z: f64) -> f64 {
    0.5 * libm::erfc(z * FRAC_1_SQRT_2)
}

/// `P(a ≤ Z < b)` for a standard normal `Z`, `a ≤ b` (infinite ends allowed).
///
/// Uses the upper tail when the interval lies right of 0 and the lower tail when it lies
/// left of 0, so the result has full relative precision down to the smallest normal
/// double (about 37 standard deviations out).
#[inline]
pub fn interval_prob(a: f64, b: f64) -> f64 {
    let p = if a >= 0.0 {
        q(a) - q(b)
    } else if b <= 0.0 {
        phi(b) - phi(a)
    } else {
        1.0 - q(b) - phi(a)
    };
    p.max(0.0)
}

/// Probability that `N(mean, sigma²)` falls in `[lo, hi)`, `sigma > 0`.
#[inline]
pub fn cell_prob(lo: f64, hi: f64, mean: f64, sigma: f64) -> f64 {
    interval_prob((lo - mean) / sigma, (hi - mean) / sigma)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        // Φ(1) − Φ(−1) = erf(1/√2) = 0.682689492137085897...
        assert!((interval_prob(-1.0, 1.0) - 0.682_689_492_137_085_9).abs() < 1e-15);
        // Q(10) = 7.619853024160526e-24 (Abramowitz–Stegun tables / mpmath).
        let t = interval_prob(10.0, f64::INFINITY);
        assert!((t / 7.619_853_024_160_526e-24 - 1.0).abs() < 1e-13, "{t}");
        let t = interval_prob(f64::NEG_INFINITY, -10.0);
        assert!((t / 7.619_853_024_160_526e-24 - 1.0).abs() < 1e-13, "{t}");
        assert_eq!(interval_prob(f64::NEG_INFINITY, f64::INFINITY), 1.0);
        assert_eq!(interval_prob(3.0, 3.0), 0.0);
    }

    #[test]
    fn symmetric_and_additive() {
        for i in -40..40 {
            let a = i as f64 * 0.37;
            let b = a + 0.25;
            let c = b + 0.5;
            let (p, r) = (interval_prob(a, b), interval_prob(-b, -a));
            assert!((p - r).abs() <= 1e-15 * p.max(1e-300) + 1e-300, "{a}");
            let sum = interval_prob(a, b) + interval_prob(b, c);
            assert!((sum - interval_prob(a, c)).abs() <= 4e-16 * sum + 1e-300);
        }
    }
}
