//! Kernels and structured value iteration of `x̂' = Π(x̂ + ν̂ + D̃ŵ + R̃ς)` (eq. `Eq:1`)
//! with a correlated covariance `Σ = R̃R̃ᵀ` (docs/method.md, "Correlated noise").
//!
//! The kernel is still shift-invariant: with `δ_j = s_j/η_j + ½` (the mean of row cell
//! `i` sits at `lower + (i + δ)η`), `q = ⌊δ⌋`, `f = δ − q`, the probability of landing in
//! cell `i + q + t` is `P((t − f)η ≤ R̃ς < (t + 1 − f)η)` for every row: one non-separable
//! d-dimensional STENCIL per distinct fractional offset `f`, computed once.
//!
//! The axes split into independent blocks (connected components of the nonzero
//! correlations): a block of one axis is the exact 1-D interval probability, of two the
//! bivariate rectangle [`crate::mvn::rect2`], of three the trivariate one
//! [`crate::mvn::rect3`]; a stencil entry is the product over blocks. Every correlated
//! value is a lower bound (its stated error subtracted, clipped at 0), so each row's
//! entries sum to at most 1 and `1 − Σ` goes to the sink, never renormalized.
//!
//! TRUNCATION RULE: the stencil's support is the box of cells whose 1-D marginal passes
//! the per-axis cutoff (the scan of `kernel.rs`), clipped to what a row can reach on the
//! grid; inside it, entries below `cutoff` are dropped. A row is the stencil's entries
//! that fall on the grid. The reported dropped mass is `max over stencils (1 − Σ kept)`,
//! an upper bound of every row's mass inside the box that is not kept (truncation plus
//! the subtracted error).
//!
//! A deterministic axis (σ_j = 0) has a one-cell stencil at `i + q`: cells are half-open,
//! so a point exactly on the box's upper face goes to the sink (sound: it only lowers
//! safety values). A shift on the half-cell lattice puts the point exactly on a face, where
//! Π depends on rounding: refused (`FACE_TOL`), as the pipeline refuses it.

#![allow(clippy::needless_range_loop)] // index loops mirror the multi-index math

use crate::error::{try_with_capacity, try_zeroed, CoreError, CoreResult};
use crate::grid::Grid;
use crate::kernel::{kernel_bytes, split_state_chunks, KernelStats};
use crate::mdp::SparseMdp;
use crate::mvn::{condition3, rect2, rect3, EPS3};
use crate::normal::interval_prob;
use crate::recursion::{Problem, Recursion};
use crate::vi::{PolicyInt, TIE_TOL};
use rayon::prelude::*;
use std::collections::HashMap;

/// Correlations below this (relative to σ_i σ_j) count as zero, as in `build_mdp`.
pub const CORRELATION_TOL: f64 = 1e-12;

/// A deterministic axis's shift this close (in cells) to the half-cell lattice counts as
/// landing on a face (the run pipeline refuses the same case before it builds a kernel).
const FACE_TOL: f64 = 1e-9;
/// Largest block of mutually correlated axes whose rectangle probabilities are computed.
pub const MAX_BLOCK: usize = 3;

/// A correlated shift kernel, validated by [`CorrPlan::new`].
#[derive(Debug, Clone)]
pub struct CorrSpec<'a> {
    pub grid: &'a Grid,
    /// `shifts[c * dim + j]`, choice `c = iu * n_internal + iw` (total shift ν̂ + D̃ŵ).
    pub shifts: &'a [f64],
    /// The covariance `R̃R̃ᵀ`, row-major `dim × dim`.
    pub cov: &'a [f64],
    pub cutoff: f64,
    pub n_internal: usize,
}

/// A kept stencil entry in [`CorrPlan::run`]: its box-relative cell per axis and value.
type Entry = ([isize; 16], f64);

/// One stencil: a dense box of cells relative to `i + q`, row-major (last axis fastest).
#[derive(Debug, Clone)]
pub struct Stencil {
    /// First relative cell `t` per axis.
    pub lo: Vec<isize>,
    /// Cells per axis (0 on some axis: the stencil is empty).
    pub shape: Vec<usize>,
    /// Lower bounds of the cell probabilities; 0 = dropped.
    pub vals: Vec<f64>,
    /// Σ vals.
    pub kept: f64,
}

