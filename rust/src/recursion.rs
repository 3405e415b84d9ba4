//! The backward recursion of the finite-horizon problems, shared by every engine.
//!
//! Safety and reach-avoid over a horizon T are one recursion whatever the engine (docs/
//! method.md §7): V_T is 1 on the safe (reach-avoid: target) states and 0 elsewhere, then
//! V_k = T(V_{k+1}) for k = T − 1, …, 0, together with row k of the policy. The engines
//! differ only in how they compute one step: a sparse matrix–vector product (`vi.rs`),
//! separable banded convolutions (`structured.rs`), dense correlated stencils
//! (`stencil.rs`). Everything around the step is here, once:
//! - the checks of the masks and the output buffers;
//! - the terminal values;
//! - where each V_k lives: row k of `values` (keep all), or two buffers in turn arranged
//!   so that V_0 lands in `values` (keep step 0 only: 2 × n_states values instead of
//!   (T + 1) × n_states, no copy at the end);
//! - the policy row handed to step k;
//! - the interrupt check before every step (Ctrl-C, `CoreError::Interrupted`).
//!
//! Why one driver: these concerns were written three times, with three buffer schemes
//! and three sets of messages; a change to one of them (a keep mode, a progress report)
//! would have had to be made, and tested, in each engine. An engine implements [`Step`];
//! the driver owns the loop.
//!
//! The sparse engine's pipelined schedule (several steps in flight, see
//! [`Recursion::run_pipelined`]) is a second entry rather than an engine that advances two
//! steps per call: its tasks run across the whole horizon (one chain of steps runs a fixed
//! lag behind the other), so cutting it into pairs of steps would add a barrier, a pipeline
//! fill and a drain per pair. It needs an engine that can compute any block of states of a
//! step on its own ([`BlockStep`]); the buffers, terminal values and interrupts are the
//! same as in [`Recursion::run`].

use crate::error::{try_zeroed, CoreError, CoreResult};

/// Unsigned integer types a policy can be stored in.
pub trait PolicyInt: Copy + Send + Sync + Default + crate::error::ZeroBits {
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

/// One engine's Bellman step: V_k into `out` and policy row k into `policy` (both
/// n_states long) from V_{k+1} in `next`. Unsafe and target states included: the
/// engine applies the masks (a target state has value 1, an unsafe one 0, both policy 0).
pub trait Step<P: PolicyInt> {
    fn step(&mut self, k: usize, next: &[f64], out: &mut [f64], policy: &mut [P]);
}

impl<P: PolicyInt, F: FnMut(usize, &[f64], &mut [f64], &mut [P])> Step<P> for F {
    #[inline]
    fn step(&mut self, k: usize, next: &[f64], out: &mut [f64], policy: &mut [P]) {
        self(k, next, out, policy)
    }
}

/// [`Step`] on one block of states, for the pipelined schedule.
pub trait BlockStep<P: PolicyInt>: Sync {
    /// Per-thread buffers of the step.
    type Scratch: Default;

    /// V_k and policy row k on the states `a .. a + out.len()`.
    ///
    /// # Safety
    /// `next` points to n_states values of V_{k+1}; those the block reads (below the
    /// block's `need`, see [`Pipeline`]) are initialized and not written concurrently.
    unsafe fn step_block(
        &self,
        k: usize,
        a: usize,
        next: *const f64,
        out: &mut [f64],
        policy: &mut [P],
        scratch: &mut Self::Scratch,
    );
}

/// The masks' lengths (`n` entries, `per_state` says which) and the policy type's range
/// (`n_inputs` indices), as every engine checks them.
pub fn check_problem<P: PolicyInt>(
    safe: &[bool],
    target: Option<&[bool]>,
    n: usize,
    per_state: &str,
    n_inputs: usize,
) -> CoreResult<()> {
    for (name, mask) in [("safe", Some(safe)), ("target", target)] {
        if let Some(m) = mask.filter(|m| m.len() != n) {
            return Err(CoreError::invalid(
                name,
                format!("mask has {} entries, expected {n} ({per_state})", m.len()),
            ));
        }
    }
    if n_inputs as u64 > P::MAX.saturating_add(1) {
        return Err(CoreError::invalid(
            "policy",
            format!("policy integer type too small for {n_inputs} inputs"),
        ));
    }
    Ok(())
}

/// A finite-horizon recursion: the problem, the engine's size, the keep mode.
#[derive(Debug, Clone, Copy)]
pub struct Recursion<'a> {
    pub problem: Problem<'a>,
    /// States per step: the length of the masks, of every V_k and of every policy row.
    pub n_states: usize,
    /// A state whose value is 0 at every step whatever its flags (the structured engines'
    /// sink, whose flags are ignored); the engine's step must keep it at 0.
    pub sink: Option<usize>,
    /// Keep every V_k (`values` has (T + 1) × n_states entries) or V_0 only (n_states).
    pub keep_all: bool,
}

