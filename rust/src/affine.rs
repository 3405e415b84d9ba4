//! General affine kernels `x' = Ã x + B̃ u + c + R̃ς` on a grid, for monolithic
//! models (several rooms in one subsystem) where rows differ per state, so no stencil is
//! shared. Diagonal noise only (σ_j per axis; 0 = deterministic on that axis).
//!
//! Row of (cell x, input u): mean `m = Ã centre(x) + B̃ u + c`; per axis the kept 1-D cell
//! probabilities (TRUNCATION RULE, the same recipe as the shift kernel: exact erfc
//! differences, entries below `cutoff` dropped on their axis), their tensor product in
//! flat-index order, and `1 − Σ` to the sink (never renormalized), written by the row writer
//! the shift kernel uses ([`crate::rows`]). Layout as `kernel.rs`:
//! `n_u` rows per cell, one self-loop row for the sink.

#![allow(clippy::needless_range_loop)] // index loops mirror the multi-index math

use crate::error::{try_with_capacity, try_zeroed, CoreError, CoreResult};
use crate::grid::Grid;
use crate::kernel::{
    check_kernel_lower_bound, check_sigma_cutoff, kernel_bytes, split_state_chunks, KernelStats,
};
use crate::mdp::SparseMdp;
use crate::normal::interval_prob;
use crate::rows::{row_len, write_row, Run};
use crate::truncation::{axis_row_at, Axis1d};
use rayon::prelude::*;

/// The affine map, validated by [`AffineSpec::validate`].
#[derive(Debug, Clone)]
pub struct AffineSpec<'a> {
    pub grid: &'a Grid,
    /// Ã, dim × dim, row-major.
    pub a: &'a [f64],
    /// B̃, dim × m, row-major.
    pub b: &'a [f64],
    /// Inputs, n_u × m, row-major.
    pub inputs: &'a [f64],
    pub m: usize,
    /// Offset c, dim.
    pub c: &'a [f64],
    /// Noise standard deviation per axis.
    pub sigma: &'a [f64],
    pub cutoff: f64,
}

fn finite(name: &str, v: &[f64]) -> CoreResult<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(k) => Err(CoreError::invalid(name, format!("entry {k} is {}", v[k]))),
        None => Ok(()),
    }
}

impl AffineSpec<'_> {
    fn dim(&self) -> usize {
        self.grid.dim()
    }

    fn n_u(&self) -> usize {
        self.inputs.len().checked_div(self.m).unwrap_or(0)
    }

    pub fn validate(&self) -> CoreResult<()> {
        let d = self.dim();
        if self.a.len() != d * d {
            return Err(CoreError::invalid(
                "A_tilde",
                format!("need {d}×{d} entries, got {}", self.a.len()),
            ));
        }
        if self.m == 0 || self.b.len() != d * self.m {
            return Err(CoreError::invalid(
                "B_tilde",
                format!(
                    "need {d}×m entries with m >= 1, got {} (m = {})",
                    self.b.len(),
                    self.m
                ),
            ));
        }
        if self.inputs.is_empty() || self.inputs.len() % self.m != 0 {
            return Err(CoreError::invalid(
                "inputs",
                format!(
                    "need n_u × {} numbers with n_u >= 1, got {}",
                    self.m,
                    self.inputs.len()
                ),
            ));
        }
        if self.c.len() != d {
            return Err(CoreError::invalid(
                "c",
                format!("need {d} entries, got {}", self.c.len()),
            ));
        }
        if self.sigma.len() != d {
            return Err(CoreError::invalid(
                "noise_std",
                format!("need {d} standard deviations, got {}", self.sigma.len()),
            ));
        }
        finite("A_tilde", self.a)?;
        finite("B_tilde", self.b)?;
        finite("inputs", self.inputs)?;
        finite("c", self.c)?;
        check_sigma_cutoff(self.sigma, self.cutoff)?;
        if self.grid.n_cells >= u32::MAX as usize {
            return Err(CoreError::invalid(
                "grid",
                format!(
                    "{} states exceed the u32 column index range",
                    self.grid.n_cells + 1
                ),
            ));
        }
        if d > 16 {
            return Err(CoreError::invalid("grid", "at most 16 axes are supported"));
        }
        Ok(())
    }
}

/// Per-axis runs of one (cell, input): first kept cell and kept values per axis, kept
/// mass and in-box mass.
struct RowParts {
    /// First kept cell of axis j (its run is contiguous).
    starts: [usize; 16],
    /// `offs[j]..offs[j+1]` index `vals` for axis j.
    offs: [usize; 17],
    vals: Vec<f64>,
    kept: f64,
    inside: f64,
}