impl Stencil {
    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// The stencils of a correlated kernel and, per choice, its stencil and offset.
#[derive(Debug, Clone)]
pub struct CorrPlan {
    pub counts: Vec<usize>,
    strides: Vec<usize>,
    pub n_cells: usize,
    pub n_choices: usize,
    pub n_internal: usize,
    pub stencils: Vec<Stencil>,
    /// Stencil of each choice.
    pub class_of: Vec<usize>,
    /// `q` of each choice, `q[c * dim + j]`.
    pub q: Vec<isize>,
    pub stats: KernelStats,
}

/// Blocks of mutually correlated noisy axes (sorted), and the standard deviations.
fn blocks(cov: &[f64], d: usize) -> CoreResult<(Vec<Vec<usize>>, Vec<f64>)> {
    let sigma: Vec<f64> = (0..d).map(|j| cov[j * d + j].max(0.0).sqrt()).collect();
    for j in 0..d {
        for k in 0..d {
            let v = cov[j * d + k];
            if !v.is_finite() || (cov[k * d + j] - v).abs() > 1e-12 * (sigma[j] * sigma[k]) {
                return Err(CoreError::invalid(
                    "R_tilde",
                    format!("the covariance R_tilde R_tilde^T is not symmetric and finite at [{j}, {k}]"),
                ));
            }
        }
        if cov[j * d + j] < 0.0 {
            return Err(CoreError::invalid(
                "R_tilde",
                format!("the covariance has a negative variance on axis {j}"),
            ));
        }
    }
    let mut comp: Vec<usize> = (0..d).collect();
    fn root(c: &mut [usize], mut j: usize) -> usize {
        while c[j] != j {
            c[j] = c[c[j]];
            j = c[j];
        }
        j
    }
    for j in 0..d {
        for k in j + 1..d {
            if sigma[j] > 0.0
                && sigma[k] > 0.0
                && cov[j * d + k].abs() > CORRELATION_TOL * sigma[j] * sigma[k]
            {
                let (a, b) = (root(&mut comp, j), root(&mut comp, k));
                comp[a.max(b)] = a.min(b);
            }
        }
    }
    let mut out: Vec<Vec<usize>> = Vec::new();
    let mut seen: HashMap<usize, usize> = HashMap::new();
    for j in (0..d).filter(|&j| sigma[j] > 0.0) {
        let r = root(&mut comp, j);
        let b = *seen.entry(r).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[b].push(j);
    }
    if let Some(b) = out.iter().find(|b| b.len() > MAX_BLOCK) {
        return Err(CoreError::invalid(
            "R_tilde",
            format!(
                "the noise correlates {} axes ({b:?}); rectangle probabilities of a \
                 correlated Gaussian are computed with a stated error bound for at most \
                 {MAX_BLOCK} mutually correlated axes (transform the state coordinates so \
                 the noise splits into blocks of at most {MAX_BLOCK} axes)",
                b.len()
            ),
        ));
    }
    Ok((out, sigma))
}

/// The kept 1-D marginal run around `t = 0` (TRUNCATION RULE of `kernel.rs`): `(t_lo,
/// t_hi)` inclusive, or `None` when even the peak cell is dropped.
fn marginal_run(
    f: f64,
    eta: f64,
    sigma: f64,
    cutoff: f64,
    reach: (isize, isize),
) -> Option<(isize, isize)> {
    if sigma == 0.0 {
        return (reach.0 <= 0 && 0 <= reach.1).then_some((0, 0));
    }
    let p = |t: isize| {
        interval_prob(
            (t as f64 - f) * eta / sigma,
            (t as f64 + 1.0 - f) * eta / sigma,
        )
    };
    let keep = |v: f64| v > 0.0 && v >= cutoff;
    if !keep(p(0)) {
        return None;
    }
    let (mut lo, mut hi) = (0isize, 0isize);
    while lo > reach.0 && keep(p(lo - 1)) {
        lo -= 1;
    }
    while hi < reach.1 && keep(p(hi + 1)) {
        hi += 1;
    }
    // the peak itself may lie beyond the reach
    let (lo, hi) = (lo.max(reach.0), hi.min(reach.1));
    (lo <= hi).then_some((lo, hi))
}

/// Computes one stencil for fractional offsets `f` (per axis).
fn make_stencil(
    g: &Grid,
    f: &[f64],
    cov: &[f64],
    sigma: &[f64],
    blocks: &[Vec<usize>],
    cutoff: f64,
    reach: &[(isize, isize)],
) -> CoreResult<Stencil> {
    let d = g.dim();
    let mut lo = vec![0isize; d];
    let mut shape = vec![0usize; d];
    for j in 0..d {
        match marginal_run(f[j], g.widths[j], sigma[j], cutoff, reach[j]) {
            Some((a, b)) => {
                lo[j] = a;
                shape[j] = (b - a + 1) as usize;
            }
            None => {
                return Ok(Stencil {
                    lo,
                    shape: vec![0; d],
                    vals: Vec::new(),
                    kept: 0.0,
                })
            }
        }
    }
    // standardized edges of axis j: (t − f) η / σ for t = lo .. lo + shape
    let edges = |j: usize| -> Vec<f64> {
        (0..=shape[j])
            .map(|k| ((lo[j] + k as isize) as f64 - f[j]) * g.widths[j] / sigma[j])
            .collect()
    };
    let mut block_vals: Vec<Vec<f64>> = Vec::with_capacity(blocks.len());
    for b in blocks {
        let v = match b.len() {
            1 => {
                let e = edges(b[0]);
                e.windows(2).map(|w| interval_prob(w[0], w[1])).collect()
            }
            2 => {
                let (a, c) = (b[0], b[1]);
                rect2(&edges(a), &edges(c), cov[a * d + c] / (sigma[a] * sigma[c]))
            }
            _ => {
                // condition on the axis least correlated with the other two
                let rho = |x: usize, y: usize| cov[x * d + y] / (sigma[x] * sigma[y]);
                let k = (0..3)
                    .min_by(|&x, &y| {
                        let m = |p: usize| {
                            (0..3)
                                .filter(|&o| o != p)
                                .map(|o| rho(b[p], b[o]).abs())
                                .fold(0.0, f64::max)
                        };
                        m(x).total_cmp(&m(y))
                    })
                    .unwrap_or(0);
                let others: Vec<usize> = (0..3).filter(|&o| o != k).collect();
                let order = [b[k], b[others[0]], b[others[1]]];
                let mut m = [[0.0; 3]; 3];
                for x in 0..3 {
                    for y in 0..3 {
                        m[x][y] = if x == y { 1.0 } else { rho(order[x], order[y]) };
                    }
                }
                let c = condition3(&m).ok_or_else(|| {
                    CoreError::invalid(
                        "R_tilde",
                        format!(
                            "the noise on axes {b:?} is (nearly) degenerate: its correlation \
                             matrix is singular or a conditional standard deviation is below \
                             {} (drop or merge the redundant noise directions)",
                            crate::mvn::MIN_COND_STD
                        ),
                    )
                })?;
                let v = rect3(&edges(order[0]), &edges(order[1]), &edges(order[2]), &c);
                // back from (k, a, b) to the block's sorted axis order
                let sh = [shape[order[0]], shape[order[1]], shape[order[2]]];
                let pos = |ax: usize| b.iter().position(|&x| x == ax).unwrap_or(0);
                let bs: Vec<usize> = b.iter().map(|&x| shape[x]).collect();
                let mut out = vec![0.0; v.len()];
                for i0 in 0..sh[0] {
                    for i1 in 0..sh[1] {
                        for i2 in 0..sh[2] {
                            let mut idx = [0usize; 3];
                            idx[pos(order[0])] = i0;
                            idx[pos(order[1])] = i1;
                            idx[pos(order[2])] = i2;
                            out[(idx[0] * bs[1] + idx[1]) * bs[2] + idx[2]] =
                                v[(i0 * sh[1] + i1) * sh[2] + i2];
                        }
                    }
                }
                out
            }
        };
        block_vals.push(v);
    }
    let n: usize = shape.iter().product();
    let mut vals = try_zeroed(n, "the correlated stencils")?;
    let mut idx = vec![0usize; d];
    for flat in 0..n {
        let mut rem = flat;
        for j in (0..d).rev() {
            idx[j] = rem % shape[j];
            rem /= shape[j];
        }
        let mut p = 1.0;
        for (b, v) in blocks.iter().zip(&block_vals) {
            let mut k = 0usize;
            for &ax in b {
                k = k * shape[ax] + idx[ax];
            }
            p *= v[k];
        }
        if p > 0.0 && p >= cutoff {
            vals[flat] = p;
        }
    }
    let kept = vals.iter().sum::<f64>();
    Ok(Stencil {
        lo,
        shape,
        vals,
        kept,
    })
}

impl CorrPlan {
    /// Validates, computes the stencils and counts the kernel (nothing grid-sized is
    /// allocated; the stencils are counted against `memory_limit`).
    pub fn new(spec: &CorrSpec<'_>, memory_limit: u64) -> CoreResult<Self> {
        let g = spec.grid;
        let d = g.dim();
        if spec.cov.len() != d * d {
            return Err(CoreError::invalid(
                "R_tilde",
                format!(
                    "need a {d} x {d} covariance, got {} numbers",
                    spec.cov.len()
                ),
            ));
        }
        if spec.shifts.is_empty() || spec.shifts.len() % d != 0 {
            return Err(CoreError::invalid(
                "inputs",
                format!("need at least one input with {d} coordinates"),
            ));
        }
        if spec.shifts.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::invalid("inputs", "an input shift is not finite"));
        }
        if !(0.0..1.0).contains(&spec.cutoff) {
            return Err(CoreError::invalid(
                "cutoff",
                format!("{} is outside [0, 1)", spec.cutoff),
            ));
        }
        let nc = spec.shifts.len() / d;
        if spec.n_internal == 0 || nc % spec.n_internal != 0 {
            return Err(CoreError::invalid(
                "w_points",
                format!(
                    "{nc} choices per state are not a multiple of n_internal = {}",
                    spec.n_internal
                ),
            ));
        }
        if g.n_cells.saturating_add(1) > u32::MAX as usize {
            return Err(CoreError::invalid(
                "grid",
                "the states exceed the u32 column index range",
            ));
        }
        let (blocks, sigma) = blocks(spec.cov, d)?;
        // class key: the bits of f; q per choice
        let mut q = vec![0isize; nc * d];
        let mut keys: HashMap<Vec<u64>, usize> = HashMap::new();
        let mut class_f: Vec<Vec<f64>> = Vec::new();
        let mut class_of = vec![0usize; nc];
        for c in 0..nc {
            let mut fk = Vec::with_capacity(d);
            let mut fv = Vec::with_capacity(d);
            for j in 0..d {
                let delta = spec.shifts[c * d + j] / g.widths[j] + 0.5;
                let qj = delta.floor();
                if qj.abs() > 1e15 {
                    return Err(CoreError::invalid(
                        "inputs",
                        "an input shift is too large for the grid",
                    ));
                }
                if sigma[j] == 0.0 && (delta - delta.round()).abs() < FACE_TOL {
                    // Without noise on axis j the successor is one cell; a shift of half a
                    // cell (modulo whole cells) puts it exactly on a face, where Π of
                    // centre + shift depends on the last bit of the sum, which the shared
                    // stencil cannot follow row by row (the diagonal kernel applies Π per row).
                    return Err(CoreError::invalid(
                        "inputs",
                        format!(
                            "input {c} moves by {} on axis {j}, which has no noise: the \
                             successors land exactly on cell faces, where the cell is decided \
                             by rounding; move the input off the half-cell lattice",
                            spec.shifts[c * d + j]
                        ),
                    ));
                }
                q[c * d + j] = qj as isize;
                let f = (delta - qj).clamp(0.0, 1.0 - f64::EPSILON / 2.0);
                fk.push(f.to_bits());
                fv.push(f);
            }
            let n = keys.len();
            let k = *keys.entry(fk).or_insert(n);
            if k == n {
                class_f.push(fv);
            }
            class_of[c] = k;
        }
        // what a row of each class can reach on the grid, per axis
        let mut reach = vec![vec![(isize::MAX, isize::MIN); d]; class_f.len()];
        for c in 0..nc {
            let r = &mut reach[class_of[c]];
            for j in 0..d {
                let n = g.counts[j] as isize;
                let qj = q[c * d + j];
                r[j].0 = r[j].0.min(-(n - 1) - qj);
                r[j].1 = r[j].1.max((n - 1) - qj);
            }
        }
        // The stencil boxes' sizes from the marginals first (cheap), checked against the
        // limit before any joint probability is computed.
        let mut box_bytes = 0u64;
        for (f, r) in class_f.iter().zip(&reach) {
            let mut cells = 1u64;
            for j in 0..d {
                cells = cells.saturating_mul(
                    marginal_run(f[j], g.widths[j], sigma[j], spec.cutoff, r[j])
                        .map_or(0, |(a, b)| (b - a + 1) as u64),
                );
            }
            box_bytes = box_bytes.saturating_add(cells.saturating_mul(8));
        }
        CoreError::check_limit(box_bytes, memory_limit, || {
            format!("the correlated stencils ({} of them)", class_f.len())
        })?;
        let stencils: Vec<Stencil> = class_f
            .par_iter()
            .zip(&reach)
            .map(|(f, r)| make_stencil(g, f, spec.cov, &sigma, &blocks, spec.cutoff, r))
            .collect::<CoreResult<_>>()?;
        let mut plan = CorrPlan {
            counts: g.counts.clone(),
            strides: g.strides.clone(),
            n_cells: g.n_cells,
            n_choices: nc,
            n_internal: spec.n_internal,
            stencils,
            class_of,
            q,
            stats: KernelStats {
                n_states: g.n_cells + 1,
                n_choices: 0,
                nnz: 0,
                dropped_mass: 0.0,
                bytes: 0,
            },
        };
        // nnz: per choice and kept entry, the number of rows that see it on the grid
        let mut nnz: u64 = spec.n_internal as u64;
        for c in 0..nc {
            let st = &plan.stencils[plan.class_of[c]];
            let mut count = g.n_cells as u64; // the sink entry of every row
            let n = st.len();
            let mut idx = vec![0usize; d];
            for flat in 0..n {
                if st.vals[flat] == 0.0 {
                    continue;
                }
                let mut rem = flat;
                for j in (0..d).rev() {
                    idx[j] = rem % st.shape[j];
                    rem /= st.shape[j];
                }
                let mut rows = 1u64;
                for j in 0..d {
                    let o = plan.q[c * d + j] + st.lo[j] + idx[j] as isize;
                    let nj = g.counts[j] as isize;
                    // rows i with 0 <= i + o < n_j
                    let lo_i = (-o).max(0);
                    let hi_i = (nj - 1 - o).min(nj - 1);
                    rows = rows.saturating_mul((hi_i - lo_i + 1).max(0) as u64);
                }
                count = count.saturating_add(rows);
            }
            nnz = nnz.saturating_add(count);
        }
        let dropped = plan
            .stencils
            .iter()
            .map(|s| (1.0 - s.kept).max(0.0))
            .fold(0.0, f64::max);
        let n_choices = g.n_cells * nc + spec.n_internal;
        let nnz = usize::try_from(nnz).map_err(|_| CoreError::MemoryLimit {
            estimate_bytes: u64::MAX,
            limit_bytes: memory_limit,
            what: "the kernel".into(),
        })?;
        plan.stats = KernelStats {
            n_states: g.n_cells + 1,
            n_choices,
            nnz,
            dropped_mass: dropped,
            bytes: kernel_bytes(nnz as u64, n_choices as u64, g.n_cells as u64 + 1),
        };
        Ok(plan)
    }

    /// Calls `f(column, value)` for the entries of row (`cell`, choice `c`) on the grid,
    /// in ascending column order.
    #[inline]
    fn for_row(&self, cell: usize, c: usize, mut f: impl FnMut(usize, f64)) {
        let d = self.counts.len();
        let st = &self.stencils[self.class_of[c]];
        if st.vals.is_empty() {
            return;
        }
        let mut x = [0isize; 16];
        let mut rem = cell;
        for j in 0..d {
            x[j] = (rem / self.strides[j]) as isize;
            rem %= self.strides[j];
        }
        // base cell of the stencil box
        let mut b = [0isize; 16];
        for j in 0..d {
            b[j] = x[j] + self.q[c * d + j] + st.lo[j];
        }
        let last = d - 1;
        let nl = self.counts[last] as isize;
        let wl = st.shape[last] as isize;
        // last-axis range of the box on the grid
        let t0 = (-b[last]).max(0);
        let t1 = (nl - b[last]).min(wl);
        if t1 <= t0 {
            return;
        }
        let outer: usize = st.shape[..last].iter().product();
        let mut k = [0usize; 16];
        'lines: for line in 0..outer {
            let mut rem = line;
            for j in (0..last).rev() {
                k[j] = rem % st.shape[j];
                rem /= st.shape[j];
            }
            let mut col = 0usize;
            for j in 0..last {
                let y = b[j] + k[j] as isize;
                if y < 0 || y >= self.counts[j] as isize {
                    continue 'lines;
                }
                col += y as usize * self.strides[j];
            }
            let base = line * wl as usize;
            for t in t0..t1 {
                let v = st.vals[base + t as usize];
                if v > 0.0 {
                    f(col + (b[last] + t) as usize, v);
                }
            }
        }
    }

    /// The stored kernel (CSR with row groups), built in parallel over states; every row
    /// of a cell ends with its sink entry `max(0, 1 − Σ)`.
    pub fn materialize(&self, memory_limit: u64) -> CoreResult<SparseMdp> {
        CoreError::check_limit(self.stats.bytes, memory_limit, || {
            format!(
                "the kernel ({} nonzeros, {} choices)",
                self.stats.nnz, self.stats.n_choices
            )
        })?;
        let (n, nc) = (self.n_cells, self.n_choices);
        let what = "the kernel";
        let mut state_ptr = try_zeroed(n + 1, what)?;
        state_ptr[1..]
            .par_iter_mut()
            .enumerate()
            .with_min_len(64)
            .for_each(|(s, out)| {
                let mut k = 0;
                for c in 0..nc {
                    self.for_row(s, c, |_, _| k += 1);
                    k += 1;
                }
                *out = k;
            });
        for s in 0..n {
            state_ptr[s + 1] += state_ptr[s];
        }
        debug_assert_eq!(state_ptr[n] + self.n_internal, self.stats.nnz);
        let mut indices = try_zeroed(self.stats.nnz, what)?;
        let mut data = try_zeroed(self.stats.nnz, what)?;
        let mut indptr = try_zeroed(self.stats.n_choices + 1, what)?;
        let (chunks, (ir, dr, pr)) = split_state_chunks(
            &state_ptr,
            nc,
            256,
            &mut indices,
            &mut data,
            &mut indptr[1..],
        );
        let base = state_ptr[n];
        for k in 0..self.n_internal {
            ir[k] = n as u32;
            dr[k] = 1.0;
            pr[k] = base + k + 1;
        }
        chunks.into_par_iter().for_each(|(s0, s1, idx, val, ptr)| {
            let mut pos = 0usize;
            for s in s0..s1 {
                for c in 0..nc {
                    let start = pos;
                    self.for_row(s, c, |col, v| {
                        idx[pos] = col as u32;
                        val[pos] = v;
                        pos += 1;
                    });
                    let sum: f64 = val[start..pos].iter().sum();
                    idx[pos] = n as u32;
                    val[pos] = (1.0 - sum).max(0.0);
                    pos += 1;
                    ptr[(s - s0) * nc + c] = state_ptr[s0] + pos;
                }
            }
        });
        let mut row_groups: Vec<usize> = try_with_capacity(n + 2, what)?;
        row_groups.extend((0..=n).map(|s| s * nc));
        row_groups.push(n * nc + self.n_internal);
        Ok(SparseMdp {
            n_states: n + 1,
            row_groups,
            indptr,
            indices,
            data,
            n_internal: self.n_internal,
        })
    }

    /// Per class: the box of `p = i + q_c + lo` over its choices and the grid (per axis
    /// `(p_lo, len)`).
    fn class_ranges(&self) -> Vec<Vec<(isize, usize)>> {
        let d = self.counts.len();
        let mut r = vec![vec![(isize::MAX, isize::MIN); d]; self.stencils.len()];
        for c in 0..self.n_choices {
            let cl = self.class_of[c];
            for j in 0..d {
                let o = self.q[c * d + j] + self.stencils[cl].lo[j];
                r[cl][j].0 = r[cl][j].0.min(o);
                r[cl][j].1 = r[cl][j].1.max(o + self.counts[j] as isize - 1);
            }
        }
        r.into_iter()
            .map(|v| {
                v.into_iter()
                    .map(|(a, b)| (a, (b - a + 1) as usize))
                    .collect()
            })
            .collect()
    }

    /// Bytes [`CorrPlan::run`] allocates besides its outputs (and the driver's value rows,
    /// which the output check counts): one array per stencil over its choices' reach and
    /// the stencils' kept entries with their box-relative cells.
    pub fn working_bytes(&self) -> u64 {
        let arrays: u64 = self
            .class_ranges()
            .iter()
            .map(|r| r.iter().fold(8u64, |a, &(_, n)| a.saturating_mul(n as u64)))
            .fold(0, u64::saturating_add);
        let entry = std::mem::size_of::<Entry>() as u64;
        let entries: u64 = self
            .stencils
            .iter()
            .map(|s| s.vals.iter().filter(|&&v| v > 0.0).count() as u64 * entry)
            .sum();
        arrays.saturating_add(entries)
    }

    /// Structured value iteration with the dense non-separable stencils: per step and
    /// stencil, `C[p] = Σ_t S[t] V[p + t]` over the class's reach (V = 0 off the grid: the
    /// sink's value), then per cell the max over inputs of the min over internal inputs of
    /// `C[i + q_c + lo]`, TIE RULE and masks as the sparse engine. Arguments as
    /// `structured::Plan::run`.
    #[allow(clippy::too_many_arguments)]
    pub fn run<P: PolicyInt>(
        &self,
        safe: &[bool],
        target: Option<&[bool]>,
        horizon: usize,
        values: &mut [f64],
        keep_all: bool,
        policy: &mut [P],
        cancel: &mut dyn FnMut() -> bool,
    ) -> CoreResult<()> {
        let n = self.n_cells;
        let n_w = self.n_internal;
        let n_u = self.n_choices / n_w;
        let rec = Recursion {
            problem: Problem {
                safe,
                target,
                horizon,
            },
            n_states: n + 1,
            sink: Some(n),
            keep_all,
        };
        rec.check(n_u, values, policy)?;
        let d = self.counts.len();
        let ranges = self.class_ranges();
        let what = "the structured engine's buffers";
        let mut arrays: Vec<Vec<f64>> = ranges
            .iter()
            .map(|r| try_zeroed(r.iter().map(|x| x.1).product(), what))
            .collect::<CoreResult<_>>()?;
        // kept entries per stencil: (box-relative cell per axis, value)
        let entries: Vec<Vec<Entry>> = self
            .stencils
            .iter()
            .map(|st| {
                let mut out = Vec::new();
                for flat in 0..st.len() {
                    if st.vals[flat] > 0.0 {
                        let mut t = [0isize; 16];
                        let mut rem = flat;
                        for j in (0..d).rev() {
                            t[j] = (rem % st.shape[j]) as isize;
                            rem /= st.shape[j];
                        }
                        out.push((t, st.vals[flat]));
                    }
                }
                out
            })
            .collect();
        let counts = &self.counts;
        let mut step = |_k: usize, next: &[f64], cur: &mut [f64], pol: &mut [P]| {
            for (cl, arr) in arrays.iter_mut().enumerate() {
                let r = &ranges[cl];
                let ll = r[d - 1].1;
                let es = &entries[cl];
                // C[p], p = p_lo + (line multi-index, last)
                arr.par_chunks_mut(ll).enumerate().for_each(|(line, out)| {
                    out.iter_mut().for_each(|v| *v = 0.0);
                    let mut p = [0isize; 16];
                    let mut rem = line;
                    for j in (0..d - 1).rev() {
                        p[j] = r[j].0 + (rem % r[j].1) as isize;
                        rem /= r[j].1;
                    }
                    for (t, v) in es {
                        let mut col = 0isize;
                        let mut inside = true;
                        for j in 0..d - 1 {
                            let y = p[j] + t[j];
                            if y < 0 || y >= counts[j] as isize {
                                inside = false;
                                break;
                            }
                            col += y * self.strides[j] as isize;
                        }
                        if !inside {
                            continue;
                        }
                        // x = p_lo + m + t_last on the grid: 0 <= x < n_last
                        let off = r[d - 1].0 + t[d - 1];
                        let nl = counts[d - 1] as isize;
                        let m0 = (-off).max(0);
                        let m1 = (nl - off).min(ll as isize);
                        if m1 <= m0 {
                            continue;
                        }
                        let src = &next[(col + off + m0) as usize..(col + off + m1) as usize];
                        for (o, &x) in out[m0 as usize..m1 as usize].iter_mut().zip(src) {
                            *o += v * x;
                        }
                    }
                });
            }
            let arrays = &arrays;
            let ranges = &ranges;
            cur[..n]
                .par_chunks_mut(256)
                .zip(pol[..n].par_chunks_mut(256))
                .enumerate()
                .for_each(|(ci, (vals, pols))| {
                    let mut g_u = vec![0.0f64; n_u];
                    for (o, (v, pp)) in vals.iter_mut().zip(pols.iter_mut()).enumerate() {
                        let s = ci * 256 + o;
                        if target.is_some_and(|t| t[s]) {
                            *v = 1.0;
                            *pp = P::default();
                            continue;
                        }
                        if !safe[s] {
                            *v = 0.0;
                            *pp = P::default();
                            continue;
                        }
                        let mut x = [0isize; 16];
                        let mut rem = s;
                        for j in 0..d {
                            x[j] = (rem / self.strides[j]) as isize;
                            rem %= self.strides[j];
                        }
                        let mut best = f64::NEG_INFINITY;
                        for u in 0..n_u {
                            let mut gmin = f64::INFINITY;
                            for w in 0..n_w {
                                let c = u * n_w + w;
                                let cl = self.class_of[c];
                                let st = &self.stencils[cl];
                                let val = if st.vals.is_empty() {
                                    0.0
                                } else {
                                    let r = &ranges[cl];
                                    let mut flat = 0usize;
                                    for j in 0..d {
                                        let pj = x[j] + self.q[c * d + j] + st.lo[j] - r[j].0;
                                        flat = flat * r[j].1 + pj as usize;
                                    }
                                    arrays[cl][flat]
                                };
                                gmin = gmin.min(val);
                            }
                            g_u[u] = gmin;
                            best = best.max(gmin);
                        }
                        let arg = g_u.iter().position(|&g| g >= best - TIE_TOL).unwrap_or(0);
                        *v = best.clamp(0.0, 1.0);
                        *pp = P::from_usize(arg);
                    }
                });
            cur[n] = 0.0;
            pol[n] = P::default();
        };
        rec.run(&mut step, values, policy, cancel)
    }
}

