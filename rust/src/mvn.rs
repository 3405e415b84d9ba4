//! Rectangle probabilities of a correlated Gaussian on up to three correlated axes, with a
//! stated absolute error bound (docs/method.md, "Correlated noise").
//!
//! - Two axes: Genz's bivariate normal `bvnu` (Drezner–Wesolowsky with Genz's 2004
//!   double-precision Gauss–Legendre rules and his expansion for |ρ| ≥ 0.925). Genz
//!   reports an absolute error of about 1e-15; we assume [`BVN_ABS_ERR`] = 2.5e-15 per
//!   evaluation (the tests check it against a 30-digit reference). A cell is the
//!   inclusion–exclusion of four lower-orthant values, so its error is at most
//!   `4 BVN_ABS_ERR` plus rounding: [`EPS2`].
//! - Three axes: condition on one axis `k` (the one least correlated with the others) and
//!   integrate, over the cell's slab of `X_k`, the density `φ(z)` times the conditional
//!   bivariate rectangle probability (conditional means and correlation from the Cholesky
//!   factor of the correlation matrix, via nalgebra). The 1-D integral is adaptive
//!   Gauss–Kronrod (G7, K15); each interval's `|K15 − G7|` is added to the cell's error
//!   bound (the Kronrod value is kept, so this over-states its error), on top of
//!   `4 BVN_ABS_ERR` for the inner bivariate values (their errors are weighted by `φ` and
//!   integrate to at most that) and rounding: [`EPS3`] plus the quadrature term.

use crate::normal::phi;
use nalgebra::Matrix3;

/// Assumed absolute error of one [`bvn_cdf`] evaluation (Genz 2004 reports ~1e-15).
pub const BVN_ABS_ERR: f64 = 2.5e-15;
/// Absolute rounding allowance of one cell's inclusion–exclusion and products.
pub const ROUND_ERR: f64 = 1e-15;
/// Error bound of one 2-D cell probability.
pub const EPS2: f64 = 4.0 * BVN_ABS_ERR + ROUND_ERR;
/// Error bound of one 3-D cell probability, before its quadrature term.
pub const EPS3: f64 = 4.0 * BVN_ABS_ERR + 2.0 * ROUND_ERR;

const TWO_PI: f64 = std::f64::consts::TAU;

// Gauss–Legendre half-rules of Genz's bvnu (nodes on (0, 1), weights).
const GL6: [(f64, f64); 3] = [
    (0.932_469_514_203_152_2, 0.171_324_492_379_170_5),
    (0.661_209_386_466_264_7, 0.360_761_573_048_138_4),
    (0.238_619_186_083_197, 0.467_913_934_572_690_4),
];
const GL12: [(f64, f64); 6] = [
    (0.981_560_634_246_719_1, 0.047_175_336_386_511_77),
    (0.904_117_256_370_475, 0.106_939_325_995_318_3),
    (0.769_902_674_194_305, 0.160_078_328_543_346_4),
    (0.587_317_954_286_617_1, 0.203_167_426_723_065_9),
    (0.367_831_498_998_180_2, 0.233_492_536_538_354_7),
    (0.125_233_408_511_469_2, 0.249_147_045_813_402_9),
];
const GL20: [(f64, f64); 10] = [
    (0.993_128_599_185_094_9, 0.017_614_007_139_152_12),
    (0.963_971_927_277_913_8, 0.040_601_429_800_386_94),
    (0.912_234_428_251_326, 0.062_672_048_334_109_06),
    (0.839_116_971_822_218_8, 0.083_276_741_576_704_75),
    (0.746_331_906_460_150_8, 0.101_930_119_817_240_4),
    (0.636_053_680_726_515, 0.118_194_531_961_518_4),
    (0.510_867_001_950_827_1, 0.131_688_638_449_176_6),
    (0.373_706_088_715_419_6, 0.142_096_109_318_382_1),
    (0.227_785_851_141_645_1, 0.149_172_986_472_603_7),
    (0.076_526_521_133_497_33, 0.152_753_387_130_725_9),
];