impl Recursion<'_> {
    /// Checks the masks and the output buffers; `n_inputs` is the most inputs of a state
    /// (the policy type must hold their indices).
    pub fn check<P: PolicyInt>(
        &self,
        n_inputs: usize,
        values: &[f64],
        policy: &[P],
    ) -> CoreResult<()> {
        let n = self.n_states;
        let per_state = if self.sink.is_some() {
            "one per state, sink included"
        } else {
            "one per state"
        };
        check_problem::<P>(
            self.problem.safe,
            self.problem.target,
            n,
            per_state,
            n_inputs,
        )?;
        let h = self.problem.horizon;
        let rows = if self.keep_all { h + 1 } else { 1 };
        for (name, len, want) in [
            ("values", values.len(), rows * n),
            ("policy", policy.len(), h * n),
        ] {
            if len != want {
                return Err(CoreError::invalid(
                    name,
                    format!("output buffer has {len} entries, expected {want}"),
                ));
            }
        }
        Ok(())
    }

    /// V_T: 1 on the safe (reach-avoid: target) states, 0 elsewhere and on the sink.
    pub fn terminal(&self, out: &mut [f64]) {
        let pb = &self.problem;
        for (s, v) in out.iter_mut().enumerate() {
            let hit = match pb.target {
                Some(t) => t[s],
                None => pb.safe[s],
            };
            *v = (hit && self.sink != Some(s)) as u8 as f64;
        }
    }

    /// Runs the recursion with one `engine` step per k = T − 1, …, 0; `cancel` is called
    /// before every step, `true` aborting with [`CoreError::Interrupted`]. The caller has
    /// run [`Recursion::check`].
    pub fn run<P: PolicyInt, E: Step<P> + ?Sized>(
        &self,
        engine: &mut E,
        values: &mut [f64],
        policy: &mut [P],
        cancel: &mut dyn FnMut() -> bool,
    ) -> CoreResult<()> {
        let (n, h) = (self.n_states, self.problem.horizon);
        // Keep step 0 only: V_k lives in `values` for even k, in `other` for odd k.
        let mut other: Vec<f64> = Vec::new();
        if self.keep_all {
            self.terminal(&mut values[h * n..]);
        } else {
            if h > 0 {
                other = try_zeroed(n, "the second value buffer")?;
            }
            self.terminal(if h % 2 == 0 { &mut *values } else { &mut other });
        }
        for k in (0..h).rev() {
            if cancel() {
                return Err(CoreError::Interrupted);
            }
            let (next, out): (&[f64], &mut [f64]) = if self.keep_all {
                let (head, tail) = values.split_at_mut((k + 1) * n);
                (&tail[..n], &mut head[k * n..])
            } else if k % 2 == 0 {
                (&other[..], &mut values[..])
            } else {
                (&values[..], &mut other[..])
            };
            engine.step(k, next, out, &mut policy[k * n..(k + 1) * n]);
        }
        Ok(())
    }

    /// [`Recursion::run`] with `plan.depth` steps in flight at a time (see [`Pipeline`]);
    /// with keep step 0 only, depth + 1 rotating buffers (V_k in buffer k mod (depth + 1),
    /// buffer 0 being `values`). Bit-identical to `run` when `step_block` computes each state as the
    /// per-step step does.
    pub fn run_pipelined<P: PolicyInt, E: BlockStep<P>>(
        &self,
        engine: &E,
        plan: &Pipeline,
        values: &mut [f64],
        policy: &mut [P],
        cancel: &mut dyn FnMut() -> bool,
    ) -> CoreResult<()> {
        use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
        let (n, h, nt, bs) = (
            self.n_states,
            self.problem.horizon,
            plan.threads,
            plan.block,
        );
        // Steps in flight: the chains of the task order, below.
        let c = plan.depth.max(2);
        let keep_all = self.keep_all;
        let mut extra: Vec<f64> = Vec::new();
        if !keep_all {
            extra = try_zeroed(c * n, "the pipeline's value buffers")?;
        }
        let vp = SharedPtr(values.as_mut_ptr());
        let ep = SharedPtr(extra.as_mut_ptr());
        let pp = SharedPtr(policy.as_mut_ptr());
        // The buffer of step k.
        let buf = move |k: usize| -> *mut f64 {
            // SAFETY: within the allocations: k <= h rows of `values` (keep_all), else
            // 1 <= k mod (c + 1) <= c rows of `extra`.
            unsafe {
                if keep_all {
                    vp.get().add(k * n)
                } else {
                    match k % (c + 1) {
                        0 => vp.get(),
                        i => ep.get().add((i - 1) * n),
                    }
                }
            }
        };
        // SAFETY: the terminal step's buffer, n values, no other thread running yet.
        self.terminal(unsafe { std::slice::from_raw_parts_mut(buf(h), n) });
        let nb = plan.need.len();
        // Blocks of step k + 1 that block j of step k waits for.
        let need_blocks: Vec<usize> = plan.need.iter().map(|&x| x.div_ceil(bs)).collect();
        let lead = need_blocks
            .iter()
            .enumerate()
            .map(|(j, &b)| b.saturating_sub(j))
            .max()
            .unwrap_or(0);
        // The task order: c chains of steps (chain i: h − 1 − i, h − 1 − i − c, …), each a
        // sweep over the blocks, merged so that chain i runs i·lag blocks behind chain 0:
        // block j of a step is claimed about c·lag tasks after block j of the step before,
        // while its kernel rows are still in the cache (c = 2: chains h − 1, h − 3, … and
        // h − 2, h − 4, …).
        let lag = lead + 2 * nt;
        let mut order: Vec<(usize, u32)> = Vec::with_capacity(h * nb);
        for d in 0..h {
            let (chain, t0) = (d % c, (d / c) * nb);
            for b in 0..nb {
                order.push((c * (t0 + b) + chain * (c * lag + 1), (d * nb + b) as u32));
            }
        }
        order.sort_unstable_by_key(|x| x.0);
        check_order(&order, h, nb, c, &need_blocks)?;
        // done[d][b]: block b of step h − 1 − d is written; frontier[d]: blocks 0..f done.
        let done: Vec<AtomicBool> = (0..h * nb).map(|_| AtomicBool::new(false)).collect();
        let frontier: Vec<AtomicUsize> = (0..h).map(|_| AtomicUsize::new(0)).collect();
        let next_task = AtomicUsize::new(0);
        let abort = AtomicBool::new(false);
        let finished = |d: usize| -> usize {
            // Step h (the terminal values) counts as done.
            if d == usize::MAX {
                nb
            } else {
                frontier[d].load(Ordering::SeqCst)
            }
        };
        let wait = |d: usize, blocks: usize| -> bool {
            let mut spins = 0u32;
            while finished(d) < blocks {
                if abort.load(Ordering::Relaxed) {
                    return false;
                }
                spins += 1;
                if spins < 1 << 10 {
                    std::hint::spin_loop();
                } else {
                    // The thread we wait for may have lost its core to another process.
                    std::thread::yield_now();
                }
            }
            true
        };
        let worker = |t: usize, cancel: &mut dyn FnMut() -> bool| {
            let mut scratch = E::Scratch::default();
            let mut since_check = usize::MAX;
            loop {
                // About once per step's worth of tasks, on one thread (`cancel` is not
                // Sync): the interrupt check of `run`.
                if t == 0 && since_check >= nb {
                    since_check = 0;
                    if cancel() {
                        abort.store(true, Ordering::Relaxed);
                    }
                }
                since_check = since_check.saturating_add(1);
                if abort.load(Ordering::Relaxed) {
                    return;
                }
                let g = next_task.fetch_add(1, Ordering::Relaxed);
                let Some(&(_, task)) = order.get(g) else {
                    return;
                };
                let (d, j) = (task as usize / nb, task as usize % nb);
                let k = h - 1 - d;
                // Step k reads step k + 1 (d − 1) below need[j], and overwrites (rotating
                // buffers) what step k + c (d − c) read: both must be far enough.
                if !wait(d.wrapping_sub(1), need_blocks[j]) || (d >= c && !wait(d - c, nb)) {
                    return;
                }
                let (next, out) = (buf(k + 1) as *const f64, buf(k));
                let (a, z) = (j * bs, ((j + 1) * bs).min(n));
                // SAFETY: block j of step k is one task, claimed by one thread; others read
                // it only after `frontier[d]` covers it (SeqCst below, after the writes).
                // `next` is read below need[j], covered by frontier[d − 1] (waited for
                // above), and its buffer is not rewritten before step k − c (keep step 0
                // only: c + 1 rotating buffers) runs, which waits for this step to finish
                // (the second wait, c steps on).
                unsafe {
                    let o = std::slice::from_raw_parts_mut(out.add(a), z - a);
                    let p = std::slice::from_raw_parts_mut(pp.get().add(k * n + a), z - a);
                    engine.step_block(k, a, next, o, p, &mut scratch);
                }
                done[d * nb + j].store(true, Ordering::SeqCst);
                // Advance the frontier over every block done; whoever finishes the block at
                // the frontier carries it on (SeqCst: no thread misses another's block).
                loop {
                    let f = frontier[d].load(Ordering::SeqCst);
                    if f >= nb || !done[d * nb + f].load(Ordering::SeqCst) {
                        break;
                    }
                    let _ =
                        frontier[d].compare_exchange(f, f + 1, Ordering::SeqCst, Ordering::SeqCst);
                }
            }
        };
        std::thread::scope(|sc| {
            for t in 1..nt {
                let worker = &worker;
                sc.spawn(move || worker(t, &mut || false));
            }
            worker(0, cancel);
        });
        if abort.load(Ordering::Relaxed) {
            return Err(CoreError::Interrupted);
        }
        Ok(())
    }
}

