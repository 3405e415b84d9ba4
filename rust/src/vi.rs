//! Finite-horizon safety and reach-avoid value iteration on a [`MdpRef`] (docs/method.md §7).
//!
//! One step is a sparse matrix–vector product followed by a min over the internal inputs
//! and a max over the inputs of each state. The step is memory bound: the CSR arrays
//! (12 bytes per nonzero) are streamed once per step, states are processed in parallel
//! chunks, and nothing is allocated per state.
//!
//! No infinite horizon here: a plain value iteration that stops on small successive
//! differences gives no bound on its error. The unbounded problems are solved by interval
//! iteration in `interval.rs`, which reuses this module's row kernels.

use crate::error::{CoreError, CoreResult};
use crate::mdp::{check_structure, MdpRef};
use rayon::prelude::*;

/// Tie rule shared with the structured engine: the policy is the smallest input whose
/// value is within this of the maximum.
pub const TIE_TOL: f64 = 1e-12;

/// States per parallel task.
const CHUNK: usize = 256;

/// Unsigned integer types a policy can be stored in.
pub trait PolicyInt: Copy + Send + Sync + Default {
    const MAX: u64;
    fn from_usize(x: usize) -> Self;
}
macro_rules! policy_int {
    ($($t:ty),*) => {$(
        impl PolicyInt for $t {
            const MAX: u64 = <$t>::MAX as u64;
            #[inline]
            fn from_usize(x: usize) -> Self { x as $t }
        }
    )*};
}
policy_int!(u8, u16, u32);

/// The masks of a problem: safety (`target = None`) or reach-avoid.
#[derive(Debug, Clone, Copy)]
pub struct Problem<'a> {
    pub safe: &'a [bool],
    pub target: Option<&'a [bool]>,
    pub horizon: usize,
}

/// The largest number of inputs (choice groups) of any state.
pub fn max_inputs(m: &MdpRef<'_>) -> usize {
    // Total on malformed input (the caller validates separately).
    m.row_groups
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]).max(0) as usize / m.n_internal.max(1))
        .max()
        .unwrap_or(0)
}

#[inline]
pub(crate) fn row_dot(m: &MdpRef<'_>, r: usize, v: &[f64]) -> f64 {
    // SAFETY: `check_structure` proved indptr monotone within 0..=nnz and every column
    // index < n_states = v.len().
    unsafe {
        let a = *m.indptr.get_unchecked(r) as usize;
        let b = *m.indptr.get_unchecked(r + 1) as usize;
        let idx = m.indices.get_unchecked(a..b);
        let dat = m.data.get_unchecked(a..b);
        // Four independent sums hide the latency of the floating-point adds.
        let mut s = [0.0f64; 4];
        let n = idx.len();
        let mut k = 0;
        while k + 4 <= n {
            for (t, acc) in s.iter_mut().enumerate() {
                *acc +=
                    dat.get_unchecked(k + t) * v.get_unchecked(*idx.get_unchecked(k + t) as usize);
            }
            k += 4;
        }
        while k < n {
            s[k & 3] += dat.get_unchecked(k) * v.get_unchecked(*idx.get_unchecked(k) as usize);
            k += 1;
        }
        (s[0] + s[1]) + (s[2] + s[3])
    }
}

/// Column indices as runs of consecutive states: `(start, len)` per run, the runs of row
/// `r` at `ptr[r] .. ptr[r+1]`, their probabilities contiguous in `data` as in the CSR.
///
/// Kernels of grid abstractions are runs of neighbouring cells along the last axis, so
/// this replaces 4 bytes of index per nonzero by ~5 bytes per run, and turns the gather
/// from the value vector into contiguous dot products the compiler can vectorize.
#[derive(Debug, Default)]
pub struct Runs {
    pub ptr: Vec<usize>,
    pub start: Vec<u32>,
    pub len: Vec<u16>,
}

/// Rows per parallel task when encoding runs.
const RUN_CHUNK: usize = 4096;

