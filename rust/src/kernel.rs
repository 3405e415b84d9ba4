//! Transition kernels of the finite abstraction `x̂' = Π(x̂ + ν̂ + D̃ŵ + R̃ς)` (eq.
//! `Eq:1`) with a diagonal covariance: the cell probability factors over the axes.
//!
//! Truncation rule (one function for every engine, `truncation::axis_row_at`): on each
//! axis the 1-D cell probabilities `p_j(i)` below `cutoff` (or exactly 0) are dropped; the
//! row's entries are the products of the kept per-axis values; `1 − Σ kept` goes to the
//! sink, never renormalized, so every safety probability computed on the kernel stays a
//! lower bound.

use crate::error::{try_push, try_with_capacity, try_zeroed, CoreError, CoreResult};
use crate::grid::Grid;
use crate::mdp::SparseMdp;
use crate::normal::interval_prob;
use crate::rows::{write_row, Run};
use crate::truncation::{axis_row_at, Axis1d};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Bytes per stored nonzero: a `u32` column index and an `f64` probability.
pub const BYTES_PER_NNZ: u64 = 12;

/// Bytes of a stored kernel with `nnz` nonzeros, `n_choices` rows and `n_states` states:
/// the nonzeros plus indptr and row groups held twice for a moment (usize, then the int64
/// copy handed to NumPy). Saturating, so absurd sizes compare as huge, never wrap.
pub fn kernel_bytes(nnz: u64, n_choices: u64, n_states: u64) -> u64 {
    nnz.saturating_mul(BYTES_PER_NNZ).saturating_add(
        n_choices
            .saturating_add(n_states)
            .saturating_add(2)
            .saturating_mul(16),
    )
}

/// `(n_states, n_choices)` of a grid kernel with `per_cell` rows per cell and
/// `sink_rows` rows for the sink, in u64 without overflow (saturating).
pub fn kernel_shape(n_cells: usize, per_cell: usize, sink_rows: usize) -> (u64, u64) {
    let n_choices = (n_cells as u64)
        .saturating_mul(per_cell as u64)
        .saturating_add(sink_rows as u64);
    ((n_cells as u64).saturating_add(1), n_choices)
}

/// Refuses a kernel from its sizes alone, before anything proportional to the grid is
/// allocated: every row stores at least one entry (its cells or the sink), so
/// `nnz >= n_choices` gives a lower bound of the exact estimate.
pub fn check_kernel_lower_bound(
    n_cells: usize,
    per_cell: usize,
    sink_rows: usize,
    memory_limit: u64,
    what: &str,
) -> CoreResult<()> {
    let (n_states, n_choices) = kernel_shape(n_cells, per_cell, sink_rows);
    CoreError::check_limit(
        kernel_bytes(n_choices, n_choices, n_states),
        memory_limit,
        || format!("{what} (at least {n_choices} nonzeros, {n_choices} choices)"),
    )
}

/// The kept 1-D cell probabilities on one axis for one (cell, choice).
#[derive(Debug, Clone, Copy, Default)]
struct AxisRun {
    /// First kept cell on the axis.
    start: u32,
    /// Offset of the probabilities in the axis's value buffer.
    offset: u32,
    len: u32,
    /// Σ of the kept probabilities.
    kept: f64,
    /// Probability of landing inside the box on this axis.
    inside: f64,
}

/// Per-axis tables of [`AxisRun`]s, indexed `[choice * counts_j + cell_j]`.
struct AxisTable {
    runs: Vec<AxisRun>,
    values: Vec<f64>,
}

/// Everything needed to build the kernel, validated.
#[derive(Debug, Clone)]
pub struct KernelSpec<'a> {
    pub grid: &'a Grid,
    /// Shift per choice of a state, `shifts[c * dim + j]`, choice `c = iu * n_internal + iw`
    /// (the total shift `ν̂ + D̃ŵ`).
    pub shifts: &'a [f64],
    /// Noise standard deviation per axis (`0` = deterministic on that axis).
    pub sigma: &'a [f64],
    pub cutoff: f64,
    /// Internal-input choices per input; the sink gets this many self-loops.
    pub n_internal: usize,
}

