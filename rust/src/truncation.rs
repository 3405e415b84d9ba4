//! The TRUNCATION RULE on one axis, in one place: the shift kernel (`kernel.rs`), the
//! affine kernels (`affine.rs`) and the structured engines all call [`axis_row_at`], so
//! every engine sees bit-identical per-axis probabilities on the real rows
//! (docs/method.md §2).

use crate::grid::Grid;
use crate::normal::cell_prob;

/// One grid axis with its noise standard deviation (0 = deterministic on this axis).
#[derive(Clone, Debug, PartialEq)]
pub struct Axis1d {
    pub lower: f64,
    pub upper: f64,
    pub width: f64,
    pub count: usize,
    pub sigma: f64,
}

impl Axis1d {
    /// Axis with `count` cells on [lower, upper] (width (upper − lower)/count, like `Grid`).
    pub fn new(lower: f64, upper: f64, count: usize, sigma: f64) -> Self {
        Axis1d {
            lower,
            upper,
            width: (upper - lower) / count as f64,
            count,
            sigma,
        }
    }

    /// The axes of a core grid with per-axis noise.
    pub fn from_grid(g: &Grid, sigma: &[f64]) -> Vec<Axis1d> {
        (0..g.dim())
            .map(|j| Axis1d {
                lower: g.lower[j],
                upper: g.upper[j],
                width: g.widths[j],
                count: g.counts[j],
                sigma: sigma[j],
            })
            .collect()
    }

    /// Centre of cell i (virtual cells outside the grid included), as `Grid::axis_center`.
    #[inline]
    pub fn center(&self, i: isize) -> f64 {
        self.lower + (i as f64 + 0.5) * self.width
    }

    /// As `Grid::axis_edges`.
    #[inline]
    pub fn edges(&self, k: usize) -> (f64, f64) {
        let lo = self.lower + k as f64 * self.width;
        let hi = if k + 1 == self.count {
            self.upper
        } else {
            self.lower + (k + 1) as f64 * self.width
        };
        (lo, hi)
    }

    /// Π on this axis: the same function as `Grid::axis_index`, so the structured engine,
    /// the affine kernels and the sparse kernels put a point on a face in the same cell.
    #[inline]
    pub fn cell_of(&self, x: f64) -> Option<usize> {
        crate::grid::axis_cell(self.lower, self.upper, self.width, self.count, x)
    }
}

/// Kept 1-D row of (virtual) cell i under shift s: (cell, probability), cells of the grid
/// only (the rest is the sink's).
pub fn axis_row(ax: &Axis1d, i: isize, s: f64, cutoff: f64, out: &mut Vec<(usize, f64)>) {
    axis_row_at(ax, ax.center(i) + s, cutoff, out)
}

/// Kept 1-D row for the mean m: the run of cells with p > 0 and p >= cutoff around the
/// cell nearest the mean (p is log-concave in the cell position, so the run is all of
/// them).
pub fn axis_row_at(ax: &Axis1d, m: f64, cutoff: f64, out: &mut Vec<(usize, f64)>) {
    out.clear();
    if ax.sigma == 0.0 {
        if let Some(k) = ax.cell_of(m) {
            out.push((k, 1.0));
        }
        return;
    }
    let n = ax.count;
    let p = |k: usize| {
        let (lo, hi) = ax.edges(k);
        cell_prob(lo, hi, m, ax.sigma)
    };
    let keep = |v: f64| v > 0.0 && v >= cutoff;
    let peak = ((m - ax.lower) / ax.width)
        .floor()
        .clamp(0.0, (n - 1) as f64) as usize;
    let pk = p(peak);
    if !keep(pk) {
        return;
    }
    let mut lo = peak;
    while lo > 0 {
        let v = p(lo - 1);
        if !keep(v) {
            break;
        }
        out.push((lo - 1, v));
        lo -= 1;
    }
    out.reverse();
    out.push((peak, pk));
    let mut hi = peak + 1;
    while hi < n {
        let v = p(hi);
        if !keep(v) {
            break;
        }
        out.push((hi, v));
        hi += 1;
    }
}
