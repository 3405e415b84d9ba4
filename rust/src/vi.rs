//! Finite-horizon safety and reach-avoid value iteration on a [`MdpRef`] (docs/method.md §7).
//!
//! One step is a sparse matrix–vector product followed by a min over the internal inputs
//! and a max over the inputs of each state. The step is memory bound: the kernel arrays
//! are streamed once per step (10 bytes per nonzero with 16-bit column offsets, 8 with
//! shared stencils, the default on grid kernels; see [`Layout`] and [`AUTO`]), states are
//! processed in parallel chunks, and nothing is allocated per state. The pipelined
//! schedules keep several steps in flight (up to 12, see [`PIPE_DEPTH`]) so that a row's
//! data is fetched from memory once per that many steps. The offsets and stencil row
//! kernels run 4 lanes wide with AVX2 and prefetch their streams where the CPU has AVX2
//! ([`RowKernel`]); every kernel gives the same bits.
//!
//! No infinite horizon here: a plain value iteration that stops on small successive
//! differences gives no bound on its error. The unbounded problems are solved by interval
//! iteration in `interval.rs`, which reuses this module's row kernels.

use crate::error::CoreResult;
use crate::mdp::{check_indices, check_rows, check_structure, MdpRef};
use crate::recursion::{BlockStep, Pipeline, Recursion, Step};
use rayon::prelude::*;

/// Tie rule shared with the structured engine: the policy is the smallest input whose
/// value is within this of the maximum.
pub const TIE_TOL: f64 = 1e-12;

/// States per parallel task.
const CHUNK: usize = 256;

pub use crate::recursion::{PolicyInt, Problem};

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
    debug_assert_eq!(v.len(), m.n_states);
    // SAFETY: v has n_states entries, all initialized.
    unsafe { row_dot_ptr(m, r, v.as_ptr()) }
}

