//! The quantization Π of `Eq:1`: a uniform rectilinear grid on a box, flat index in
//! row-major (C) order with the last axis fastest, cell centres as representatives.

use crate::error::{CoreError, CoreResult};

/// A uniform grid on the box `[lower, upper]`; cell `i` on axis `j` is
/// `[lower_j + i η_j, lower_j + (i+1) η_j)`, and the box's upper face belongs to the last
/// cell, so every point of the closed box has a cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub widths: Vec<f64>,
    pub counts: Vec<usize>,
    /// `strides[j]` = number of cells spanned by one step on axis `j`.
    pub strides: Vec<usize>,
    pub n_cells: usize,
}

impl Grid {
    /// A grid with `counts[j]` cells of width `(upper_j − lower_j)/counts[j]` on axis `j`.
    pub fn new(lower: &[f64], upper: &[f64], counts: &[usize]) -> CoreResult<Self> {
        let d = lower.len();
        if d == 0 {
            return Err(CoreError::invalid(
                "lower",
                "the box needs at least one axis",
            ));
        }
        if upper.len() != d || counts.len() != d {
            return Err(CoreError::invalid(
                "upper",
                format!(
                    "lower, upper and counts must have one entry per axis (got {}, {}, {})",
                    d,
                    upper.len(),
                    counts.len()
                ),
            ));
        }
        for j in 0..d {
            if !lower[j].is_finite() || !upper[j].is_finite() {
                return Err(CoreError::invalid(
                    "lower",
                    format!(
                        "axis {j}: the box [{}, {}] is not finite",
                        lower[j], upper[j]
                    ),
                ));
            }
            if upper[j] <= lower[j] {
                return Err(CoreError::invalid(
                    "upper",
                    format!("axis {j}: the box [{}, {}] is empty", lower[j], upper[j]),
                ));
            }
            if counts[j] == 0 {
                return Err(CoreError::invalid(
                    "counts",
                    format!("axis {j}: zero cells"),
                ));
            }
        }
        let mut strides = vec![1usize; d];
        let mut n: usize = 1;
        for j in (0..d).rev() {
            strides[j] = n;
            n = n.checked_mul(counts[j]).ok_or_else(|| {
                CoreError::invalid("counts", "the number of cells overflows usize")
            })?;
        }
        let widths = (0..d)
            .map(|j| (upper[j] - lower[j]) / counts[j] as f64)
            .collect();
        Ok(Grid {
            lower: lower.to_vec(),
            upper: upper.to_vec(),
            widths,
            counts: counts.to_vec(),
            strides,
            n_cells: n,
        })
    }

    pub fn dim(&self) -> usize {
        self.lower.len()
    }

    /// Cell index of coordinate `x` on axis `j`, `None` outside `[lower_j, upper_j]` (or NaN).
    #[inline]
    pub fn axis_index(&self, j: usize, x: f64) -> Option<usize> {
        axis_cell(
            self.lower[j],
            self.upper[j],
            self.widths[j],
            self.counts[j],
            x,
        )
    }

    /// Flat index of Π(x); `n_cells` (the sink) for points outside the closed box.
    pub fn index_of(&self, x: &[f64]) -> usize {
        let mut flat = 0;
        for (j, &xj) in x.iter().enumerate() {
            match self.axis_index(j, xj) {
                Some(i) => flat += i * self.strides[j],
                None => return self.n_cells,
            }
        }
        flat
    }

    #[inline]
    pub fn axis_center(&self, j: usize, i: usize) -> f64 {
        self.lower[j] + (i as f64 + 0.5) * self.widths[j]
    }

    /// Lower and upper edge of cell `i` on axis `j`; the last cell's upper edge is the
    /// box's face exactly.
    #[inline]
    pub fn axis_edges(&self, j: usize, i: usize) -> (f64, f64) {
        let lo = self.lower[j] + i as f64 * self.widths[j];
        let hi = if i + 1 == self.counts[j] {
            self.upper[j]
        } else {
            self.lower[j] + (i + 1) as f64 * self.widths[j]
        };
        (lo, hi)
    }

    pub fn multi_index(&self, mut flat: usize) -> Vec<usize> {
        let mut m = vec![0; self.dim()];
        for (mj, &st) in m.iter_mut().zip(&self.strides) {
            *mj = flat / st;
            flat %= st;
        }
        m
    }

    pub fn center(&self, flat: usize) -> Vec<f64> {
        self.multi_index(flat)
            .iter()
            .enumerate()
            .map(|(j, &i)| self.axis_center(j, i))
            .collect()
    }