/// Counts and masses known before allocating the kernel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelStats {
    pub n_states: usize,
    pub n_choices: usize,
    pub nnz: usize,
    /// Largest mass a row sends to the sink by truncation alone.
    pub dropped_mass: f64,
    /// Bytes the stored kernel needs.
    pub bytes: u64,
}

impl KernelSpec<'_> {
    fn dim(&self) -> usize {
        self.grid.dim()
    }

    fn choices_per_state(&self) -> usize {
        self.shifts.len() / self.dim()
    }

    pub fn validate(&self) -> CoreResult<()> {
        let d = self.dim();
        if self.shifts.is_empty() || self.shifts.len() % d != 0 {
            return Err(CoreError::invalid(
                "inputs",
                format!(
                    "need at least one input with {d} coordinates (got {} numbers)",
                    self.shifts.len()
                ),
            ));
        }
        if let Some(k) = self.shifts.iter().position(|v| !v.is_finite()) {
            return Err(CoreError::invalid(
                "inputs",
                format!(
                    "input shift {} coordinate {} is {}",
                    k / d,
                    k % d,
                    self.shifts[k]
                ),
            ));
        }
        if self.sigma.len() != d {
            return Err(CoreError::invalid(
                "noise_std",
                format!(
                    "need {d} standard deviations (one per axis), got {}",
                    self.sigma.len()
                ),
            ));
        }
        check_sigma_cutoff(self.sigma, self.cutoff)?;
        if self.n_internal == 0 || self.choices_per_state() % self.n_internal != 0 {
            return Err(CoreError::invalid(
                "w_points",
                format!(
                    "{} choices per state are not a multiple of n_internal = {}",
                    self.choices_per_state(),
                    self.n_internal
                ),
            ));
        }
        let n_states = self.grid.n_cells.saturating_add(1);
        if n_states > u32::MAX as usize {
            return Err(CoreError::invalid(
                "grid",
                format!("{n_states} states exceed the u32 column index range"),
            ));
        }
        Ok(())
    }

    /// The runs and values of axis `j`; `budget` holds the bytes the tables may still
    /// take (shared by the axes), so a wide noise stencil is refused while it grows.
    fn axis_table(&self, j: usize, budget: &AtomicU64, limit: u64) -> CoreResult<AxisTable> {
        let g = self.grid;
        let (n, nc, d) = (g.counts[j], self.choices_per_state(), self.dim());
        let sigma = self.sigma[j];
        let mut runs = try_with_capacity(n * nc, "the per-axis kernel tables")?;
        let mut values: Vec<f64> = Vec::new();
        let what = "the per-axis kernel tables";
        let ax = &Axis1d::from_grid(g, self.sigma)[j];
        let mut row = Vec::new();
        for c in 0..nc {
            for i in 0..n {
                let mean = g.axis_center(j, i) + self.shifts[c * d + j];
                let offset = values.len() as u32;
                axis_row_at(ax, mean, self.cutoff, &mut row);
                for &(_, v) in &row {
                    try_push(&mut values, v, what)?;
                }
                let start = row.first().map_or(0, |e| e.0 as u32);
                let len = row.len() as u32;
                let run = if sigma == 0.0 {
                    // Π of the mean: one cell with probability 1, or none (the sink's).
                    let hit = len as f64;
                    AxisRun {
                        start,
                        offset,
                        len,
                        kept: hit,
                        inside: hit,
                    }
                } else {
                    // Clamped: a sum of cell probabilities can exceed 1 by an ulp, and
                    // with every factor in [0, 1] "the row's product of kept masses is
                    // < 1" is exactly "some axis' kept mass is < 1", which `plan` counts
                    // per axis.
                    let kept = values[offset as usize..].iter().sum::<f64>().min(1.0);
                    let inside =
                        interval_prob((g.lower[j] - mean) / sigma, (g.upper[j] - mean) / sigma);
                    AxisRun {
                        start,
                        offset,
                        len,
                        kept,
                        inside,
                    }
                };
                let used = 8 * run.len as u64;
                if budget
                    .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| {
                        b.checked_sub(used)
                    })
                    .is_err()
                {
                    return Err(CoreError::MemoryLimit {
                        estimate_bytes: limit
                            .saturating_add(used)
                            .saturating_sub(budget.load(Ordering::Relaxed)),
                        limit_bytes: limit,
                        what: format!(
                            "the per-axis kernel tables (on axis {j} the noise spreads over \
                             {} cells per row)",
                            run.len
                        ),
                    });
                }
                runs.push(run);
            }
        }
        Ok(AxisTable { runs, values })
    }
}