struct Ctx<'a> {
    spec: &'a AffineSpec<'a>,
    axes: Vec<Axis1d>,
    /// B̃u + c per input, n_u × dim.
    bu: Vec<f64>,
}

impl Ctx<'_> {
    fn row(&self, centre: &[f64], u: usize, parts: &mut RowParts, buf: &mut Vec<(usize, f64)>) {
        let d = self.axes.len();
        parts.vals.clear();
        parts.kept = 1.0;
        parts.inside = 1.0;
        parts.offs[0] = 0;
        for j in 0..d {
            let mut mean = self.bu[u * d + j];
            for (l, &x) in centre.iter().enumerate() {
                mean += self.spec.a[j * d + l] * x;
            }
            let ax = &self.axes[j];
            axis_row_at(ax, mean, self.spec.cutoff, buf);
            // capped as the shift kernel does (a sum of kept entries may exceed 1 by an
            // ulp): a row has a sink entry iff some axis keeps less than 1, in both kernels
            let kept: f64 = buf.iter().map(|e| e.1).sum::<f64>().min(1.0);
            let inside = if ax.sigma == 0.0 {
                kept
            } else {
                interval_prob((ax.lower - mean) / ax.sigma, (ax.upper - mean) / ax.sigma)
            };
            parts.kept *= kept;
            parts.inside *= inside;
            debug_assert!(buf.windows(2).all(|w| w[1].0 == w[0].0 + 1));
            parts.starts[j] = buf.first().map_or(0, |e| e.0);
            parts.vals.extend(buf.iter().map(|e| e.1));
            parts.offs[j + 1] = parts.vals.len();
        }
    }

    /// The runs of `parts` for the shared row writer.
    fn runs<'p>(parts: &'p RowParts, d: usize, out: &mut [Run<'p>; 16]) {
        for j in 0..d {
            out[j] = Run {
                start: parts.starts[j],
                vals: &parts.vals[parts.offs[j]..parts.offs[j + 1]],
            };
        }
    }
}

fn centre_of(g: &Grid, flat: usize, out: &mut [f64]) {
    let mut rem = flat;
    for j in 0..g.dim() {
        let i = rem / g.strides[j];
        rem %= g.strides[j];
        out[j] = g.axis_center(j, i);
    }
}

fn new_parts() -> RowParts {
    RowParts {
        starts: [0; 16],
        offs: [0; 17],
        vals: Vec::new(),
        kept: 1.0,
        inside: 1.0,
    }
}

/// Bytes of the per-cell counts `count` keeps (a nonzero count and a mass per cell).
const COUNT_BYTES_PER_CELL: u64 = 16;

/// Refuses from the sizes alone, before the per-cell counts are allocated: those, and the
/// kernel's lower bound (one entry per row), must fit in `memory_limit`.
fn check_sizes(spec: &AffineSpec<'_>, memory_limit: u64) -> CoreResult<()> {
    let n = spec.grid.n_cells as u64;
    CoreError::check_limit(n.saturating_mul(COUNT_BYTES_PER_CELL), memory_limit, || {
        format!("the affine kernel's per-cell counts ({n} cells)")
    })?;
    check_kernel_lower_bound(
        spec.grid.n_cells,
        spec.n_u(),
        1,
        memory_limit,
        "the affine kernel",
    )
}

/// Counts the kernel exactly (nonzeros, dropped mass) without allocating it; the count's
/// own per-cell buffer must fit in `memory_limit`.
pub fn plan(spec: &AffineSpec<'_>, memory_limit: u64) -> CoreResult<KernelStats> {
    spec.validate()?;
    let n = spec.grid.n_cells as u64;
    CoreError::check_limit(n.saturating_mul(COUNT_BYTES_PER_CELL), memory_limit, || {
        format!("the affine kernel's per-cell counts ({n} cells)")
    })?;
    let ctx = context(spec);
    Ok(count(&ctx)?.0)
}

fn context<'a>(spec: &'a AffineSpec<'a>) -> Ctx<'a> {
    let d = spec.dim();
    let n_u = spec.n_u();
    let mut bu = vec![0.0; n_u * d];
    for u in 0..n_u {
        for j in 0..d {
            let mut s = 0.0;
            for k in 0..spec.m {
                s += spec.b[j * spec.m + k] * spec.inputs[u * spec.m + k];
            }
            bu[u * d + j] = s + spec.c[j];
        }
    }
    Ctx {
        spec,
        axes: Axis1d::from_grid(spec.grid, spec.sigma),
        bu,
    }
}