/// [`row_dot`] on a raw value vector.
///
/// # Safety
/// `v` points to `n_states` initialized values, none of the row's columns being written
/// concurrently.
#[inline]
unsafe fn row_dot_ptr(m: &MdpRef<'_>, r: usize, v: *const f64) -> f64 {
    // SAFETY: `check_structure` proved indptr monotone within 0..=nnz and every column
    // index < n_states; the caller vouches for `v`.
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
                *acc += dat.get_unchecked(k + t) * *v.add(*idx.get_unchecked(k + t) as usize);
            }
            k += 4;
        }
        while k < n {
            s[k & 3] += dat.get_unchecked(k) * *v.add(*idx.get_unchecked(k) as usize);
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

/// The dot product of row `r` with `v` through [`Runs`].
///
/// # Safety
/// `runs` encodes `m`; `v` as in [`row_dot_ptr`].
#[inline]
unsafe fn row_dot_runs(m: &MdpRef<'_>, runs: &Runs, r: usize, v: *const f64) -> f64 {
    // SAFETY: the runs were encoded from validated indices (every covered column
    // < n_states) and cover exactly the row's entries indptr[r]..indptr[r+1].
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
            let val = v.add(st);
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
    /// One past the largest column the row reads (0 for a row that reads none): the
    /// step pipeline waits until the previous step has produced the values below it.
    pub hi: Vec<u32>,
}

/// Encodes `m` as [`Offsets`], or `None` when some row spans more than 65535 columns
/// (before its trailing dead entry). `dead[s]`: the value of `s` is 0 at every step.
/// The column indices must have passed [`check_structure`].
pub fn encode_offsets(m: &MdpRef<'_>, dead: &[bool]) -> Option<Offsets> {
    match encode_offsets_impl::<false>(m, dead) {
        Encoded::Done(q) => Some(q),
        Encoded::Wide | Encoded::OutOfRange => None,
    }
}

/// [`encode_offsets`] of an MDP whose rows passed [`check_rows`] but whose column indices
/// are unchecked: the range check of [`check_indices`] fused into the encoding's single
/// read of the indices (they are 210 MB at 5·10^7 nonzeros; reading them twice cost about
/// two steps' time per call). Errors exactly as [`check_indices`].
fn encode_offsets_checked(m: &MdpRef<'_>, dead: &[bool]) -> CoreResult<Option<Offsets>> {
    match encode_offsets_impl::<true>(m, dead) {
        Encoded::Done(q) => Ok(Some(q)),
        // The full scan names the first bad entry it finds, as `check_structure` does;
        // a wide row with every index in range falls back to the plain layout.
        Encoded::Wide | Encoded::OutOfRange => check_indices(m).map(|()| None),
    }
}

/// Prefetches the column indices 4 KiB past the row `a .. z`, one prefetch per cache line
/// of its span there. The encoders read the rows in order, but without it every row waited
/// on its first lines (half of the offsets encoder's time).
#[inline(always)]
fn prefetch_indices(m: &MdpRef<'_>, a: usize, z: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let p = m.indices.as_ptr().wrapping_add(a + 1024) as *const i8;
        let mut k = 0;
        while k < 4 * (z - a) {
            // SAFETY: a prefetch is a hint; past the end of the array it never faults.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(k)) };
            k += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (m, a, z);
}

/// The outcome of [`encode_offsets_impl`].
enum Encoded {
    Done(Offsets),
    /// A row spans more than 65535 columns.
    Wide,
    /// A column index is not a state (only looked for with `CHECK`).
    OutOfRange,
}

/// [`encode_offsets`], checking with `CHECK` that every column index is below `n_states`
/// (else the indices must have been checked before). Parallel over blocks of rows, each
/// writing its own part of the fresh arrays once (no zero fill before).
fn encode_offsets_impl<const CHECK: bool>(m: &MdpRef<'_>, dead: &[bool]) -> Encoded {
    use std::mem::MaybeUninit;
    let n_rows = m.indptr.len() - 1;
    let nnz = m.data.len();
    let n = m.n_states as u32;
    let mut off: Vec<u16> = Vec::with_capacity(nnz);
    let mut base: Vec<u32> = Vec::with_capacity(n_rows);
    let mut len: Vec<u32> = Vec::with_capacity(n_rows);
    let mut hi_end: Vec<u32> = Vec::with_capacity(n_rows);
    type Task<'a> = (
        usize,
        usize,
        &'a mut [MaybeUninit<u16>],
        &'a mut [MaybeUninit<u32>],
        &'a mut [MaybeUninit<u32>],
        &'a mut [MaybeUninit<u32>],
    );
    // Disjoint output slices per block of rows, filled in parallel.
    let mut tasks: Vec<Task<'_>> = Vec::with_capacity(n_rows / RUN_CHUNK + 1);
    {
        let mut o = &mut off.spare_capacity_mut()[..nnz];
        let mut b = &mut base.spare_capacity_mut()[..n_rows];
        let mut l = &mut len.spare_capacity_mut()[..n_rows];
        let mut e = &mut hi_end.spare_capacity_mut()[..n_rows];
        let mut r0 = 0;
        while r0 < n_rows {
            let r1 = (r0 + RUN_CHUNK).min(n_rows);
            let k = (m.indptr[r1] - m.indptr[r0]) as usize;
            let (oa, ob) = std::mem::take(&mut o).split_at_mut(k);
            let (ba, bb) = std::mem::take(&mut b).split_at_mut(r1 - r0);
            let (la, lb) = std::mem::take(&mut l).split_at_mut(r1 - r0);
            let (ea, eb) = std::mem::take(&mut e).split_at_mut(r1 - r0);
            tasks.push((r0, r1, oa, ba, la, ea));
            o = ob;
            b = bb;
            l = lb;
            e = eb;
            r0 = r1;
        }
        // The rows cover 0..nnz (`check_rows`), so the blocks fill every entry.
        debug_assert!(o.is_empty());
    }
    let wide = std::sync::atomic::AtomicBool::new(false);
    let ok = tasks.into_par_iter().all(|(r0, r1, o, b, l, e)| {
        let first = m.indptr[r0] as usize;
        for r in r0..r1 {
            let (a, z_all) = (m.indptr[r] as usize, m.indptr[r + 1] as usize);
            prefetch_indices(m, a, z_all);
            let Some((&last, body)) = m.indices[a..z_all].split_last() else {
                b[r - r0].write(0);
                l[r - r0].write(0);
                e[r - r0].write(0);
                continue;
            };
            // The bounds of all entries but the last (one pass for both: min and max
            // vectorize), then the last, which is dropped when its state is dead.
            let (lo, hi) = body
                .iter()
                .fold((u32::MAX, 0u32), |(lo, hi), &c| (lo.min(c), hi.max(c)));
            if CHECK && (hi >= n || last >= n) {
                return false;
            }
            let keep_last = !dead[last as usize];
            let (lo, hi) = if keep_last {
                (lo.min(last), hi.max(last))
            } else if body.is_empty() {
                (0, 0)
            } else {
                (lo, hi)
            };
            let z = if keep_last { z_all } else { z_all - 1 };
            let cols = &m.indices[a..z];
            if hi - lo > u16::MAX as u32 {
                wide.store(true, std::sync::atomic::Ordering::Relaxed);
                return false;
            }
            b[r - r0].write(lo);
            l[r - r0].write((z - a) as u32);
            e[r - r0].write(if z > a { hi + 1 } else { 0 });
            // The dropped trailing entry's slot is never read; it is written too, so
            // that every entry of `off` is initialized.
            let dst = &mut o[a - first..z_all - first];
            // Zipped slices, no index arithmetic: the loop vectorizes.
            for (d, &c) in dst.iter_mut().zip(cols) {
                d.write((c - lo) as u16);
            }
            for d in &mut dst[cols.len()..] {
                d.write(0);
            }
        }
        true
    });
    if !ok {
        return if wide.into_inner() {
            Encoded::Wide
        } else {
            Encoded::OutOfRange
        };
    }
    // SAFETY: the blocks cover rows 0..n_rows and entries 0..nnz (indptr runs from 0 to
    // nnz, non-decreasing: `check_rows`), and every task wrote each entry of its slices.
    unsafe {
        off.set_len(nnz);
        base.set_len(n_rows);
        len.set_len(n_rows);
        hi_end.set_len(n_rows);
    }
    Encoded::Done(Offsets {
        base,
        len,
        off,
        hi: hi_end,
    })
}

/// One row's dot product with `v`, with the [`row_kernel`] of this CPU (the same bits
/// either way): the interval iteration's entry, which has no chunk loop to dispatch once.
#[inline]
pub(crate) fn row_dot_offsets(m: &MdpRef<'_>, q: &Offsets, r: usize, v: &[f64]) -> f64 {
    debug_assert_eq!(v.len(), m.n_states);
    #[cfg(target_arch = "x86_64")]
    if row_kernel() == RowKernel::Avx2 {
        // SAFETY: v has n_states entries, all initialized; the CPU has AVX2.
        return unsafe { row_dot_offsets_avx2(m, q, r, v.as_ptr()) };
    }
    // SAFETY: v has n_states entries, all initialized.
    unsafe { row_dot_offsets_ptr(m, q, r, v.as_ptr()) }
}

/// Column offsets a row kernel reads: 16-bit per nonzero ([`Offsets`]) or 32-bit from a
/// stencil table ([`Stencils`]).
trait Off: Copy {
    fn get(self) -> usize;
    /// Four offsets as the gather's i32 lanes.
    ///
    /// # Safety
    /// `p` points to 4 offsets, each below 2^31; a CPU with AVX2.
    #[cfg(target_arch = "x86_64")]
    unsafe fn load4(p: *const Self) -> std::arch::x86_64::__m128i;
}
impl Off for u16 {
    #[inline(always)]
    fn get(self) -> usize {
        self as usize
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load4(p: *const u16) -> std::arch::x86_64::__m128i {
        use std::arch::x86_64::*;
        // SAFETY: the caller's contract (8 bytes readable).
        unsafe { _mm_cvtepu16_epi32(_mm_loadl_epi64(p as *const __m128i)) }
    }
}
impl Off for u32 {
    #[inline(always)]
    fn get(self) -> usize {
        self as usize
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load4(p: *const u32) -> std::arch::x86_64::__m128i {
        // SAFETY: the caller's contract (16 bytes readable).
        unsafe { std::arch::x86_64::_mm_loadu_si128(p as *const std::arch::x86_64::__m128i) }
    }
}

/// The sparse engine's row dot product `Σ_k dat[k]·vb[off[k]]` over `n` entries in its
/// fixed order: entry k into `s_{k mod 4}` in order, the `n mod 4` trailing entries into
/// `s0`, then `(s0 + s1) + (s2 + s3)`. Every row kernel of every layout computes exactly
/// these sums, which is why the layouts give the same bits.
///
/// # Safety
/// `dat` and `off` point to `n` entries, `vb[off[k]]` are initialized values.
#[inline(always)]
unsafe fn dot_scalar<O: Off>(dat: *const f64, off: *const O, vb: *const f64, n: usize) -> f64 {
    // SAFETY: the caller's contract.
    unsafe {
        let (mut s0, mut s1, mut s2, mut s3) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let mut k = 0;
        while k + 4 <= n {
            // As in the AVX2 kernel: one prefetch per cache line, 4 KiB ahead.
            #[cfg(target_arch = "x86_64")]
            if k % 8 == 0 {
                use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
                _mm_prefetch::<_MM_HINT_T0>(dat.wrapping_add(k + PREFETCH_DATA) as *const i8);
            }
            s0 += *dat.add(k) * *vb.add((*off.add(k)).get());
            s1 += *dat.add(k + 1) * *vb.add((*off.add(k + 1)).get());
            s2 += *dat.add(k + 2) * *vb.add((*off.add(k + 2)).get());
            s3 += *dat.add(k + 3) * *vb.add((*off.add(k + 3)).get());
            k += 4;
        }
        while k < n {
            s0 += *dat.add(k) * *vb.add((*off.add(k)).get());
            k += 1;
        }
        (s0 + s1) + (s2 + s3)
    }
}

/// [`dot_scalar`] with AVX2: lane t of one accumulator is `s_t` (4 probabilities loaded, 4
/// offsets widened, a 4-element gather from the values, a multiply and an add, no FMA: it
/// would round once instead of twice), the tail into lane 0, then `(s0 + s1) + (s2 + s3)`:
/// the same bits. `PF_OFF`: prefetch the offsets too (a per-nonzero stream; a stencil
/// table stays in L1).
///
/// # Safety
/// As [`dot_scalar`], every offset below 2^31, on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dot_avx2<O: Off, const PF_OFF: bool>(
    dat: *const f64,
    off: *const O,
    vb: *const f64,
    n: usize,
) -> f64 {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract; a 4-entry chunk is read only when all 4 are among
    // the n entries.
    unsafe {
        let mut acc = _mm256_setzero_pd();
        let mut k = 0;
        while k + 4 <= n {
            // One prefetch per cache line of each stream; a prefetch past the end of
            // the arrays is a hint, never a fault.
            if k % 8 == 0 {
                _mm_prefetch::<_MM_HINT_T0>(dat.wrapping_add(k + PREFETCH_DATA) as *const i8);
            }
            if PF_OFF && k % 32 == 0 {
                _mm_prefetch::<_MM_HINT_T0>(off.wrapping_add(k + PREFETCH_OFF) as *const i8);
            }
            let x = _mm256_i32gather_pd::<8>(vb, O::load4(off.add(k)));
            acc = _mm256_add_pd(acc, _mm256_mul_pd(_mm256_loadu_pd(dat.add(k)), x));
            k += 4;
        }
        let mut s = [0.0f64; 4];
        _mm256_storeu_pd(s.as_mut_ptr(), acc);
        while k < n {
            s[0] += *dat.add(k) * *vb.add((*off.add(k)).get());
            k += 1;
        }
        (s[0] + s[1]) + (s[2] + s[3])
    }
}

/// Row `r`'s probabilities, 16-bit offsets, values from its base, and entry count.
///
/// # Safety
/// `q` encodes `m`; `v` points to `n_states` values.
#[inline(always)]
unsafe fn offsets_row(
    m: &MdpRef<'_>,
    q: &Offsets,
    r: usize,
    v: *const f64,
) -> (*const f64, *const u16, *const f64, usize) {
    // SAFETY: encoded from validated indices: base + off < n_states for the first len[r]
    // entries of the row, which lie within indptr[r]..indptr[r+1].
    unsafe {
        let a = *m.indptr.get_unchecked(r) as usize;
        (
            m.data.as_ptr().add(a),
            q.off.as_ptr().add(a),
            v.add(*q.base.get_unchecked(r) as usize),
            *q.len.get_unchecked(r) as usize,
        )
    }
}

/// [`row_dot_offsets`] on a raw value vector: reads `v` only below `q.hi[r]`.
///
/// # Safety
/// `q` encodes `m`; `v` as in [`row_dot_ptr`].
#[inline]
unsafe fn row_dot_offsets_ptr(m: &MdpRef<'_>, q: &Offsets, r: usize, v: *const f64) -> f64 {
    // SAFETY: the caller's contract is `offsets_row`'s and `dot_scalar`'s.
    unsafe {
        let (dat, off, vb, n) = offsets_row(m, q, r, v);
        dot_scalar(dat, off, vb, n)
    }
}

/// The row kernels of the offsets and stencil layouts: the scalar [`dot_scalar`], or the
/// same sums 4 lanes wide with AVX2, [`dot_avx2`] (chosen at run time; the crate is built
/// for generic x86-64). Both give the same bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowKernel {
    Scalar,
    Avx2,
}

/// How far ahead, in entries of the row arrays, the SIMD kernel prefetches the
/// probabilities and the offsets: 4 KiB of each. Without it one thread streaming a
/// kernel far larger than the caches waited on memory (10 steps at 5·10^7 nonzeros:
/// 0.98 s of CPU, 0.56–0.64 s with it); 4–8 KiB measured alike, 1 KiB gained nothing
/// (benches/README.md, "Roofline").
const PREFETCH_DATA: usize = 512;
const PREFETCH_OFF: usize = 2048;

/// `false` makes [`row_kernel`] pick the scalar kernel (benches compare both).
static SIMD: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Lets [`row_kernel`] pick a SIMD kernel (`true`, the default) or not, and returns the
/// previous setting. For benches/bench_roofline.py: results are the same bits either way.
#[doc(hidden)]
pub fn set_simd(on: bool) -> bool {
    SIMD.swap(on, std::sync::atomic::Ordering::Relaxed)
}

/// The row kernel of this CPU: AVX2 where it has it and [`set_simd`] allows it.
pub fn row_kernel() -> RowKernel {
    #[cfg(target_arch = "x86_64")]
    if SIMD.load(std::sync::atomic::Ordering::Relaxed)
        && std::arch::is_x86_feature_detected!("avx2")
    {
        return RowKernel::Avx2;
    }
    RowKernel::Scalar
}

/// [`row_dot_offsets_ptr`] with AVX2 ([`dot_avx2`]; the same bits).
///
/// # Safety
/// As [`row_dot_offsets_ptr`], on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn row_dot_offsets_avx2(m: &MdpRef<'_>, q: &Offsets, r: usize, v: *const f64) -> f64 {
    // SAFETY: as in `row_dot_offsets_ptr`; 16-bit offsets are below 2^31.
    unsafe {
        let (dat, off, vb, n) = offsets_row(m, q, r, v);
        dot_avx2::<u16, true>(dat, off, vb, n)
    }
}