/// Encodes the column indices of `m` as runs (parallel over row blocks).
pub fn encode_runs(m: &MdpRef<'_>) -> Runs {
    let n_rows = m.indptr.len() - 1;
    let blocks: Vec<(Vec<usize>, Vec<u32>, Vec<u16>)> = (0..n_rows.div_ceil(RUN_CHUNK))
        .into_par_iter()
        .map(|b| {
            let (r0, r1) = (b * RUN_CHUNK, ((b + 1) * RUN_CHUNK).min(n_rows));
            let mut counts = Vec::with_capacity(r1 - r0);
            let mut start = Vec::new();
            let mut len: Vec<u16> = Vec::new();
            for r in r0..r1 {
                let before = start.len();
                let (a, z) = (m.indptr[r] as usize, m.indptr[r + 1] as usize);
                let mut k = a;
                while k < z {
                    let s = m.indices[k];
                    let mut l = 1usize;
                    while k + l < z
                        && l < u16::MAX as usize
                        && m.indices[k + l] == s.wrapping_add(l as u32)
                    {
                        l += 1;
                    }
                    start.push(s);
                    len.push(l as u16);
                    k += l;
                }
                counts.push(start.len() - before);
            }
            (counts, start, len)
        })
        .collect();
    let total: usize = blocks.iter().map(|b| b.1.len()).sum();
    let mut runs = Runs {
        ptr: Vec::with_capacity(n_rows + 1),
        start: Vec::with_capacity(total),
        len: Vec::with_capacity(total),
    };
    runs.ptr.push(0);
    for (counts, start, len) in blocks {
        for c in counts {
            let last = *runs.ptr.last().unwrap_or(&0);
            runs.ptr.push(last + c);
        }
        runs.start.extend_from_slice(&start);
        runs.len.extend_from_slice(&len);
    }
    runs
}

#[inline]
fn row_dot_runs(m: &MdpRef<'_>, runs: &Runs, r: usize, v: &[f64]) -> f64 {
    // SAFETY: the runs were encoded from validated indices (every covered column
    // < n_states = v.len()) and cover exactly the row's entries indptr[r]..indptr[r+1].
    unsafe {
        let mut d = *m.indptr.get_unchecked(r) as usize;
        let (q0, q1) = (*runs.ptr.get_unchecked(r), *runs.ptr.get_unchecked(r + 1));
        // Four sums carried across the runs: runs are short (a stencil's width), so
        // per-run accumulators would leave the adds latency bound.
        let (mut s0, mut s1, mut s2, mut s3) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for q in q0..q1 {
            let st = *runs.start.get_unchecked(q) as usize;
            let l = *runs.len.get_unchecked(q) as usize;
            let dat = m.data.as_ptr().add(d);
            let val = v.as_ptr().add(st);
            let mut k = 0;
            while k + 4 <= l {
                s0 += *dat.add(k) * *val.add(k);
                s1 += *dat.add(k + 1) * *val.add(k + 1);
                s2 += *dat.add(k + 2) * *val.add(k + 2);
                s3 += *dat.add(k + 3) * *val.add(k + 3);
                k += 4;
            }
            if k + 2 <= l {
                s0 += *dat.add(k) * *val.add(k);
                s1 += *dat.add(k + 1) * *val.add(k + 1);
                k += 2;
            }
            if k < l {
                s2 += *dat.add(k) * *val.add(k);
            }
            d += l;
        }
        (s0 + s1) + (s2 + s3)
    }
}

/// Column indices as 16-bit offsets from a per-row base, aligned with `data`; a trailing
/// entry into a state whose value is always 0 (the sink: never safe, never a target) is
/// dropped from the row. 10 bytes per nonzero instead of 12 on grid kernels, whose rows
/// span a few grid lines.
#[derive(Debug, Default)]
pub struct Offsets {
    pub base: Vec<u32>,
    pub len: Vec<u32>,
    pub off: Vec<u16>,
}