/// `P(X > h, Y > k)` for standard normals with correlation `r ∈ [−1, 1]` (Genz's bvnu).
pub fn bvnu(h: f64, k: f64, r: f64) -> f64 {
    if h == f64::INFINITY || k == f64::INFINITY {
        return 0.0;
    }
    if h == f64::NEG_INFINITY {
        return if k == f64::NEG_INFINITY { 1.0 } else { phi(-k) };
    }
    if k == f64::NEG_INFINITY {
        return phi(-h);
    }
    if r == 0.0 {
        return phi(-h) * phi(-k);
    }
    let ar = r.abs();
    let rule: &[(f64, f64)] = if ar < 0.3 {
        &GL6
    } else if ar < 0.75 {
        &GL12
    } else {
        &GL20
    };
    let mut k = k;
    let mut hk = h * k;
    let mut bvn = 0.0;
    if ar < 0.925 {
        let hs = (h * h + k * k) / 2.0;
        let asr = r.asin();
        for &(x, w) in rule {
            for s in [-1.0, 1.0] {
                let sn = (asr * (s * x + 1.0) / 2.0).sin();
                bvn += w * ((sn * hk - hs) / (1.0 - sn * sn)).exp();
            }
        }
        bvn = bvn * asr / (2.0 * TWO_PI) + phi(-h) * phi(-k);
    } else {
        if r < 0.0 {
            k = -k;
            hk = -hk;
        }
        if ar < 1.0 {
            let as_ = (1.0 - r) * (1.0 + r);
            let mut a = as_.sqrt();
            let bs = (h - k) * (h - k);
            let c = (4.0 - hk) / 8.0;
            let d = (12.0 - hk) / 16.0;
            let asr = -(bs / as_ + hk) / 2.0;
            if asr > -100.0 {
                bvn = a
                    * asr.exp()
                    * (1.0 - c * (bs - as_) * (1.0 - d * bs / 5.0) / 3.0 + c * d * as_ * as_ / 5.0);
            }
            if -hk < 100.0 {
                let b = bs.sqrt();
                let sp = TWO_PI.sqrt() * phi(-b / a);
                bvn -= (-hk / 2.0).exp() * sp * b * (1.0 - c * bs * (1.0 - d * bs / 5.0) / 3.0);
            }
            a /= 2.0;
            for &(x, w) in rule {
                for s in [-1.0, 1.0] {
                    let xs = (a * (s * x + 1.0)).powi(2);
                    let rs = (1.0 - xs).sqrt();
                    let asr = -(bs / xs + hk) / 2.0;
                    if asr > -100.0 {
                        let sp = 1.0 + c * xs * (1.0 + d * xs);
                        let ep = (-hk * (1.0 - rs) / (2.0 * (1.0 + rs))).exp() / rs;
                        bvn += a * w * asr.exp() * (ep - sp);
                    }
                }
            }
            bvn = -bvn / TWO_PI;
        }
        if r > 0.0 {
            bvn += phi(-h.max(k));
        } else {
            bvn = -bvn;
            if k > h {
                bvn += phi(k) - phi(h);
            }
        }
    }
    bvn.clamp(0.0, 1.0)
}

/// `P(X < h, Y < k)` for standard normals with correlation `r ∈ [−1, 1]`.
#[inline]
pub fn bvn_cdf(h: f64, k: f64, r: f64) -> f64 {
    bvnu(-h, -k, r)
}

/// The correlated 2-D cells `[ea[i], ea[i+1]) × [eb[j], eb[j+1])` (standardized edges,
/// correlation `r`), row-major, each a lower bound: the value minus [`EPS2`], at least 0.
pub fn rect2(ea: &[f64], eb: &[f64], r: f64) -> Vec<f64> {
    let (na, nb) = (ea.len() - 1, eb.len() - 1);
    let f: Vec<f64> = ea
        .iter()
        .flat_map(|&x| eb.iter().map(move |&y| bvn_cdf(x, y, r)))
        .collect();
    let at = |i: usize, j: usize| f[i * (nb + 1) + j];
    let mut out = Vec::with_capacity(na * nb);
    for i in 0..na {
        for j in 0..nb {
            let p = at(i + 1, j + 1) - at(i, j + 1) - at(i + 1, j) + at(i, j);
            out.push((p - EPS2).max(0.0));
        }
    }
    out
}

