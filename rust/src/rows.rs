//! CSR rows of the grid kernels as tensor products of per-axis runs.
//!
//! With a diagonal covariance a row of `Eq:1` factors over the axes: on each axis the
//! kept 1-D cell probabilities form one contiguous run (the truncation rule of
//! `kernel.rs`), and the row's entries are the products of one value per axis, in
//! flat-index order, followed by the sink entry `max(0, 1 − Σ)` when mass was dropped.
//! The shift kernel (`kernel.rs`) and the affine kernel (`affine.rs`) both write their rows
//! here, so the two produce the same bits for the same runs (the identity-dynamics test in
//! `affine.rs` relies on it) and a change of layout or rounding happens in one place.

/// The kept run of one axis: cells `start .. start + vals.len()` of the axis with their
/// 1-D probabilities (empty: nothing of the row lands on the grid along this axis).
#[derive(Debug, Clone, Copy, Default)]
pub struct Run<'a> {
    pub start: usize,
    pub vals: &'a [f64],
}

/// Entries of the row the runs span: Π_j len_j on the grid, plus one if it has a sink
/// entry.
#[inline]
pub fn row_len(runs: &[Run<'_>], sink: bool) -> usize {
    runs.iter().map(|r| r.vals.len()).product::<usize>() + sink as usize
}

/// Writes the row of `runs` (one per axis, `strides` the grid's flat-index strides, the
/// last axis contiguous) into `idx`/`val` and returns the number of entries written,
/// [`row_len`].
///
/// Entries come in ascending column order (an odometer over the outer axes, the last
/// axis as the inner loop), each `((1·p_0)·p_1 ···)·p_{d−1}` — the product in axis order,
/// so every caller rounds alike. With `sink = Some(s)` the row ends with `(s, max(0, 1 −
/// Σ))`, the sum taken over the row's entries in order: the dropped mass goes to the sink,
/// never renormalized, so values computed on the kernel stay lower bounds.
#[inline]
pub fn write_row(
    runs: &[Run<'_>],
    strides: &[usize],
    sink: Option<u32>,
    idx: &mut [u32],
    val: &mut [f64],
) -> usize {
    let d = runs.len();
    debug_assert!((1..=16).contains(&d) && strides.len() == d && strides[d - 1] == 1);
    let mut pos = 0usize;
    if runs.iter().all(|r| !r.vals.is_empty()) {
        let last = runs[d - 1];
        let mut k = [0usize; 16];
        'entries: loop {
            let mut col = last.start;
            let mut p = 1.0f64;
            for j in 0..d - 1 {
                col += (runs[j].start + k[j]) * strides[j];
                p *= runs[j].vals[k[j]];
            }
            for (t, &v) in last.vals.iter().enumerate() {
                idx[pos] = (col + t) as u32;
                val[pos] = p * v;
                pos += 1;
            }
            let mut j = d - 1;
            loop {
                if j == 0 {
                    break 'entries;
                }
                j -= 1;
                k[j] += 1;
                if k[j] < runs[j].vals.len() {
                    break;
                }
                k[j] = 0;
            }
        }
    }
    if let Some(s) = sink {
        let sum: f64 = val[..pos].iter().sum();
        idx[pos] = s;
        val[pos] = (1.0 - sum).max(0.0);
        pos += 1;
    }
    pos
}

#[cfg(test)]
mod tests {
    use crate::affine::{self, AffineSpec};
    use crate::grid::Grid;
    use crate::kernel::{self, KernelSpec};
    use crate::mdp::SparseMdp;
    use crate::normal::cell_prob;
    use proptest::prelude::*;

    /// The kept 1-D probabilities of axis `j` for the mean `m`, dense over the axis (no
    /// run search): every cell whose probability is > 0 and >= `cutoff`, or the cell
    /// Π puts `m` in when the axis is deterministic.
    fn dense_axis(g: &Grid, j: usize, m: f64, sigma: f64, cutoff: f64) -> Vec<(usize, f64)> {
        if sigma == 0.0 {
            return g.axis_index(j, m).map(|k| (k, 1.0)).into_iter().collect();
        }
        (0..g.counts[j])
            .filter_map(|k| {
                let (lo, hi) = g.axis_edges(j, k);
                let v = cell_prob(lo, hi, m, sigma);
                (v > 0.0 && v >= cutoff).then_some((k, v))
            })
            .collect()
    }

    /// One row from the per-axis kept lists: every combination in flat-index order with
    /// the probability `((1·p_0)·p_1)···p_{d−1}`, then the sink entry if `sink`.
    fn dense_row(axes: &[Vec<(usize, f64)>], g: &Grid, sink: bool, row: &mut Vec<(u32, f64)>) {
        let mut combos: Vec<(usize, f64)> = vec![(0, 1.0)];
        for (j, ax) in axes.iter().enumerate() {
            combos = combos
                .iter()
                .flat_map(|&(col, p)| {
                    ax.iter()
                        .map(move |&(k, v)| (col + k * g.strides[j], p * v))
                })
                .collect();
        }
        let start = row.len();
        row.extend(combos.iter().map(|&(c, p)| (c as u32, p)));
        if sink {
            let s: f64 = row[start..].iter().map(|e| e.1).sum();
            row.push((g.n_cells as u32, (1.0 - s).max(0.0)));
        }
    }

    fn kept(ax: &[(usize, f64)]) -> f64 {
        ax.iter().map(|e| e.1).sum()
    }

    /// Assembles the CSR arrays from rows listed per cell (`per_cell` rows each) plus
    /// `sink_rows` self-loops of the sink.
    fn csr(
        g: &Grid,
        rows: Vec<Vec<(u32, f64)>>,
        per_cell: usize,
        sink_rows: usize,
        n_internal: usize,
    ) -> SparseMdp {
        let mut m = SparseMdp {
            n_states: g.n_cells + 1,
            row_groups: (0..=g.n_cells).map(|s| s * per_cell).collect(),
            indptr: vec![0],
            indices: Vec::new(),
            data: Vec::new(),
            n_internal,
        };
        m.row_groups.push(g.n_cells * per_cell + sink_rows);
        let sink = vec![(g.n_cells as u32, 1.0)];
        for r in rows.iter().chain(std::iter::repeat_n(&sink, sink_rows)) {
            m.indices.extend(r.iter().map(|e| e.0));
            m.data.extend(r.iter().map(|e| e.1));
            m.indptr.push(m.indices.len());
        }
        m
    }

    /// The shift kernel by the dense recipe: a sink entry iff some axis kept less than
    /// all its mass (the per-axis kept sums clamped to 1, as the kernel's plan counts).
    fn reference_shift(
        g: &Grid,
        shifts: &[f64],
        sigma: &[f64],
        cutoff: f64,
        n_internal: usize,
    ) -> SparseMdp {
        let d = g.dim();
        let nc = shifts.len() / d;
        let mut rows = Vec::new();
        for flat in 0..g.n_cells {
            let cell = g.multi_index(flat);
            for c in 0..nc {
                let axes: Vec<_> = (0..d)
                    .map(|j| {
                        dense_axis(
                            g,
                            j,
                            g.axis_center(j, cell[j]) + shifts[c * d + j],
                            sigma[j],
                            cutoff,
                        )
                    })
                    .collect();
                let sink = axes.iter().any(|a| kept(a).min(1.0) < 1.0);
                let mut row = Vec::new();
                dense_row(&axes, g, sink, &mut row);
                rows.push(row);
            }
        }
        csr(g, rows, nc, n_internal, n_internal)
    }

    /// The affine kernel by the dense recipe: mean `(Σ_k B̃_jk u_k + c_j) + Σ_l Ã_jl x_l`
    /// (summed in that order), a sink entry iff the product of the per-axis kept sums is
    /// below 1.
    #[allow(clippy::too_many_arguments)]
    fn reference_affine(
        g: &Grid,
        a: &[f64],
        b: &[f64],
        inputs: &[f64],
        m: usize,
        c: &[f64],
        sigma: &[f64],
        cutoff: f64,
    ) -> SparseMdp {
        let d = g.dim();
        let n_u = inputs.len() / m;
        let mut rows = Vec::new();
        for flat in 0..g.n_cells {
            let cell = g.multi_index(flat);
            let x: Vec<f64> = (0..d).map(|j| g.axis_center(j, cell[j])).collect();
            for u in 0..n_u {
                let axes: Vec<_> = (0..d)
                    .map(|j| {
                        let bu =
                            (0..m).fold(0.0, |s, k| s + b[j * m + k] * inputs[u * m + k]) + c[j];
                        let mean = (0..d).fold(bu, |s, l| s + a[j * d + l] * x[l]);
                        dense_axis(g, j, mean, sigma[j], cutoff)
                    })
                    .collect();
                let sink = axes.iter().map(|a| kept(a)).product::<f64>() < 1.0;
                let mut row = Vec::new();
                dense_row(&axes, g, sink, &mut row);
                rows.push(row);
            }
        }
        csr(g, rows, n_u, 1, 1)
    }

    fn assert_bits_equal(got: &SparseMdp, want: &SparseMdp) {
        assert_eq!(got.n_states, want.n_states);
        assert_eq!(got.n_internal, want.n_internal);
        assert_eq!(got.row_groups, want.row_groups);
        assert_eq!(got.indptr, want.indptr);
        assert_eq!(got.indices, want.indices);
        let bits = |m: &SparseMdp| m.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(got), bits(want));
    }

    fn grid(d: usize, counts: &[usize], widths: &[f64]) -> Grid {
        let lower: Vec<f64> = (0..d).map(|j| -0.3 * j as f64).collect();
        let upper: Vec<f64> = (0..d)
            .map(|j| lower[j] + widths[j] * counts[j] as f64)
            .collect();
        Grid::new(&lower, &upper, &counts[..d]).unwrap()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]

        /// `build_mdp`'s kernel equals the dense recipe bit for bit: same entries, same
        /// order, same floating-point products and sink values.
        #[test]
        fn shift_kernel_equals_the_dense_recipe(
            d in 1usize..4,
            counts in prop::collection::vec(1usize..7, 3),
            widths in prop::collection::vec(0.1f64..1.0, 3),
            sig in prop::collection::vec(prop_oneof![Just(0.0), 0.02f64..1.5], 3),
            sh in prop::collection::vec(-1.5f64..1.5, 9),
            nc in 1usize..4,
            per_input in any::<bool>(),
            cut in prop_oneof![Just(0.0), Just(1e-12), 1e-5f64..0.2],
        ) {
            let g = grid(d, &counts, &widths);
            // n_internal divides the choices: 1, or all of them (one input, nc internal).
            let shifts = &sh[..nc * d];
            let ni = if per_input { 1 } else { nc };
            let spec = KernelSpec { grid: &g, shifts, sigma: &sig[..d], cutoff: cut, n_internal: ni };
            let (got, _) = kernel::build(spec, u64::MAX).unwrap();
            assert_bits_equal(&got, &reference_shift(&g, shifts, &sig[..d], cut, ni));
        }

        /// `build_affine_mdp`'s kernel (diagonal noise) equals the dense recipe bit for bit.
        #[test]
        fn affine_kernel_equals_the_dense_recipe(
            d in 1usize..4,
            counts in prop::collection::vec(1usize..7, 3),
            widths in prop::collection::vec(0.1f64..1.0, 3),
            a in prop::collection::vec(-1.2f64..1.2, 9),
            b in prop::collection::vec(-1.0f64..1.0, 6),
            inputs in prop::collection::vec(-1.0f64..1.0, 6),
            m in 1usize..3,
            c in prop::collection::vec(-0.5f64..0.5, 3),
            sig in prop::collection::vec(prop_oneof![Just(0.0), 0.02f64..1.5], 3),
            cut in prop_oneof![Just(0.0), Just(1e-12), 1e-5f64..0.2],
        ) {
            let g = grid(d, &counts, &widths);
            let (a, b, c, sigma) = (&a[..d * d], &b[..d * m], &c[..d], &sig[..d]);
            let spec = AffineSpec { grid: &g, a, b, inputs: &inputs, m, c, sigma, cutoff: cut };
            let (got, _) = affine::build(&spec, u64::MAX).unwrap();
            assert_bits_equal(&got, &reference_affine(&g, a, b, &inputs, m, c, sigma, cut));
        }
    }

    /// Boundary rows, truncation on every axis and rows without any kept cell, on a
    /// grid larger than the random ones.
    #[test]
    fn both_kernels_equal_the_dense_recipe_with_truncation_everywhere() {
        let g = Grid::new(&[0.0, 0.0, 0.0], &[3.0, 2.0, 2.5], &[12, 8, 10]).unwrap();
        let shifts = [0.0, 0.0, 0.0, 0.13, -0.07, 0.31, -0.4, 0.2, 2.9];
        let sigma = [0.2, 0.0, 0.15];
        let a = [0.9, 0.05, 0.0, 0.0, 0.8, 0.1, 0.02, 0.0, 0.95];
        let b = [0.1, 0.0, 0.05];
        let c = [0.01, 0.02, 0.0];
        let inputs = [0.0, 1.0, 2.0, 30.0];
        for cutoff in [0.0, 1e-12, 1e-4, 0.05] {
            let spec = KernelSpec {
                grid: &g,
                shifts: &shifts,
                sigma: &sigma,
                cutoff,
                n_internal: 3,
            };
            let (got, _) = kernel::build(spec, u64::MAX).unwrap();
            let want = reference_shift(&g, &shifts, &sigma, cutoff, 3);
            assert!(want.indices.contains(&(g.n_cells as u32)));
            assert_bits_equal(&got, &want);
            let spec = AffineSpec {
                grid: &g,
                a: &a,
                b: &b,
                inputs: &inputs,
                m: 1,
                c: &c,
                sigma: &sigma,
                cutoff,
            };
            let (got, _) = affine::build(&spec, u64::MAX).unwrap();
            assert_bits_equal(
                &got,
                &reference_affine(&g, &a, &b, &inputs, 1, &c, &sigma, cutoff),
            );
        }
    }
}