/// Encodes `m` as [`Offsets`], or `None` when some row spans more than 65535 columns
/// (before its trailing dead entry). `dead[s]`: the value of `s` is 0 at every step.
pub fn encode_offsets(m: &MdpRef<'_>, dead: &[bool]) -> Option<Offsets> {
    let n_rows = m.indptr.len() - 1;
    let mut off = vec![0u16; m.data.len()];
    let mut base = vec![0u32; n_rows];
    let mut len = vec![0u32; n_rows];
    // Disjoint output slices per block of rows, filled in parallel.
    let mut tasks = Vec::with_capacity(n_rows / RUN_CHUNK + 1);
    {
        let (mut o, mut b, mut l) = (&mut off[..], &mut base[..], &mut len[..]);
        let mut r0 = 0;
        while r0 < n_rows {
            let r1 = (r0 + RUN_CHUNK).min(n_rows);
            let nnz = (m.indptr[r1] - m.indptr[r0]) as usize;
            let (oa, ob) = std::mem::take(&mut o).split_at_mut(nnz);
            let (ba, bb) = std::mem::take(&mut b).split_at_mut(r1 - r0);
            let (la, lb) = std::mem::take(&mut l).split_at_mut(r1 - r0);
            tasks.push((r0, r1, oa, ba, la));
            o = ob;
            b = bb;
            l = lb;
            r0 = r1;
        }
    }
    let ok = tasks.into_par_iter().all(|(r0, r1, o, b, l)| {
        let first = m.indptr[r0] as usize;
        for r in r0..r1 {
            let (a, mut z) = (m.indptr[r] as usize, m.indptr[r + 1] as usize);
            if z > a && dead[m.indices[z - 1] as usize] {
                z -= 1;
            }
            let cols = &m.indices[a..z];
            let lo = cols.iter().copied().min().unwrap_or(0);
            let hi = cols.iter().copied().max().unwrap_or(0);
            if hi - lo > u16::MAX as u32 {
                return false;
            }
            b[r - r0] = lo;
            l[r - r0] = (z - a) as u32;
            for (k, &c) in cols.iter().enumerate() {
                o[a - first + k] = (c - lo) as u16;
            }
        }
        true
    });
    ok.then_some(Offsets { base, len, off })
}

#[inline]
pub(crate) fn row_dot_offsets(m: &MdpRef<'_>, q: &Offsets, r: usize, v: &[f64]) -> f64 {
    // SAFETY: encoded from validated indices: base + off < n_states = v.len() for the
    // first len[r] entries of the row, which lie within indptr[r]..indptr[r+1].
    unsafe {
        let a = *m.indptr.get_unchecked(r) as usize;
        let n = *q.len.get_unchecked(r) as usize;
        let vb = v.as_ptr().add(*q.base.get_unchecked(r) as usize);
        let dat = m.data.as_ptr().add(a);
        let off = q.off.as_ptr().add(a);
        let (mut s0, mut s1, mut s2, mut s3) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let mut k = 0;
        while k + 4 <= n {
            s0 += *dat.add(k) * *vb.add(*off.add(k) as usize);
            s1 += *dat.add(k + 1) * *vb.add(*off.add(k + 1) as usize);
            s2 += *dat.add(k + 2) * *vb.add(*off.add(k + 2) as usize);
            s3 += *dat.add(k + 3) * *vb.add(*off.add(k + 3) as usize);
            k += 4;
        }
        while k < n {
            s0 += *dat.add(k) * *vb.add(*off.add(k) as usize);
            k += 1;
        }
        (s0 + s1) + (s2 + s3)
    }
}

/// The column encoding chosen for one value iteration.
enum Cols {
    Plain,
    Runs(Runs),
    Offsets(Offsets),
}

/// One Bellman step for the states `s0 .. s0 + out.len()`.
#[inline]
#[allow(clippy::too_many_arguments)]
fn step_chunk<P: PolicyInt>(
    m: &MdpRef<'_>,
    cols: &Cols,
    pb: &Problem<'_>,
    s0: usize,
    next: &[f64],
    out: &mut [f64],
    pol: &mut [P],
    scratch: &mut Vec<f64>,
) {
    let ni = m.n_internal;
    for (k, (o, p)) in out.iter_mut().zip(pol.iter_mut()).enumerate() {
        let s = s0 + k;
        if pb.target.is_some_and(|t| t[s]) {
            *o = 1.0;
            *p = P::default();
            continue;
        }
        if !pb.safe[s] {
            *o = 0.0;
            *p = P::default();
            continue;
        }
        let (r0, r1) = (m.row_groups[s] as usize, m.row_groups[s + 1] as usize);
        scratch.clear();
        let mut best = f64::NEG_INFINITY;
        let mut r = r0;
        while r < r1 {
            let mut g = f64::INFINITY;
            for rr in r..r + ni {
                let x = match cols {
                    Cols::Plain => row_dot(m, rr, next),
                    Cols::Runs(q) => row_dot_runs(m, q, rr, next),
                    Cols::Offsets(q) => row_dot_offsets(m, q, rr, next),
                };
                g = g.min(x);
            }
            best = best.max(g);
            scratch.push(g);
            r += ni;
        }
        let arg = scratch
            .iter()
            .position(|&g| g >= best - TIE_TOL)
            .unwrap_or(0);
        *o = best.clamp(0.0, 1.0);
        *p = P::from_usize(arg);
    }
}