/// The pipelined schedule of [`Recursion::run_pipelined`]: the work is one list of tasks
/// (step, block of `block` states) that `threads` threads claim in order from an atomic
/// counter. With `depth` = 2 the steps T − 1, T − 3, … and T − 2, T − 4, … are two chains
/// of sweeps, merged so that the second runs a fixed lag of blocks behind the first (with
/// `depth` = c, c chains, each a lag behind the one before); block j of step k waits until
/// step k + 1 has finished its blocks up to `need[j]` (one frontier per step). With kernels
/// whose rows read near their own state (grid abstractions: a few grid lines), step k then
/// reads the kernel rows that step k + 1 has just brought into the cache: one trip to
/// memory per `depth` steps instead of one per step, with one thread too. Tasks are claimed,
/// not assigned, so a thread that loses its core to another process holds up one block, not
/// a whole step.
#[derive(Debug, Clone)]
pub struct Pipeline {
    pub threads: usize,
    /// Steps in flight (at least 2): the task order needs
    /// `(depth − 1)·(lead + 2·threads) + lead < blocks` (lead: the most blocks a block's
    /// `need` runs ahead of it), else a task would wait for one claimed after it.
    pub depth: usize,
    /// States per block: the unit of the progress counters.
    pub block: usize,
    /// `need[j]`: block j may run once the previous step has produced the values of the
    /// states below `need[j]` (non-decreasing in j; one entry per block).
    pub need: Vec<usize>,
}