/// Calls `f(choice, runs)` for every choice of cell `flat`, `runs[j]` the axis run.
#[inline]
fn for_each_choice(
    grid: &Grid,
    tables: &[AxisTable],
    nc: usize,
    flat: usize,
    mut f: impl FnMut(usize, &[AxisRun]),
) {
    let d = grid.dim();
    let mut cell = [0usize; 16];
    let mut rem = flat;
    for (cj, &st) in cell.iter_mut().zip(&grid.strides) {
        *cj = rem / st;
        rem %= st;
    }
    let mut runs = [AxisRun::default(); 16];
    for c in 0..nc {
        for j in 0..d {
            runs[j] = tables[j].runs[c * grid.counts[j] + cell[j]];
        }
        f(c, &runs[..d]);
    }
}

#[inline]
fn row_info(runs: &[AxisRun]) -> (usize, bool, f64) {
    let len: usize = runs.iter().map(|r| r.len as usize).product();
    let kept: f64 = runs.iter().map(|r| r.kept).product();
    let inside: f64 = runs.iter().map(|r| r.inside).product();
    (len, kept < 1.0, (inside - kept).max(0.0))
}

/// The kernel's tables plus counts; building this allocates only O(Σ_j counts_j × choices).
pub struct Plan<'a> {
    spec: KernelSpec<'a>,
    tables: Vec<AxisTable>,
    pub stats: KernelStats,
}

/// The (inside, kept) pairs of one axis and choice that can attain the largest dropped
/// mass: those not dominated by a pair with inside' >= inside and kept' <= kept.
fn pareto_front(runs: &[AxisRun]) -> Vec<(f64, f64)> {
    let mut pairs: Vec<(f64, f64)> = runs.iter().map(|r| (r.inside, r.kept)).collect();
    // inside descending, then kept ascending: a pair survives iff its kept is below
    // every kept seen so far.
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.total_cmp(&b.1)));
    let mut front = Vec::new();
    let mut min_kept = f64::INFINITY;
    for (inside, kept) in pairs {
        if kept < min_kept {
            front.push((inside, kept));
            min_kept = kept;
        }
    }
    front
}

/// Exact nonzero count and largest dropped mass of choice `c` over all cells, computed
/// per axis instead of per row; equal to summing / maximizing [`row_info`] over the rows.
///
/// - nonzeros: a row has Π_j len_j grid entries, so the cells contribute
///   Π_j (Σ_i len_j(i)); a row has a sink entry iff Π_j kept_j < 1, i.e. (kept masses
///   clamped to [0, 1]) iff some kept_j < 1, so the rows without one number
///   Π_j #{i : kept_j(i) = 1}.
/// - dropped mass: a row's value `max(fl(Π inside_j) − fl(Π kept_j), 0)` (the products in
///   axis order, as in `row_info`) is, in floating point, nondecreasing in every inside_j
///   and nonincreasing in every kept_j (rounding is monotone and all factors are >= 0).
///   A row whose axis-j pair is dominated therefore never exceeds the row with the
///   dominating pair, and the maximum over all rows equals the maximum over the product
///   of the per-axis Pareto fronts — bit for bit.
fn choice_counts(tables: &[AxisTable], counts: &[usize], c: usize) -> (u128, f64) {
    let d = counts.len();
    let axis_runs = |j: usize| &tables[j].runs[c * counts[j]..(c + 1) * counts[j]];
    let mut entries: u128 = 1;
    let mut no_sink: u128 = 1;
    let mut cells: u128 = 1;
    let mut fronts = Vec::with_capacity(d);
    for (j, &n_j) in counts.iter().enumerate() {
        let runs = axis_runs(j);
        entries *= runs.iter().map(|r| r.len as u128).sum::<u128>();
        no_sink *= runs.iter().filter(|r| r.kept >= 1.0).count() as u128;
        cells *= n_j as u128;
        fronts.push(pareto_front(runs));
    }
    let mut dropped = 0.0f64;
    let mut k = [0usize; 16];
    'odometer: loop {
        let inside: f64 = (0..d).map(|j| fronts[j][k[j]].0).product();
        let kept: f64 = (0..d).map(|j| fronts[j][k[j]].1).product();
        dropped = dropped.max((inside - kept).max(0.0));
        let mut j = d;
        loop {
            if j == 0 {
                break 'odometer;
            }
            j -= 1;
            k[j] += 1;
            if k[j] < fronts[j].len() {
                break;
            }
            k[j] = 0;
        }
    }
    (entries + (cells - no_sink), dropped)
}