/// Runs the value iteration. `values` has `(horizon + 1) × n_states` entries (row `k` =
/// probability from step `k`), `policy` `horizon × n_states` (the input group chosen at
/// step `k`). `cancel` is called between steps; returning `true` aborts with
/// [`CoreError::Interrupted`].
pub fn value_iteration<P: PolicyInt>(
    m: &MdpRef<'_>,
    pb: &Problem<'_>,
    values: &mut [f64],
    policy: &mut [P],
    cancel: &mut dyn FnMut() -> bool,
) -> CoreResult<()> {
    value_iteration_with(m, pb, Layout::Auto, values, policy, cancel)
}

/// How the value iteration reads the column indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// One `u32` per nonzero (any MDP).
    Plain,
    /// Runs of consecutive columns ([`Runs`], encoded once per call).
    Runs,
    /// 16-bit offsets from a per-row base ([`Offsets`]), falling back to plain when a
    /// row spans more than 65535 columns.
    Offsets,
    /// Currently [`Layout::Offsets`] (with its fallback). Measured on grid kernels (runs
    /// of ~7 columns), the runs layout saves more bandwidth, but its per-run overhead
    /// and its encoding (~4 steps' time per call) ate the gain.
    Auto,
}

/// [`value_iteration`] with an explicit [`Layout`] (both give identical results up to
/// the order of floating-point additions within a row).
pub fn value_iteration_with<P: PolicyInt>(
    m: &MdpRef<'_>,
    pb: &Problem<'_>,
    layout: Layout,
    values: &mut [f64],
    policy: &mut [P],
    cancel: &mut dyn FnMut() -> bool,
) -> CoreResult<()> {
    value_iteration_keep(m, pb, layout, true, values, policy, cancel)
}