/// [`row_dot_stencil`] with AVX2 ([`dot_avx2`]; the same bits).
///
/// # Safety
/// As [`row_dot_stencil`], on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn row_dot_stencil_avx2(m: &MdpRef<'_>, q: &Stencils, r: usize, v: *const f64) -> f64 {
    // SAFETY: as in `row_dot_stencil`; the offsets fit i32 (checked by the encoder).
    unsafe {
        let (dat, off, vb, n) = stencil_row(m, q, r, v);
        dot_avx2::<u32, false>(dat, off, vb, n)
    }
}

/// Column indices as a per-row base and a shared stencil: row `r` reads the values
/// `base[r] + off[t]` for the entries `t` in `ptr[p] .. ptr[p + 1]` of its stencil
/// `p = pat[r]`, in the order of its entries in `data` (from `indptr[r]`); a trailing
/// entry into a dead state is dropped as in [`Offsets`]. A stencil's offsets are the
/// [`Offsets`] layout's `off` of each of its rows, so the row kernels are those of the
/// offsets with the offsets read from the stencil table: the same bits.
///
/// Grid kernels have few distinct stencils (one for the interior, a few near the faces
/// of the grid), also after the probabilities are perturbed. The table (here 25 stencils,
/// 5 KB) stays in L1, so a row costs 8 bytes of columns (its base and stencil id, plus
/// its `indptr`) whatever its length: ~8.3 bytes per nonzero in all instead of 10.4 with
/// [`Offsets`], and a call allocates 12 bytes per row instead of 2 per nonzero.
#[derive(Debug, Default)]
pub struct Stencils {
    pub base: Vec<u32>,
    pub pat: Vec<u32>,
    pub ptr: Vec<u32>,
    pub off: Vec<u32>,
    /// As [`Offsets::hi`].
    pub hi: Vec<u32>,
}

/// A multiply–rotate hasher for the stencil keys (short `u32` slices): SipHash would
/// cost more than the encoding's memory traffic.
#[derive(Default, Clone, Copy)]
struct KeyHasher(u64);
impl std::hash::Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_u32(&mut self, x: u32) {
        self.write_u64(x as u64);
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, x: usize) {
        self.write_u64(x as u64);
    }
}
type KeyMap = std::collections::HashMap<Vec<u32>, u32, std::hash::BuildHasherDefault<KeyHasher>>;

/// Encodes `m` as [`Stencils`], or `None` when the rows do not share their stencils
/// (more than one distinct stencil per 64 rows, more than 256 in a block of rows, or
/// more than 2^16 stencil entries in all) or a row spans 2^31 columns. `dead` as in
/// [`encode_offsets`]. The column indices must have passed [`check_structure`].
pub fn encode_stencils(m: &MdpRef<'_>, dead: &[bool]) -> Option<Stencils> {
    match encode_stencils_impl::<false>(m, dead) {
        StencilsEncoded::Done(q) => Some(q),
        StencilsEncoded::Unshared | StencilsEncoded::OutOfRange => None,
    }
}

