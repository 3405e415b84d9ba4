//! Shift-invariant structured value iteration (docs/method.md §2, §7).
//!
//! For the shift-form abstraction Π(x + u + D̃w + R̃ς) with diagonal noise the kernel row
//! of (x, u, w) is the tensor product of one 1-D row per axis (TRUNCATION RULE: 1-D
//! probabilities below `cutoff` are dropped on that axis, their mass goes to the sink).
//! A Bellman step is then, per input shift, a separable product of 1-D banded operators
//! applied to the value array (sink value 0, so zero padding outside the grid is exact),
//! followed by a max over inputs (min over internal inputs) with the TIE RULE.
//!
//! Two kinds of sharing keep the cost near O(states × (stencil width × axes + choices)):
//! - choices whose shift differs by whole cells on an axis use ONE operator on that axis,
//!   evaluated on an extended row range; the choice reads it at an index offset. Sharing
//!   is accepted only after checking, row by row on the real grid, that the offset rows
//!   equal the directly computed ones (same kept cells, probabilities within
//!   `SHARE_TOL`), so deterministic axes and cell-face cases never silently differ;
//! - choices with the same operators on the first-processed axes share the partial
//!   convolutions (depth-first over the sorted operator tuples).
//!
//! Memory: one array per distinct operator tuple ("class") plus one buffer per level,
//! each about the size of the grid; no kernel is stored.

#![allow(clippy::needless_range_loop)] // index loops mirror the multi-index math

use crate::error::{try_with_capacity, try_zeroed, CoreError, CoreResult};
use rayon::prelude::*;
use std::collections::HashMap;

use crate::recursion::{Problem, Recursion};
pub use crate::truncation::{axis_row, axis_row_at, Axis1d};
pub use crate::vi::{PolicyInt, TIE_TOL};

/// Largest difference of a 1-D probability accepted when one operator serves two shifts
/// that differ by whole cells. The two rows differ only by the rounding of the mean
/// (centre + shift, a few ulps of the coordinates' magnitude M), which moves a cell
/// probability by about ulp(M)/σ · φ ≤ 0.4 ulp(M)/σ; that is the kernel's own
/// floating-point noise. Allow 16× that, never more than 1e-13.
fn share_tol(ax: &Axis1d, max_shift: f64) -> f64 {
    let m = ax.lower.abs().max(ax.upper.abs()) + max_shift;
    if ax.sigma == 0.0 {
        return 0.0;
    }
    (16.0 * 0.4 * f64::EPSILON * m / ax.sigma).clamp(4e-15, 1e-13)
}

/// A 1-D banded operator on one axis, rows `row0 .. row0 + n_rows` (virtual rows outside
/// the grid serve choices that read it at an offset); row r reads grid cells
/// `row0 + r + c + t`, t < w, with coefficient `coef[t * n_rows + r]` (0 where dropped).
#[derive(Clone, Debug)]
struct AxisOp {
    row0: isize,
    n_rows: usize,
    c: isize,
    w: usize,
    coef: Vec<f64>,
}

impl AxisOp {
    fn build(ax: &Axis1d, s: f64, row_lo: isize, row_hi: isize, cutoff: f64) -> CoreResult<Self> {
        let n_rows = (row_hi - row_lo + 1) as usize;
        let what = "the structured engine's axis operators";
        let mut rows = try_with_capacity(n_rows, what)?;
        let mut buf = Vec::new();
        let (mut cmin, mut cmax) = (isize::MAX, isize::MIN);
        for r in 0..n_rows {
            let i = row_lo + r as isize;
            axis_row(ax, i, s, cutoff, &mut buf);
            for &(k, _) in &buf {
                cmin = cmin.min(k as isize - i);
                cmax = cmax.max(k as isize - i);
            }
            rows.push(buf.clone());
        }
        if cmin > cmax {
            return Ok(AxisOp {
                row0: row_lo,
                n_rows,
                c: 0,
                w: 0,
                coef: Vec::new(),
            });
        }
        let w = (cmax - cmin + 1) as usize;
        let mut coef = try_zeroed(w.saturating_mul(n_rows), what)?;
        for (r, row) in rows.iter().enumerate() {
            let i = row_lo + r as isize;
            for &(k, p) in row {
                let t = (k as isize - i - cmin) as usize;
                coef[t * n_rows + r] = p;
            }
        }
        Ok(AxisOp {
            row0: row_lo,
            n_rows,
            c: cmin,
            w,
            coef,
        })
    }
}

/// Precomputed operators and sharing plan of one structured MDP.
#[derive(Clone, Debug)]
pub struct Plan {
    axes: Vec<Axis1d>,
    n_u: usize,
    n_w: usize,
    /// ops[j][id]: distinct operators of axis j.
    ops: Vec<Vec<AxisOp>>,
    /// Operator id per axis of each class, classes sorted for prefix sharing (last axis
    /// first, the order the passes run in).
    classes: Vec<Vec<usize>>,
    /// Per choice (u-major, choice = iu * n_w + iw): its class and its flat read offset
    /// into the class array (index offsets and the class' row origin folded in).
    choice_class: Vec<usize>,
    choice_base: Vec<isize>,
    /// Set when the inputs form a box on the lattice: the max runs as a separable filter.
    sep: Option<SepMax>,
    /// `false` forces the per-input max even for a box (benches and tests compare both).
    use_sep: bool,
}

/// Inputs whose whole-cell offsets form a product set S_0 × … × S_{d−1} (one class, no
/// internal inputs, duplicates allowed): the max over inputs of the class array C is a
/// max over S_{d−1}, then S_{d−2}, …, then S_0 (a max over a product is the iterated
/// max). Offsets are stored relative to the class' row origin, i.e. as indices into C.
#[derive(Clone, Debug)]
struct SepMax {
    /// Per axis: the distinct offsets, ascending.
    sets: Vec<Vec<usize>>,
    /// Per choice (index order): its offset on axis 0 and its flat offset on the others
    /// inside one axis-0 plane of C.
    ch0: Vec<usize>,
    ch_rest: Vec<usize>,
}

/// The box test of `SepMax`: 2-D and up (a 1-D box gains nothing: its one axis is the
/// streamed axis, maxed per input anyway), no internal inputs, one class, and the
/// distinct offset tuples are exactly the product of the per-axis offset sets.
fn sep_max(
    ops: &[Vec<AxisOp>],
    classes: &[Vec<usize>],
    ch_op: &[(usize, isize)],
    d: usize,
    n_u: usize,
    n_w: usize,
) -> Option<SepMax> {
    if d < 2 || n_w != 1 || classes.len() != 1 {
        return None;
    }
    let key = &classes[0];
    let mut offs = vec![0usize; n_u * d];
    let mut sets: Vec<Vec<usize>> = vec![Vec::new(); d];
    for u in 0..n_u {
        for j in 0..d {
            let op = &ops[j][key[j]];
            let o = ch_op[u * d + j].1 - op.row0;
            if o < 0 || o as usize >= op.n_rows {
                return None;
            }
            offs[u * d + j] = o as usize;
            sets[j].push(o as usize);
        }
    }
    for st in sets.iter_mut() {
        st.sort_unstable();
        st.dedup();
    }
    let mut tuples: Vec<&[usize]> = offs.chunks(d).collect();
    tuples.sort_unstable();
    tuples.dedup();
    let product = sets
        .iter()
        .try_fold(1usize, |acc, st| acc.checked_mul(st.len()))?;
    // the distinct tuples are a subset of the product; equal counts make them all of it
    if tuples.len() != product {
        return None;
    }
    // flat strides of C inside one axis-0 plane (axes 1 ..= d-1, extended rows)
    let mut stride = vec![1usize; d];
    for j in (1..d - 1).rev() {
        stride[j] = stride[j + 1] * ops[j + 1][key[j + 1]].n_rows;
    }
    let ch0 = (0..n_u).map(|u| offs[u * d]).collect();
    let ch_rest = (0..n_u)
        .map(|u| (1..d).map(|j| offs[u * d + j] * stride[j]).sum())
        .collect();
    Some(SepMax { sets, ch0, ch_rest })
}

fn shape_len(shape: &[usize]) -> usize {
    shape.iter().product()
}