/// [`value_iteration_with`] that keeps either every step's values (`keep_all`: `values`
/// has `(horizon + 1) × n_states` entries) or only step 0 (`values` has `n_states`
/// entries; one extra `n_states` buffer is allocated for the alternating steps, so the
/// values need 2 × n_states instead of (horizon + 1) × n_states). The policy is always
/// complete; step 0's values are bit-identical either way.
#[allow(clippy::too_many_arguments)]
pub fn value_iteration_keep<P: PolicyInt>(
    m: &MdpRef<'_>,
    pb: &Problem<'_>,
    layout: Layout,
    keep_all: bool,
    values: &mut [f64],
    policy: &mut [P],
    cancel: &mut dyn FnMut() -> bool,
) -> CoreResult<()> {
    check_structure(m)?;
    let n = m.n_states;
    if pb.safe.len() != n {
        return Err(CoreError::invalid(
            "safe",
            format!("mask has {} entries, the MDP has {n} states", pb.safe.len()),
        ));
    }
    if let Some(t) = pb.target {
        if t.len() != n {
            return Err(CoreError::invalid(
                "target",
                format!("mask has {} entries, the MDP has {n} states", t.len()),
            ));
        }
    }
    if (max_inputs(m) as u64) > P::MAX + 1 {
        return Err(CoreError::invalid(
            "policy",
            "policy integer type too small for the inputs",
        ));
    }
    let h = pb.horizon;
    let rows = if keep_all { h + 1 } else { 1 };
    if values.len() != rows * n || policy.len() != h * n {
        return Err(CoreError::invalid(
            "values",
            "output buffers have the wrong size",
        ));
    }
    let dead: Vec<bool> = (0..n)
        .map(|s| !pb.safe[s] && !pb.target.is_some_and(|t| t[s]))
        .collect();
    let cols = match layout {
        Layout::Plain => Cols::Plain,
        _ if h == 0 => Cols::Plain,
        Layout::Runs => Cols::Runs(encode_runs(m)),
        Layout::Offsets | Layout::Auto => {
            encode_offsets(m, &dead).map_or(Cols::Plain, Cols::Offsets)
        }
    };
    let cols = &cols;
    let terminal = |term: &mut [f64]| {
        for s in 0..n {
            term[s] = match pb.target {
                Some(t) => t[s] as u8 as f64,
                None => pb.safe[s] as u8 as f64,
            };
        }
    };
    // keep_all = false: steps alternate between `values` and `other`; the terminal step
    // starts in the buffer that makes step 0 land in `values` (h even: `values`).
    let mut other: Vec<f64> = Vec::new();
    if keep_all {
        terminal(&mut values[h * n..]);
    } else {
        other
            .try_reserve_exact(if h == 0 { 0 } else { n })
            .map_err(|_| CoreError::MemoryLimit {
                estimate_bytes: n as u64 * 8,
                limit_bytes: 0,
                what: "the second value buffer".into(),
            })?;
        if h > 0 {
            other.resize(n, 0.0);
        }
        terminal(if h % 2 == 0 { &mut *values } else { &mut other });
    }
    for k in (0..h).rev() {
        if cancel() {
            return Err(CoreError::Interrupted);
        }
        let (next, out): (&[f64], &mut [f64]) = if keep_all {
            let (head, tail) = values.split_at_mut((k + 1) * n);
            (&tail[..n], &mut head[k * n..])
        } else if k % 2 == 0 {
            (&other[..], &mut values[..])
        } else {
            (&values[..], &mut other[..])
        };
        let pol = &mut policy[k * n..(k + 1) * n];
        out.par_chunks_mut(CHUNK)
            .zip(pol.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each_init(Vec::new, |scratch, (c, (o, p))| {
                step_chunk(m, cols, pb, c * CHUNK, next, o, p, scratch)
            });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;
    use crate::kernel::{build, KernelSpec};
    use crate::mdp::{SparseMdp, ROW_SUM_TOL};
    use proptest::prelude::*;

    fn as_ref(m: &SparseMdp) -> (Vec<i64>, Vec<i64>) {
        (
            m.row_groups.iter().map(|&x| x as i64).collect(),
            m.indptr.iter().map(|&x| x as i64).collect(),
        )
    }

    /// A random 1- to 3-D Gaussian or deterministic kernel.
    fn mdp_strategy() -> impl Strategy<Value = (SparseMdp, Grid)> {
        (
            1usize..4,
            2usize..6,
            1usize..4,
            prop::bool::ANY,
            0.0f64..1.5,
            1usize..3,
        )
            .prop_flat_map(|(d, n, nu, det, sig, nw)| {
                let shifts = prop::collection::vec(-1.5f64..1.5, d * nu * nw);
                shifts.prop_map(move |sh| {
                    let g = Grid::new(&vec![0.0; d], &vec![n as f64; d], &vec![n; d]).unwrap();
                    let sigma = vec![if det { 0.0 } else { sig + 0.05 }; d];
                    let spec = KernelSpec {
                        grid: &g,
                        shifts: &sh,
                        sigma: &sigma,
                        cutoff: 1e-9,
                        n_internal: nw,
                    };
                    let (m, _) = build(spec, u64::MAX).unwrap();
                    (m, g)
                })
            })
    }

    fn run(m: &SparseMdp, safe: &[bool], target: Option<&[bool]>, h: usize) -> Vec<f64> {
        let (rg, ip) = as_ref(m);
        let r = MdpRef {
            n_states: m.n_states,
            row_groups: &rg,
            indptr: &ip,
            indices: &m.indices,
            data: &m.data,
            n_internal: m.n_internal,
        };
        let mut v = vec![0.0; (h + 1) * m.n_states];
        let mut p = vec![0u32; h * m.n_states];
        value_iteration(
            &r,
            &Problem {
                safe,
                target,
                horizon: h,
            },
            &mut v,
            &mut p,
            &mut || false,
        )
        .unwrap();
        v
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn rows_sum_to_one_with_the_sink((m, g) in mdp_strategy()) {
            for r in 0..m.n_choices() {
                let row = &m.data[m.indptr[r]..m.indptr[r + 1]];
                let s: f64 = row.iter().sum();
                prop_assert!((s - 1.0).abs() < 1e-12, "row {} sums to {}", r, s);
                prop_assert!(row.iter().all(|&p| (0.0..=1.0).contains(&p)));
                let cols = &m.indices[m.indptr[r]..m.indptr[r + 1]];
                prop_assert!(cols.windows(2).all(|w| w[0] < w[1]));
                prop_assert!(cols.iter().all(|&c| (c as usize) <= g.n_cells));
            }
            prop_assert!(ROW_SUM_TOL > 0.0);
        }

        #[test]
        fn values_are_probabilities_monotone_in_horizon(
            (m, _g) in mdp_strategy(), bits in prop::collection::vec(prop::bool::ANY, 64)
        ) {
            let n = m.n_states;
            let mut safe: Vec<bool> = (0..n).map(|s| bits[s % 64] || s % 3 == 0).collect();
            safe[n - 1] = false;
            let target: Vec<bool> = (0..n).map(|s| bits[(s + 7) % 64] && s % 2 == 0 && s + 1 < n).collect();
            let h = 6;
            let vs = run(&m, &safe, None, h);
            let vr = run(&m, &safe, Some(&target), h);
            for k in 0..h {
                for s in 0..n {
                    let (a, b) = (vs[k * n + s], vs[(k + 1) * n + s]);
                    prop_assert!((0.0..=1.0).contains(&a));
                    // Safety over more remaining steps is harder, reach-avoid easier.
                    prop_assert!(a <= b + 1e-12);
                    let (a, b) = (vr[k * n + s], vr[(k + 1) * n + s]);
                    prop_assert!((0.0..=1.0).contains(&a));
                    prop_assert!(a + 1e-12 >= b);
                }
            }
            // The sink never counts.
            prop_assert_eq!(vs[n - 1], 0.0);
            prop_assert_eq!(vr[n - 1], 0.0);
        }
    }

    #[test]
    fn layouts_agree() {
        let g = Grid::new(&[0.0, 0.0], &[3.0, 2.0], &[9, 7]).unwrap();
        let shifts = [0.0, 0.0, 0.4, -0.2, -0.3, 0.1];
        let spec = KernelSpec {
            grid: &g,
            shifts: &shifts,
            sigma: &[0.4, 0.3],
            cutoff: 1e-12,
            n_internal: 1,
        };
        let (m, _) = build(spec, u64::MAX).unwrap();
        let (rg, ip) = as_ref(&m);
        let r = MdpRef {
            n_states: m.n_states,
            row_groups: &rg,
            indptr: &ip,
            indices: &m.indices,
            data: &m.data,
            n_internal: 1,
        };
        let runs = encode_runs(&r);
        assert!(runs.start.len() * 3 < m.nnz(), "grid kernels are runs");
        let safe: Vec<bool> = (0..m.n_states)
            .map(|s| s % 5 != 0 && s + 1 < m.n_states)
            .collect();
        let h = 8;
        let mut out = vec![];
        for lay in [Layout::Plain, Layout::Runs, Layout::Offsets] {
            let mut v = vec![0.0; (h + 1) * m.n_states];
            let mut p = vec![0u8; h * m.n_states];
            let pb = Problem {
                safe: &safe,
                target: None,
                horizon: h,
            };
            value_iteration_with(&r, &pb, lay, &mut v, &mut p, &mut || false).unwrap();
            out.push((v, p));
        }
        for o in &out[1..] {
            for (a, b) in out[0].0.iter().zip(&o.0) {
                assert!((a - b).abs() < 1e-14);
            }
        }
        assert!(out[0].0.iter().any(|&x| x > 0.01 && x < 0.99));
    }

    #[test]
    fn keeping_step_zero_only_gives_the_same_step_zero_and_policy() {
        let g = Grid::new(&[0.0, 0.0], &[3.0, 2.0], &[7, 5]).unwrap();
        let shifts = [0.0, 0.0, 0.4, -0.2, -0.3, 0.1, 0.2, 0.2];
        let spec = KernelSpec {
            grid: &g,
            shifts: &shifts,
            sigma: &[0.4, 0.3],
            cutoff: 1e-12,
            n_internal: 2,
        };
        let (m, _) = build(spec, u64::MAX).unwrap();
        let (rg, ip) = as_ref(&m);
        let r = MdpRef {
            n_states: m.n_states,
            row_groups: &rg,
            indptr: &ip,
            indices: &m.indices,
            data: &m.data,
            n_internal: 2,
        };
        let n = m.n_states;
        let safe: Vec<bool> = (0..n).map(|s| s % 4 != 1 && s + 1 < n).collect();
        let target: Vec<bool> = (0..n).map(|s| s % 9 == 3 && s + 1 < n).collect();
        // Both parities of the horizon (the buffers alternate) and horizon 0.
        for h in [0usize, 1, 2, 5, 6] {
            for tgt in [None, Some(&target[..])] {
                let pb = Problem {
                    safe: &safe,
                    target: tgt,
                    horizon: h,
                };
                let mut va = vec![0.0; (h + 1) * n];
                let mut pa = vec![0u8; h * n];
                value_iteration_keep(&r, &pb, Layout::Auto, true, &mut va, &mut pa, &mut || false)
                    .unwrap();
                let mut v0 = vec![f64::NAN; n];
                let mut p0 = vec![7u8; h * n];
                value_iteration_keep(&r, &pb, Layout::Auto, false, &mut v0, &mut p0, &mut || {
                    false
                })
                .unwrap();
                assert_eq!(&va[..n], &v0[..], "h = {h}");
                assert_eq!(pa, p0, "h = {h}");
                if h >= 2 {
                    assert!(v0.iter().any(|&x| x > 0.01 && x < 0.99));
                }
                let mut wrong = vec![0.0; (h + 1) * n];
                let e = value_iteration_keep(
                    &r,
                    &pb,
                    Layout::Auto,
                    false,
                    &mut wrong,
                    &mut p0,
                    &mut || false,
                );
                if h > 0 {
                    assert!(
                        matches!(&e, Err(CoreError::InvalidArgument { arg, .. }) if arg == "values"),
                        "{e:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn hand_computed_two_state_game() {
        // State 0: input 0 = {w0: stay, w1: go to 1}; input 1 = {w0: 0.5/0.5, w1: 0.7/0.3}.
        // min over w: input 0 -> 0 (w1 leaves), input 1 -> 0.5 (w0) ... safety of {0}.
        let rg = [0i64, 4, 6];
        let ip = [0i64, 1, 2, 4, 6, 7, 8];
        let idx = [0u32, 1, 0, 1, 0, 1, 1, 1];
        let dat = [1.0, 1.0, 0.5, 0.5, 0.7, 0.3, 1.0, 1.0];
        let m = MdpRef {
            n_states: 2,
            row_groups: &rg,
            indptr: &ip,
            indices: &idx,
            data: &dat,
            n_internal: 2,
        };
        let safe = [true, false];
        let mut v = vec![0.0; 3 * 2];
        let mut p = vec![0u8; 2 * 2];
        value_iteration(
            &m,
            &Problem {
                safe: &safe,
                target: None,
                horizon: 2,
            },
            &mut v,
            &mut p,
            &mut || false,
        )
        .unwrap();
        assert_eq!(&v[4..], &[1.0, 0.0]);
        assert_eq!(&v[2..4], &[0.5, 0.0]);
        assert_eq!(&v[0..2], &[0.25, 0.0]);
        assert_eq!(p, vec![1, 0, 1, 0]);
    }

    #[test]
    fn cancel_interrupts() {
        let rg = [0i64, 1];
        let ip = [0i64, 1];
        let m = MdpRef {
            n_states: 1,
            row_groups: &rg,
            indptr: &ip,
            indices: &[0],
            data: &[1.0],
            n_internal: 1,
        };
        let mut v = vec![0.0; 4];
        let mut p = vec![0u8; 3];
        let r = value_iteration(
            &m,
            &Problem {
                safe: &[true],
                target: None,
                horizon: 3,
            },
            &mut v,
            &mut p,
            &mut || true,
        );
        assert_eq!(r, Err(CoreError::Interrupted));
    }
}