fn count(ctx: &Ctx<'_>) -> CoreResult<(KernelStats, Vec<usize>)> {
    let g = ctx.spec.grid;
    let d = g.dim();
    let n_u = ctx.spec.n_u();
    let mut per_state: Vec<(usize, f64)> = try_with_capacity(g.n_cells, "the per-cell counts")?;
    (0..g.n_cells)
        .into_par_iter()
        .with_min_len(64)
        .map_init(
            || (new_parts(), Vec::new(), vec![0.0; d]),
            |(parts, buf, centre), s| {
                centre_of(g, s, centre);
                let mut nnz = 0;
                let mut drop = 0.0f64;
                for u in 0..n_u {
                    ctx.row(centre, u, parts, buf);
                    let mut runs = [Run::default(); 16];
                    Ctx::runs(parts, d, &mut runs);
                    nnz += row_len(&runs[..d], parts.kept < 1.0);
                    drop = drop.max((parts.inside - parts.kept).max(0.0));
                }
                (nnz, drop)
            },
        )
        .collect_into_vec(&mut per_state);
    let nnz_cells = per_state
        .iter()
        .try_fold(0usize, |a, p| a.checked_add(p.0))
        .ok_or_else(|| CoreError::MemoryLimit {
            estimate_bytes: u64::MAX,
            limit_bytes: 0,
            what: "the affine kernel (its nonzeros overflow the address space)".into(),
        })?;
    let dropped = per_state.iter().fold(0.0f64, |a, p| a.max(p.1));
    let n_states = g.n_cells + 1;
    let n_choices = g.n_cells * n_u + 1;
    let nnz = nnz_cells + 1;
    // the same estimate as kernel.rs (index arrays twice: usize in Rust, int64 copies)
    let bytes = kernel_bytes(nnz as u64, n_choices as u64, n_states as u64);
    Ok((
        KernelStats {
            n_states,
            n_choices,
            nnz,
            dropped_mass: dropped,
            bytes,
        },
        per_state.into_iter().map(|p| p.0).collect(),
    ))
}