impl Plan {
    /// `shifts`: (n_u * n_w) × dim, row-major, u-major choices, shift = u + D̃w.
    pub fn new(
        axes: Vec<Axis1d>,
        shifts: &[f64],
        n_u: usize,
        n_w: usize,
        cutoff: f64,
    ) -> CoreResult<Plan> {
        let d = axes.len();
        if d == 0 {
            return Err(CoreError::invalid("grid", "the grid has no axes"));
        }
        if n_u == 0 || n_w == 0 {
            return Err(CoreError::invalid(
                "inputs",
                "need at least one input and one internal input",
            ));
        }
        let n_ch = n_u * n_w;
        if shifts.len() != n_ch * d {
            return Err(CoreError::invalid(
                "inputs",
                format!(
                    "expected {} shift coordinates, got {}",
                    n_ch * d,
                    shifts.len()
                ),
            ));
        }
        if shifts.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::invalid("inputs", "shifts must be finite"));
        }
        if !(0.0..1.0).contains(&cutoff) {
            return Err(CoreError::invalid(
                "cutoff",
                format!("must lie in [0, 1), got {cutoff}"),
            ));
        }
        for (j, ax) in axes.iter().enumerate() {
            if ax.count == 0
                || ax.width.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
                || !ax.width.is_finite()
                || !ax.lower.is_finite()
            {
                return Err(CoreError::invalid(
                    "grid",
                    format!("axis {j} is malformed: {ax:?}"),
                ));
            }
            if !ax.sigma.is_finite() || ax.sigma < 0.0 {
                return Err(CoreError::invalid(
                    "noise_std",
                    format!("axis {j}: must be finite and >= 0, got {}", ax.sigma),
                ));
            }
        }
        let mut ops = Vec::with_capacity(d);
        // per axis, per choice: (op id, whole-cell offset)
        let mut ch_op = vec![(0usize, 0isize); n_ch * d];
        for (j, ax) in axes.iter().enumerate() {
            let mut vals: Vec<f64> = (0..n_ch).map(|c| shifts[c * d + j]).collect();
            let tol = share_tol(ax, vals.iter().fold(0.0f64, |a, v| a.max(v.abs())));
            vals.sort_by(f64::total_cmp);
            vals.dedup();
            // reps: (shift, min offset, max offset)
            let mut reps: Vec<(f64, isize, isize)> = Vec::new();
            let mut assign: HashMap<u64, (usize, isize)> = HashMap::new();
            for &s in &vals {
                let mut found = None;
                for (ri, rep) in reps.iter().enumerate() {
                    let q = (s - rep.0) / ax.width;
                    let k = q.round();
                    if (q - k).abs() > 1e-6 || k.abs() > ax.count as f64 {
                        continue;
                    }
                    let k = k as isize;
                    let ok = (0..ax.count as isize)
                        .into_par_iter()
                        .with_min_len(4096)
                        .all(|i| {
                            let (mut a, mut b) = (Vec::new(), Vec::new());
                            axis_row(ax, i, s, cutoff, &mut a);
                            axis_row(ax, i + k, rep.0, cutoff, &mut b);
                            a.len() == b.len()
                                && a.iter()
                                    .zip(&b)
                                    .all(|(a, b)| a.0 == b.0 && (a.1 - b.1).abs() <= tol)
                        });
                    if ok {
                        found = Some((ri, k));
                        break;
                    }
                }
                let (ri, k) = match found {
                    Some(f) => f,
                    None => {
                        reps.push((s, 0, 0));
                        (reps.len() - 1, 0)
                    }
                };
                reps[ri].1 = reps[ri].1.min(k);
                reps[ri].2 = reps[ri].2.max(k);
                assign.insert(s.to_bits(), (ri, k));
            }
            let axis_ops: Vec<AxisOp> = reps
                .par_iter()
                .map(|&(s, kmin, kmax)| {
                    AxisOp::build(ax, s, kmin, ax.count as isize - 1 + kmax, cutoff)
                })
                .collect::<CoreResult<_>>()?;
            for c in 0..n_ch {
                ch_op[c * d + j] = assign[&shifts[c * d + j].to_bits()];
            }
            ops.push(axis_ops);
        }
        // classes = distinct operator tuples
        let mut class_of: HashMap<Vec<usize>, usize> = HashMap::new();
        let mut classes: Vec<Vec<usize>> = Vec::new();
        for c in 0..n_ch {
            let key: Vec<usize> = (0..d).map(|j| ch_op[c * d + j].0).collect();
            if !class_of.contains_key(&key) {
                class_of.insert(key.clone(), classes.len());
                classes.push(key);
            }
        }
        // Sort by (op of axis d-1, op of axis d-2, ...): passes run last axis first, so
        // consecutive classes share the longest prefix of partial convolutions.
        classes.sort_by(|a, b| a.iter().rev().cmp(b.iter().rev()));
        for (i, k) in classes.iter().enumerate() {
            class_of.insert(k.clone(), i);
        }
        let mut choice_class = Vec::with_capacity(n_ch);
        let mut choice_base = Vec::with_capacity(n_ch);
        for c in 0..n_ch {
            let key: Vec<usize> = (0..d).map(|j| ch_op[c * d + j].0).collect();
            let cl = class_of[&key];
            let mut stride = 1isize;
            let mut base = 0isize;
            for j in (0..d).rev() {
                let op = &ops[j][key[j]];
                base += (ch_op[c * d + j].1 - op.row0) * stride;
                stride *= op.n_rows as isize;
            }
            choice_class.push(cl);
            choice_base.push(base);
        }
        let sep = sep_max(&ops, &classes, &ch_op, d, n_u, n_w);
        Ok(Plan {
            axes,
            n_u,
            n_w,
            ops,
            classes,
            choice_class,
            choice_base,
            sep,
            use_sep: true,
        })
    }

    /// Whether the max over inputs runs as the separable filter (inputs form a box).
    pub fn separable_max(&self) -> bool {
        self.sep.is_some() && self.use_sep
    }

    /// Turns the separable max off (or back on): the per-input max gives bit-identical
    /// values and policies, so this only changes speed and memory (benches, tests).
    #[doc(hidden)]
    pub fn set_separable_max(&mut self, on: bool) {
        self.use_sep = on;
    }

    pub fn n_cells(&self) -> usize {
        self.axes.iter().map(|a| a.count).product()
    }

    pub fn n_classes(&self) -> usize {
        self.classes.len()
    }

    fn class_shape(&self, cl: usize) -> Vec<usize> {
        (0..self.axes.len())
            .map(|j| self.ops[j][self.classes[cl][j]].n_rows)
            .collect()
    }

    /// Shape after the passes of axes d-1 ..= a of class `cl`.
    fn level_shape(&self, cl: usize, level: usize) -> Vec<usize> {
        let d = self.axes.len();
        (0..d)
            .map(|j| {
                if j >= d - 1 - level {
                    self.ops[j][self.classes[cl][j]].n_rows
                } else {
                    self.axes[j].count
                }
            })
            .collect()
    }

    /// Working memory of `run` in bytes, outputs excluded.
    pub fn working_bytes(&self) -> u64 {
        if self.separable_max() {
            return self.sep_chunks().1 as u64 * self.sep_scratch_len() as u64 * 8;
        }
        let d = self.axes.len();
        let mut total = 0u64;
        for cl in 0..self.classes.len() {
            total += shape_len(&self.class_shape(cl)) as u64 * 8;
        }
        for level in 0..d.saturating_sub(1) {
            let m = (0..self.classes.len())
                .map(|cl| shape_len(&self.level_shape(cl, level)))
                .max()
                .unwrap_or(0);
            total += m as u64 * 8;
        }
        total
    }

    /// Finite-horizon safety (target None) or reach-avoid value iteration.
    ///
    /// `safe`, `target`: one flag per state (n_cells + 1, the sink's flag is ignored: the
    /// sink is never safe nor a target). `values`: (horizon + 1) × n_states when
    /// `keep_all`, else n_states (step 0 only). `policy`: horizon × n_states.
    /// `cancel` runs before every step; `true` aborts with `CoreError::Interrupted` (Ctrl-C).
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
        let n_cells = self.n_cells();
        let rec = Recursion {
            problem: Problem {
                safe,
                target,
                horizon,
            },
            n_states: n_cells + 1,
            sink: Some(n_cells),
            keep_all,
        };
        rec.check(self.n_u, values, policy)?;
        let d = self.axes.len();
        let counts: Vec<usize> = self.axes.iter().map(|a| a.count).collect();
        let what = "the structured engine's buffers";
        let sep = self.sep.as_ref().filter(|_| self.use_sep);
        let mut sep_scratch: Vec<SepScratch> = match sep {
            Some(_) => (0..self.sep_chunks().1)
                .map(|_| self.sep_scratch())
                .collect::<CoreResult<_>>()?,
            None => Vec::new(),
        };
        let n_arrays = if sep.is_some() { 0 } else { self.classes.len() };
        let mut class_arrays: Vec<Vec<f64>> = (0..n_arrays)
            .map(|cl| try_zeroed(shape_len(&self.class_shape(cl)), what))
            .collect::<CoreResult<_>>()?;
        let n_bufs = if sep.is_some() {
            0
        } else {
            d.saturating_sub(1)
        };
        let mut bufs: Vec<Vec<f64>> = (0..n_bufs)
            .map(|level| {
                let m = (0..self.classes.len())
                    .map(|cl| shape_len(&self.level_shape(cl, level)))
                    .max()
                    .unwrap_or(0);
                try_zeroed(m, what)
            })
            .collect::<CoreResult<_>>()?;
        let mut step = |_k: usize, next: &[f64], cur: &mut [f64], pol_k: &mut [P]| {
            let v_grid = &next[..n_cells];
            if let Some(sp) = sep {
                self.step_sep(sp, v_grid, safe, target, cur, pol_k, &mut sep_scratch);
                return;
            }
            // partial convolutions, depth-first over the sorted classes
            let mut prev: Option<&Vec<usize>> = None;
            for cl in 0..self.classes.len() {
                let key = &self.classes[cl];
                let first = match prev {
                    None => 0,
                    Some(p) => (0..d)
                        .find(|&lv| p[d - 1 - lv] != key[d - 1 - lv])
                        .unwrap_or(d),
                };
                prev = Some(key);
                for level in first..d {
                    let a = d - 1 - level;
                    let op = &self.ops[a][key[a]];
                    let in_shape = if level == 0 {
                        counts.clone()
                    } else {
                        self.level_shape(cl, level - 1)
                    };
                    let out_len = shape_len(&self.level_shape(cl, level));
                    if level == d - 1 {
                        let out = &mut class_arrays[cl][..out_len];
                        let input: &[f64] = if level == 0 { v_grid } else { &bufs[level - 1] };
                        pass(op, input, &in_shape, a, out);
                    } else if level == 0 {
                        pass(op, v_grid, &in_shape, a, &mut bufs[0][..out_len]);
                    } else {
                        let (lo, hi) = bufs.split_at_mut(level);
                        pass(op, &lo[level - 1], &in_shape, a, &mut hi[0][..out_len]);
                    }
                }
            }
            self.bellman(&class_arrays, safe, target, cur, pol_k);
        };
        rec.run(&mut step, values, policy, cancel)
    }

    /// Axis-0 planes per work chunk and the number of chunks of the separable step: one
    /// per thread, as long as a chunk is at least twice the (stencil width + window − 2)
    /// planes it recomputes at its lower edge.
    fn sep_chunks(&self) -> (usize, usize) {
        let op0 = &self.ops[0][self.classes[0][0]];
        let n0 = self.axes[0].count;
        let halo = op0.w + (op0.n_rows - n0);
        let want = rayon::current_num_threads().max(1);
        let n_chunks = (n0 / (2 * halo.max(1))).clamp(1, want);
        let ppc = n0.div_ceil(n_chunks);
        (ppc, n0.div_ceil(ppc))
    }

    /// Plane sizes of the separable step: grid plane P (axes 1 ..), extended plane PB
    /// (class rows on axes 1 ..), the B ring's length (axis-0 stencil width + 1: the
    /// axis-0 pass makes two C planes at a time) and the window's length.
    fn sep_sizes(&self) -> (usize, usize, usize, usize) {
        let key = &self.classes[0];
        let d = self.axes.len();
        let p: usize = (1..d).map(|j| self.axes[j].count).product();
        let pb: usize = (1..d).map(|j| self.ops[j][key[j]].n_rows).product();
        let op0 = &self.ops[0][key[0]];
        (
            p,
            pb,
            op0.w + AX0_PLANES - 1,
            op0.n_rows - self.axes[0].count + 1,
        )
    }

    fn sep_scratch_len(&self) -> usize {
        let (p, pb, w0, ring) = self.sep_sizes();
        let vh = self.sep.as_ref().map_or(0, |sp| {
            sp.sets.iter().map(|st| st.len() + 1).max().unwrap_or(0) * pb
        });
        let cr = ring + AX0_PLANES - 1;
        w0 * pb
            + cr * pb
            + cr * p
            + self.sep_z_len()
            + 2 * pb
            + vh
            + (2 + 2 * AX0_PLANES) * self.n_u
    }

    /// Whether the in-plane maxima and the output lines run inside the axis-0 pass, row by
    /// row along axis 1 (see `sep_chunk`): 3-D (a 2-D plane is one line) and at most
    /// `FUSE_MAX_SET` offsets on axis 1 (maxed directly over that many rows; wider sets
    /// keep van Herk on whole planes).
    fn sep_fused(&self) -> bool {
        self.axes.len() == 3
            && self
                .sep
                .as_ref()
                .is_some_and(|sp| sp.sets[1].len() <= FUSE_MAX_SET)
    }

    /// Length of the fused path's ring of rows maxed along axis 2: per plane of an
    /// axis-0 group, the rows max(S_1) − min(S_1) + 1 that one row of Y needs.
    fn sep_z_len(&self) -> usize {
        match self.sep.as_ref() {
            Some(sp) if self.sep_fused() => {
                let s1 = &sp.sets[1];
                let z_len: usize = (2..self.axes.len()).map(|j| self.axes[j].count).product();
                AX0_PLANES * (s1[s1.len() - 1] - s1[0] + 1) * z_len
            }
            _ => 0,
        }
    }

    fn sep_scratch(&self) -> CoreResult<SepScratch> {
        let (p, pb, w0, ring) = self.sep_sizes();
        let what = "the structured engine's buffers";
        Ok(SepScratch {
            b1: try_zeroed(w0 * pb, what)?,
            c: try_zeroed((ring + AX0_PLANES - 1) * pb, what)?,
            y: try_zeroed((ring + AX0_PLANES - 1) * p, what)?,
            z: try_zeroed(self.sep_z_len(), what)?,
            ta: try_zeroed(pb, what)?,
            tb: try_zeroed(pb, what)?,
            vh: Vec::new(),
            offs: vec![0; self.n_u],
            yoffs: vec![0; self.sep.as_ref().map_or(0, |sp| sp.sets[0].len())],
            offs0: vec![0; AX0_PLANES * self.n_u],
            yoffs0: vec![0; AX0_PLANES * self.sep.as_ref().map_or(0, |sp| sp.sets[0].len())],
        })
    }

    /// One Bellman step through the separable max (inputs form a box, see `SepMax`).
    ///
    /// ORDER. Q_u(x) = C(x + u), C = K ∗ V the complete separable convolution (all axes).
    /// The max must come after all of it: a max along one axis does not commute with a
    /// convolution along another (Σ_t k_t max_u f ≥ max_u Σ_t k_t f, strictly in general).
    /// Once C is complete, max_{u ∈ S_0×…×S_{d−1}} C(x + u) = max_{u_0} max_{u_1} … C(x + u)
    /// (a max over a product set is the iterated max), so per axis-0 plane p:
    ///   B(q)  = V plane q convolved along axes d−1 … 1          (the engine's first passes)
    ///   C(p)  = Σ_t k0_t(p) · B(p + base + t)                     (the axis-0 pass)
    ///   Y(p)  = C(p) maxed along axes d−1 … 1 over S_{d−1} … S_1 (in-plane, `max_pass`)
    ///   best(x_0) = max over o ∈ S_0 of Y(x_0 + o)
    /// streamed in increasing p with rings of the last w_0 B planes and the last window of
    /// C and Y planes, so a chunk reads V and writes values and policy once; the rest stays
    /// in per-thread buffers. C has the same bits as the per-input engine's class array
    /// (same operators, same order of the sums, `pass_impl`), and best is the max of the
    /// same finite set of numbers ≥ +0.0, so best is bit-identical too.
    ///
    /// TIE RULE, exactly: the policy is the smallest input index u with
    /// C(x + u) ≥ best − TIE_TOL. A separable max cannot carry that index (the threshold
    /// depends on the global best), so it is recovered per line by scanning the inputs in
    /// index order against the C ring and stopping when every lane is resolved; unsafe and
    /// target lanes start resolved. Some u attains best, so every lane is resolved.
    #[allow(clippy::too_many_arguments)]
    fn step_sep<P: PolicyInt>(
        &self,
        sp: &SepMax,
        v_grid: &[f64],
        safe: &[bool],
        target: Option<&[bool]>,
        cur: &mut [f64],
        pol: &mut [P],
        scratch: &mut [SepScratch],
    ) {
        let n_cells = self.n_cells();
        let (p, ..) = self.sep_sizes();
        let (ppc, _) = self.sep_chunks();
        cur[n_cells] = 0.0;
        pol[n_cells] = P::default();
        cur[..n_cells]
            .par_chunks_mut(ppc * p)
            .zip(pol[..n_cells].par_chunks_mut(ppc * p))
            .zip(scratch.par_iter_mut())
            .enumerate()
            .for_each(|(ci, ((vals, pols), sc))| {
                let x_lo = ci * ppc;
                let x_hi = x_lo + vals.len() / p;
                self.sep_chunk(sp, v_grid, safe, target, x_lo, x_hi, vals, pols, sc);
            });
    }

    /// Output planes x_lo .. x_hi of `step_sep` on the calling thread.
    #[allow(clippy::too_many_arguments)]
    fn sep_chunk<P: PolicyInt>(
        &self,
        sp: &SepMax,
        v_grid: &[f64],
        safe: &[bool],
        target: Option<&[bool]>,
        x_lo: usize,
        x_hi: usize,
        vals: &mut [f64],
        pols: &mut [P],
        sc: &mut SepScratch,
    ) {
        let d = self.axes.len();
        let key = &self.classes[0];
        let (p, pb, wr, ring) = self.sep_sizes();
        let n: Vec<usize> = self.axes.iter().map(|a| a.count).collect();
        let r: Vec<usize> = (0..d).map(|j| self.ops[j][key[j]].n_rows).collect();
        let op0 = &self.ops[0][key[0]];
        let (n0, nr0, w0) = (n[0], r[0], op0.w);
        let base0 = op0.row0 + op0.c;
        let l = n[d - 1];
        // in-plane shapes before each conv step (axes d−1 … 1 turn n_j into r_j) and
        // before each max step (r_j back into n_j)
        let mut conv_shapes = vec![n[1..].to_vec()];
        let mut max_shapes = vec![r[1..].to_vec()];
        for j in (1..d).rev() {
            let mut sh = conv_shapes.last().unwrap().clone();
            sh[j - 1] = r[j];
            conv_shapes.push(sh);
            let mut sh = max_shapes.last().unwrap().clone();
            sh[j - 1] = n[j];
            max_shapes.push(sh);
        }
        let mut stride_c = vec![1usize; d];
        for j in (1..d - 1).rev() {
            stride_c[j] = stride_c[j + 1] * r[j + 1];
        }
        let SepScratch {
            b1,
            c,
            y,
            z,
            ta,
            tb,
            vh,
            offs,
            yoffs,
            offs0,
            yoffs0,
        } = sc;
        let m = d - 1;
        // C and Y rings: AX0_PLANES − 1 planes more than the window (a group's later
        // planes are made before the first one's output lines read the window)
        let cr = ring + AX0_PLANES - 1;
        let fused = self.sep_fused();
        // fused path: slabs of C along axis 1 (sl values each), maxed along axes 2 … into
        // z_len values, a ring of zr of them per plane of the group
        let sl = pb / r[1];
        let z_len = p / n[1];
        let s1 = &sp.sets[1];
        let zr = s1[s1.len() - 1] - s1[0] + 1;
        // output line `line` of plane x, from the C and Y rings (`offs0`, `yoffs0`: the
        // plane's first line in them)
        #[allow(clippy::too_many_arguments)]
        let out_line = |c: &[f64],
                        y: &[f64],
                        offs: &mut [usize],
                        yoffs: &mut [usize],
                        offs0: &[usize],
                        yoffs0: &[usize],
                        x: usize,
                        line: usize,
                        vals: &mut [f64],
                        pols: &mut [P]| {
            let f = x * p + line * l;
            let mut rem = line;
            let mut line_c = 0;
            for j in (1..d - 1).rev() {
                line_c += (rem % n[j]) * stride_c[j];
                rem /= n[j];
            }
            for (of, &ob) in offs.iter_mut().zip(offs0.iter()) {
                *of = ob + line_c;
            }
            for (yo, &yb) in yoffs.iter_mut().zip(yoffs0.iter()) {
                *yo = yb + line * l;
            }
            let o = f - x_lo * p;
            simd::sep_line(
                c,
                offs,
                y,
                yoffs,
                &safe[f..f + l],
                &mut vals[o..o + l],
                &mut pols[o..o + l],
            );
            if let Some(t) = target {
                // target lanes: value 1, input 0 (v·0 + 1 = 1, v·1 + 0 = v)
                for ((v, pu), &g) in vals[o..o + l]
                    .iter_mut()
                    .zip(pols[o..o + l].iter_mut())
                    .zip(&t[f..f + l])
                {
                    let gf = g as u8 as f64;
                    *v = *v * (1.0 - gf) + gf;
                    if g {
                        *pu = P::default();
                    }
                }
            }
        };
        let (n_u, n_s0) = (self.n_u, sp.sets[0].len());
        let mut next_q = (x_lo as isize + base0).max(0) as usize;
        let end = x_hi + ring - 1;
        let mut pl = x_lo;
        while pl < end {
            let last = (pl + AX0_PLANES - 1).min(end - 1);
            if w0 > 0 {
                let q_hi = (last as isize + base0 + w0 as isize - 1).min(n0 as isize - 1);
                while next_q as isize <= q_hi {
                    let q = next_q;
                    let dst = &mut b1[(q % wr) * pb..(q % wr + 1) * pb];
                    chain(
                        m,
                        &v_grid[q * p..(q + 1) * p],
                        dst,
                        ta,
                        tb,
                        |k| shape_len(&conv_shapes[k + 1]),
                        |k, src, out| {
                            let j = d - 1 - k;
                            pass_serial(&self.ops[j][key[j]], src, &conv_shapes[k], j - 1, out)
                        },
                    );
                    next_q += 1;
                }
            }
            // axis-0 pass: C(p) = Σ_t k0_t(p) · B(p + base0 + t) over the in-grid planes with
            // a nonzero coefficient, in increasing t (as `pass_impl`). AX0_PLANES planes
            // pl + j run together: B plane q is tap q − pl − j − base0 of plane pl + j, so
            // each sum still takes its taps in increasing t; a tap a plane lacks gets
            // coefficient 0.0 there, whose product with a finite B is ±0.0 and leaves the
            // sum (≥ +0.0, never −0.0) unchanged.
            let coef0 = |p_out: usize, q: isize| -> f64 {
                let t = q - p_out as isize - base0;
                if t >= 0 && (t as usize) < w0 {
                    op0.coef[t as usize * nr0 + p_out]
                } else {
                    0.0
                }
            };
            if last + 1 - pl == AX0_PLANES {
                let mut taps: Vec<([f64; AX0_PLANES], &[f64])> =
                    Vec::with_capacity(w0 + AX0_PLANES - 1);
                for q in pl as isize + base0..pl as isize + base0 + (w0 + AX0_PLANES - 1) as isize {
                    if q < 0 || q >= n0 as isize {
                        continue;
                    }
                    let ks: [f64; AX0_PLANES] = std::array::from_fn(|j| coef0(pl + j, q));
                    if ks.iter().all(|&k| k == 0.0) {
                        continue;
                    }
                    let qs = q as usize % wr;
                    taps.push((ks, &b1[qs * pb..(qs + 1) * pb]));
                }
                if !fused {
                    // the group's planes are consecutive, so distinct slots of the C ring
                    let mut slots: Vec<Option<&mut [f64]>> = c.chunks_mut(pb).map(Some).collect();
                    let dsts: [&mut [f64]; AX0_PLANES] =
                        std::array::from_fn(|j| slots[(pl + j) % cr].take().unwrap());
                    simd::conv_planes(dsts, &taps);
                } else {
                    // FUSED (3-D): the group's C planes row by row along axis 1, and while
                    // a row is in L1 its max along axis 2 (Z row i), the rows of Y it
                    // completes (Y row x = max over k ∈ S_1 of Z row x + k, once row
                    // x + max(S_1) is made) and the output lines those complete. Same sums
                    // as the whole-plane pass (each entry's taps in the same order), a max
                    // is exact, and an output line reads only C rows ≤ x + max(S_1) and Y
                    // row x of planes ≤ its group plane: all made by then.
                    let s1_hi = s1[s1.len() - 1];
                    // per group plane j with an output plane x = pl + j + 1 − ring: its
                    // first line in the rings (once per plane: a division each)
                    let mut outs = [false; AX0_PLANES];
                    for (j, out) in outs.iter_mut().enumerate() {
                        let q = pl + j;
                        if q + 1 < x_lo + ring {
                            continue;
                        }
                        *out = true;
                        let x = q + 1 - ring;
                        for (ob, (&c0, &cr_)) in offs0[j * n_u..(j + 1) * n_u]
                            .iter_mut()
                            .zip(sp.ch0.iter().zip(&sp.ch_rest))
                        {
                            *ob = ((x + c0) % cr) * pb + cr_;
                        }
                        for (yb, &o0) in
                            yoffs0[j * n_s0..(j + 1) * n_s0].iter_mut().zip(&sp.sets[0])
                        {
                            *yb = ((x + o0) % cr) * p;
                        }
                    }
                    let mut taps_i: Vec<([f64; AX0_PLANES], &[f64])> =
                        Vec::with_capacity(taps.len());
                    for i in 0..r[1] {
                        if i % FUSE_BAND == 0 {
                            // C rows i .. i + FUSE_BAND in one call (long sweeps)
                            let (lo, hi) = (i * sl, (i + FUSE_BAND).min(r[1]) * sl);
                            taps_i.clear();
                            taps_i.extend(taps.iter().map(|&(ks, src)| (ks, &src[lo..hi])));
                            simd::conv_planes(group_rows(c, pb, cr, pl, lo, hi), &taps_i);
                        }
                        if i < s1[0] || i > n[1] - 1 + s1_hi {
                            continue; // no row of Y reads this one
                        }
                        let (lo, hi) = (i * sl, (i + 1) * sl);
                        for j in 0..AX0_PLANES {
                            let cs = ((pl + j) % cr) * pb;
                            let row = &c[cs + lo..cs + hi];
                            let zs = (j * zr + i % zr) * z_len;
                            max_rows(
                                &mut z[zs..zs + z_len],
                                sp.sets[2].iter().map(|&k| &row[k..k + z_len]),
                            );
                            let Some(x) = i.checked_sub(s1_hi) else {
                                continue;
                            };
                            let ys = ((pl + j) % cr) * p + x * z_len;
                            max_rows(
                                &mut y[ys..ys + z_len],
                                s1.iter().map(|&k| {
                                    let zk = (j * zr + (x + k) % zr) * z_len;
                                    &z[zk..zk + z_len]
                                }),
                            );
                            if outs[j] {
                                out_line(
                                    c,
                                    y,
                                    offs,
                                    yoffs,
                                    &offs0[j * n_u..(j + 1) * n_u],
                                    &yoffs0[j * n_s0..(j + 1) * n_s0],
                                    pl + j + 1 - ring,
                                    x,
                                    vals,
                                    pols,
                                );
                            }
                        }
                    }
                }
            } else {
                // the chunk's last planes, fewer than a group: one at a time
                let mut taps: Vec<(f64, &[f64])> = Vec::with_capacity(w0);
                for p_out in pl..=last {
                    taps.clear();
                    for q in p_out as isize + base0..p_out as isize + base0 + w0 as isize {
                        if q < 0 || q >= n0 as isize {
                            continue;
                        }
                        let cf = coef0(p_out, q);
                        if cf == 0.0 {
                            continue;
                        }
                        let qs = q as usize % wr;
                        taps.push((cf, &b1[qs * pb..(qs + 1) * pb]));
                    }
                    let cs = p_out % cr;
                    simd::conv(&mut c[cs * pb..(cs + 1) * pb], &taps);
                }
            }
            let y_done = fused && last + 1 - pl == AX0_PLANES;
            for pl in pl..=last {
                let cs = pl % cr;
                if y_done {
                    continue; // Y and the output lines made slab by slab above
                }
                {
                    chain(
                        m,
                        &c[cs * pb..(cs + 1) * pb],
                        &mut y[(pl % cr) * p..(pl % cr + 1) * p],
                        ta,
                        tb,
                        |k| shape_len(&max_shapes[k + 1]),
                        |k, src, out| {
                            let j = d - 1 - k;
                            max_pass(&sp.sets[j], src, &max_shapes[k], j - 1, n[j], out, vh)
                        },
                    );
                }
                if pl + 1 < x_lo + ring {
                    continue;
                }
                // output plane x: Y and C planes x .. x + ring are in the rings
                let x = pl + 1 - ring;
                // the planes' starts in the rings, once per plane (a division each)
                let (offs0, yoffs0) = (&mut offs0[..n_u], &mut yoffs0[..n_s0]);
                for (ob, (&c0, &cr_)) in offs0.iter_mut().zip(sp.ch0.iter().zip(&sp.ch_rest)) {
                    *ob = ((x + c0) % cr) * pb + cr_;
                }
                for (yb, &o0) in yoffs0.iter_mut().zip(&sp.sets[0]) {
                    *yb = ((x + o0) % cr) * p;
                }
                for line in 0..p / l {
                    out_line(c, y, offs, yoffs, offs0, yoffs0, x, line, vals, pols);
                }
            }
            pl = last + 1;
        }
    }

    /// Max over inputs of min over internal inputs, TIE RULE, masks; writes one step.
    fn bellman<P: PolicyInt>(
        &self,
        class_arrays: &[Vec<f64>],
        safe: &[bool],
        target: Option<&[bool]>,
        cur: &mut [f64],
        pol: &mut [P],
    ) {
        let d = self.axes.len();
        let n_cells = self.n_cells();
        let l = self.axes[d - 1].count;
        let (n_u, n_w) = (self.n_u, self.n_w);
        // per class: strides of the non-last axes
        let class_strides: Vec<Vec<usize>> = (0..self.classes.len())
            .map(|cl| {
                let sh = self.class_shape(cl);
                let mut st = vec![1usize; d];
                for j in (0..d - 1).rev() {
                    st[j] = st[j + 1] * sh[j + 1];
                }
                st
            })
            .collect();
        let chunk = if d >= 2 { l * (4096 / l).max(1) } else { 4096 };
        cur[n_cells] = 0.0;
        pol[n_cells] = P::default();
        let (cur_cells, pol_cells) = (&mut cur[..n_cells], &mut pol[..n_cells]);
        cur_cells
            .par_chunks_mut(chunk)
            .zip(pol_cells.par_chunks_mut(chunk))
            .enumerate()
            .for_each_init(
                || {
                    (
                        vec![0.0f64; 0],
                        vec![0.0f64; 0],
                        vec![0.0f64; 0],
                        vec![0.0f64; 0],
                        vec![0usize; 0],
                    )
                },
                |(best, qmin, thr, idx, line_base), (ci, (vals, pols))| {
                    let f0 = ci * chunk;
                    let f1 = f0 + vals.len();
                    let mut f = f0;
                    while f < f1 {
                        let line = f / l;
                        let x_last = f % l;
                        let len = (l - x_last).min(f1 - f);
                        // multi-index of the line
                        line_base.clear();
                        line_base.resize(self.classes.len(), 0);
                        let mut rem = line;
                        for j in (0..d - 1).rev() {
                            let xj = rem % self.axes[j].count;
                            rem /= self.axes[j].count;
                            for (cl, b) in line_base.iter_mut().enumerate() {
                                *b += xj * class_strides[cl][j];
                            }
                        }
                        let src = |ch: usize| -> &[f64] {
                            let cl = self.choice_class[ch];
                            let start = (line_base[cl] + x_last) as isize + self.choice_base[ch];
                            &class_arrays[cl][start as usize..start as usize + len]
                        };
                        best.clear();
                        best.resize(len, f64::NEG_INFINITY);
                        if n_w > 1 {
                            qmin.clear();
                            qmin.resize(n_u * len, f64::INFINITY);
                            for u in 0..n_u {
                                let q = &mut qmin[u * len..(u + 1) * len];
                                for w in 0..n_w {
                                    simd::vmin(q, src(u * n_w + w));
                                }
                                simd::vmax(best, q);
                            }
                        } else {
                            for u in 0..n_u {
                                simd::vmax(best, src(u));
                            }
                        }
                        // index as f64 lanes: compare and blend stay in one lane width
                        thr.clear();
                        thr.extend(best.iter().map(|b| b - TIE_TOL));
                        // forward over the inputs: the first one within the window wins;
                        // stop once every lane has one (often after a few inputs)
                        let unset = n_u as f64;
                        idx.clear();
                        idx.resize(len, unset);
                        for u in 0..n_u {
                            let q: &[f64] = if n_w > 1 {
                                &qmin[u * len..(u + 1) * len]
                            } else {
                                src(u)
                            };
                            simd::tie_first(idx, thr, q, u as f64, unset);
                            if u % 2 == 1 && u + 1 < n_u && simd::all_below(idx, unset) {
                                break;
                            }
                        }
                        let o = f - f0;
                        for i in 0..len {
                            let s = f + i;
                            let (v, p) = match target {
                                Some(t) if t[s] => (1.0, 0),
                                // clamped like the sparse engine (sums of kept entries may exceed 1 by an ulp)
                                _ if safe[s] => (best[i].clamp(0.0, 1.0), idx[i] as usize),
                                _ => (0.0, 0),
                            };
                            vals[o + i] = v;
                            pols[o + i] = P::from_usize(p);
                        }
                        f += len;
                    }
                },
            );
    }
}