/// Plans the kernel: validates, builds the per-axis tables, counts the nonzeros and the
/// dropped mass exactly (per axis and choice, see [`choice_counts`]; no pass over rows).
///
/// The tables (O(Σ_j counts_j × choices)) must fit in `memory_limit` bytes: their run
/// records are estimated from the sizes before anything is allocated, their values are
/// counted against the rest of the limit while they grow.
pub fn plan<'a>(spec: KernelSpec<'a>, memory_limit: u64) -> CoreResult<Plan<'a>> {
    spec.validate()?;
    if spec.dim() > 16 {
        return Err(CoreError::invalid("grid", "at most 16 axes are supported"));
    }
    let nc = spec.choices_per_state() as u64;
    let run_bytes = spec
        .grid
        .counts
        .iter()
        .fold(0u64, |a, &n| {
            a.saturating_add((n as u64).saturating_mul(nc))
        })
        .saturating_mul(std::mem::size_of::<AxisRun>() as u64);
    CoreError::check_limit(run_bytes, memory_limit, || {
        format!(
            "the per-axis kernel tables ({} choices on axes of {:?} cells)",
            nc, spec.grid.counts
        )
    })?;
    let budget = AtomicU64::new(memory_limit - run_bytes);
    let tables: Vec<AxisTable> = (0..spec.dim())
        .into_par_iter()
        .map(|j| spec.axis_table(j, &budget, memory_limit))
        .collect::<CoreResult<_>>()?;
    let g = spec.grid;
    let nc = spec.choices_per_state();
    let (nnz_cells, dropped) = (0..nc)
        .into_par_iter()
        .map(|c| choice_counts(&tables, &g.counts, c))
        .reduce(|| (0, 0.0), |a, b| (a.0 + b.0, a.1.max(b.1)));
    let nnz_cells = usize::try_from(nnz_cells)
        .ok()
        .and_then(|n| n.checked_add(spec.n_internal).map(|_| n))
        .ok_or_else(|| CoreError::MemoryLimit {
            estimate_bytes: u64::MAX,
            limit_bytes: 0,
            what: format!("the kernel ({nnz_cells} nonzeros)"),
        })?;
    let n_states = g.n_cells + 1;
    let n_choices = g.n_cells * nc + spec.n_internal;
    let nnz = nnz_cells + spec.n_internal;
    let bytes = kernel_bytes(nnz as u64, n_choices as u64, n_states as u64);
    Ok(Plan {
        spec,
        tables,
        stats: KernelStats {
            n_states,
            n_choices,
            nnz,
            dropped_mass: dropped,
            bytes,
        },
    })
}

/// Fills the rows of one state through the shared row writer ([`crate::rows`]).
#[inline]
fn write_state(
    plan: &Plan<'_>,
    flat: usize,
    indptr: &mut [usize],
    base: usize,
    idx: &mut [u32],
    val: &mut [f64],
) {
    let g = plan.spec.grid;
    let sink = g.n_cells as u32;
    let mut pos = 0usize;
    let mut rows = [Run::default(); 16];
    for_each_choice(
        g,
        &plan.tables,
        plan.spec.choices_per_state(),
        flat,
        |c, runs| {
            let (_, has_sink, _) = row_info(runs);
            for (j, (out, r)) in rows.iter_mut().zip(runs).enumerate() {
                *out = Run {
                    start: r.start as usize,
                    vals: &plan.tables[j].values[r.offset as usize..][..r.len as usize],
                };
            }
            pos += write_row(
                &rows[..runs.len()],
                &g.strides,
                has_sink.then_some(sink),
                &mut idx[pos..],
                &mut val[pos..],
            );
            indptr[c] = base + pos;
        },
    );
    debug_assert_eq!(pos, idx.len());
}