/// Plans and, with `materialize`, builds the correlated kernel.
pub fn build(
    spec: &CorrSpec<'_>,
    memory_limit: u64,
    materialize: bool,
) -> CoreResult<(Option<SparseMdp>, KernelStats)> {
    let plan = CorrPlan::new(spec, memory_limit)?;
    let m = if materialize {
        Some(plan.materialize(memory_limit)?)
    } else {
        None
    };
    Ok((m, plan.stats))
}

/// The kernel of `x' = Ã x + B̃ u + c + R̃ς` with a correlated covariance `cov` (`R̃R̃ᵀ`,
/// dim × dim): the affine map is not shift-invariant, so every row (cell centre x̂, input
/// u) gets its own stencil at the fractional offset of its mean `m = Ã x̂ + B̃ u + c`
/// (`δ = (m − lower)/η`, `q = ⌊δ⌋`, cell `q + t` with the stencil's lower bounds), clipped
/// to the grid; `1 − Σ` goes to the sink. `spec.sigma` is ignored (the marginals come
/// from `cov`). The reported dropped mass is the largest over rows of `P(inside the box) −
/// Σ kept`, with `P(inside)` the box's own rectangle probability (the same rules, on a
/// one-cell grid) plus 3 ε₃ per correlated block: an upper bound of the mass inside the
/// box that is not kept (up to the box's quadrature estimate on a 3-D block).
pub fn build_affine(
    spec: &crate::affine::AffineSpec<'_>,
    cov: &[f64],
    memory_limit: u64,
) -> CoreResult<(SparseMdp, KernelStats)> {
    use std::sync::atomic::{AtomicU64, Ordering};
    let g = spec.grid;
    let d = g.dim();
    if cov.len() != d * d {
        return Err(CoreError::invalid(
            "R_tilde",
            format!("need a {d} x {d} covariance, got {} numbers", cov.len()),
        ));
    }
    let (blocks, sigma) = blocks(cov, d)?;
    let check = crate::affine::AffineSpec {
        sigma: &sigma,
        ..spec.clone()
    };
    check.validate()?;
    let m = spec.m;
    let n_u = spec.inputs.len() / m;
    let n = g.n_cells;
    crate::kernel::check_kernel_lower_bound(n, n_u, 1, memory_limit, "the kernel")?;
    // bytes the rows may still take while they are computed (12 per entry)
    let budget = AtomicU64::new(memory_limit);
    // the box as one cell: its rectangle probability per row
    let whole = Grid::new(&g.lower, &g.upper, &vec![1; d])?;
    let n_corr = blocks.iter().filter(|b| b.len() > 1).count() as f64;
    let rows: Vec<(Vec<(u32, f64)>, f64)> = (0..n * n_u)
        .into_par_iter()
        .with_min_len(16)
        .map(|r| -> CoreResult<(Vec<(u32, f64)>, f64)> {
            let (cell, u) = (r / n_u, r % n_u);
            let x = g.center(cell);
            let mut f = vec![0.0; d];
            let mut q = vec![0isize; d];
            let mut reach = vec![(0isize, 0isize); d];
            let mut fw = vec![0.0; d];
            let mut rw = vec![(0isize, 0isize); d];
            for j in 0..d {
                let mut mj = spec.c[j];
                for k in 0..d {
                    mj += spec.a[j * d + k] * x[k];
                }
                for k in 0..m {
                    mj += spec.b[j * m + k] * spec.inputs[u * m + k];
                }
                let delta = (mj - g.lower[j]) / g.widths[j];
                if delta.is_nan() || delta.abs() >= 1e15 {
                    return Ok((Vec::new(), 0.0));
                }
                let qj = delta.floor();
                q[j] = qj as isize;
                f[j] = (delta - qj).clamp(0.0, 1.0 - f64::EPSILON / 2.0);
                let nj = g.counts[j] as isize;
                reach[j] = (-q[j], nj - 1 - q[j]);
                let dw = (mj - g.lower[j]) / whole.widths[j];
                let qw = dw.floor();
                fw[j] = (dw - qw).clamp(0.0, 1.0 - f64::EPSILON / 2.0);
                rw[j] = (-(qw as isize), -(qw as isize));
            }
            let bx = make_stencil(&whole, &fw, cov, &sigma, &blocks, 0.0, &rw)?;
            let inside = (bx.vals.first().copied().unwrap_or(0.0) + 3.0 * EPS3 * n_corr).min(1.0);
            let st = make_stencil(g, &f, cov, &sigma, &blocks, spec.cutoff, &reach)?;
            let mut out = Vec::new();
            let mut idx = vec![0usize; d];
            for (flat, &v) in st.vals.iter().enumerate() {
                if v <= 0.0 {
                    continue;
                }
                let mut rem = flat;
                for j in (0..d).rev() {
                    idx[j] = rem % st.shape[j];
                    rem /= st.shape[j];
                }
                let mut col = 0usize;
                for j in 0..d {
                    col += (q[j] + st.lo[j] + idx[j] as isize) as usize * g.strides[j];
                }
                out.push((col as u32, v));
            }
            let used = 12 * (out.len() as u64 + 1);
            if budget
                .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| {
                    b.checked_sub(used)
                })
                .is_err()
            {
                return Err(CoreError::MemoryLimit {
                    estimate_bytes: memory_limit.saturating_add(used),
                    limit_bytes: memory_limit,
                    what: "the correlated affine kernel's rows".into(),
                });
            }
            let kept: f64 = out.iter().map(|e| e.1).sum();
            Ok((out, (inside - kept).max(0.0)))
        })
        .collect::<CoreResult<_>>()?;
    let nnz = rows.iter().map(|r| r.0.len() + 1).sum::<usize>() + 1;
    let n_choices = n * n_u + 1;
    let bytes = kernel_bytes(nnz as u64, n_choices as u64, n as u64 + 1);
    CoreError::check_limit(bytes, memory_limit, || {
        format!("the kernel ({nnz} nonzeros, {n_choices} choices)")
    })?;
    let what = "the kernel";
    let mut indices = try_with_capacity(nnz, what)?;
    let mut data = try_with_capacity(nnz, what)?;
    let mut indptr = try_with_capacity(n_choices + 1, what)?;
    indptr.push(0usize);
    let mut dropped = 0.0f64;
    for (entries, drop) in &rows {
        let mut sum = 0.0;
        for &(c, v) in entries {
            indices.push(c);
            data.push(v);
            sum += v;
        }
        indices.push(n as u32);
        data.push((1.0 - sum).max(0.0));
        indptr.push(indices.len());
        dropped = dropped.max(*drop);
    }
    indices.push(n as u32);
    data.push(1.0);
    indptr.push(indices.len());
    let mut row_groups: Vec<usize> = try_with_capacity(n + 2, what)?;
    row_groups.extend((0..=n).map(|s| s * n_u));
    row_groups.push(n * n_u + 1);
    let stats = KernelStats {
        n_states: n + 1,
        n_choices,
        nnz,
        dropped_mass: dropped,
        bytes,
    };
    Ok((
        SparseMdp {
            n_states: n + 1,
            row_groups,
            indptr,
            indices,
            data,
            n_internal: 1,
        },
        stats,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mdp::MdpRef;
    use crate::vi::{value_iteration, Problem};

    fn spec<'a>(g: &'a Grid, sh: &'a [f64], cov: &'a [f64], n_w: usize) -> CorrSpec<'a> {
        CorrSpec {
            grid: g,
            shifts: sh,
            cov,
            cutoff: 1e-12,
            n_internal: n_w,
        }
    }

    #[test]
    fn rows_are_substochastic_and_engines_agree() {
        let g = Grid::new(&[0.0, 0.0], &[2.0, 1.6], &[10, 8]).unwrap();
        let sh = [0.0, 0.0, 0.2, -0.2, -0.13, 0.31, 0.05, 0.0];
        let cov = [0.04, 0.024, 0.024, 0.0225];
        for n_w in [1, 2] {
            let s = spec(&g, &sh, &cov, n_w);
            let plan = CorrPlan::new(&s, u64::MAX).unwrap();
            let m = plan.materialize(u64::MAX).unwrap();
            assert_eq!(m.nnz(), plan.stats.nnz);
            for r in 0..m.n_choices() {
                let row = &m.data[m.indptr[r]..m.indptr[r + 1]];
                let sum: f64 = row.iter().sum();
                assert!(
                    sum <= 1.0 + 1e-15 && row.iter().all(|&p| p >= 0.0),
                    "row {r}: {sum}"
                );
            }
            let safe: Vec<bool> = (0..=g.n_cells)
                .map(|s| s < g.n_cells && s % 7 != 3)
                .collect();
            let h = 6;
            let ns = g.n_cells + 1;
            let (mut v1, mut p1) = (vec![0.0; (h + 1) * ns], vec![0u8; h * ns]);
            let rg: Vec<i64> = m.row_groups.iter().map(|&x| x as i64).collect();
            let ip: Vec<i64> = m.indptr.iter().map(|&x| x as i64).collect();
            let mr = MdpRef {
                n_states: ns,
                row_groups: &rg,
                indptr: &ip,
                indices: &m.indices,
                data: &m.data,
                n_internal: n_w,
            };
            let pb = Problem {
                safe: &safe,
                target: None,
                horizon: h,
            };
            value_iteration(&mr, &pb, &mut v1, &mut p1, &mut || false).unwrap();
            let (mut v2, mut p2) = (vec![0.0; (h + 1) * ns], vec![0u8; h * ns]);
            plan.run(&safe, None, h, &mut v2, true, &mut p2, &mut || false)
                .unwrap();
            for (a, b) in v1.iter().zip(&v2) {
                assert!((a - b).abs() <= 1e-12, "{a} vs {b}");
            }
            assert_eq!(p1, p2);
            assert!(v1[..ns].iter().any(|&v| v > 0.1));
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(40))]
        #[test]
        fn random_kernels_are_substochastic_and_engines_agree(
            d in 1usize..4,
            counts in proptest::collection::vec(1usize..7, 3),
            l in proptest::collection::vec(-0.3f64..0.3, 9),
            sh in proptest::collection::vec(-0.5f64..0.5, 9),
            n_u in 1usize..4,
            cutoff in proptest::prop_oneof![proptest::strategy::Just(0.0), 1e-12f64..1e-3],
        ) {
            let lower = vec![0.0; d];
            let upper: Vec<f64> = (0..d).map(|j| 0.25 * counts[j] as f64).collect();
            let g = Grid::new(&lower, &upper, &counts[..d]).unwrap();
            // Σ = L Lᵀ + 1e-3 I, L lower triangular: positive definite, correlated
            let mut cov = vec![0.0; d * d];
            for i in 0..d {
                for j in 0..d {
                    let mut v = if i == j { 1e-3 } else { 0.0 };
                    for k in 0..=i.min(j) {
                        v += l[i * 3 + k] * l[j * 3 + k];
                    }
                    cov[i * d + j] = v;
                }
            }
            let s = CorrSpec { grid: &g, shifts: &sh[..n_u * d], cov: &cov, cutoff, n_internal: 1 };
            let plan = match CorrPlan::new(&s, u64::MAX) {
                Ok(p) => p,
                // a degenerate 3-D block is refused, never mis-integrated
                Err(CoreError::InvalidArgument { arg, .. }) => {
                    proptest::prop_assert_eq!(arg, "R_tilde");
                    return Ok(());
                }
                Err(e) => panic!("{e:?}"),
            };
            let m = plan.materialize(u64::MAX).unwrap();
            proptest::prop_assert_eq!(m.nnz(), plan.stats.nnz);
            for r in 0..m.n_choices() {
                let row = &m.data[m.indptr[r]..m.indptr[r + 1]];
                // Each probability is its exact value rounded (a few ulps), and the exact
                // cell masses sum to at most 1; so the computed sum may pass 1 by rounding
                // alone, at most about (entries + 1) ulps (seen: 1 + 2^-52 on a 1-D row
                // with no cutoff, the case in proptest-regressions). The sink entry is then
                // max(0, 1 − Σ) = 0 and the engines clamp values to [0, 1], as the shift
                // kernel does.
                let cells: f64 = row.iter().take(row.len() - 1).sum();
                let slack = (row.len() as f64 + 1.0) * 4.0 * f64::EPSILON;
                proptest::prop_assert!(cells <= 1.0 + slack, "row {r}: {cells}");
                proptest::prop_assert!(row.iter().all(|&p| p >= 0.0));
            }
            let ns = g.n_cells + 1;
            let safe: Vec<bool> = (0..ns).map(|s| s < g.n_cells && s % 5 != 2).collect();
            let h = 4;
            let rg: Vec<i64> = m.row_groups.iter().map(|&x| x as i64).collect();
            let ip: Vec<i64> = m.indptr.iter().map(|&x| x as i64).collect();
            let mr = MdpRef {
                n_states: ns,
                row_groups: &rg,
                indptr: &ip,
                indices: &m.indices,
                data: &m.data,
                n_internal: 1,
            };
            let pb = Problem { safe: &safe, target: None, horizon: h };
            let (mut v1, mut p1) = (vec![0.0; (h + 1) * ns], vec![0u8; h * ns]);
            value_iteration(&mr, &pb, &mut v1, &mut p1, &mut || false).unwrap();
            let (mut v2, mut p2) = (vec![0.0; (h + 1) * ns], vec![0u8; h * ns]);
            plan.run(&safe, None, h, &mut v2, true, &mut p2, &mut || false).unwrap();
            for (a, b) in v1.iter().zip(&v2) {
                proptest::prop_assert!((a - b).abs() <= 1e-12);
            }
            proptest::prop_assert_eq!(p1, p2);
        }
    }

    #[test]
    fn four_correlated_axes_are_refused() {
        let g = Grid::new(&[0.0; 4], &[1.0; 4], &[2; 4]).unwrap();
        let mut cov = [0.01; 16];
        for j in 0..4 {
            cov[j * 5] = 0.02;
        }
        let e = CorrPlan::new(&spec(&g, &[0.0; 4], &cov, 1), u64::MAX).unwrap_err();
        assert!(
            matches!(e, CoreError::InvalidArgument { ref arg, .. } if arg == "R_tilde"),
            "{e:?}"
        );
    }
}