/// Lines ahead of the one convolved whose input the last-axis pass prefetches.
const PREFETCH_LINES: usize = 2;

/// C planes per axis-0 sweep of the separable step: each block of a B plane loaded from
/// the ring (L2 or L3, not L1) serves this many outputs. Measured at 150³ on one thread:
/// 2 planes −12 % CPU time against 1, 4 and 8 a few % more (8 kept).
const AX0_PLANES: usize = 8;

/// Largest axis-1 offset set whose max runs inside the axis-0 pass (`Plan::sep_fused`).
const FUSE_MAX_SET: usize = 4;

/// Rows along axis 1 per call of the fused path's axis-0 pass.
const FUSE_BAND: usize = 8;

/// Entries lo .. hi of the C ring's planes pl .. pl + AX0_PLANES (slots modulo `cr`,
/// planes of `pb` values; `cr` ≥ AX0_PLANES, so the slots are distinct).
fn group_rows(
    c: &mut [f64],
    pb: usize,
    cr: usize,
    pl: usize,
    lo: usize,
    hi: usize,
) -> [&mut [f64]; AX0_PLANES] {
    let mut rows: [Option<&mut [f64]>; AX0_PLANES] = Default::default();
    for (slot, plane) in c.chunks_mut(pb).enumerate() {
        let j = (slot + cr - pl % cr) % cr;
        if j < AX0_PLANES {
            rows[j] = Some(&mut plane[lo..hi]);
        }
    }
    rows.map(|r| r.expect("group_rows: a slot per plane"))
}