    /// `δ = sup_x ||Π(x) − x||₂ = ½ ||η||₂`, attained at a cell corner.
    pub fn delta(&self) -> f64 {
        0.5 * self.widths.iter().map(|w| w * w).sum::<f64>().sqrt()
    }
}

/// Π on one axis: the cell of `x` among the `count` cells of width `width` on
/// `[lower, upper]`, `None` outside the closed interval (or for NaN).
///
/// Every quantizer of the crate calls this function ([`Grid::axis_index`], the structured
/// engine's and the affine kernels' axes), and `ctabs.Grid.index_of` calls
/// [`Grid::index_of`] through the binding; `tests/test_quantizer_identity.py` checks the
/// kernels' Π against it and the Python grid's faces against it, cell faces included.
#[inline]
pub fn axis_cell(lower: f64, upper: f64, width: f64, count: usize, x: f64) -> Option<usize> {
    if !(x >= lower && x <= upper) {
        return None;
    }
    let mut i = (((x - lower) / width).floor() as usize).min(count - 1);
    // The division can round across a cell face; correct against the faces lower + k·width
    // (k < count) so Π agrees exactly with `Grid::axis_edges` (cell i = [edge_i, edge_{i+1})).
    if i + 1 < count && x >= lower + (i + 1) as f64 * width {
        i += 1;
    } else if i > 0 && x < lower + i as f64 * width {
        i -= 1;
    }
    Some(i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn grid_strategy() -> impl Strategy<Value = Grid> {
        prop::collection::vec((-5.0f64..5.0, 0.1f64..4.0, 1usize..7), 1..4).prop_map(|axes| {
            let lower: Vec<f64> = axes.iter().map(|a| a.0).collect();
            let upper: Vec<f64> = axes.iter().map(|a| a.0 + a.1).collect();
            let counts: Vec<usize> = axes.iter().map(|a| a.2).collect();
            Grid::new(&lower, &upper, &counts).unwrap()
        })
    }

    proptest! {
        #[test]
        fn every_point_of_a_cell_maps_to_its_centre(
            g in grid_strategy(), seed in prop::collection::vec((0.0f64..1.0, 0.001f64..0.999), 3)
        ) {
            let flat = ((seed[0].0 * g.n_cells as f64) as usize).min(g.n_cells - 1);
            let m = g.multi_index(flat);
            let x: Vec<f64> = (0..g.dim())
                .map(|j| g.lower[j] + (m[j] as f64 + seed[j].1) * g.widths[j])
                .collect();
            let i = g.index_of(&x);
            prop_assert_eq!(i, flat);
            let c = g.center(i);
            let dist = x.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
            prop_assert!(dist <= g.delta() * (1.0 + 1e-12));
        }

        #[test]
        fn delta_is_attained_at_a_corner(g in grid_strategy(), k in 0usize..1000) {
            let flat = k % g.n_cells;
            let m = g.multi_index(flat);
            let corner: Vec<f64> = (0..g.dim()).map(|j| g.axis_edges(j, m[j]).0).collect();
            let c = g.center(flat);
            prop_assert_eq!(g.index_of(&corner), flat);
            let dist = corner.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
            prop_assert!((dist - g.delta()).abs() <= 1e-12 * (1.0 + g.delta()));
        }

        #[test]
        fn outside_goes_to_the_sink(g in grid_strategy(), j in 0usize..3, eps in 1e-9f64..1.0) {
            let j = j % g.dim();
            let mut x = g.center(0);
            x[j] = g.upper[j] + eps;
            prop_assert_eq!(g.index_of(&x), g.n_cells);
            x[j] = g.lower[j] - eps;
            prop_assert_eq!(g.index_of(&x), g.n_cells);
            x[j] = g.upper[j];
            prop_assert!(g.index_of(&x) < g.n_cells);
        }
    }

    #[test]
    fn rejects_bad_boxes() {
        let arg = |r: CoreResult<Grid>| match r {
            Err(CoreError::InvalidArgument { arg, .. }) => arg,
            other => panic!("expected InvalidArgument, got {other:?}"),
        };
        assert_eq!(arg(Grid::new(&[0.0], &[0.0], &[1])), "upper");
        assert_eq!(arg(Grid::new(&[0.0], &[f64::NAN], &[1])), "lower");
        assert_eq!(arg(Grid::new(&[0.0], &[1.0], &[0])), "counts");
        assert_eq!(arg(Grid::new(&[0.0, 1.0], &[1.0], &[1])), "upper");
        assert_eq!(arg(Grid::new(&[], &[], &[])), "lower");
    }
}