// QUADPACK's 15-point Kronrod rule with its embedded 7-point Gauss rule on [−1, 1]:
// nodes x_i ≥ 0 (the rule is symmetric), Kronrod weights, Gauss weights (0 where the
// node is not a Gauss node).
const XGK: [f64; 8] = [
    0.991_455_371_120_812_6,
    0.949_107_912_342_758_5,
    0.864_864_423_359_769_1,
    0.741_531_185_599_394_4,
    0.586_087_235_467_691_1,
    0.405_845_151_377_397_2,
    0.207_784_955_007_898_5,
    0.0,
];
const WGK: [f64; 8] = [
    0.022_935_322_010_529_22,
    0.063_092_092_629_978_55,
    0.104_790_010_322_250_2,
    0.140_653_259_715_525_9,
    0.169_004_726_639_267_9,
    0.190_350_578_064_785_4,
    0.204_432_940_075_298_9,
    0.209_482_141_084_727_8,
];
const WG: [f64; 8] = [
    0.0,
    0.129_484_966_168_869_7,
    0.0,
    0.279_705_391_489_276_7,
    0.0,
    0.381_830_050_505_118_9,
    0.0,
    0.417_959_183_673_469_4,
];

/// The conditioning of a 3-D correlation block on its axis `k`: given `X_k = z`, the
/// other two are `N((ma z, mb z), diag(sa, sb) [[1, rc], [rc, 1]] diag(sa, sb))`.
#[derive(Debug, Clone, Copy)]
pub struct Cond3 {
    pub ma: f64,
    pub mb: f64,
    pub sa: f64,
    pub sb: f64,
    pub rc: f64,
}

/// Smallest conditional standard deviation accepted for a 3-D block (the conditional
/// bivariate steepens as 1/s in z; below this the block is refused as degenerate).
pub const MIN_COND_STD: f64 = 1e-3;

/// Conditions the correlation matrix `rho` (3 × 3, order `(k, a, b)`) on its first axis.
/// `None` when the matrix is not positive definite or a conditional standard deviation
/// is below [`MIN_COND_STD`].
pub fn condition3(rho: &[[f64; 3]; 3]) -> Option<Cond3> {
    let m = Matrix3::from_fn(|i, j| rho[i][j]);
    let l = m.cholesky()?.unpack();
    // X = L Z: X_k = Z_0, so (X_a, X_b) | X_k = z has means (L10 z, L20 z) and the
    // covariance of (L11 Z_1, L21 Z_1 + L22 Z_2).
    let (ma, mb) = (l[(1, 0)], l[(2, 0)]);
    let sa = l[(1, 1)];
    let sb = (l[(2, 1)] * l[(2, 1)] + l[(2, 2)] * l[(2, 2)]).sqrt();
    if !(sa >= MIN_COND_STD && sb >= MIN_COND_STD) {
        return None;
    }
    let rc = (l[(2, 1)] / sb).clamp(-1.0, 1.0);
    Some(Cond3 { ma, mb, sa, sb, rc })
}

/// Adaptive Gauss–Kronrod tolerance per slab (absolute, on every cell at once).
const QUAD_TOL: f64 = 1e-15;
/// Bisection depth limit; an interval not converged by then still adds its |K − G|.
const MAX_DEPTH: u32 = 30;