/// Per-chunk buffers of the separable step (see `Plan::step_sep`).
struct SepScratch {
    /// Ring of the last w_0 planes convolved along axes 1 …
    b1: Vec<f64>,
    /// Rings of the complete convolution C and of its in-plane max Y, one window plus
    /// one axis-0 group long.
    c: Vec<f64>,
    y: Vec<f64>,
    /// The fused path's ring of C slabs maxed along axes 2 … (`Plan::sep_z_len`).
    z: Vec<f64>,
    /// Ping-pong planes of the in-plane passes, van Herk rows; per input its line's start
    /// in the C ring, per axis-0 offset its line's start in the Y ring.
    ta: Vec<f64>,
    tb: Vec<f64>,
    vh: Vec<f64>,
    offs: Vec<usize>,
    yoffs: Vec<usize>,
    /// The same for the output plane's first line.
    offs0: Vec<usize>,
    yoffs0: Vec<usize>,
}

/// Runs steps k = 0 .. m of `f(k, input, output)` from `src` to `dst` through the
/// ping-pong buffers; `out_len(k)` is the length step k writes.
fn chain(
    m: usize,
    src: &[f64],
    dst: &mut [f64],
    ta: &mut Vec<f64>,
    tb: &mut Vec<f64>,
    out_len: impl Fn(usize) -> usize,
    mut f: impl FnMut(usize, &[f64], &mut [f64]),
) {
    if m == 0 {
        dst.copy_from_slice(src);
        return;
    }
    let (mut a, mut b) = (ta, tb);
    for k in 0..m {
        let last = k + 1 == m;
        if k == 0 {
            if last {
                f(0, src, dst);
            } else {
                f(0, src, &mut a[..out_len(0)]);
            }
        } else if last {
            f(k, &a[..out_len(k - 1)], dst);
        } else {
            f(k, &a[..out_len(k - 1)], &mut b[..out_len(k)]);
            std::mem::swap(&mut a, &mut b);
        }
    }
}

struct SyncPtr(*mut f64);
// SAFETY: the pointer is only written through disjoint per-work-item ranges (the SAFETY
// comments at each use), and the buffer outlives the parallel loop that shares it.
unsafe impl Sync for SyncPtr {}
// SAFETY: as for Sync: no two threads touch the same element.
unsafe impl Send for SyncPtr {}

/// One 1-D pass along axis `a`: `in_shape[a]` is the grid's count on that axis, the output
/// has `op.n_rows` there; zero outside the grid (the sink's value).
fn pass(op: &AxisOp, input: &[f64], in_shape: &[usize], a: usize, out: &mut [f64]) {
    pass_impl(op, input, in_shape, a, out, true)
}

/// `pass` on the calling thread (the separable path runs one per worker).
fn pass_serial(op: &AxisOp, input: &[f64], in_shape: &[usize], a: usize, out: &mut [f64]) {
    pass_impl(op, input, in_shape, a, out, false)
}

/// Every output entry is Σ_t coef·input over the in-grid taps in increasing t, summed from
/// 0.0 with separate multiply and add (taps with coefficient 0 or outside the grid add
/// +0.0, which leaves a sum ≥ +0.0 unchanged): the same bits whether `par` or not, and the
/// same as the kernel's row sums up to summation order.
fn pass_impl(op: &AxisOp, input: &[f64], in_shape: &[usize], a: usize, out: &mut [f64], par: bool) {
    let d = in_shape.len();
    let n_in = in_shape[a] as isize;
    let nr = op.n_rows;
    let outer: usize = in_shape[..a].iter().product();
    let inner: usize = in_shape[a + 1..].iter().product();
    // A hard check (once per pass, not per element): the raw-pointer writes below rely
    // on it for staying inside `out`.
    assert_eq!(out.len(), outer * nr * inner, "pass: output length");
    if op.w == 0 {
        out.fill(0.0);
        return;
    }
    let base = op.row0 + op.c;
    let ptr = SyncPtr(out.as_mut_ptr());
    let ptr = &ptr;
    if a == d - 1 {
        // Work items are (line, block of rows), so a single long line (1-D grids) is
        // split across threads too.
        const BLK: usize = 4096;
        // rows at each end of a line that may read outside the grid (one vector block)
        const EDGE: usize = 8;
        let n_in_u = n_in as usize;
        let nblk = nr.div_ceil(BLK);
        let w = op.w;
        // Rows whose taps leave the grid read a copy of the line padded with zeros: the
        // taps outside add coef · 0.0 = +0.0, which leaves the sum (never −0.0, it starts
        // at +0.0) unchanged, so every row runs in the vector sweep with the same bits as
        // a sum over the in-grid taps only.
        let body = |pad: &mut Vec<f64>, it: usize| {
            let o = it / nblk;
            let b0 = (it % nblk) * BLK;
            let b1 = (b0 + BLK).min(nr);
            // SAFETY: work item (o, block) alone writes out[o, b0..b1].
            let oline = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(o * nr + b0), b1 - b0) };
            let iline = &input[o * n_in_u..(o + 1) * n_in_u];
            // the input comes from memory (the value array): ask for the line PREFETCH_LINES
            // ahead while this one is convolved
            if it % nblk == 0 && o + PREFETCH_LINES < outer {
                simd::prefetch(
                    &input[(o + PREFETCH_LINES) * n_in_u..(o + PREFETCH_LINES + 1) * n_in_u],
                );
            }
            // rows b0 .. b1 read the columns c_lo .. c_lo + span
            let len = b1 - b0;
            let span = len + w - 1;
            let c_lo = b0 as isize + base;
            let in_grid = |c0: isize, n: usize| c0 >= 0 && c0 + n as isize <= n_in;
            // columns c0 .. c0 + n of the line, zero outside the grid
            let padded = |pad: &mut Vec<f64>, c0: isize, n: usize| {
                pad.clear();
                pad.resize(n, 0.0);
                let lo = c0.max(0);
                let hi = (c0 + n as isize).min(n_in);
                if lo < hi {
                    pad[(lo - c0) as usize..(hi - c0) as usize]
                        .copy_from_slice(&iline[lo as usize..hi as usize]);
                }
            };
            if in_grid(c_lo, span) {
                simd::conv_v(
                    oline,
                    &op.coef[b0..],
                    nr,
                    &iline[c_lo as usize..][..span],
                    w,
                );
            } else if len >= 3 * EDGE && in_grid(c_lo + EDGE as isize, span - 2 * EDGE) {
                // only the first and last EDGE rows read outside the grid: those from short
                // padded copies, the rest straight from the line (no copy of it)
                padded(pad, c_lo, EDGE + w - 1);
                simd::conv_v(&mut oline[..EDGE], &op.coef[b0..], nr, pad, w);
                simd::conv_v(
                    &mut oline[EDGE..len - EDGE],
                    &op.coef[b0 + EDGE..],
                    nr,
                    &iline[(c_lo + EDGE as isize) as usize..][..span - 2 * EDGE],
                    w,
                );
                padded(pad, c_lo + (len - EDGE) as isize, EDGE + w - 1);
                simd::conv_v(&mut oline[len - EDGE..], &op.coef[b1 - EDGE..], nr, pad, w);
            } else {
                padded(pad, c_lo, span);
                simd::conv_v(oline, &op.coef[b0..], nr, pad, w);
            }
        };
        if par {
            (0..outer * nblk)
                .into_par_iter()
                .with_min_len(16)
                .for_each_init(Vec::new, body);
        } else {
            let mut pad = Vec::new();
            (0..outer * nblk).for_each(|it| body(&mut pad, it));
        }
    } else {
        const BLK: usize = 1024;
        let nblk = inner.div_ceil(BLK);
        let body = |it: usize| {
            let o = it / nblk;
            let j0 = (it % nblk) * BLK;
            let len = BLK.min(inner - j0);
            let mut taps: Vec<(f64, &[f64])> = Vec::with_capacity(op.w);
            for r in 0..nr {
                // SAFETY: work item (o, block) alone writes out[o, r, j0..j0+len] for all r.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(ptr.0.add((o * nr + r) * inner + j0), len)
                };
                taps.clear();
                for t in 0..op.w {
                    let col = r as isize + base + t as isize;
                    if col < 0 || col >= n_in {
                        continue;
                    }
                    let c = op.coef[t * nr + r];
                    if c == 0.0 {
                        continue;
                    }
                    let s0 = (o * n_in as usize + col as usize) * inner + j0;
                    taps.push((c, &input[s0..s0 + len]));
                }
                simd::conv(dst, &taps);
            }
        };
        if par {
            (0..outer * nblk).into_par_iter().for_each(body);
        } else {
            (0..outer * nblk).for_each(body);
        }
    }
}