/// Per-axis noise standard deviations finite and non-negative, `cutoff` in [0, 1)
/// (shared by the shift and the affine kernel).
pub(crate) fn check_sigma_cutoff(sigma: &[f64], cutoff: f64) -> CoreResult<()> {
    if let Some(j) = sigma.iter().position(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(CoreError::invalid(
            "noise_std",
            format!(
                "axis {j}: {} is not a finite non-negative standard deviation",
                sigma[j]
            ),
        ));
    }
    if !(0.0..1.0).contains(&cutoff) {
        return Err(CoreError::invalid(
            "cutoff",
            format!("{cutoff} is outside [0, 1)"),
        ));
    }
    Ok(())
}

/// One chunk of states `s0..s1` with its disjoint CSR output slices (indices, data,
/// row ends `indptr[1..]`).
pub(crate) type StateChunk<'a> = (usize, usize, &'a mut [u32], &'a mut [f64], &'a mut [usize]);

/// What is left after the cells' chunks: the sink's indices, data and row ends.
pub(crate) type SinkTail<'a> = (&'a mut [u32], &'a mut [f64], &'a mut [usize]);

/// Splits the CSR buffers into disjoint per-chunk slices of `chunk` cells each, so the
/// chunks can be filled in parallel; `state_ptr` (length n_cells + 1) is the prefix sum of
/// the cells' nonzeros and every cell has `rows_per_state` rows.
pub(crate) fn split_state_chunks<'a>(
    state_ptr: &[usize],
    rows_per_state: usize,
    chunk: usize,
    indices: &'a mut [u32],
    data: &'a mut [f64],
    row_ends: &'a mut [usize],
) -> (Vec<StateChunk<'a>>, SinkTail<'a>) {
    let n_cells = state_ptr.len() - 1;
    let mut chunks = Vec::with_capacity(n_cells / chunk + 1);
    let (mut ir, mut dr, mut pr) = (indices, data, row_ends);
    let mut s0 = 0;
    while s0 < n_cells {
        let s1 = (s0 + chunk).min(n_cells);
        let len = state_ptr[s1] - state_ptr[s0];
        let (a, b) = std::mem::take(&mut ir).split_at_mut(len);
        let (c, e) = std::mem::take(&mut dr).split_at_mut(len);
        let (p, q) = std::mem::take(&mut pr).split_at_mut((s1 - s0) * rows_per_state);
        chunks.push((s0, s1, a, c, p));
        ir = b;
        dr = e;
        pr = q;
        s0 = s1;
    }
    (chunks, (ir, dr, pr))
}