/// The outcome of [`encode_stencils_impl`].
enum StencilsEncoded {
    Done(Stencils),
    /// The rows do not share their stencils (see [`encode_stencils`]).
    Unshared,
    /// A column index is not a state (only looked for with `CHECK`).
    OutOfRange,
}

/// [`encode_stencils`] of an MDP whose rows passed [`check_rows`], checking with `CHECK`
/// that every column index is a state (in the encoding's one read of the indices, as
/// [`encode_offsets_checked`] does).
fn encode_stencils_impl<const CHECK: bool>(m: &MdpRef<'_>, dead: &[bool]) -> StencilsEncoded {
    let n_rows = m.indptr.len() - 1;
    let n = m.n_states as u64;
    let max_pats = (n_rows / 64).max(64);
    // Rows that share no stencils (a random MDP) give up within a few hundred rows, not
    // after hashing every row.
    let block_pats = max_pats.min(256);
    let mut base = vec![0u32; n_rows];
    let mut pat = vec![0u32; n_rows];
    let mut hi = vec![0u32; n_rows];
    let bad = std::sync::atomic::AtomicBool::new(false);
    // Per block of rows: its distinct stencils (flattened off, len pairs) and each row's
    // local stencil id; the blocks' stencils are merged afterwards.
    let blocks: Option<Vec<Vec<Vec<u32>>>> = base
        .par_chunks_mut(RUN_CHUNK)
        .zip(pat.par_chunks_mut(RUN_CHUNK))
        .zip(hi.par_chunks_mut(RUN_CHUNK))
        .enumerate()
        .map(|(blk, ((b, p), e))| {
            let mut map = KeyMap::default();
            let mut keys: Vec<Vec<u32>> = Vec::new();
            let mut key: Vec<u32> = Vec::new();
            let mut last = u32::MAX;
            for i in 0..b.len() {
                let r = blk * RUN_CHUNK + i;
                let (a, mut z) = (m.indptr[r] as usize, m.indptr[r + 1] as usize);
                prefetch_indices(m, a, z);
                if z > a {
                    let last = m.indices[z - 1];
                    if CHECK && last as u64 >= n {
                        bad.store(true, std::sync::atomic::Ordering::Relaxed);
                        return None;
                    }
                    if dead[last as usize] {
                        z -= 1;
                    }
                }
                let cols = &m.indices[a..z];
                let lo = cols.iter().copied().min().unwrap_or(0);
                key.clear();
                let mut end = 0u64;
                let mut k = 0;
                while k < cols.len() {
                    let s = cols[k] - lo;
                    let mut l = 1usize;
                    while k + l < cols.len() && cols[k + l] == cols[k].wrapping_add(l as u32) {
                        l += 1;
                    }
                    key.push(s);
                    key.push(l as u32);
                    end = end.max(s as u64 + l as u64);
                    k += l;
                }
                let top = lo as u64 + end;
                if CHECK && z > a && top > n {
                    bad.store(true, std::sync::atomic::Ordering::Relaxed);
                    return None;
                }
                if end > i32::MAX as u64 || top > u32::MAX as u64 {
                    return None;
                }
                b[i] = lo;
                e[i] = if z > a { top as u32 } else { 0 };
                // Neighbouring rows (the inputs of one state) mostly share a stencil.
                let id = if last != u32::MAX && keys[last as usize] == key {
                    last
                } else if let Some(&id) = map.get(&key) {
                    id
                } else {
                    if keys.len() >= block_pats {
                        return None;
                    }
                    let id = keys.len() as u32;
                    keys.push(key.clone());
                    map.insert(key.clone(), id);
                    id
                };
                p[i] = id;
                last = id;
            }
            Some(keys)
        })
        .collect();
    let Some(blocks) = blocks else {
        return if bad.into_inner() {
            StencilsEncoded::OutOfRange
        } else {
            StencilsEncoded::Unshared
        };
    };
    // Global ids: the blocks' stencils merged in order.
    let mut map = KeyMap::default();
    let mut keys: Vec<&Vec<u32>> = Vec::new();
    let remap: Vec<Vec<u32>> = blocks
        .iter()
        .map(|bk| {
            bk.iter()
                .map(|k| {
                    *map.entry(k.clone()).or_insert_with(|| {
                        keys.push(k);
                        keys.len() as u32 - 1
                    })
                })
                .collect()
        })
        .collect();
    // The table must stay in the cache.
    let n_entries: usize = keys
        .iter()
        .map(|k| {
            k.iter()
                .skip(1)
                .step_by(2)
                .map(|&l| l as usize)
                .sum::<usize>()
        })
        .sum();
    if keys.len() > max_pats || n_entries > 1 << 16 {
        return StencilsEncoded::Unshared;
    }
    pat.par_chunks_mut(RUN_CHUNK)
        .zip(&remap)
        .for_each(|(p, g)| p.iter_mut().for_each(|x| *x = g[*x as usize]));
    let mut q = Stencils {
        base,
        pat,
        ptr: Vec::with_capacity(keys.len() + 1),
        off: Vec::with_capacity(n_entries),
        hi,
    };
    q.ptr.push(0);
    for k in keys {
        for w in k.chunks_exact(2) {
            q.off.extend(w[0]..w[0] + w[1]);
        }
        q.ptr.push(q.off.len() as u32);
    }
    StencilsEncoded::Done(q)
}

/// Row `r`'s probabilities, stencil offsets, values from its base, and entry count.
///
/// # Safety
/// `q` encodes `m`; `v` points to `n_states` values.
#[inline(always)]
unsafe fn stencil_row(
    m: &MdpRef<'_>,
    q: &Stencils,
    r: usize,
    v: *const f64,
) -> (*const f64, *const u32, *const f64, usize) {
    // SAFETY: encoded from validated indices: base + off < hi[r] <= n_states for each of
    // the stencil's entries, as many as the row's entries after the dropped dead one,
    // within indptr[r]..indptr[r+1].
    unsafe {
        let a = *m.indptr.get_unchecked(r) as usize;
        let p = *q.pat.get_unchecked(r) as usize;
        let e0 = *q.ptr.get_unchecked(p) as usize;
        let n = *q.ptr.get_unchecked(p + 1) as usize - e0;
        (
            m.data.as_ptr().add(a),
            q.off.as_ptr().add(e0),
            v.add(*q.base.get_unchecked(r) as usize),
            n,
        )
    }
}

/// The dot product of row `r` with `v` through [`Stencils`]: [`dot_scalar`] with the
/// row's offsets from its stencil, the sums of [`row_dot_offsets_ptr`] (the same bits).
///
/// # Safety
/// `q` encodes `m`; `v` as in [`row_dot_ptr`], below `q.hi[r]`.
#[inline]
unsafe fn row_dot_stencil(m: &MdpRef<'_>, q: &Stencils, r: usize, v: *const f64) -> f64 {
    // SAFETY: the caller's contract is `stencil_row`'s and `dot_scalar`'s.
    unsafe {
        let (dat, off, vb, n) = stencil_row(m, q, r, v);
        dot_scalar(dat, off, vb, n)
    }
}

/// The column encoding chosen for one value iteration.
enum Cols {
    Plain,
    Runs(Runs),
    Offsets(Offsets),
    Stencils(Stencils),
}

impl Cols {
    /// One past the largest column each row reads, where the layout knows it.
    fn hi(&self) -> Option<&[u32]> {
        match self {
            Cols::Offsets(q) => Some(&q.hi),
            Cols::Stencils(q) => Some(&q.hi),
            _ => None,
        }
    }
}