/// Max filter along axis `a` (serial): `out[.., x, ..] = max over k in set of
/// input[.., x + k, ..]`, x < n_out. Windows of 4 or more consecutive offsets use van Herk /
/// Gil–Werman (about 3 comparisons per sample whatever the window), smaller or gapped
/// sets compare directly (|set| − 1 per sample). Either way each output is one of its
/// inputs, the largest: a max is exact, so the order of the comparisons cannot change it.
fn max_pass(
    set: &[usize],
    input: &[f64],
    in_shape: &[usize],
    a: usize,
    n_out: usize,
    out: &mut [f64],
    vh: &mut Vec<f64>,
) {
    let outer: usize = in_shape[..a].iter().product();
    let inner: usize = in_shape[a + 1..].iter().product();
    let r = in_shape[a];
    assert_eq!(out.len(), outer * n_out * inner, "max_pass: output length");
    let m = set.len();
    let herk = m >= 4 && set[m - 1] - set[0] + 1 == m;
    if herk {
        vh.resize((m + 1) * inner, 0.0);
    }
    for o in 0..outer {
        let src = &input[o * r * inner..(o + 1) * r * inner];
        let dst = &mut out[o * n_out * inner..(o + 1) * n_out * inner];
        if herk {
            herk_rows(&src[set[0] * inner..], inner, m, n_out, dst, vh);
        } else {
            // row x of the output is the max of input rows x + k (rows of one value when
            // `inner` is 1: then the row loop runs once over the whole line)
            let (rows, len) = if inner == 1 {
                (1, n_out)
            } else {
                (n_out, inner)
            };
            for x in 0..rows {
                let drow = &mut dst[x * len..(x + 1) * len];
                let at = |k: usize| &src[(x + k) * inner..(x + k) * inner + len];
                max_rows(drow, set.iter().map(|&k| at(k)));
            }
        }
    }
}

/// dst = the elementwise max of the rows (at least one).
fn max_rows<'a>(dst: &mut [f64], mut rows: impl Iterator<Item = &'a [f64]>) {
    let first = rows.next().expect("max_rows: no rows");
    match rows.next() {
        None => dst.copy_from_slice(first),
        Some(second) => match rows.next() {
            None => simd::vmax2(dst, first, second),
            Some(third) => {
                // three at a time: one pass over dst instead of two
                simd::vmax3(dst, first, second, third);
                for r in rows {
                    simd::vmax(dst, r);
                }
            }
        },
    }
}

/// van Herk / Gil–Werman on rows of `inner` values: `dst` row x = max of `src` rows
/// x .. x + m. Output block [b, b + m) needs the suffix maxima of input rows b .. b + m
/// (one row each) and a running prefix max of rows b + m .. ; the window of x = b + i is
/// suffix i ∪ prefix i − 1. Rows read stay below n_out + m − 1 ≤ the rows of `src`.
fn herk_rows(src: &[f64], inner: usize, m: usize, n_out: usize, dst: &mut [f64], vh: &mut [f64]) {
    let row = |i: usize| &src[i * inner..(i + 1) * inner];
    let (suf, pre) = vh.split_at_mut(m * inner);
    let pre = &mut pre[..inner];
    let mut b = 0;
    while b < n_out {
        suf[(m - 1) * inner..].copy_from_slice(row(b + m - 1));
        for i in (0..m - 1).rev() {
            let (lo, hi) = suf.split_at_mut((i + 1) * inner);
            let si = &mut lo[i * inner..];
            si.copy_from_slice(row(b + i));
            simd::vmax(si, &hi[..inner]);
        }
        dst[b * inner..(b + 1) * inner].copy_from_slice(&suf[..inner]);
        for i in 1..m.min(n_out - b) {
            if i == 1 {
                pre.copy_from_slice(row(b + m));
            } else {
                simd::vmax(pre, row(b + m + i - 1));
            }
            let drow = &mut dst[(b + i) * inner..(b + i + 1) * inner];
            drow.copy_from_slice(&suf[i * inner..(i + 1) * inner]);
            simd::vmax(drow, pre);
        }
        b += m;
    }
}

/// Hot loops, compiled three times: baseline, AVX2 and AVX-512F (chosen at run time, the
/// crate is built for generic x86-64). IEEE add/mul/max/compare give the same bits
/// either way.
mod simd {
    use super::{PolicyInt, AX0_PLANES, TIE_TOL};