/// Checks that every task of the pipeline's claim `order` (`(key, d·nb + j)`, sorted)
/// comes after every task it waits for: block `need_blocks[j] − 1` of step d − 1 and, from
/// d = c on, the last block of step d − c. Then the earliest unfinished task never waits,
/// so the threads cannot all wait (a plan whose depth does not fit would hang instead).
fn check_order(
    order: &[(usize, u32)],
    h: usize,
    nb: usize,
    c: usize,
    need_blocks: &[usize],
) -> CoreResult<()> {
    // Task ids are u32 (the order's), so positions are too.
    let mut pos = vec![0u32; h * nb];
    for (g, &(_, task)) in order.iter().enumerate() {
        pos[task as usize] = g as u32;
    }
    for d in 0..h {
        for (j, &nj) in need_blocks.iter().enumerate() {
            let at = pos[d * nb + j];
            let late = (d >= 1 && nj > 0 && pos[(d - 1) * nb + (nj - 1).min(nb - 1)] > at)
                || (d >= c && pos[(d - c) * nb + nb - 1] > at);
            if late {
                return Err(CoreError::invalid(
                    "plan",
                    format!(
                        "a pipeline of depth {c} over {nb} blocks orders block {j} of step {} \
                         before a block it waits for; use a smaller depth (see Pipeline::depth)",
                        h - 1 - d
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// A raw pointer shared by the pipeline's threads; what each may touch through it is
/// fixed by the progress counters (see [`Recursion::run_pipelined`]).
#[derive(Clone, Copy)]
struct SharedPtr<T>(*mut T);
// SAFETY: the pointees are plain numbers; `run_pipelined` hands every element to one
// writer at a time and lets readers read it only after the writer has published it.
unsafe impl<T> Send for SharedPtr<T> {}
// SAFETY: as for Send.
unsafe impl<T> Sync for SharedPtr<T> {}
impl<T> SharedPtr<T> {
    /// The pointer (a method, so that closures capture the whole Sync wrapper).
    fn get(self) -> *mut T {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A step with a closed form: V_k(s) = ½ V_{k+1}(s + 1) (0 for the last state),
    /// target states 1, unsafe states 0; policy row k is k on every state. From
    /// V_T = 1 on safe states, V_{T−m}(s) = 2^−m when the states s, …, s + m are all safe
    /// (and s + m < n), else 0 (no target).
    struct Halve<'a> {
        pb: Problem<'a>,
        calls: usize,
        /// V_k(s) = ¼ V_{k+1}(s + 1) + ¼ V_{k+1}(s mod 8) instead: every block reads block 0.
        back: bool,
    }

    impl Halve<'_> {
        fn at(&self, k: usize, s: usize, next: &[f64]) -> (f64, u8) {
            let n = next.len();
            let v = if self.pb.target.is_some_and(|t| t[s]) {
                1.0
            } else if !self.pb.safe[s] || s + 1 == n {
                0.0
            } else if self.back {
                0.25 * next[s + 1] + 0.25 * next[s % 8]
            } else {
                0.5 * next[s + 1]
            };
            (v, k as u8)
        }
    }

    impl Step<u8> for Halve<'_> {
        fn step(&mut self, k: usize, next: &[f64], out: &mut [f64], pol: &mut [u8]) {
            self.calls += 1;
            for s in 0..out.len() {
                (out[s], pol[s]) = self.at(k, s, next);
            }
        }
    }

    /// The closed form of [`Halve`] with safety masks (no target).
    fn truth(safe: &[bool], sink: Option<usize>, h: usize, k: usize) -> Vec<f64> {
        let n = safe.len();
        let m = h - k;
        (0..n)
            .map(|s| {
                let ok = s + m < n && (s..=s + m).all(|t| safe[t] && sink != Some(t));
                if ok {
                    0.5f64.powi(m as i32)
                } else {
                    0.0
                }
            })
            .collect()
    }

    fn masks(n: usize) -> Vec<bool> {
        (0..n).map(|s| s % 7 != 3).collect()
    }

    #[test]
    fn every_step_and_step_zero_match_the_closed_form() {
        let n = 40;
        let safe = masks(n);
        for sink in [None, Some(n - 1)] {
            for h in [0usize, 1, 2, 5, 6] {
                let pb = Problem {
                    safe: &safe,
                    target: None,
                    horizon: h,
                };
                for keep_all in [true, false] {
                    let rec = Recursion {
                        problem: pb,
                        n_states: n,
                        sink,
                        keep_all,
                    };
                    let rows = if keep_all { h + 1 } else { 1 };
                    let mut values = vec![f64::NAN; rows * n];
                    let mut policy = vec![u8::MAX; h * n];
                    rec.check(1, &values, &policy).unwrap();
                    let mut e = Halve {
                        pb,
                        calls: 0,
                        back: false,
                    };
                    rec.run(&mut e, &mut values, &mut policy, &mut || false)
                        .unwrap();
                    assert_eq!(e.calls, h);
                    for k in 0..rows {
                        let k_of_row = if keep_all { k } else { 0 };
                        assert_eq!(
                            values[k * n..(k + 1) * n],
                            truth(&safe, sink, h, k_of_row)[..],
                            "h {h}, keep_all {keep_all}, row {k}"
                        );
                    }
                    for k in 0..h {
                        assert!(policy[k * n..(k + 1) * n].iter().all(|&p| p == k as u8));
                    }
                }
            }
        }
    }

    #[test]
    fn target_states_start_at_one() {
        let n = 10;
        let safe = vec![true; n];
        let target: Vec<bool> = (0..n).map(|s| s == 6).collect();
        let pb = Problem {
            safe: &safe,
            target: Some(&target),
            horizon: 3,
        };
        let rec = Recursion {
            problem: pb,
            n_states: n,
            sink: None,
            keep_all: true,
        };
        let mut values = vec![f64::NAN; 4 * n];
        let mut policy = vec![0u8; 3 * n];
        let mut e = Halve {
            pb,
            calls: 0,
            back: false,
        };
        rec.run(&mut e, &mut values, &mut policy, &mut || false)
            .unwrap();
        // Reaching state 6 from s takes 6 − s halvings and must happen within the steps
        // left: V_k(s) = 2^−(6−s) for 6 − h + k <= s <= 6, else 0.
        for k in 0..=3 {
            for s in 0..n {
                let want = if s <= 6 && 6 - s <= 3 - k {
                    0.5f64.powi((6 - s) as i32)
                } else {
                    0.0
                };
                assert_eq!(values[k * n + s], want, "k {k}, s {s}");
            }
        }
    }

    #[test]
    fn cancel_stops_before_the_next_step() {
        let n = 12;
        let safe = vec![true; n];
        let h = 8;
        let pb = Problem {
            safe: &safe,
            target: None,
            horizon: h,
        };
        for stop_at in 1..=h {
            let rec = Recursion {
                problem: pb,
                n_states: n,
                sink: None,
                keep_all: true,
            };
            let mut values = vec![f64::NAN; (h + 1) * n];
            let mut policy = vec![0u8; h * n];
            let mut e = Halve {
                pb,
                calls: 0,
                back: false,
            };
            let mut asked = 0;
            let mut cancel = || {
                asked += 1;
                asked == stop_at
            };
            let r = rec.run(&mut e, &mut values, &mut policy, &mut cancel);
            assert!(matches!(r, Err(CoreError::Interrupted)));
            assert_eq!(e.calls, stop_at - 1);
            // The steps done before the interrupt are complete.
            for k in h + 1 - stop_at..=h {
                assert_eq!(values[k * n..(k + 1) * n], truth(&safe, None, h, k)[..]);
            }
        }
    }

    #[test]
    fn bad_masks_and_buffers_name_the_argument() {
        let n = 5;
        let (safe, short) = (vec![true; n], vec![true; n - 1]);
        let rec = |safe, target, keep_all| Recursion {
            problem: Problem {
                safe,
                target,
                horizon: 2,
            },
            n_states: n,
            sink: Some(n - 1),
            keep_all,
        };
        let name = |r: CoreResult<()>| match r {
            Err(CoreError::InvalidArgument { arg, .. }) => arg,
            other => panic!("{other:?}"),
        };
        let (v3, v1, p2) = (vec![0.0; 3 * n], vec![0.0; n], vec![0u8; 2 * n]);
        assert_eq!(name(rec(&short, None, true).check(1, &v3, &p2)), "safe");
        assert_eq!(
            name(rec(&safe, Some(&short), true).check(1, &v3, &p2)),
            "target"
        );
        assert_eq!(name(rec(&safe, None, true).check(1, &v1, &p2)), "values");
        assert_eq!(name(rec(&safe, None, false).check(1, &v3, &p2)), "values");
        assert_eq!(
            name(rec(&safe, None, false).check(1, &v1, &p2[1..])),
            "policy"
        );
        assert_eq!(name(rec(&safe, None, true).check(257, &v3, &p2)), "policy");
        rec(&safe, None, true).check(256, &v3, &p2).unwrap();
        rec(&safe, None, false).check(256, &v1, &p2).unwrap();
    }

    impl BlockStep<u8> for Halve<'_> {
        type Scratch = ();

        unsafe fn step_block(
            &self,
            k: usize,
            a: usize,
            next: *const f64,
            out: &mut [f64],
            pol: &mut [u8],
            _: &mut (),
        ) {
            let n = self.pb.safe.len();
            // Some blocks slow, as on a shared machine, so that a block that ran before
            // its inputs were published would read the NaN the buffers start with.
            if self.calls == 1 && (a / 16 + k) % 5 == 0 {
                std::thread::sleep(std::time::Duration::from_micros(200));
            }
            // SAFETY: the caller's contract; the block reads below need = its end + 1.
            let next = unsafe { std::slice::from_raw_parts(next, n) };
            for (i, (o, p)) in out.iter_mut().zip(pol.iter_mut()).enumerate() {
                (*o, *p) = self.at(k, a + i, next);
            }
        }
    }

    #[test]
    fn pipelined_schedule_matches_the_closed_form() {
        // 193 blocks: room for 12 steps in flight with 4 threads, the task order
        // `vi::pipeline` checks ((c − 1)·(lead + 2·threads) + lead + 1 < blocks)
        let (n, block) = (3 * 64 * 16 + 5, 16);
        let safe = masks(n);
        let nb = n.div_ceil(block);
        let need: Vec<usize> = (0..nb).map(|j| ((j + 1) * block + 1).min(n)).collect();
        for (threads, depth) in [
            (1, 2),
            (4, 2),
            (1, 3),
            (4, 3),
            (2, 4),
            (4, 4),
            (2, 12),
            (4, 12),
        ] {
            for h in [2usize, 3, 9, 10, 13] {
                for keep_all in [true, false] {
                    let pb = Problem {
                        safe: &safe,
                        target: None,
                        horizon: h,
                    };
                    let rec = Recursion {
                        problem: pb,
                        n_states: n,
                        sink: None,
                        keep_all,
                    };
                    let plan = Pipeline {
                        threads,
                        depth,
                        block,
                        need: need.clone(),
                    };
                    let rows = if keep_all { h + 1 } else { 1 };
                    let mut values = vec![f64::NAN; rows * n];
                    let mut policy = vec![u8::MAX; h * n];
                    // `calls` = 1: slow blocks.
                    let mut e = Halve {
                        pb,
                        calls: 1,
                        back: true,
                    };
                    rec.run_pipelined(&e, &plan, &mut values, &mut policy, &mut || false)
                        .unwrap();
                    // The truth: the same step, one fresh vector per step, in order.
                    let mut want = vec![safe.iter().map(|&x| x as u8 as f64).collect::<Vec<_>>()];
                    for k in (0..h).rev() {
                        let next = &want[0];
                        let v: Vec<f64> = (0..n).map(|s| e.at(k, s, next).0).collect();
                        want.insert(0, v);
                    }
                    for k in 0..rows {
                        assert_eq!(
                            values[k * n..(k + 1) * n],
                            want[k][..],
                            "threads {threads}, depth {depth}, h {h}, keep_all {keep_all}, \
                             row {k}"
                        );
                    }
                    e.calls = 0;
                    for k in 0..h {
                        assert!(policy[k * n..(k + 1) * n].iter().all(|&p| p == k as u8));
                    }
                    // Interrupted at once: no result, the error says so.
                    let r = rec.run_pipelined(&e, &plan, &mut values, &mut policy, &mut || true);
                    assert!(matches!(r, Err(CoreError::Interrupted)));
                }
            }
        }
    }

    /// A plan deeper than its blocks allow (the task order would make a block wait for
    /// one claimed after it: on one thread that waits forever) is an error naming the
    /// plan, at every depth where it does not fit, for every thread count; where it fits
    /// the values are the closed form's.
    #[test]
    fn a_plan_that_does_not_fit_is_an_error_not_a_hang() {
        let (n, block) = (65 * 16 - 3, 16);
        let safe = masks(n);
        let nb = n.div_ceil(block);
        let need: Vec<usize> = (0..nb).map(|j| ((j + 1) * block + 1).min(n)).collect();
        let h = 30;
        let pb = Problem {
            safe: &safe,
            target: None,
            horizon: h,
        };
        let rec = Recursion {
            problem: pb,
            n_states: n,
            sink: None,
            keep_all: true,
        };
        let e = Halve {
            pb,
            calls: 0,
            back: true,
        };
        let mut want = vec![safe.iter().map(|&x| x as u8 as f64).collect::<Vec<_>>()];
        for k in (0..h).rev() {
            let v: Vec<f64> = (0..n).map(|s| e.at(k, s, &want[0]).0).collect();
            want.insert(0, v);
        }
        let want: Vec<f64> = want.concat();
        for threads in [1, 2, 4] {
            let mut refused = vec![];
            for depth in 2..=16 {
                let plan = Pipeline {
                    threads,
                    depth,
                    block,
                    need: need.clone(),
                };
                let mut values = vec![f64::NAN; (h + 1) * n];
                let mut policy = vec![u8::MAX; h * n];
                match rec.run_pipelined(&e, &plan, &mut values, &mut policy, &mut || false) {
                    Ok(()) => assert_eq!(values, want, "threads {threads}, depth {depth}"),
                    Err(CoreError::InvalidArgument { arg, reason }) => {
                        assert_eq!(arg, "plan");
                        assert!(reason.contains(&format!("depth {depth}")), "{reason}");
                        refused.push(depth);
                    }
                    Err(other) => panic!("{other:?}"),
                }
            }
            // In closed form: block j waits for block j + 1 of the step before (lead 2),
            // which for the first step of chain 0 is in chain c − 1, (c − 1)·(c·lag + 1)
            // keys later, lag = lead + 2·threads: it fits when c·(nb − 1) exceeds that.
            let lag = 2 + 2 * threads;
            let want: Vec<usize> = (2..=16)
                .filter(|&c| c * (nb - 1) <= (c - 1) * (c * lag + 1))
                .collect();
            assert_eq!(refused, want, "threads {threads}");
            // Depth 12 on 65 blocks with 2 and 4 threads: the hang of the sixth session.
            assert_eq!(refused.contains(&12), threads > 1);
        }
    }
}