/// Plans, checks the estimate against `memory_limit` (bytes), then builds the kernel in
/// parallel over cells.
pub fn build(spec: &AffineSpec<'_>, memory_limit: u64) -> CoreResult<(SparseMdp, KernelStats)> {
    spec.validate()?;
    check_sizes(spec, memory_limit)?;
    let ctx = context(spec);
    let (st, per_state) = count(&ctx)?;
    CoreError::check_limit(st.bytes, memory_limit, || {
        format!(
            "the affine kernel ({} nonzeros, {} choices)",
            st.nnz, st.n_choices
        )
    })?;
    let g = spec.grid;
    let d = g.dim();
    let n_u = spec.n_u();
    let sink = g.n_cells as u32;
    let what = "the affine kernel";
    let mut state_ptr = try_zeroed(g.n_cells + 1, what)?;
    for s in 0..g.n_cells {
        state_ptr[s + 1] = state_ptr[s] + per_state[s];
    }
    let mut indices = try_zeroed(st.nnz, what)?;
    let mut data = try_zeroed(st.nnz, what)?;
    let mut indptr = try_zeroed(st.n_choices + 1, what)?;
    // Disjoint mutable slices per chunk of states.
    let (chunks, (ir, dr, pr)) = split_state_chunks(
        &state_ptr,
        n_u,
        256,
        &mut indices,
        &mut data,
        &mut indptr[1..],
    );
    ir[0] = sink;
    dr[0] = 1.0;
    pr[0] = state_ptr[g.n_cells] + 1;
    let strides = &g.strides;
    chunks.into_par_iter().for_each(|(s0, s1, idx, val, ptr)| {
        let mut parts = new_parts();
        let mut buf = Vec::new();
        let mut centre = vec![0.0; d];
        let mut pos = 0usize;
        let base = state_ptr[s0];
        for s in s0..s1 {
            centre_of(g, s, &mut centre);
            for u in 0..n_u {
                ctx.row(&centre, u, &mut parts, &mut buf);
                let mut runs = [Run::default(); 16];
                Ctx::runs(&parts, d, &mut runs);
                pos += write_row(
                    &runs[..d],
                    strides,
                    (parts.kept < 1.0).then_some(sink),
                    &mut idx[pos..],
                    &mut val[pos..],
                );
                ptr[(s - s0) * n_u + u] = base + pos;
            }
        }
        debug_assert_eq!(pos, idx.len());
    });
    let mut row_groups: Vec<usize> = try_with_capacity(g.n_cells + 2, what)?;
    row_groups.extend((0..=g.n_cells).map(|s| s * n_u));
    row_groups.push(g.n_cells * n_u + 1);
    Ok((
        SparseMdp {
            n_states: st.n_states,
            row_groups,
            indptr,
            indices,
            data,
            n_internal: 1,
        },
        st,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::{self, KernelSpec};

    #[test]
    fn huge_grids_are_refused_before_the_count() {
        // 4e9 cells: counting alone would take 64 GB and minutes; the sizes refuse it.
        let g = Grid::new(&[0.0], &[1.0], &[4_000_000_000]).unwrap();
        let spec = AffineSpec {
            grid: &g,
            a: &[1.0],
            b: &[1.0],
            inputs: &[-1e-9, 0.0, 1e-9],
            m: 1,
            c: &[0.0],
            sigma: &[0.0],
            cutoff: 0.0,
        };
        let t = std::time::Instant::now();
        for limit in [64 << 30, 1_000_000_000] {
            let e = build(&spec, limit).unwrap_err();
            assert!(
                matches!(e, CoreError::MemoryLimit { limit_bytes, .. } if limit_bytes == limit),
                "{e:?}"
            );
        }
        assert!(matches!(
            plan(&spec, 1_000_000_000),
            Err(CoreError::MemoryLimit { .. })
        ));
        assert!(t.elapsed().as_millis() < 500, "{:?}", t.elapsed());
    }

    /// With Ã = I, B̃ = I, c = 0 the affine kernel is the shift kernel: identical arrays.
    #[test]
    fn identity_dynamics_equal_the_shift_kernel() {
        let g = Grid::new(&[0.0, -1.0], &[1.0, 2.0], &[5, 7]).unwrap();
        let inputs = [0.0, 0.0, 0.2, -0.43, -0.31, 0.9];
        let sigma = [0.15, 0.0];
        let eye = [1.0, 0.0, 0.0, 1.0];
        let spec = AffineSpec {
            grid: &g,
            a: &eye,
            b: &eye,
            inputs: &inputs,
            m: 2,
            c: &[0.0, 0.0],
            sigma: &sigma,
            cutoff: 1e-9,
        };
        let (m1, s1) = build(&spec, u64::MAX).unwrap();
        let ks = KernelSpec {
            grid: &g,
            shifts: &inputs,
            sigma: &sigma,
            cutoff: 1e-9,
            n_internal: 1,
        };
        let (m2, s2) = kernel::build(ks, u64::MAX).unwrap();
        assert_eq!(s1, s2);
        assert_eq!(m1, m2);
    }

    #[test]
    fn rows_sum_to_one_and_bad_input_is_refused() {
        let g = Grid::new(&[0.0, 0.0, 0.0], &[1.0, 1.0, 1.0], &[4, 3, 5]).unwrap();
        let a = [0.9, 0.05, 0.0, 0.0, 0.8, 0.1, 0.02, 0.0, 0.95];
        let b = [0.1, 0.0, 0.05];
        let spec = AffineSpec {
            grid: &g,
            a: &a,
            b: &b,
            inputs: &[0.0, 1.0, 2.0],
            m: 1,
            c: &[0.01, 0.02, 0.0],
            sigma: &[0.05, 0.1, 0.0],
            cutoff: 1e-12,
        };
        let (m, st) = build(&spec, u64::MAX).unwrap();
        assert_eq!(st.n_choices, 4 * 3 * 5 * 3 + 1);
        for r in 0..m.n_choices() {
            let s: f64 = m.data[m.indptr[r]..m.indptr[r + 1]].iter().sum();
            assert!((s - 1.0).abs() < 1e-12, "row {r}: {s}");
        }
        assert!(matches!(
            build(&spec, 10),
            Err(CoreError::MemoryLimit { limit_bytes: 10, estimate_bytes, .. }) if estimate_bytes > 10
        ));
        assert_eq!(plan(&spec, u64::MAX).unwrap(), st);
        let bad = AffineSpec {
            sigma: &[0.05, -1.0, 0.0],
            ..spec.clone()
        };
        assert!(
            matches!(bad.validate(), Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "noise_std")
        );
        let bad = AffineSpec { a: &a[..4], ..spec };
        assert!(
            matches!(bad.validate(), Err(CoreError::InvalidArgument { ref arg, .. }) if arg == "A_tilde")
        );
    }
}