    macro_rules! dispatch {
        ($name:ident, $body:ident, ($($a:ident: $t:ty),*)) => {
            dispatch!($name, $body, ($($a: $t),*) -> ());
        };
        ($name:ident, $body:ident, ($($a:ident: $t:ty),*) -> $r:ty) => {
            #[inline]
            pub fn $name($($a: $t),*) -> $r {
                #[cfg(target_arch = "x86_64")]
                {
                    #[target_feature(enable = "avx512f")]
                    unsafe fn avx512($($a: $t),*) -> $r {
                        $body($($a),*)
                    }
                    #[target_feature(enable = "avx2")]
                    unsafe fn avx2($($a: $t),*) -> $r {
                        $body($($a),*)
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: the CPU supports AVX-512F (checked just above).
                        return unsafe { avx512($($a),*) };
                    }
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU supports AVX2 (checked just above).
                        return unsafe { avx2($($a),*) };
                    }
                }
                $body($($a),*)
            }
        };
    }

    #[inline(always)]
    fn vmax_b(best: &mut [f64], q: &[f64]) {
        for (b, &v) in best.iter_mut().zip(q) {
            *b = if v > *b { v } else { *b };
        }
    }
    #[inline(always)]
    fn vmax2_b(dst: &mut [f64], a: &[f64], b: &[f64]) {
        for ((d, &x), &y) in dst.iter_mut().zip(a).zip(b) {
            *d = if y > x { y } else { x };
        }
    }
    #[inline(always)]
    fn vmax3_b(dst: &mut [f64], a: &[f64], b: &[f64], c: &[f64]) {
        for (((d, &x), &y), &z) in dst.iter_mut().zip(a).zip(b).zip(c) {
            let m = if y > x { y } else { x };
            *d = if z > m { z } else { m };
        }
    }
    #[inline(always)]
    fn vmin_b(acc: &mut [f64], q: &[f64]) {
        for (a, &v) in acc.iter_mut().zip(q) {
            *a = if v < *a { v } else { *a };
        }
    }
    #[inline(always)]
    fn tie_first_b(idx: &mut [f64], thr: &[f64], q: &[f64], u: f64, unset: f64) {
        for ((ix, &t), &v) in idx.iter_mut().zip(thr).zip(q) {
            *ix = if v >= t && *ix == unset { u } else { *ix };
        }
    }
    #[inline(always)]
    fn all_below_b(idx: &[f64], unset: f64) -> bool {
        // no short-circuit: a branch-free max reduction vectorizes
        idx.iter()
            .fold(f64::NEG_INFINITY, |m, &v| if v > m { v } else { m })
            < unset
    }
    /// Lanes per register block: 8 AVX-512 accumulators, twice what hides the add latency
    /// (fewer loop trips per tap; measured ~5 % faster than 4 on the 215³ roofline).
    const LANES: usize = 64;
    /// dst = Σ_taps c·src in tap order, from 0.0 (no FMA contraction: Rust never fuses).
    #[inline(always)]
    fn conv_b(dst: &mut [f64], taps: &[(f64, &[f64])]) {
        let n = dst.len();
        let mut i = 0;
        while i + LANES <= n {
            let mut acc = [0.0f64; LANES];
            for &(c, s) in taps {
                let s = &s[i..i + LANES];
                for l in 0..LANES {
                    acc[l] += c * s[l];
                }
            }
            dst[i..i + LANES].copy_from_slice(&acc);
            i += LANES;
        }
        while i + 8 <= n {
            let mut acc = [0.0f64; 8];
            for &(c, s) in taps {
                let s = &s[i..i + 8];
                for l in 0..8 {
                    acc[l] += c * s[l];
                }
            }
            dst[i..i + 8].copy_from_slice(&acc);
            i += 8;
        }
        for j in i..n {
            let mut a = 0.0;
            for &(c, s) in taps {
                a += c * s[j];
            }
            dst[j] = a;
        }
    }
    /// Lanes per register block of `conv_planes_b`: one AVX-512 register per output.
    const LANES_K: usize = 8;
    /// K outputs from one pass over the sources: dst_j = Σ c_j·src, each in tap order from
    /// 0.0 (each source block is loaded once for all K).
    #[inline(always)]
    fn conv_k_b<const K: usize>(dst: [&mut [f64]; K], taps: &[([f64; K], &[f64])]) {
        let n = dst[0].len();
        for d in dst.iter() {
            assert_eq!(d.len(), n, "conv_planes: output lengths");
        }
        // a function, not a closure: inlined, it gets the caller's target features
        #[inline(always)]
        fn block<const K: usize>(dst: &mut [&mut [f64]; K], taps: &[([f64; K], &[f64])], i: usize) {
            let mut acc = [[0.0f64; LANES_K]; K];
            for &(ks, s) in taps {
                let s = &s[i..i + LANES_K];
                for j in 0..K {
                    for l in 0..LANES_K {
                        acc[j][l] += ks[j] * s[l];
                    }
                }
            }
            for j in 0..K {
                dst[j][i..i + LANES_K].copy_from_slice(&acc[j]);
            }
        }
        let mut dst = dst;
        let mut i = 0;
        while i + LANES_K <= n {
            block(&mut dst, taps, i);
            i += LANES_K;
        }
        if i < n && n >= LANES_K {
            // the last n − i entries as one block ending at n (the fused path's slabs are
            // rows, rarely a multiple of LANES_K): the entries it repeats get the same sums
            block(&mut dst, taps, n - LANES_K);
            i = n;
        }
        for x in i..n {
            let mut acc = [0.0f64; K];
            for &(ks, s) in taps {
                for j in 0..K {
                    acc[j] += ks[j] * s[x];
                }
            }
            for j in 0..K {
                dst[j][x] = acc[j];
            }
        }
    }
    #[inline(always)]
    fn conv_planes_b(dst: [&mut [f64]; AX0_PLANES], taps: &[([f64; AX0_PLANES], &[f64])]) {
        conv_k_b::<AX0_PLANES>(dst, taps)
    }
    /// As `conv_b` with one coefficient per output entry: tap t multiplies
    /// `coef[t * nr + i]` by `src[t + i]`.
    #[inline(always)]
    fn conv_v_b(dst: &mut [f64], coef: &[f64], nr: usize, src: &[f64], w: usize) {
        let n = dst.len();
        let mut i = 0;
        while i + LANES <= n {
            let mut acc = [0.0f64; LANES];
            for t in 0..w {
                let c = &coef[t * nr + i..t * nr + i + LANES];
                let s = &src[t + i..t + i + LANES];
                for l in 0..LANES {
                    acc[l] += c[l] * s[l];
                }
            }
            dst[i..i + LANES].copy_from_slice(&acc);
            i += LANES;
        }
        /// Rows i .. i + 8, taps in order.
        #[inline(always)]
        fn block8(dst: &mut [f64], coef: &[f64], nr: usize, src: &[f64], w: usize, i: usize) {
            let mut acc = [0.0f64; 8];
            for t in 0..w {
                let c = &coef[t * nr + i..t * nr + i + 8];
                let s = &src[t + i..t + i + 8];
                for l in 0..8 {
                    acc[l] += c[l] * s[l];
                }
            }
            dst[i..i + 8].copy_from_slice(&acc);
        }
        while i + 8 <= n {
            block8(dst, coef, nr, src, w, i);
            i += 8;
        }
        if i < n && n >= 8 {
            // the last n − i rows as one block ending at n: the rows it repeats get the
            // same sums again
            block8(dst, coef, nr, src, w, n - 8);
            return;
        }
        for j in i..n {
            let mut a = 0.0;
            for t in 0..w {
                a += coef[t * nr + j] * src[t + j];
            }
            dst[j] = a;
        }
    }
    /// Lanes per block of `sep_line_b`: thresholds and indices stay in 8 AVX-512 registers
    /// while the inputs pass.
    const TIE_LANES: usize = 32;
    /// The tail of one output line of the separable step: the max over the axis-0 offsets
    /// (`y[yoffs[k]..][..n]`, the in-plane maxima Y), values and the TIE RULE policy.
    /// Input u's line of C is `c[offs[u]..][..n]`. Each lane starts resolved at input 0
    /// if unsafe, else scans the inputs in index order and takes the first u with
    /// C_u ≥ best − TIE_TOL (some u attains best, so there is one); a block of lanes stops
    /// once all its lanes are resolved. Unsafe lanes get value +0 and input 0.
    #[inline(always)]
    fn sep_line_b<P: PolicyInt>(
        c: &[f64],
        offs: &[usize],
        y: &[f64],
        yoffs: &[usize],
        safe: &[bool],
        vals: &mut [f64],
        pols: &mut [P],
    ) {
        let n = vals.len();
        let (safe, pols) = (&safe[..n], &mut pols[..n]);
        // Hard checks once per line: the unchecked reads in `sep_block` rely on them.
        assert!(offs.iter().all(|&o| o + n <= c.len()), "sep_line: offsets");
        assert!(
            !yoffs.is_empty() && yoffs.iter().all(|&o| o + n <= y.len()),
            "sep_line: Y offsets"
        );
        let mut i = 0;
        while i + TIE_LANES <= n {
            sep_block::<TIE_LANES, P>(c, offs, y, yoffs, safe, vals, pols, i);
            i += TIE_LANES;
        }
        while i + 8 <= n {
            sep_block::<8, P>(c, offs, y, yoffs, safe, vals, pols, i);
            i += 8;
        }
        while i < n {
            sep_block::<1, P>(c, offs, y, yoffs, safe, vals, pols, i);
            i += 1;
        }
    }
    /// W consecutive values at `src[o + i..]`.
    ///
    /// # Safety
    /// o + i + W <= src.len().
    #[inline(always)]
    unsafe fn lanes<const W: usize>(src: &[f64], o: usize, i: usize) -> &[f64; W] {
        debug_assert!(o + i + W <= src.len());
        // SAFETY: the caller's contract keeps o + i .. o + i + W inside `src`.
        unsafe { &*(src.as_ptr().add(o + i) as *const [f64; W]) }
    }
    /// Whether some lane equals `x` (a bitwise or of the lane compares: mask registers,
    /// no horizontal max).
    #[inline(always)]
    fn any_eq<const W: usize>(v: &[f64; W], x: f64) -> bool {
        let mut any = false;
        for &a in v {
            any |= a == x;
        }
        any
    }
    /// Lanes i .. i + W of `sep_line_b` (W a constant: the lanes stay in registers).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn sep_block<const W: usize, P: PolicyInt>(
        c: &[f64],
        offs: &[usize],
        y: &[f64],
        yoffs: &[usize],
        safe: &[bool],
        vals: &mut [f64],
        pols: &mut [P],
        i: usize,
    ) {
        let safe: &[bool; W] = safe[i..i + W].try_into().unwrap();
        let vals: &mut [f64; W] = (&mut vals[i..i + W]).try_into().unwrap();
        let pols: &mut [P; W] = (&mut pols[i..i + W]).try_into().unwrap();
        // SAFETY: here and at every `lanes` call below, `sep_line_b` asserted
        // o + n <= len for each offset o, and i + W <= n (the slices above have length W).
        let first = unsafe { lanes::<W>(y, yoffs[0], i) };
        let mut best = *first;
        for &o in &yoffs[1..] {
            // SAFETY: see above.
            let q = unsafe { lanes::<W>(y, o, i) };
            for l in 0..W {
                best[l] = if q[l] > best[l] { q[l] } else { best[l] };
            }
        }
        let mut thr = [0.0f64; W];
        for l in 0..W {
            thr[l] = best[l] - TIE_TOL;
        }
        let unset = offs.len() as f64;
        let mut ix = [0.0f64; W];
        for l in 0..W {
            ix[l] = if safe[l] { unset } else { 0.0 };
        }
        for (u, &o) in offs.iter().enumerate() {
            // SAFETY: see above.
            let q = unsafe { lanes::<W>(c, o, i) };
            let uf = u as f64;
            for l in 0..W {
                ix[l] = if q[l] >= thr[l] && ix[l] == unset {
                    uf
                } else {
                    ix[l]
                };
            }
            // after every input: the test is a few mask instructions, and a block where
            // every lane is within the tie window at input 0 (all inputs ≈ 1) ends at once
            if !any_eq::<W>(&ix, unset) {
                break;
            }
        }
        for l in 0..W {
            let s = safe[l] as u8;
            // clamped like the sparse engine (sums of kept entries may exceed 1 by an ulp);
            // b·1 = b, b·0 = +0 (b ≥ 0 after the clamp)
            vals[l] = best[l].clamp(0.0, 1.0) * s as f64;
            // ix[l] is an input index 0 ..= n_u − 1 (every lane is resolved), and n_u fits
            // u32 (checked in `run`): the unchecked conversion is exact and, unlike the
            // saturating `as`, vectorizes (one instruction for all lanes, not one per lane)
            // SAFETY: a whole number in 0 .. 2^32 converts to u32 exactly.
            let u = unsafe { ix[l].to_int_unchecked::<u32>() };
            pols[l] = P::from_usize(u as usize);
        }
    }
    /// Hints the cache lines of `src` into L1 (a hint only: no effect on any value).
    #[inline]
    pub fn prefetch(src: &[f64]) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            for k in (0..src.len()).step_by(8) {
                // SAFETY: a prefetch of an address inside `src`; it reads nothing and
                // cannot fault.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(src.as_ptr().add(k) as *const i8) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = src;
    }
    /// `sep_line_b`, dispatched like the others (`dispatch!` takes no type parameters).
    #[inline]
    pub fn sep_line<P: PolicyInt>(
        c: &[f64],
        offs: &[usize],
        y: &[f64],
        yoffs: &[usize],
        safe: &[bool],
        vals: &mut [f64],
        pols: &mut [P],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f")]
            unsafe fn avx512<P: PolicyInt>(
                c: &[f64],
                offs: &[usize],
                y: &[f64],
                yoffs: &[usize],
                safe: &[bool],
                vals: &mut [f64],
                pols: &mut [P],
            ) {
                sep_line_b(c, offs, y, yoffs, safe, vals, pols)
            }
            #[target_feature(enable = "avx2")]
            unsafe fn avx2<P: PolicyInt>(
                c: &[f64],
                offs: &[usize],
                y: &[f64],
                yoffs: &[usize],
                safe: &[bool],
                vals: &mut [f64],
                pols: &mut [P],
            ) {
                sep_line_b(c, offs, y, yoffs, safe, vals, pols)
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F (checked just above).
                return unsafe { avx512(c, offs, y, yoffs, safe, vals, pols) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                return unsafe { avx2(c, offs, y, yoffs, safe, vals, pols) };
            }
        }
        sep_line_b(c, offs, y, yoffs, safe, vals, pols)
    }
    /// The separable step's kernels, compiled three ways (baseline, AVX2, AVX-512F as
    /// `dispatch!` does), give the same bits on the same inputs (and the convolutions the
    /// bits of the plain sums in tap order).
    #[cfg(test)]
    mod paths {
        use super::*;

        fn data(n: usize, seed: u64) -> Vec<f64> {
            let mut st = seed | 1;
            (0..n)
                .map(|_| {
                    st ^= st << 13;
                    st ^= st >> 7;
                    st ^= st << 17;
                    // ties on purpose: a quarter of the values are 0.5
                    let x = (st >> 11) as f64 / (1u64 << 53) as f64;
                    if st % 4 == 0 {
                        0.5
                    } else {
                        x
                    }
                })
                .collect()
        }

        type Out = (Vec<u64>, Vec<u64>, Vec<u64>, Vec<u8>, Vec<u64>);

        #[inline(always)]
        fn body(n: usize) -> Out {
            let src: Vec<Vec<f64>> = (0..AX0_PLANES + 8).map(|k| data(n, 7 + k as u64)).collect();
            let taps: Vec<([f64; AX0_PLANES], &[f64])> = src
                .iter()
                .enumerate()
                .map(|(k, s)| {
                    let ks = std::array::from_fn(|j| {
                        if (j + k) % 5 == 0 {
                            0.0
                        } else {
                            0.1 + 0.01 * (j + k) as f64
                        }
                    });
                    (ks, &s[..])
                })
                .collect();
            let mut out = vec![vec![0.0; n]; AX0_PLANES];
            {
                let mut it = out.iter_mut();
                let dst: [&mut [f64]; AX0_PLANES] =
                    std::array::from_fn(|_| &mut it.next().unwrap()[..]);
                conv_planes_b(dst, &taps);
            }
            let mut m3 = vec![0.0; n];
            vmax3_b(&mut m3, &src[0], &src[1], &src[2]);
            // a line kernel over 27 inputs whose lines overlap in one buffer
            let c = data(n + 40, 99);
            let offs: Vec<usize> = (0..27).map(|u| (u * 7) % 41).collect();
            // Y as the caller makes it: the lane's max over the inputs is the max over the
            // Y rows (here the first row; the second is below it)
            let best: Vec<f64> = (0..n)
                .map(|i| offs.iter().map(|&o| c[o + i]).fold(0.0, f64::max))
                .collect();
            let y: Vec<f64> = best
                .iter()
                .chain(best.iter())
                .enumerate()
                .map(|(k, &b)| if k < n { b } else { b * 0.5 })
                .collect();
            let yoffs = [n, 0];
            let safe: Vec<bool> = (0..n).map(|i| i % 7 != 3).collect();
            let mut vals = vec![0.0; n];
            let mut pols = vec![0u8; n];
            sep_line_b(&c, &offs, &y, &yoffs, &safe, &mut vals, &mut pols);
            // the last-axis pass's kernel, 9 taps with a coefficient per row
            let w = 9;
            let coef = data(w * n, 5);
            let src_v = data(n + w - 1, 6);
            let mut cv = vec![0.0; n];
            conv_v_b(&mut cv, &coef, n, &src_v, w);
            // every block (the overlapping last one too) is the plain sum in tap order
            for (j, &v) in cv.iter().enumerate() {
                let sum = (0..w).fold(0.0, |a, t| a + coef[t * n + j] * src_v[t + j]);
                assert_eq!(v.to_bits(), sum.to_bits(), "conv_v row {j}");
            }
            for (j, plane) in out.iter().enumerate() {
                for (x, &v) in plane.iter().enumerate() {
                    let sum = taps.iter().fold(0.0, |a, (ks, s)| a + ks[j] * s[x]);
                    assert_eq!(v.to_bits(), sum.to_bits(), "conv_planes {j} entry {x}");
                }
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
            (bits(&out.concat()), bits(&m3), bits(&vals), pols, bits(&cv))
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn body_avx2(n: usize) -> Out {
            body(n)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn body_avx512(n: usize) -> Out {
            body(n)
        }

        #[test]
        fn kernels_have_the_same_bits_on_every_path() {
            // 77 = 2·32 + 8 + 5: every block width of the kernels runs
            for n in [5usize, 77, 300] {
                let base = body(n);
                // the policy is a real tie-rule index: below 27 on safe lanes, 0 elsewhere
                assert!(base.3.iter().all(|&u| u < 27));
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU supports AVX2 (checked just above).
                        assert_eq!(unsafe { body_avx2(n) }, base, "avx2, n = {n}");
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: the CPU supports AVX-512F (checked just above).
                        assert_eq!(unsafe { body_avx512(n) }, base, "avx512, n = {n}");
                    }
                }
            }
        }
    }
    dispatch!(conv, conv_b, (dst: &mut [f64], taps: &[(f64, &[f64])]));
    dispatch!(conv_planes, conv_planes_b, (dst: [&mut [f64]; AX0_PLANES], taps: &[([f64; AX0_PLANES], &[f64])]));
    dispatch!(conv_v, conv_v_b, (dst: &mut [f64], coef: &[f64], nr: usize, src: &[f64], w: usize));
    dispatch!(vmax, vmax_b, (best: &mut [f64], q: &[f64]));
    dispatch!(vmax2, vmax2_b, (dst: &mut [f64], a: &[f64], b: &[f64]));
    dispatch!(vmax3, vmax3_b, (dst: &mut [f64], a: &[f64], b: &[f64], c: &[f64]));
    dispatch!(vmin, vmin_b, (acc: &mut [f64], q: &[f64]));
    dispatch!(tie_first, tie_first_b, (idx: &mut [f64], thr: &[f64], q: &[f64], u: f64, unset: f64));
    dispatch!(all_below, all_below_b, (idx: &[f64], unset: f64) -> bool);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;
    use proptest::prelude::*;

    /// Dense reference: explicit rows (tensor product of the 1-D rows), plain Bellman
    /// step with the TIE RULE, no sharing.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        axes: &[Axis1d],
        shifts: &[f64],
        n_u: usize,
        n_w: usize,
        cutoff: f64,
        safe: &[bool],
        target: Option<&[bool]>,
        horizon: usize,
    ) -> (Vec<Vec<f64>>, Vec<Vec<usize>>) {
        let d = axes.len();
        let n: usize = axes.iter().map(|a| a.count).product();
        let mut rows: Vec<Vec<Vec<(usize, f64)>>> = vec![Vec::new(); n]; // [state][choice] -> entries
        let mut buf = Vec::new();
        for (x, row_x) in rows.iter_mut().enumerate() {
            let mut mi = vec![0usize; d];
            let mut rem = x;
            for j in (0..d).rev() {
                mi[j] = rem % axes[j].count;
                rem /= axes[j].count;
            }
            for ch in 0..n_u * n_w {
                let mut entries = vec![(0usize, 1.0f64)];
                for j in 0..d {
                    axis_row(
                        &axes[j],
                        mi[j] as isize,
                        shifts[ch * d + j],
                        cutoff,
                        &mut buf,
                    );
                    let mut nxt = Vec::new();
                    for &(f, p) in &entries {
                        for &(k, q) in &buf {
                            nxt.push((f * axes[j].count + k, p * q));
                        }
                    }
                    entries = nxt;
                }
                row_x.push(entries);
            }
        }
        let mut vals = vec![vec![0.0; n + 1]; horizon + 1];
        let mut pol = vec![vec![0usize; n + 1]; horizon];
        for s in 0..n {
            vals[horizon][s] = if target.map_or(safe[s], |t| t[s]) {
                1.0
            } else {
                0.0
            };
        }
        for k in (0..horizon).rev() {
            for s in 0..n {
                if target.is_some_and(|t| t[s]) {
                    vals[k][s] = 1.0;
                    continue;
                }
                if !safe[s] {
                    continue;
                }
                let q: Vec<f64> = (0..n_u)
                    .map(|u| {
                        (0..n_w)
                            .map(|w| {
                                rows[s][u * n_w + w]
                                    .iter()
                                    .map(|&(c, p)| p * vals[k + 1][c])
                                    .sum::<f64>()
                            })
                            .fold(f64::INFINITY, f64::min)
                    })
                    .collect();
                let m = q.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                vals[k][s] = m.clamp(0.0, 1.0);
                pol[k][s] = q.iter().position(|&v| v >= m - TIE_TOL).unwrap();
            }
        }
        (vals, pol)
    }

    #[allow(clippy::type_complexity)]
    fn case() -> impl Strategy<
        Value = (
            Vec<Axis1d>,
            Vec<f64>,
            usize,
            usize,
            f64,
            Vec<bool>,
            Vec<bool>,
            bool,
        ),
    > {
        (1usize..=3, 1usize..=4, 1usize..=2, any::<u64>()).prop_map(|(d, n_u, n_w, seed)| {
            let mut st = seed | 1;
            let mut rnd = move || {
                st ^= st << 13;
                st ^= st >> 7;
                st ^= st << 17;
                (st >> 11) as f64 / (1u64 << 53) as f64
            };
            let axes: Vec<Axis1d> = (0..d)
                .map(|_| {
                    let count = 2 + (rnd() * 5.0) as usize;
                    let width = 0.25 + rnd();
                    let lower = rnd() * 4.0 - 2.0;
                    let sigma = if rnd() < 0.3 {
                        0.0
                    } else {
                        rnd() * 1.5 * width
                    };
                    Axis1d::new(lower, lower + count as f64 * width, count, sigma)
                })
                .collect();
            let on_lattice = rnd() < 0.5;
            let shifts: Vec<f64> = (0..n_u * n_w * d)
                .map(|i| {
                    let w = axes[i % d].width;
                    let k = (rnd() * 5.0).floor() - 2.0;
                    if on_lattice {
                        k * w
                    } else {
                        (k + rnd()) * w
                    }
                })
                .collect();
            let n: usize = axes.iter().map(|a| a.count).product();
            let safe: Vec<bool> = (0..=n).map(|s| s < n && rnd() < 0.8).collect();
            let target: Vec<bool> = (0..=n).map(|s| s < n && rnd() < 0.15).collect();
            let cutoff = if rnd() < 0.5 { 1e-12 } else { 1e-3 };
            (axes, shifts, n_u, n_w, cutoff, safe, target, rnd() < 0.5)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]
        #[test]
        fn matches_dense_reference(c in case()) {
            let (axes, shifts, n_u, n_w, cutoff, safe, target, ra) = c;
            let horizon = 4;
            let plan = Plan::new(axes.clone(), &shifts, n_u, n_w, cutoff).unwrap();
            let n = plan.n_cells() + 1;
            let tgt = if ra { Some(&target[..]) } else { None };
            let mut vals = vec![0.0; (horizon + 1) * n];
            let mut pol = vec![0u32; horizon * n];
            plan.run(&safe, tgt, horizon, &mut vals, true, &mut pol, &mut || false).unwrap();
            let (rv, rp) = reference(&axes, &shifts, n_u, n_w, cutoff, &safe, tgt, horizon);
            for k in 0..=horizon {
                for s in 0..n {
                    prop_assert!((vals[k * n + s] - rv[k][s]).abs() <= 1e-12, "k={} s={} {} vs {}", k, s, vals[k*n+s], rv[k][s]);
                }
            }
            for k in 0..horizon {
                for s in 0..n {
                    prop_assert_eq!(pol[k * n + s] as usize, rp[k][s]);
                }
            }
            // memory-saving path returns the same step-0 values
            let mut v0 = vec![0.0; n];
            let mut pol2 = vec![0u32; horizon * n];
            plan.run(&safe, tgt, horizon, &mut v0, false, &mut pol2, &mut || false).unwrap();
            prop_assert_eq!(&v0[..], &vals[..n]);
            prop_assert_eq!(pol2, pol);
        }
    }

    /// The core's stored kernel + sparse engine on the same grids: values within 1e-12,
    /// policies equal.
    #[test]
    fn matches_core_sparse_engine() {
        use crate::kernel::{build, KernelSpec};
        use crate::mdp::MdpRef;
        use crate::vi::{value_iteration, Problem};
        let mut st = 0x9e3779b97f4a7c15u64;
        let mut rnd = move || {
            st ^= st << 13;
            st ^= st >> 7;
            st ^= st << 17;
            (st >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..60 {
            let d = 1 + case % 3;
            let counts: Vec<usize> = (0..d).map(|_| 2 + (rnd() * 6.0) as usize).collect();
            let lower: Vec<f64> = (0..d).map(|_| rnd() * 4.0 - 2.0).collect();
            let upper: Vec<f64> = (0..d).map(|j| lower[j] + 0.5 + rnd() * 3.0).collect();
            let g = Grid::new(&lower, &upper, &counts).unwrap();
            let sigma: Vec<f64> = (0..d)
                .map(|j| {
                    if rnd() < 0.3 {
                        0.0
                    } else {
                        (0.1 + rnd()) * g.widths[j]
                    }
                })
                .collect();
            let (n_u, n_w) = (1 + (rnd() * 4.0) as usize, 1 + (rnd() * 2.0) as usize);
            let on = rnd() < 0.5;
            let shifts: Vec<f64> = (0..n_u * n_w * d)
                .map(|i| {
                    let k = (rnd() * 5.0).floor() - 2.0;
                    g.widths[i % d] * if on { k } else { k + rnd() }
                })
                .collect();
            let cutoff = if case % 2 == 0 { 1e-12 } else { 1e-4 };
            let spec = KernelSpec {
                grid: &g,
                shifts: &shifts,
                sigma: &sigma,
                cutoff,
                n_internal: n_w,
            };
            let (m, _) = build(spec, u64::MAX).unwrap();
            let rg: Vec<i64> = m.row_groups.iter().map(|&x| x as i64).collect();
            let ip: Vec<i64> = m.indptr.iter().map(|&x| x as i64).collect();
            let r = MdpRef {
                n_states: m.n_states,
                row_groups: &rg,
                indptr: &ip,
                indices: &m.indices,
                data: &m.data,
                n_internal: n_w,
            };
            let n = m.n_states;
            let safe: Vec<bool> = (0..n).map(|s| s + 1 < n && rnd() < 0.8).collect();
            let target: Vec<bool> = (0..n).map(|s| s + 1 < n && rnd() < 0.2).collect();
            let tgt = if case % 4 < 2 {
                None
            } else {
                Some(&target[..])
            };
            let h = 5;
            let mut v1 = vec![0.0; (h + 1) * n];
            let mut p1 = vec![0u32; h * n];
            let pb = Problem {
                safe: &safe,
                target: tgt,
                horizon: h,
            };
            value_iteration(&r, &pb, &mut v1, &mut p1, &mut || false).unwrap();
            let plan = Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, n_u, n_w, cutoff).unwrap();
            let mut v2 = vec![0.0; (h + 1) * n];
            let mut p2 = vec![0u32; h * n];
            plan.run(&safe, tgt, h, &mut v2, true, &mut p2, &mut || false)
                .unwrap();
            for i in 0..v1.len() {
                assert!(
                    (v1[i] - v2[i]).abs() <= 1e-12,
                    "case {case} entry {i}: {} vs {}",
                    v1[i],
                    v2[i]
                );
            }
            assert_eq!(p1, p2, "case {case}");
        }
    }

    /// Axes longer than one pass block (4096 rows), so lines are split across work items.
    #[test]
    fn long_axes_match_core_sparse_engine() {
        use crate::kernel::{build, KernelSpec};
        use crate::vi::{value_iteration, Problem};
        for (lower, upper, counts, sigma) in [
            (vec![0.0], vec![9.0], vec![9001usize], vec![1.7e-3]),
            (
                vec![-1.0, 0.0],
                vec![1.0, 2.0],
                vec![3, 8200],
                vec![0.0, 4e-4],
            ),
        ] {
            let g = Grid::new(&lower, &upper, &counts).unwrap();
            let d = g.dim();
            let e = g.widths[d - 1];
            let mut shifts = Vec::new();
            for k in [-2.0, 0.0, 1.0, 0.37] {
                for j in 0..d {
                    shifts.push(if j == d - 1 { k * e } else { 0.0 });
                }
            }
            let n_u = shifts.len() / d;
            let spec = KernelSpec {
                grid: &g,
                shifts: &shifts,
                sigma: &sigma,
                cutoff: 1e-12,
                n_internal: 1,
            };
            let (m, _) = build(spec, u64::MAX).unwrap();
            let off = m.offsets64();
            let r = m.view(&off);
            let n = m.n_states;
            let safe: Vec<bool> = (0..n).map(|s| s + 1 < n && s % 997 != 0).collect();
            let h = 3;
            let (mut v1, mut p1) = (vec![0.0; (h + 1) * n], vec![0u8; h * n]);
            let pb = Problem {
                safe: &safe,
                target: None,
                horizon: h,
            };
            value_iteration(&r, &pb, &mut v1, &mut p1, &mut || false).unwrap();
            let plan = Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, n_u, 1, 1e-12).unwrap();
            let (mut v2, mut p2) = (vec![0.0; (h + 1) * n], vec![0u8; h * n]);
            plan.run(&safe, None, h, &mut v2, true, &mut p2, &mut || false)
                .unwrap();
            let md = v1
                .iter()
                .zip(&v2)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(md <= 1e-12, "max diff {md}");
            assert_eq!(p1, p2);
        }
    }

    /// Box inputs: per axis a set of whole-cell offsets (contiguous windows of 1 … 6, odd
    /// and even, often wider than the axis, or a set with a gap), their product listed in a
    /// random order with random duplicates, so the index order of the TIE RULE is not the
    /// lattice order.
    #[allow(clippy::type_complexity)]
    fn box_case() -> impl Strategy<
        Value = (
            Vec<Axis1d>,
            Vec<f64>,
            usize,
            f64,
            Vec<bool>,
            Vec<bool>,
            bool,
        ),
    > {
        (1usize..=3, any::<u64>()).prop_map(|(d, seed)| {
            let mut st = seed | 1;
            let mut rnd = move || {
                st ^= st << 13;
                st ^= st >> 7;
                st ^= st << 17;
                (st >> 11) as f64 / (1u64 << 53) as f64
            };
            // deterministic axes make exact ties (values 0 and 1 only)
            let all_det = rnd() < 0.25;
            let axes: Vec<Axis1d> = (0..d)
                .map(|_| {
                    let count = 1 + (rnd() * 6.0) as usize;
                    let width = 0.25 + rnd();
                    let lower = rnd() * 4.0 - 2.0;
                    let sigma = if all_det || rnd() < 0.3 {
                        0.0
                    } else {
                        rnd() * 1.5 * width
                    };
                    Axis1d::new(lower, lower + count as f64 * width, count, sigma)
                })
                .collect();
            // spans up to count (the plan shares one operator only that far), so a window
            // is up to count + 1 cells: wider than the axis
            let sets: Vec<Vec<i64>> = axes
                .iter()
                .map(|ax| {
                    let c = ax.count as i64;
                    let lo = -((rnd() * (c + 1) as f64) as i64).min(c);
                    if rnd() < 0.2 && c >= 2 {
                        vec![lo, lo + 2]
                    } else {
                        let m = 1 + (rnd() * 6.0) as i64;
                        (lo..lo + m.min(c + 1)).collect()
                    }
                })
                .collect();
            let mut pts: Vec<Vec<i64>> = vec![Vec::new()];
            for st in &sets {
                pts = pts
                    .iter()
                    .flat_map(|p| {
                        st.iter().map(move |&k| {
                            let mut q = p.clone();
                            q.push(k);
                            q
                        })
                    })
                    .collect();
            }
            let n_dup = (rnd() * 3.0) as usize;
            for _ in 0..n_dup {
                let i = (rnd() * pts.len() as f64) as usize;
                pts.push(pts[i].clone());
            }
            for i in (1..pts.len()).rev() {
                let j = (rnd() * (i + 1) as f64) as usize;
                pts.swap(i, j);
            }
            let shifts: Vec<f64> = pts
                .iter()
                .flat_map(|p| p.iter().enumerate().map(|(j, &k)| k as f64 * axes[j].width))
                .collect();
            let n_u = pts.len();
            let n: usize = axes.iter().map(|a| a.count).product();
            let safe: Vec<bool> = (0..=n).map(|s| s < n && rnd() < 0.85).collect();
            let target: Vec<bool> = (0..=n).map(|s| s < n && rnd() < 0.15).collect();
            let cutoff = if rnd() < 0.5 { 1e-12 } else { 1e-3 };
            (axes, shifts, n_u, cutoff, safe, target, rnd() < 0.5)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        /// The separable max against the dense reference (values within 1e-12, policies
        /// equal) and against the per-input max on the same plan (bit-identical).
        #[test]
        fn box_inputs_match_reference_and_per_input_max(c in box_case()) {
            let (axes, shifts, n_u, cutoff, safe, target, ra) = c;
            let horizon = 4;
            let mut plan = Plan::new(axes.clone(), &shifts, n_u, 1, cutoff).unwrap();
            // whole-cell sharing can fail on a face (rounding): then two classes, no box
            prop_assert_eq!(plan.separable_max(), axes.len() >= 2 && plan.n_classes() == 1);
            let n = plan.n_cells() + 1;
            let tgt = if ra { Some(&target[..]) } else { None };
            let mut vals = vec![0.0; (horizon + 1) * n];
            let mut pol = vec![0u32; horizon * n];
            plan.run(&safe, tgt, horizon, &mut vals, true, &mut pol, &mut || false).unwrap();
            let (rv, rp) = reference(&axes, &shifts, n_u, 1, cutoff, &safe, tgt, horizon);
            for k in 0..=horizon {
                for s in 0..n {
                    prop_assert!((vals[k * n + s] - rv[k][s]).abs() <= 1e-12, "k={} s={} {} vs {}", k, s, vals[k*n+s], rv[k][s]);
                }
            }
            for k in 0..horizon {
                for s in 0..n {
                    prop_assert_eq!(pol[k * n + s] as usize, rp[k][s], "k={} s={}", k, s);
                }
            }
            plan.set_separable_max(false);
            let mut v2 = vec![0.0; (horizon + 1) * n];
            let mut p2 = vec![0u32; horizon * n];
            plan.run(&safe, tgt, horizon, &mut v2, true, &mut p2, &mut || false).unwrap();
            prop_assert!(vals.iter().zip(&v2).all(|(a, b)| a.to_bits() == b.to_bits()));
            prop_assert_eq!(pol, p2);
        }
    }

    /// Grids long enough on axis 0 for several work chunks (each recomputing its lower
    /// halo), windows of 3 and 5 (van Herk), against the per-input max (bit-identical) and
    /// the core's stored kernel with the sparse engine (1e-12, policies equal).
    #[test]
    fn box_chunks_match_per_input_max_and_sparse_engine() {
        use crate::kernel::{build, KernelSpec};
        use crate::vi::{value_iteration, Problem};
        for (counts, win, sig) in [
            (vec![400usize, 6], vec![5i64, 3], vec![0.7, 0.4]),
            (vec![260, 5, 4], vec![3, 5, 2], vec![0.6, 0.0, 0.9]),
            // last axes of 75 = 2·32 + 8 + 3 and 45 = 32 + 8 + 5 cells: the line kernel's
            // 32-, 8- and 1-lane blocks all run
            (vec![200, 75], vec![3, 5], vec![0.3, 0.45]),
            (vec![120, 3, 45], vec![3, 3, 3], vec![0.3, 0.0, 0.4]),
        ] {
            let d = counts.len();
            let g = Grid::new(&vec![0.0; d], &vec![1.0; d], &counts).unwrap();
            let sigma: Vec<f64> = (0..d).map(|j| sig[j] * g.widths[j]).collect();
            let mut pts: Vec<Vec<i64>> = vec![Vec::new()];
            for &m in &win[..d] {
                let lo = -(m - 1) / 2;
                pts = pts
                    .iter()
                    .flat_map(|p| {
                        (lo..lo + m).map(move |k| {
                            let mut q = p.clone();
                            q.push(k);
                            q
                        })
                    })
                    .collect();
            }
            let shifts: Vec<f64> = pts
                .iter()
                .flat_map(|p| p.iter().enumerate().map(|(j, &k)| k as f64 * g.widths[j]))
                .collect();
            let n_u = pts.len();
            let mut plan =
                Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, n_u, 1, 1e-12).unwrap();
            assert!(plan.separable_max());
            // 3-D with at most 4 offsets on axis 1: the fused axis-0 pass (rows of Y and
            // output lines inside it) runs
            assert_eq!(plan.sep_fused(), d == 3 && win[1] <= 4);
            assert!(plan.sep_chunks().1 > 1 || rayon::current_num_threads() == 1);
            let n = g.n_cells + 1;
            let safe: Vec<bool> = (0..n)
                .map(|s| {
                    s + 1 < n
                        && g.multi_index(s)
                            .iter()
                            .zip(&counts)
                            .all(|(&i, &c)| i > 0 && i + 1 < c || c < 8)
                })
                .collect();
            let target: Vec<bool> = (0..n).map(|s| s + 1 < n && s % 37 == 5).collect();
            let h = 6;
            for tgt in [None, Some(&target[..])] {
                let (mut v1, mut p1) = (vec![0.0; (h + 1) * n], vec![0u16; h * n]);
                plan.set_separable_max(true);
                plan.run(&safe, tgt, h, &mut v1, true, &mut p1, &mut || false)
                    .unwrap();
                let (mut v2, mut p2) = (vec![0.0; (h + 1) * n], vec![0u16; h * n]);
                plan.set_separable_max(false);
                plan.run(&safe, tgt, h, &mut v2, true, &mut p2, &mut || false)
                    .unwrap();
                assert!(v1.iter().zip(&v2).all(|(a, b)| a.to_bits() == b.to_bits()));
                assert_eq!(p1, p2);
                let spec = KernelSpec {
                    grid: &g,
                    shifts: &shifts,
                    sigma: &sigma,
                    cutoff: 1e-12,
                    n_internal: 1,
                };
                let (m, _) = build(spec, u64::MAX).unwrap();
                let off = m.offsets64();
                let r = m.view(&off);
                let pb = Problem {
                    safe: &safe,
                    target: tgt,
                    horizon: h,
                };
                let (mut v3, mut p3) = (vec![0.0; (h + 1) * n], vec![0u16; h * n]);
                value_iteration(&r, &pb, &mut v3, &mut p3, &mut || false).unwrap();
                let md = v1
                    .iter()
                    .zip(&v3)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(md <= 1e-12, "{counts:?}: max diff {md}");
                assert_eq!(p1, p3, "{counts:?}");
                // the memory-saving path too
                let mut v0 = vec![0.0; n];
                let mut p0 = vec![0u16; h * n];
                plan.set_separable_max(true);
                plan.run(&safe, tgt, h, &mut v0, false, &mut p0, &mut || false)
                    .unwrap();
                assert_eq!(&v0[..], &v1[..n]);
                assert_eq!(p0, p1);
            }
        }
    }

    /// Not a box: a missing corner, internal inputs, or two classes fall back.
    #[test]
    fn non_box_inputs_fall_back() {
        let axes: Vec<Axis1d> = (0..2).map(|_| Axis1d::new(0.0, 1.0, 10, 0.05)).collect();
        let full: Vec<f64> = [(-1, -1), (-1, 0), (0, -1), (0, 0)]
            .iter()
            .flat_map(|&(a, b)| [a as f64 * 0.1, b as f64 * 0.1])
            .collect();
        assert!(Plan::new(axes.clone(), &full, 4, 1, 1e-12)
            .unwrap()
            .separable_max());
        assert!(!Plan::new(axes.clone(), &full[..6], 3, 1, 1e-12)
            .unwrap()
            .separable_max());
        assert!(!Plan::new(axes.clone(), &full, 2, 2, 1e-12)
            .unwrap()
            .separable_max());
        let mut off = full.clone();
        off[0] += 0.03;
        assert!(!Plan::new(axes, &off, 4, 1, 1e-12).unwrap().separable_max());
    }

    #[test]
    fn lattice_inputs_share_one_class() {
        let axes: Vec<Axis1d> = (0..3).map(|_| Axis1d::new(0.0, 1.2, 12, 0.1)).collect();
        let mut shifts = Vec::new();
        for a in -1..=1 {
            for b in -1..=1 {
                for c in -1..=1 {
                    shifts.extend([a as f64 * 0.1, b as f64 * 0.1, c as f64 * 0.1]);
                }
            }
        }
        let plan = Plan::new(axes, &shifts, 27, 1, 1e-12).unwrap();
        assert_eq!(plan.n_classes(), 1);
    }
}