/// Allocates and fills the kernel (CSR with row groups), in parallel over states.
pub fn materialize(plan: &Plan<'_>) -> CoreResult<SparseMdp> {
    let g = plan.spec.grid;
    let nc = plan.spec.choices_per_state();
    let st = plan.stats;
    let what = "the kernel";
    // Row lengths first: the prefix sum gives every state its disjoint output slice.
    let mut state_nnz = try_zeroed(g.n_cells + 1, what)?;
    state_nnz[1..]
        .par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .for_each(|(s, out)| {
            let mut n = 0;
            for_each_choice(g, &plan.tables, nc, s, |_, runs| {
                let (len, sink, _) = row_info(runs);
                n += len + sink as usize;
            });
            *out = n;
        });
    for s in 0..g.n_cells {
        state_nnz[s + 1] += state_nnz[s];
    }
    let state_ptr = state_nnz;
    let mut indices = try_zeroed(st.nnz, what)?;
    let mut data = try_zeroed(st.nnz, what)?;
    let mut indptr = try_zeroed(st.n_choices + 1, what)?;

    let (chunks, (ir, dr, pr)) = split_state_chunks(
        &state_ptr,
        nc,
        512,
        &mut indices,
        &mut data,
        &mut indptr[1..],
    );
    // The sink: n_internal self-loops, one input group.
    let base = state_ptr[g.n_cells];
    for k in 0..plan.spec.n_internal {
        ir[k] = g.n_cells as u32;
        dr[k] = 1.0;
        pr[k] = base + k + 1;
    }
    chunks.into_par_iter().for_each(|(s0, s1, idx, val, ptr)| {
        let mut off = 0;
        for s in s0..s1 {
            let n = state_ptr[s + 1] - state_ptr[s];
            write_state(
                plan,
                s,
                &mut ptr[(s - s0) * nc..(s - s0 + 1) * nc],
                state_ptr[s],
                &mut idx[off..off + n],
                &mut val[off..off + n],
            );
            off += n;
        }
    });
    let mut row_groups: Vec<usize> = try_with_capacity(g.n_cells + 2, what)?;
    row_groups.extend((0..=g.n_cells).map(|s| s * nc));
    row_groups.push(g.n_cells * nc + plan.spec.n_internal);
    Ok(SparseMdp {
        n_states: st.n_states,
        row_groups,
        indptr,
        indices,
        data,
        n_internal: plan.spec.n_internal,
    })
}