/// Per-thread buffers of [`step_chunk`].
#[derive(Default)]
struct Scratch {
    /// The inputs' values of one state.
    g: Vec<f64>,
}

/// One Bellman step for the states `s0 .. s0 + out.len()`.
///
/// # Safety
/// `next` points to `n_states` values, those the rows of these states read (below
/// [`Offsets::hi`] with the offsets layout, any column otherwise) initialized and not
/// written concurrently; `cols` encodes `m`.
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn step_chunk<P: PolicyInt>(
    m: &MdpRef<'_>,
    cols: &Cols,
    pb: &Problem<'_>,
    kernel: RowKernel,
    s0: usize,
    next: *const f64,
    out: &mut [f64],
    pol: &mut [P],
    scratch: &mut Scratch,
) {
    #[cfg(target_arch = "x86_64")]
    {
        /// The whole chunk compiled with AVX2, so that the row kernel inlines.
        #[target_feature(enable = "avx2")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx2<P: PolicyInt>(
            m: &MdpRef<'_>,
            cols: &Cols,
            pb: &Problem<'_>,
            s0: usize,
            next: *const f64,
            out: &mut [f64],
            pol: &mut [P],
            scratch: &mut Scratch,
        ) {
            // SAFETY: the caller's contract; the CPU has AVX2.
            unsafe { step_chunk_body::<P, true>(m, cols, pb, s0, next, out, pol, scratch) }
        }
        if kernel == RowKernel::Avx2 {
            // SAFETY: the caller's contract; `RowKernel::Avx2` is only chosen (by
            // `row_kernel`) on a CPU with AVX2.
            return unsafe { avx2(m, cols, pb, s0, next, out, pol, scratch) };
        }
    }
    let _ = kernel;
    // SAFETY: the caller's contract.
    unsafe { step_chunk_body::<P, false>(m, cols, pb, s0, next, out, pol, scratch) }
}

/// [`step_chunk`] with the AVX2 row kernel (`AVX2`, in a function compiled for AVX2) or
/// the scalar one.
///
/// # Safety
/// As [`step_chunk`]; with `AVX2`, a CPU with AVX2.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn step_chunk_body<P: PolicyInt, const AVX2: bool>(
    m: &MdpRef<'_>,
    cols: &Cols,
    pb: &Problem<'_>,
    s0: usize,
    next: *const f64,
    out: &mut [f64],
    pol: &mut [P],
    scratch: &mut Scratch,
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
        scratch.g.clear();
        let mut best = f64::NEG_INFINITY;
        let mut r = r0;
        while r < r1 {
            let mut g = f64::INFINITY;
            for rr in r..r + ni {
                // SAFETY: the caller's contract.
                let x = unsafe {
                    match cols {
                        Cols::Plain => row_dot_ptr(m, rr, next),
                        Cols::Runs(q) => row_dot_runs(m, q, rr, next),
                        #[cfg(target_arch = "x86_64")]
                        Cols::Offsets(q) if AVX2 => row_dot_offsets_avx2(m, q, rr, next),
                        Cols::Offsets(q) => row_dot_offsets_ptr(m, q, rr, next),
                        #[cfg(target_arch = "x86_64")]
                        Cols::Stencils(q) if AVX2 => row_dot_stencil_avx2(m, q, rr, next),
                        Cols::Stencils(q) => row_dot_stencil(m, q, rr, next),
                    }
                };
                g = g.min(x);
            }
            best = best.max(g);
            scratch.g.push(g);
            r += ni;
        }
        let arg = scratch
            .g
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
    /// row spans more than 65535 columns. One parallel sweep per step.
    Offsets,
    /// [`Layout::Offsets`] with the steps pipelined across threads (see [`Pipeline`]);
    /// per-step sweeps where the pipeline does not apply (one thread, a row reading far
    /// ahead of its state, the offsets fallback).
    Pipelined,
    /// Shared stencils ([`Stencils`]), falling back to [`Layout::Offsets`] when the
    /// rows do not share them (then to plain). One parallel sweep per step.
    Stencils,
    /// [`Layout::Stencils`] with the steps pipelined as in [`Layout::Pipelined`].
    StencilsPipelined,
    /// [`AUTO`].
    Auto,
}

/// The layout of [`Layout::Auto`]: the one measured fastest in benches/README.md
/// ("Roofline"). Since the seventh session the stencil layouts run the offsets kernels
/// with the offsets read from the stencil table (8.4 instead of 10.4 bytes per nonzero
/// from memory, 12 bytes per row allocated per call instead of 2 per nonzero); on the
/// perturbed Gaussian MDP the pipelined stencils took 0.817 s against 0.903 for the
/// pipelined offsets (medians of 12 calls alternated in one process, 1-step calls 0.084
/// against 0.104). Where the rows share no stencils (any MDP that is not a grid kernel)
/// the encoder gives up within a few hundred rows and the pipelined offsets run. Every
/// layout gives the same bits, so the choice changes no result.
/// Measured on grid kernels (runs of ~7 columns), the runs layout saves bandwidth too,
/// but its per-run overhead and its encoding (~4 steps' time per call) ate the gain.
pub const AUTO: Layout = Layout::StencilsPipelined;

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
/// entries; one extra `n_states` buffer is allocated for the alternating steps, two with
/// the pipelined schedules, so the values need 2 or 3 × n_states instead of
/// (horizon + 1) × n_states). The policy is always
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
    value_iteration_kernel(
        m,
        pb,
        layout,
        row_kernel(),
        PIPE_DEPTH,
        keep_all,
        values,
        policy,
        cancel,
    )
}

/// [`value_iteration_keep`] with the row kernel and the most steps in flight of the
/// pipelined schedules given (tests run every kernel and several depths).
#[allow(clippy::too_many_arguments)]
fn value_iteration_kernel<P: PolicyInt>(
    m: &MdpRef<'_>,
    pb: &Problem<'_>,
    layout: Layout,
    kernel: RowKernel,
    max_depth: usize,
    keep_all: bool,
    values: &mut [f64],
    policy: &mut [P],
    cancel: &mut dyn FnMut() -> bool,
) -> CoreResult<()> {
    let layout = if layout == Layout::Auto { AUTO } else { layout };
    let h = pb.horizon;
    // The offsets layouts check the column indices while they encode them (one read of
    // the indices instead of two); every other path checks them first.
    let fused = h > 0
        && matches!(
            layout,
            Layout::Offsets | Layout::Pipelined | Layout::Stencils | Layout::StencilsPipelined
        );
    if fused {
        check_rows(m)?;
    } else {
        check_structure(m)?;
    }
    let n = m.n_states;
    let rec = Recursion {
        problem: *pb,
        n_states: n,
        sink: None,
        keep_all,
    };
    if let Err(e) = rec.check(max_inputs(m), values, policy) {
        // The errors in the order of the unfused checks: the indices' first.
        if fused {
            check_indices(m)?;
        }
        return Err(e);
    }
    let dead: Vec<bool> = (0..n)
        .map(|s| !pb.safe[s] && !pb.target.is_some_and(|t| t[s]))
        .collect();
    let cols = match layout {
        Layout::Plain | Layout::Auto => Cols::Plain,
        _ if h == 0 => Cols::Plain,
        Layout::Runs => Cols::Runs(encode_runs(m)),
        Layout::Offsets | Layout::Pipelined => {
            encode_offsets_checked(m, &dead)?.map_or(Cols::Plain, Cols::Offsets)
        }
        Layout::Stencils | Layout::StencilsPipelined => {
            match encode_stencils_impl::<true>(m, &dead) {
                StencilsEncoded::Done(q) => Cols::Stencils(q),
                // A bad index: the offsets encoder finds it again and names it as
                // `check_structure` does.
                StencilsEncoded::OutOfRange | StencilsEncoded::Unshared => {
                    encode_offsets_checked(m, &dead)?.map_or(Cols::Plain, Cols::Offsets)
                }
            }
        }
    };
    let engine = Sparse {
        m,
        cols: &cols,
        pb,
        kernel,
    };
    let pipe = matches!(layout, Layout::Pipelined | Layout::StencilsPipelined);
    if let (true, Some(hi)) = (pipe, cols.hi()) {
        if let Some(plan) = pipeline(m, hi, pb, keep_all, max_depth) {
            return rec.run_pipelined(&engine, &plan, values, policy, cancel);
        }
    }
    rec.run(&mut &engine, values, policy, cancel)
}