/// The 3-D cells `[ek[s], ek[s+1]) × [ea[i], ea[i+1]) × [eb[j], eb[j+1])` (standardized
/// edges, axis order `(k, a, b)` of [`condition3`]), row-major, each a lower bound: the
/// Kronrod value minus its accumulated `|K15 − G7|` and [`EPS3`], at least 0.
pub fn rect3(ek: &[f64], ea: &[f64], eb: &[f64], c: &Cond3) -> Vec<f64> {
    let (nk, na, nb) = (ek.len() - 1, ea.len() - 1, eb.len() - 1);
    let ncell = na * nb;
    let mut out = vec![0.0; nk * ncell];
    for (s, slab) in out.chunks_mut(ncell).enumerate() {
        // φ is below the smallest double beyond |z| = 38.6
        let (z0, z1) = (ek[s].max(-39.0), ek[s + 1].min(39.0));
        if z1 <= z0 {
            continue;
        }
        let mut val = vec![0.0; ncell];
        let mut err = vec![0.0; ncell];
        let mut kv = vec![0.0; ncell];
        let mut gv = vec![0.0; ncell];
        let mut corner = vec![0.0; (na + 1) * (nb + 1)];
        let mut stack = vec![(z0, z1, 0u32)];
        let len = z1 - z0;
        while let Some((lo, hi, depth)) = stack.pop() {
            let (mid, half) = ((lo + hi) / 2.0, (hi - lo) / 2.0);
            kv.iter_mut().for_each(|v| *v = 0.0);
            gv.iter_mut().for_each(|v| *v = 0.0);
            for (i, &x) in XGK.iter().enumerate() {
                let signs: &[f64] = if x == 0.0 { &[1.0] } else { &[-1.0, 1.0] };
                for &sg in signs {
                    let z = mid + sg * half * x;
                    let dens = (-0.5 * z * z).exp() / TWO_PI.sqrt();
                    for (ia, &xa) in ea.iter().enumerate() {
                        let ha = (xa - c.ma * z) / c.sa;
                        for (ib, &xb) in eb.iter().enumerate() {
                            let hb = (xb - c.mb * z) / c.sb;
                            corner[ia * (nb + 1) + ib] = bvn_cdf(ha, hb, c.rc);
                        }
                    }
                    let at = |p: usize, q: usize| corner[p * (nb + 1) + q];
                    for p in 0..na {
                        for q in 0..nb {
                            let r = at(p + 1, q + 1) - at(p, q + 1) - at(p + 1, q) + at(p, q);
                            let f = dens * r;
                            kv[p * nb + q] += WGK[i] * f;
                            gv[p * nb + q] += WG[i] * f;
                        }
                    }
                }
            }
            let e_max = kv
                .iter()
                .zip(&gv)
                .map(|(k, g)| (k - g).abs() * half)
                .fold(0.0, f64::max);
            if e_max <= QUAD_TOL * (hi - lo) / len || depth >= MAX_DEPTH {
                for t in 0..ncell {
                    val[t] += kv[t] * half;
                    err[t] += (kv[t] - gv[t]).abs() * half;
                }
            } else {
                stack.push((lo, mid, depth + 1));
                stack.push((mid, hi, depth + 1));
            }
        }
        for t in 0..ncell {
            slab[t] = (val[t] - err[t] - EPS3).max(0.0);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn kronrod_rule_is_exact_for_degree_22() {
        for deg in 0..=22 {
            let (mut k, mut g) = (0.0, 0.0);
            for i in 0..8 {
                let x: f64 = XGK[i];
                let sum = if x == 0.0 {
                    if deg == 0 {
                        1.0
                    } else {
                        0.0
                    }
                } else {
                    x.powi(deg) + (-x).powi(deg)
                };
                k += WGK[i] * sum;
                g += WG[i] * sum;
            }
            let exact = if deg % 2 == 1 {
                0.0
            } else {
                2.0 / (deg as f64 + 1.0)
            };
            assert!(
                (k - exact).abs() < 1e-15,
                "K15 degree {deg}: {k} vs {exact}"
            );
            if deg <= 13 {
                assert!((g - exact).abs() < 1e-15, "G7 degree {deg}: {g} vs {exact}");
            }
        }
    }

    #[test]
    fn bivariate_orthant_closed_form() {
        // P(X < 0, Y < 0) = 1/4 + asin(ρ)/(2π), across all three of Genz's branches.
        for i in -100..=100 {
            let r = i as f64 / 100.0;
            let want = 0.25 + r.asin() / (2.0 * PI);
            let got = bvn_cdf(0.0, 0.0, r);
            assert!(
                (got - want).abs() <= BVN_ABS_ERR,
                "ρ = {r}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn bivariate_limits_and_symmetries() {
        for &(h, k) in &[(0.3, -1.2), (-2.0, 2.5), (1.7, 1.1), (-0.4, -0.9)] {
            assert!((bvn_cdf(h, k, 0.0) - phi(h) * phi(k)).abs() < 1e-16);
            // ρ = 1: min; ρ = −1: max(0, Φ(h) + Φ(k) − 1)
            assert!((bvn_cdf(h, k, 1.0) - phi(h.min(k))).abs() < 1e-16);
            let lo = (phi(h) + phi(k) - 1.0).max(0.0);
            assert!((bvn_cdf(h, k, -1.0) - lo).abs() < 1e-15);
            for r in [-0.95, -0.5, 0.2, 0.8, 0.99] {
                // exchange symmetry and P(X<h,Y<k) + P(X<h,Y>=k) = Φ(h)
                let a = bvn_cdf(h, k, r);
                assert!((a - bvn_cdf(k, h, r)).abs() <= 2.0 * BVN_ABS_ERR);
                let b = bvn_cdf(h, f64::INFINITY, r) - a;
                assert!((a + b - phi(h)).abs() < 1e-15);
                assert!(
                    (bvn_cdf(h, k, r) + bvn_cdf(h, -k, -r) - phi(h)).abs() <= 2.0 * BVN_ABS_ERR
                );
            }
        }
        assert_eq!(bvn_cdf(f64::INFINITY, f64::INFINITY, 0.5), 1.0);
        assert_eq!(bvn_cdf(f64::NEG_INFINITY, 0.3, 0.5), 0.0);
    }

    fn orthant3(r12: f64, r13: f64, r23: f64) -> f64 {
        // the orthant X < 0 as the cell [−39, 0)³ (φ's mass beyond 39 is below 1e-300)
        let rho = [[1.0, r12, r13], [r12, 1.0, r23], [r13, r23, 1.0]];
        let c = condition3(&rho).expect("positive definite");
        let v = rect3(&[-39.0, 0.0], &[-39.0, 0.0], &[-39.0, 0.0], &c);
        v[0]
    }

    #[test]
    fn trivariate_orthant_closed_form() {
        // P(X < 0) = 1/8 + (asin ρ12 + asin ρ13 + asin ρ23)/(4π)
        let cases = [
            (0.5, 0.3, 0.2),
            (-0.4, 0.6, -0.1),
            (0.9, 0.85, 0.8),
            (-0.7, 0.2, 0.3),
            (0.0, 0.0, 0.95),
            (0.3, -0.3, -0.8),
        ];
        for &(a, b, c) in &cases {
            let want = 0.125 + (f64::asin(a) + f64::asin(b) + f64::asin(c)) / (4.0 * PI);
            let got = orthant3(a, b, c);
            // a lower bound within its stated error
            assert!(got <= want, "{a},{b},{c}: {got} > {want}");
            assert!(
                want - got <= 2.0 * EPS3 + 1e-14,
                "{a},{b},{c}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn singular_or_degenerate_blocks_are_refused() {
        let rho = [[1.0, 1.0, 0.5], [1.0, 1.0, 0.5], [0.5, 0.5, 1.0]];
        assert!(condition3(&rho).is_none());
        let rho = [
            [1.0, 0.999_999_9, 0.0],
            [0.999_999_9, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        assert!(condition3(&rho).is_none());
    }

    #[test]
    fn rect2_cells_sum_to_the_box() {
        let ea: Vec<f64> = (0..=8).map(|i| -2.0 + 0.5 * i as f64).collect();
        let eb: Vec<f64> = (0..=6).map(|i| -1.5 + 0.5 * i as f64).collect();
        for r in [-0.9, -0.3, 0.5, 0.97] {
            let v = rect2(&ea, &eb, r);
            let s: f64 = v.iter().sum();
            let boxp = bvn_cdf(2.0, 1.5, r) - bvn_cdf(-2.0, 1.5, r) - bvn_cdf(2.0, -1.5, r)
                + bvn_cdf(-2.0, -1.5, r);
            assert!(s <= boxp);
            assert!(boxp - s <= 48.0 * (EPS2 + BVN_ABS_ERR), "{s} vs {boxp}");
        }
    }
}