/// Plans, checks the memory estimate against `memory_limit` (bytes), then builds.
///
/// The sizes alone refuse a kernel that cannot fit (see [`check_kernel_lower_bound`])
/// before the plan allocates its tables.
pub fn build(spec: KernelSpec<'_>, memory_limit: u64) -> CoreResult<(SparseMdp, KernelStats)> {
    spec.validate()?;
    check_kernel_lower_bound(
        spec.grid.n_cells,
        spec.choices_per_state(),
        spec.n_internal,
        memory_limit,
        "the kernel",
    )?;
    let p = plan(spec, memory_limit)?;
    CoreError::check_limit(p.stats.bytes, memory_limit, || {
        format!(
            "the kernel ({} nonzeros, {} choices)",
            p.stats.nnz, p.stats.n_choices
        )
    })?;
    Ok((materialize(&p)?, p.stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The row-by-row count the per-axis one replaces.
    fn rowwise(p: &Plan<'_>) -> (usize, f64) {
        let g = p.spec.grid;
        let nc = p.spec.choices_per_state();
        let (mut nnz, mut dropped) = (p.spec.n_internal, 0.0f64);
        for s in 0..g.n_cells {
            for_each_choice(g, &p.tables, nc, s, |_, runs| {
                let (len, sink, drop) = row_info(runs);
                nnz += len + sink as usize;
                dropped = dropped.max(drop);
            });
        }
        (nnz, dropped)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]
        #[test]
        fn per_axis_counts_equal_the_row_by_row_counts(
            d in 1usize..4,
            counts in prop::collection::vec(1usize..9, 3),
            sig in prop::collection::vec(prop_oneof![Just(0.0), 0.01f64..2.0], 3),
            sh in prop::collection::vec(-2.0f64..2.0, 12),
            nc in 1usize..4,
            cut in prop_oneof![Just(0.0), Just(1e-12), 1e-6f64..0.2],
        ) {
            let lower: Vec<f64> = (0..d).map(|j| -0.5 * j as f64).collect();
            let upper: Vec<f64> = (0..d).map(|j| lower[j] + 0.7 * counts[j] as f64).collect();
            let g = Grid::new(&lower, &upper, &counts[..d]).unwrap();
            let shifts = &sh[..nc * d];
            let spec = KernelSpec {
                grid: &g,
                shifts,
                sigma: &sig[..d],
                cutoff: cut,
                n_internal: 1,
            };
            let p = plan(spec, u64::MAX).unwrap();
            let (nnz, dropped) = rowwise(&p);
            prop_assert_eq!(p.stats.nnz, nnz);
            prop_assert_eq!(p.stats.dropped_mass.to_bits(), dropped.to_bits());
            let m = materialize(&p).unwrap();
            prop_assert_eq!(m.nnz(), nnz);
        }
    }

    fn spec_1d<'a>(g: &'a Grid, shifts: &'a [f64], sigma: &'a [f64]) -> KernelSpec<'a> {
        KernelSpec {
            grid: g,
            shifts,
            sigma,
            cutoff: 0.0,
            n_internal: 1,
        }
    }

    #[test]
    fn huge_grids_are_refused_from_their_sizes() {
        // 4e9 cells x 3 inputs: the lower bound alone is ~336 GB; nothing grid-sized may
        // be allocated before the refusal (the test would abort or take seconds).
        let g = Grid::new(&[0.0], &[1.0], &[4_000_000_000]).unwrap();
        let sh = [-1e-9, 0.0, 1e-9];
        let t = std::time::Instant::now();
        let e = build(spec_1d(&g, &sh, &[0.0]), 64 << 30).unwrap_err();
        let CoreError::MemoryLimit { estimate_bytes, .. } = e else {
            panic!("{e:?}")
        };
        assert!(estimate_bytes >= 12_000_000_000 * 28);
        // An explicit limit is honoured: 4e8 cells need >= 4e8 * 3 * 28 bytes.
        let g = Grid::new(&[0.0], &[1.0], &[400_000_000]).unwrap();
        assert!(matches!(
            build(spec_1d(&g, &sh, &[0.0]), 1_000_000_000),
            Err(CoreError::MemoryLimit {
                limit_bytes: 1_000_000_000,
                ..
            })
        ));
        // The plan alone (materialize=False) needs its tables: 24 bytes per run.
        assert!(matches!(
            plan(spec_1d(&g, &sh, &[0.0]), 1_000_000_000),
            Err(CoreError::MemoryLimit { .. })
        ));
        let g = Grid::new(&[0.0, 0.0], &[1.0, 1.0], &[40_000, 40_000]).unwrap();
        assert!(matches!(
            build(spec_1d(&g, &[0.0, 0.0], &[0.0, 0.0]), 8 << 30),
            Err(CoreError::MemoryLimit { .. })
        ));
        assert!(t.elapsed().as_millis() < 500, "{:?}", t.elapsed());
    }

    #[test]
    fn a_wide_stencil_is_refused_while_the_tables_grow() {
        // sigma = 100 box widths with cutoff 0: every row keeps all 20000 cells, so the
        // value tables alone need 20000^2 * 8 = 3.2 GB.
        let g = Grid::new(&[0.0], &[1.0], &[20_000]).unwrap();
        let sh = [0.0];
        let e = plan(spec_1d(&g, &sh, &[100.0]), 64 << 20).err().unwrap();
        assert!(
            matches!(e, CoreError::MemoryLimit { limit_bytes, estimate_bytes, .. }
                if limit_bytes == 64 << 20 && estimate_bytes > limit_bytes),
            "{e:?}"
        );
        // The same kernel on a small grid passes and its exact estimate covers the tables'
        // run records.
        let g = Grid::new(&[0.0], &[1.0], &[50]).unwrap();
        let p = plan(spec_1d(&g, &sh, &[100.0]), 1 << 20).unwrap();
        assert_eq!(p.stats.nnz, 50 * 50 + 50 + 1);
    }

    #[test]
    fn per_axis_counts_on_a_grid_with_truncation_everywhere() {
        // Interior rows drop mass on every axis, boundary rows lose mass off the grid.
        let g = Grid::new(&[0.0, 0.0, 0.0], &[3.0, 2.0, 2.5], &[30, 20, 25]).unwrap();
        let shifts = [0.0, 0.0, 0.0, 0.13, -0.07, 0.31, -0.4, 0.2, 0.0];
        for cutoff in [0.0, 1e-12, 1e-4] {
            let spec = KernelSpec {
                grid: &g,
                shifts: &shifts,
                sigma: &[0.2, 0.0, 0.15],
                cutoff,
                n_internal: 3,
            };
            let p = plan(spec, u64::MAX).unwrap();
            let (nnz, dropped) = rowwise(&p);
            assert_eq!(p.stats.nnz, nnz);
            assert_eq!(p.stats.dropped_mass.to_bits(), dropped.to_bits());
            assert!(cutoff == 0.0 || dropped > 0.0);
        }
    }
}