/// The sparse engine's step: [`step_chunk`] over parallel chunks of states.
struct Sparse<'a> {
    m: &'a MdpRef<'a>,
    cols: &'a Cols,
    pb: &'a Problem<'a>,
    kernel: RowKernel,
}

impl<P: PolicyInt> Step<P> for &Sparse<'_> {
    fn step(&mut self, _k: usize, next: &[f64], out: &mut [f64], pol: &mut [P]) {
        let (m, cols, pb, kernel) = (self.m, self.cols, self.pb, self.kernel);
        out.par_chunks_mut(CHUNK)
            .zip(pol.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each_init(Scratch::default, |scratch, (c, (o, p))| {
                // SAFETY: `next` is a whole step's values, read-only during this step.
                unsafe { step_chunk(m, cols, pb, kernel, c * CHUNK, next.as_ptr(), o, p, scratch) }
            });
    }
}

impl<P: PolicyInt> BlockStep<P> for Sparse<'_> {
    type Scratch = Scratch;

    unsafe fn step_block(
        &self,
        _k: usize,
        a: usize,
        next: *const f64,
        out: &mut [f64],
        pol: &mut [P],
        scratch: &mut Scratch,
    ) {
        // SAFETY: the caller's contract is `step_chunk`'s.
        unsafe {
            step_chunk(
                self.m,
                self.cols,
                self.pb,
                self.kernel,
                a,
                next,
                out,
                pol,
                scratch,
            )
        }
    }
}

/// States per block of the step pipeline: the unit of its progress counters. Smaller
/// blocks shorten the lag between the steps in flight (a shorter reuse window): on both
/// threads of the idle 2-core VM the 50-step call on the perturbed Gaussian MDP took
/// 0.810–0.841 s with 128, 0.824–0.876 with 64, 0.868–0.973 with 256 and 0.855–0.875
/// with 512 (medians of 5, alternated runs, depth 12). Every size gives the same bits.
const PIPE_BLOCK: usize = 128;

/// The most steps in flight of the pipelined schedules (fewer where the task order does
/// not fit them, see [`Pipeline::depth`]; 2 when only step 0's values are kept). A row is
/// fetched from memory once per `depth` steps and re-read from the cache by the others.
/// On the perturbed Gaussian MDP of benches/README.md ("Roofline", 5.25·10^7 nonzeros, one
/// thread, CPU time of 20 steps) depths 2, 3, 4, 6, 8 took 0.80–0.85, 0.76–0.79, 0.75,
/// 0.69–0.74 and 0.70 s; 12 and 16 were slower in some runs (their reuse window outgrows
/// what the cache keeps). On both threads of the idle 2-core VM, the 50-step call took
/// 0.873–0.887 s at depth 6 and 0.826–0.858 s at 12 (medians of 5, four alternated runs;
/// 10, 16, 20: 0.875–0.878, 0.841–0.851, 0.872–0.899), so 12. Every depth gives the
/// same bits; a machine with a smaller last-level cache may prefer fewer.
const PIPE_DEPTH: usize = 12;

/// Where the step pipeline applies, and what each block of states waits for: `None`
/// when the pipeline would not help (a horizon below 2, few blocks, or rows reading far
/// ahead of their state: then the next step could start only near the end of the
/// previous one).
fn pipeline(
    m: &MdpRef<'_>,
    hi: &[u32],
    pb: &Problem<'_>,
    keep_all: bool,
    max_depth: usize,
) -> Option<Pipeline> {
    let threads = rayon::current_num_threads().min(pb.horizon).min(8);
    let n = m.n_states;
    let nb = n.div_ceil(PIPE_BLOCK);
    if pb.horizon < 2 || nb < 8 * threads {
        return None;
    }
    let mut need: Vec<usize> = (0..nb)
        .into_par_iter()
        .map(|j| {
            let (a, z) = (j * PIPE_BLOCK, ((j + 1) * PIPE_BLOCK).min(n));
            (a..z)
                // Rows of target and unsafe states are never evaluated.
                .filter(|&s| pb.safe[s] && !pb.target.is_some_and(|t| t[s]))
                .flat_map(|s| m.row_groups[s] as usize..m.row_groups[s + 1] as usize)
                .map(|r| hi[r] as usize)
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut run = 0;
    let mut lead = 0;
    for (j, x) in need.iter_mut().enumerate() {
        run = run.max(*x);
        *x = run;
        lead = lead.max(run.saturating_sub((j + 1) * PIPE_BLOCK));
    }
    // A lead of n/8 lets a step start after an eighth of the previous one; the task
    // order needs the lag 2·lead + 2·threads below the blocks of a step (else a
    // task would wait for a later one).
    let lead_blocks = lead.div_ceil(PIPE_BLOCK) + 1;
    let fits = |c: usize| (c - 1) * (lead_blocks + 2 * threads) + lead_blocks + 1 < nb;
    // Keeping step 0 only, the values take 3 rows (documented, and estimated by the
    // callers): 2 steps in flight.
    let most = if keep_all { max_depth.max(2) } else { 2 };
    let depth = (2..=most).rev().find(|&c| fits(c))?;
    (lead <= n / 8).then_some(Pipeline {
        threads,
        depth,
        block: PIPE_BLOCK,
        need,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::CoreError;
    use crate::grid::Grid;
    use crate::kernel::{build, KernelSpec};
    use crate::mdp::{SparseMdp, ROW_SUM_TOL};
    use proptest::prelude::*;

    fn as_ref(m: &SparseMdp) -> (Vec<i64>, Vec<i64>) {
        m.offsets64()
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
        for lay in [
            Layout::Plain,
            Layout::Runs,
            Layout::Offsets,
            Layout::Stencils,
        ] {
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

    /// The row kernels this CPU runs: the scalar one, and AVX2 where the CPU has it.
    fn kernels() -> Vec<RowKernel> {
        let mut k = vec![RowKernel::Scalar];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            k.push(RowKernel::Avx2);
        }
        k
    }

    /// The AVX2 row kernel against the scalar one, bit for bit, on rows of every length
    /// 0 ..= 70 (every remainder mod 4, rows shorter than one vector), offsets spanning
    /// up to 65535 columns, probabilities and values spread over many binades (so that
    /// the roundings differ between summation orders: a kernel adding in another order
    /// would fail), and a row whose trailing dead entry is dropped.
    #[test]
    fn simd_row_kernel_is_bit_identical_to_the_scalar_one() {
        let n = 70_000usize;
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let (mut ip, mut idx, mut dat) = (vec![0i64], vec![], vec![]);
        for rep in 0..40 {
            for len in 0..=70usize {
                let span = if rep % 2 == 0 { 300 } else { 65_000 };
                let lo = (rnd() % (n as u64 - span)) as u32;
                let mut cols: Vec<u32> = (0..len).map(|_| lo + (rnd() % span) as u32).collect();
                cols.sort_unstable();
                cols.dedup();
                // The last state is dead: a row ending there drops that entry.
                if rep % 5 == 0 {
                    cols.push(n as u32 - 1);
                }
                for &c in &cols {
                    let e = (rnd() % 40) as i32;
                    dat.push((rnd() % 1000 + 1) as f64 / 1000.0 * 2f64.powi(-e));
                    idx.push(c);
                }
                ip.push(idx.len() as i64);
            }
        }
        let rows = ip.len() - 1;
        // Only the rows are read here (the encoder and the row kernels), not the states.
        let rg: Vec<i64> = (0..=rows as i64).collect();
        let m = MdpRef {
            n_states: n,
            row_groups: &rg,
            indptr: &ip,
            indices: &idx,
            data: &dat,
            n_internal: 1,
        };
        let mut dead = vec![false; n];
        dead[n - 1] = true;
        let q = encode_offsets(&m, &dead).unwrap();
        let v: Vec<f64> = (0..n)
            .map(|s| {
                if s == n - 1 {
                    0.0
                } else {
                    (rnd() % 1_000_001) as f64 / 1e6 * 2f64.powi(-((rnd() % 30) as i32))
                }
            })
            .collect();
        let mut vector_rows = 0;
        for r in 0..rows {
            // SAFETY: `q` encodes `m`; `v` has n_states values.
            let a = unsafe { row_dot_offsets_ptr(&m, &q, r, v.as_ptr()) };
            // An independent check of the scalar kernel: the same products summed in
            // row order. The terms are non-negative, so each of the two sums is within
            // (len - 1)·ε of the exact one, relative (the standard bound for recursive
            // summation); they may differ by twice that.
            let (s, t) = (ip[r] as usize, ip[r + 1] as usize);
            let naive: f64 = (s..t).map(|k| dat[k] * v[idx[k] as usize]).sum();
            let tol = 2.0 * (t - s) as f64 * f64::EPSILON * naive;
            assert!((a - naive).abs() <= tol, "row {r}: {a} vs {naive}");
            for kernel in kernels() {
                let b = match kernel {
                    RowKernel::Scalar => a,
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above; the CPU has AVX2 (`kernels`).
                    RowKernel::Avx2 => unsafe { row_dot_offsets_avx2(&m, &q, r, v.as_ptr()) },
                    #[cfg(not(target_arch = "x86_64"))]
                    RowKernel::Avx2 => unreachable!(),
                };
                assert_eq!(a.to_bits(), b.to_bits(), "row {r}, {kernel:?}");
            }
            vector_rows += usize::from(q.len[r] >= 4);
        }
        assert!(vector_rows > rows / 2);
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            kernels().len(),
            1 + usize::from(std::arch::is_x86_feature_detected!("avx2"))
        );
    }

    #[test]
    fn set_simd_chooses_the_row_kernel() {
        let before = set_simd(false);
        assert_eq!(row_kernel(), RowKernel::Scalar);
        set_simd(true);
        assert_eq!(row_kernel(), *kernels().last().unwrap());
        set_simd(before);
    }

    /// The pipelined steps and the stencil layout against the per-step sweeps with
    /// offsets: the same arithmetic, so the same bits, for 2 and 3 threads, both buffer
    /// schemes, safety and reach-avoid, with and without internal inputs, with each row
    /// kernel of the CPU.
    #[test]
    fn pipelined_steps_are_bit_identical_to_per_step_sweeps() {
        let g = Grid::new(&[0.0, 0.0], &[1.0, 1.0], &[120, 90]).unwrap();
        let e = g.widths[0];
        let shifts = [
            0.0,
            0.0,
            e,
            0.3 * e,
            -e,
            0.0,
            0.5 * e,
            -e,
            0.0,
            e,
            -0.2 * e,
            0.0,
        ];
        for ni in [1usize, 2] {
            let spec = KernelSpec {
                grid: &g,
                shifts: &shifts,
                sigma: &[0.6 * e, 0.4 * e],
                cutoff: 1e-9,
                n_internal: ni,
            };
            let (m, _) = build(spec, u64::MAX).unwrap();
            let (rg, ip) = as_ref(&m);
            let r = MdpRef {
                n_states: m.n_states,
                row_groups: &rg,
                indptr: &ip,
                indices: &m.indices,
                data: &m.data,
                n_internal: ni,
            };
            let n = m.n_states;
            let safe: Vec<bool> = (0..n)
                .map(|s| {
                    s + 1 < n && {
                        let x = g.center(s);
                        (x[0] - 0.5).abs() < 0.45 && (x[1] - 0.5).abs() < 0.45 && s % 97 != 5
                    }
                })
                .collect();
            let target: Vec<bool> = (0..n).map(|s| s + 1 < n && s % 41 == 7).collect();
            for threads in [1usize, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                for (h, tgt, keep_all) in [
                    (1, None, true),
                    (7, None, true),
                    (8, None, false),
                    (9, Some(&target[..]), false),
                    (10, Some(&target[..]), true),
                ] {
                    let pb = Problem {
                        safe: &safe,
                        target: tgt,
                        horizon: h,
                    };
                    let dead: Vec<bool> = (0..n)
                        .map(|s| !safe[s] && !tgt.is_some_and(|t: &[bool]| t[s]))
                        .collect();
                    let q = encode_offsets(&r, &dead).unwrap();
                    let plan = |c| pool.install(|| pipeline(&r, &q.hi, &pb, keep_all, c));
                    assert_eq!(plan(2).is_some(), h >= 2, "h = {h}");
                    // Deeper pipelines where the task order fits them (keeping step 0
                    // only: 2 steps in flight, 3 value rows).
                    let deep = if keep_all && h >= 2 { 4 } else { 2 };
                    assert_eq!(plan(4).map(|p| p.depth), (h >= 2).then_some(deep));
                    let rows = if keep_all { h + 1 } else { 1 };
                    let mut out = vec![];
                    let st = encode_stencils(&r, &dead).unwrap();
                    assert!(st.ptr.len() - 1 < 200, "a grid kernel has few stencils");
                    assert_eq!(st.hi, q.hi);
                    let mut lays = vec![];
                    for kernel in kernels() {
                        for lay in [
                            Layout::Offsets,
                            Layout::Pipelined,
                            Layout::Stencils,
                            Layout::StencilsPipelined,
                            Layout::Auto,
                        ] {
                            lays.push((lay, kernel, PIPE_DEPTH));
                        }
                        for depth in [2, 3, 4, 6] {
                            lays.push((Layout::Pipelined, kernel, depth));
                            // The default since the seventh session.
                            lays.push((Layout::StencilsPipelined, kernel, depth));
                        }
                    }
                    for &(lay, kernel, depth) in &lays {
                        let mut v = vec![f64::NAN; rows * n];
                        let mut p = vec![u8::MAX; h * n];
                        pool.install(|| {
                            value_iteration_kernel(
                                &r,
                                &pb,
                                lay,
                                kernel,
                                depth,
                                keep_all,
                                &mut v,
                                &mut p,
                                &mut || false,
                            )
                        })
                        .unwrap();
                        out.push((v, p));
                    }
                    let a = &out[0];
                    for (b, lay) in out[1..].iter().zip(&lays[1..]) {
                        assert!(
                            a.0.iter()
                                .zip(&b.0)
                                .all(|(x, y)| x.to_bits() == y.to_bits()),
                            "values, h = {h}, {threads} threads, {lay:?}"
                        );
                        assert_eq!(a.1, b.1, "policy, h = {h}, {threads} threads, {lay:?}");
                    }
                    assert!(a.0[..n].iter().any(|&x| x > 0.01 && x < 0.99));
                    assert!(a.1.iter().any(|&u| u > 0));
                }
            }
        }
    }

    /// Rows with unshared column sets (a random MDP) are refused by the stencil encoder,
    /// and the value iteration then falls back to the offsets (same bits).
    #[test]
    fn stencils_refuse_unshared_rows() {
        let n = 3000usize;
        let mut ip = vec![0i64];
        let (mut idx, mut dat) = (vec![], vec![]);
        let mut x = 12345u64;
        for _ in 0..n {
            let mut cols: Vec<u32> = (0..6)
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 33) % n as u64) as u32
                })
                .collect();
            cols.sort_unstable();
            cols.dedup();
            let w = 1.0 / cols.len() as f64;
            dat.extend(cols.iter().map(|_| w));
            idx.extend(cols);
            ip.push(idx.len() as i64);
        }
        let rg: Vec<i64> = (0..=n as i64).collect();
        let r = MdpRef {
            n_states: n,
            row_groups: &rg,
            indptr: &ip,
            indices: &idx,
            data: &dat,
            n_internal: 1,
        };
        assert!(encode_stencils(&r, &vec![false; n]).is_none());
        let safe: Vec<bool> = (0..n).map(|s| s % 11 != 0).collect();
        let pb = Problem {
            safe: &safe,
            target: None,
            horizon: 5,
        };
        let mut out = vec![];
        for lay in [Layout::Offsets, Layout::Stencils] {
            let mut v = vec![0.0; 6 * n];
            let mut p = vec![0u8; 5 * n];
            value_iteration_with(&r, &pb, lay, &mut v, &mut p, &mut || false).unwrap();
            out.push(v);
        }
        assert_eq!(out[0], out[1]);
        assert!(out[0][..n].iter().any(|&x| x > 0.01 && x < 0.99));
    }

    #[test]
    fn pipelined_steps_can_be_interrupted() {
        let g = Grid::new(&[0.0, 0.0], &[1.0, 1.0], &[100, 100]).unwrap();
        let e = g.widths[0];
        let spec = KernelSpec {
            grid: &g,
            shifts: &[0.0, 0.0, e, 0.0],
            sigma: &[0.5 * e, 0.5 * e],
            cutoff: 1e-9,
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
        let n = m.n_states;
        let safe: Vec<bool> = (0..n).map(|s| s + 1 < n).collect();
        // One thread runs every task and checks once per step's worth of them, so the
        // third check comes; with two, the checking thread may lose its core on a shared
        // machine while the other finishes the run (then no third check, and no error).
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let h = 20;
            let pb = Problem {
                safe: &safe,
                target: None,
                horizon: h,
            };
            let dead: Vec<bool> = safe.iter().map(|&x| !x).collect();
            let q = encode_offsets(&r, &dead).unwrap();
            assert!(pool.install(|| pipeline(&r, &q.hi, &pb, false, PIPE_DEPTH).is_some()));
            let mut calls = 0;
            let mut v = vec![0.0; n];
            let mut p = vec![0u8; h * n];
            let res = pool.install(|| {
                value_iteration_keep(
                    &r,
                    &pb,
                    Layout::Pipelined,
                    false,
                    &mut v,
                    &mut p,
                    &mut || {
                        calls += 1;
                        calls == 3
                    },
                )
            });
            assert!(calls <= 3, "checked after the interrupt: {calls}");
            if threads == 1 || calls == 3 {
                assert_eq!(calls, 3);
                assert_eq!(res, Err(CoreError::Interrupted));
            } else {
                assert_eq!(res, Ok(()));
            }
        }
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

    /// The offsets layouts check the column indices inside their encoding: every layout
    /// must still reject an out-of-range index with `check_structure`'s error (the same
    /// entry named), wherever it sits (first, middle or last entry of a row, where the
    /// encoder looks up whether the state is dead; in a row spanning more than 65535
    /// columns, which the encoder refuses), also when a mask is wrong too (the index
    /// error comes first, as before), and accept the same arrays with the index fixed.
    #[test]
    fn every_layout_rejects_bad_indices_as_the_structure_check() {
        let n = 70_000usize;
        // Row r of state r: 3 entries, b, b + 1 and b + 2 for b = min(r, n - 3).
        let rg: Vec<i64> = (0..=n as i64).collect();
        let ip: Vec<i64> = (0..=n as i64).map(|r| 3 * r).collect();
        let plain: Vec<u32> = (0..n as u32)
            .map(|r| r.min(n as u32 - 3))
            .flat_map(|b| [b, b + 1, b + 2])
            .collect();
        // The same with the row of state 7 spanning 69 991 columns to a safe state.
        let mut wide = plain.clone();
        wide[3 * 7 + 2] = n as u32 - 2;
        let dat = vec![1.0 / 3.0; 3 * n];
        let safe: Vec<bool> = (0..n).map(|s| s % 3 != 0).collect();
        let h = 4;
        let layouts = [
            Layout::Plain,
            Layout::Runs,
            Layout::Offsets,
            Layout::Pipelined,
            Layout::Stencils,
            Layout::StencilsPipelined,
            Layout::Auto,
        ];
        let solve = |idx: &[u32], lay: Layout, mask: &[bool]| {
            let m = MdpRef {
                n_states: n,
                row_groups: &rg,
                indptr: &ip,
                indices: idx,
                data: &dat,
                n_internal: 1,
            };
            let pb = Problem {
                safe: mask,
                target: None,
                horizon: h,
            };
            let mut v = vec![0.0; (h + 1) * n];
            let mut p = vec![0u8; h * n];
            (
                check_structure(&m),
                value_iteration_with(&m, &pb, lay, &mut v, &mut p, &mut || false),
            )
        };
        let dead: Vec<bool> = safe.iter().map(|&s| !s).collect();
        for (idx, fits) in [(&plain, true), (&wide, false)] {
            let m = MdpRef {
                n_states: n,
                row_groups: &rg,
                indptr: &ip,
                indices: idx,
                data: &dat,
                n_internal: 1,
            };
            assert_eq!(encode_offsets(&m, &dead).is_some(), fits);
        }
        for (lay, good) in layouts.into_iter().flat_map(|l| [(l, &plain), (l, &wide)]) {
            assert_eq!(solve(good, lay, &safe), (Ok(()), Ok(())), "{lay:?}");
            // Entries 0, 1 and 2 of rows 0, 7 (wide), 40 000 and n - 1; a dead
            // (unsafe) state's index n is looked up in the row's last entry.
            for k in [0, 1, 2, 21, 22, 23, 120_001, 120_002, 3 * n - 1] {
                let mut bad = good.clone();
                bad[k] = n as u32 + (k as u32 % 2);
                let (want, got) = solve(&bad, lay, &safe);
                let want = want.unwrap_err();
                assert!(
                    matches!(&want, CoreError::InvalidArgument { arg, .. } if arg == "indices"),
                    "{want:?}"
                );
                assert_eq!(got, Err(want.clone()), "{lay:?}, entry {k}");
                let (_, got) = solve(&bad, lay, &safe[1..]);
                assert_eq!(got, Err(want), "{lay:?}, entry {k}, short mask");
            }
            let (_, got) = solve(good, lay, &safe[1..]);
            assert!(
                matches!(&got, Err(CoreError::InvalidArgument { arg, .. }) if arg == "safe"),
                "{got:?}"
            );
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
