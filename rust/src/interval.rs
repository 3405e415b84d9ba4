//! Unbounded-horizon safety and reach-avoid on a finite MDP: graph pre-computation, then
//! interval iteration with a lower and an upper bound (Haddad & Monmege, TCS 2018; Baier,
//! Klein, Leuschner, Parker & Wunderlich, CAV 2017), stopped when
//! `max_s (upper − lower) ≤ precision`.
//!
//! Reach-avoid, `Pmax(S U G)`: the states with value 0 are those that cannot reach `G`
//! through `S` (Baier & Katoen, *Principles of Model Checking*, Alg. 45: Storm's
//! `performProb0A`); the states with value 1 are Prob1E (Baier & Katoen Alg. 46, the
//! nested fixed point `νX. μY. G ∪ {s ∈ S : ∃a, post(s,a) ⊆ X ∧ post(s,a) ∩ Y ≠ ∅}`,
//! Storm's `performProb1E`). On the remaining states the max operator can have many fixed
//! points, one per way of staying forever in an end component, so the upper iteration
//! from 1 need not converge. The maximal end components (MECs) of the remaining states
//! (de Alfaro's decomposition, Baier & Katoen Alg. 47) are collapsed as in Baier et al.
//! 2017 §4: a MEC becomes one unit whose value is the max over the actions that leave
//! it, shared by all its states. The quotient has no end component left among the
//! undecided states, so its operator has a unique fixed point, and both iterations
//! converge to it.
//!
//! Safety, `Pmax(G S) = 1 − Pmin(F ¬S)`: the states with value 1 are those that can stay
//! in `S` surely, `νX. S ∩ {s : ∃a, post(s,a) ⊆ X}` (Pmin = 0 of reaching `¬S`, Storm's
//! `performProb0E`); the states with value 0 are those that cannot reach that set
//! through `S` (Pmin = 1, Storm's `performProb1A`). An end component among the remaining
//! states would be surely safe, hence in the first set: none is left, so the safety
//! operator (1 minus the min-reachability operator) has a unique fixed point there and
//! needs no collapsing.
//!
//! Policy: greedy, first maximal action, with respect to the final lower bound `L`.
//! `L ≤ T L` holds along an iteration from below, so `L ≤ T_σ L` for the greedy `σ`:
//! for safety the value of `σ` is the greatest fixed point of `T_σ`, hence `≥ L`; for
//! reach-avoid on the quotient `T_σ` has a unique fixed point (no end component), hence
//! again `≥ L`. In a collapsed MEC the greedy exit action is taken at the state that owns
//! it, and every other state of the MEC takes an action inside the MEC that moves one
//! step closer to that state (a backward breadth-first search over the MEC's internal
//! actions): the MEC is left almost surely through the chosen exit. Value-1 states take
//! the Prob1E witness action (a step down the attractor layers), surely safe states an
//! action that stays surely safe.
//!
//! Only `n_internal == 1` is handled: with internal inputs the problem is a stochastic
//! game, whose interval iteration needs another end-component treatment.

use crate::error::{try_zeroed, CoreError, CoreResult};
use crate::mdp::{check_structure, MdpRef};
use crate::vi::{encode_offsets, row_dot, row_dot_offsets, Offsets, PolicyInt};
use rayon::prelude::*;
use std::collections::VecDeque;

/// Units (states or collapsed MECs) per parallel task.
const CHUNK: usize = 256;
/// No unit.
const NONE: u32 = u32::MAX;

/// An unbounded problem: safety (`target = None`) or reach-avoid.
#[derive(Debug, Clone, Copy)]
pub struct Unbounded<'a> {
    pub safe: &'a [bool],
    pub target: Option<&'a [bool]>,
    /// Stop when `max(upper − lower) ≤ precision`.
    pub precision: f64,
    /// Give up (`converged = false`) after this many iterations.
    pub max_iterations: u64,
}

/// What the solve did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    pub iterations: u64,
    /// `max(upper − lower)` at the end.
    pub gap: f64,
    pub converged: bool,
    /// The last iteration left both bounds bit-identical with the gap above the
    /// precision: floating-point rounding stops the bounds from closing further.
    pub stalled: bool,
    /// States whose value the graph analysis left open.
    pub n_undecided: usize,
    /// Maximal end components collapsed (reach-avoid only).
    pub n_mecs: usize,
    /// States inside them.
    pub n_mec_states: usize,
}

/// Successors of row `r` with positive probability.
#[inline]
fn succ<'a>(m: &'a MdpRef<'_>, r: usize) -> impl Iterator<Item = usize> + 'a {
    let (a, b) = (m.indptr[r] as usize, m.indptr[r + 1] as usize);
    m.indices[a..b]
        .iter()
        .zip(&m.data[a..b])
        .filter(|(_, &p)| p > 0.0)
        .map(|(&j, _)| j as usize)
}

#[inline]
fn rows_of(m: &MdpRef<'_>, s: usize) -> std::ops::Range<usize> {
    m.row_groups[s] as usize..m.row_groups[s + 1] as usize
}

/// The state of every row, and for every state the rows with a positive entry into it.
struct Graph {
    row_state: Vec<u32>,
    pred_ptr: Vec<usize>,
    pred_row: Vec<u32>,
}

impl Graph {
    fn new(m: &MdpRef<'_>) -> CoreResult<Graph> {
        let n = m.n_states;
        let n_rows = m.indptr.len() - 1;
        if n_rows > u32::MAX as usize {
            return Err(CoreError::invalid(
                "horizon",
                format!("{n_rows} choices exceed the unbounded solver's u32 row index"),
            ));
        }
        let mut row_state = try_zeroed(n_rows, "the unbounded solver's row table")?;
        for s in 0..n {
            for r in rows_of(m, s) {
                row_state[r] = s as u32;
            }
        }
        let mut pred_ptr = try_zeroed(n + 1, "the unbounded solver's predecessors")?;
        for r in 0..n_rows {
            for j in succ(m, r) {
                pred_ptr[j + 1] += 1;
            }
        }
        for s in 0..n {
            pred_ptr[s + 1] += pred_ptr[s];
        }
        let mut fill = pred_ptr.clone();
        let mut pred_row = try_zeroed(pred_ptr[n], "the unbounded solver's predecessors")?;
        for r in 0..n_rows {
            for j in succ(m, r) {
                pred_row[fill[j]] = r as u32;
                fill[j] += 1;
            }
        }
        Ok(Graph {
            row_state,
            pred_ptr,
            pred_row,
        })
    }

    #[inline]
    fn preds(&self, t: usize) -> &[u32] {
        &self.pred_row[self.pred_ptr[t]..self.pred_ptr[t + 1]]
    }

    /// `seeds` and every state satisfying `through` with some action reaching the set
    /// with positive probability (backward breadth-first search).
    fn backward(&self, seeds: &[bool], through: impl Fn(usize) -> bool) -> Vec<bool> {
        let mut reach = seeds.to_vec();
        let mut queue: VecDeque<usize> = (0..seeds.len()).filter(|&s| seeds[s]).collect();
        while let Some(t) = queue.pop_front() {
            for &r in self.preds(t) {
                let s = self.row_state[r as usize] as usize;
                if !reach[s] && through(s) {
                    reach[s] = true;
                    queue.push_back(s);
                }
            }
        }
        reach
    }
}

/// Pmax = 1 of `S U G` (Prob1E) and, for each such state outside `G`, a witness row.
fn prob1e(
    m: &MdpRef<'_>,
    g: &Graph,
    safe: &[bool],
    target: &[bool],
    positive: &[bool],
) -> (Vec<bool>, Vec<u32>) {
    let n = m.n_states;
    let n_rows = m.indptr.len() - 1;
    let mut x = positive.to_vec();
    let mut choice = vec![NONE; n];
    loop {
        let inside: Vec<bool> = (0..n_rows)
            .into_par_iter()
            .map(|r| succ(m, r).all(|j| x[j]))
            .collect();
        let mut y = target.to_vec();
        choice.fill(NONE);
        let mut queue: VecDeque<usize> = (0..n).filter(|&s| target[s]).collect();
        while let Some(t) = queue.pop_front() {
            for &r in g.preds(t) {
                let s = g.row_state[r as usize] as usize;
                if x[s] && !y[s] && safe[s] && inside[r as usize] {
                    y[s] = true;
                    choice[s] = r;
                    queue.push_back(s);
                }
            }
        }
        if y == x {
            return (x, choice);
        }
        x = y;
    }
}

/// The states of `safe` that can stay in `safe` surely (Pmin = 0 of reaching its
/// complement) and, for each, a row that stays in the set.
fn surely_safe(m: &MdpRef<'_>, g: &Graph, safe: &[bool]) -> (Vec<bool>, Vec<u32>) {
    let n = m.n_states;
    let n_rows = m.indptr.len() - 1;
    let mut inside = safe.to_vec();
    // Entries of each row leading outside the current set, and each state's rows with none.
    let mut out: Vec<u32> = (0..n_rows)
        .into_par_iter()
        .map(|r| succ(m, r).filter(|&j| !safe[j]).count() as u32)
        .collect();
    let mut good: Vec<u32> = (0..n)
        .map(|s| rows_of(m, s).filter(|&r| out[r] == 0).count() as u32)
        .collect();
    let mut queue: VecDeque<usize> = VecDeque::new();
    for s in 0..n {
        if inside[s] && good[s] == 0 {
            inside[s] = false;
            queue.push_back(s);
        }
    }
    while let Some(t) = queue.pop_front() {
        for &r in g.preds(t) {
            let r = r as usize;
            out[r] += 1;
            if out[r] == 1 {
                let s = g.row_state[r] as usize;
                good[s] -= 1;
                if inside[s] && good[s] == 0 {
                    inside[s] = false;
                    queue.push_back(s);
                }
            }
        }
    }
    let choice = (0..n)
        .map(|s| {
            if inside[s] {
                rows_of(m, s)
                    .find(|&r| out[r] == 0)
                    .map_or(NONE, |r| r as u32)
            } else {
                NONE
            }
        })
        .collect();
    (inside, choice)
}

/// Strongly connected components (iterative Tarjan) of the graph on the `active`
/// states with successor lists `adj_ptr`/`adj`. Returns the component of each active
/// state (`NONE` elsewhere).
fn tarjan(active: &[bool], adj_ptr: &[usize], adj: &[u32]) -> Vec<u32> {
    let n = active.len();
    let mut index = vec![NONE; n];
    let mut low = vec![0u32; n];
    let mut on_stack = vec![false; n];
    let mut comp = vec![NONE; n];
    let mut stack: Vec<usize> = Vec::new();
    let mut call: Vec<(usize, usize)> = Vec::new();
    let (mut counter, mut n_comp) = (0u32, 0u32);
    for root in 0..n {
        if !active[root] || index[root] != NONE {
            continue;
        }
        index[root] = counter;
        low[root] = counter;
        counter += 1;
        stack.push(root);
        on_stack[root] = true;
        call.push((root, adj_ptr[root]));
        while let Some(&(v, pos)) = call.last() {
            if pos < adj_ptr[v + 1] {
                if let Some(top) = call.last_mut() {
                    top.1 += 1;
                }
                let w = adj[pos] as usize;
                if index[w] == NONE {
                    index[w] = counter;
                    low[w] = counter;
                    counter += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    call.push((w, adj_ptr[w]));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
            } else {
                call.pop();
                if let Some(&(u, _)) = call.last() {
                    low[u] = low[u].min(low[v]);
                }
                if low[v] == index[v] {
                    while let Some(w) = stack.pop() {
                        on_stack[w] = false;
                        comp[w] = n_comp;
                        if w == v {
                            break;
                        }
                    }
                    n_comp += 1;
                }
            }
        }
    }
    comp
}

/// Maximal end components of the sub-MDP on the `undecided` states (actions whose
/// support lies inside). Returns the MEC of each state (`NONE` outside any) and, per
/// row, whether it is an action of its state's MEC.
fn mecs(m: &MdpRef<'_>, undecided: &[bool]) -> (Vec<u32>, Vec<bool>) {
    let n = m.n_states;
    let n_rows = m.indptr.len() - 1;
    let mut allowed = vec![false; n_rows];
    for s in (0..n).filter(|&s| undecided[s]) {
        for r in rows_of(m, s) {
            allowed[r] = succ(m, r).all(|j| undecided[j]);
        }
    }
    let mut active: Vec<bool> = (0..n)
        .map(|s| undecided[s] && rows_of(m, s).any(|r| allowed[r]))
        .collect();
    loop {
        let mut adj_ptr = vec![0usize; n + 1];
        let mut adj: Vec<u32> = Vec::new();
        for s in 0..n {
            if active[s] {
                for r in rows_of(m, s).filter(|&r| allowed[r]) {
                    adj.extend(succ(m, r).filter(|&j| active[j]).map(|j| j as u32));
                }
            }
            adj_ptr[s + 1] = adj.len();
        }
        let comp = tarjan(&active, &adj_ptr, &adj);
        let mut changed = false;
        for s in 0..n {
            if !active[s] {
                continue;
            }
            for r in rows_of(m, s) {
                if allowed[r] && succ(m, r).any(|j| !active[j] || comp[j] != comp[s]) {
                    allowed[r] = false;
                    changed = true;
                }
            }
            if !rows_of(m, s).any(|r| allowed[r]) {
                active[s] = false;
                changed = true;
            }
        }
        if !changed {
            let comp = (0..n)
                .map(|s| if active[s] { comp[s] } else { NONE })
                .collect();
            return (comp, allowed);
        }
    }
}

/// The undecided states grouped into units: a state alone with all its rows, or a MEC
/// with the rows that leave it.
struct Units {
    of_state: Vec<u32>,
    row_ptr: Vec<usize>,
    rows: Vec<u32>,
}

fn units(m: &MdpRef<'_>, undecided: &[bool], mec: &[u32], allowed: &[bool]) -> Units {
    let n = m.n_states;
    let mut of_state = vec![NONE; n];
    let mut mec_unit: Vec<u32> = Vec::new();
    let mut n_units = 0u32;
    for s in (0..n).filter(|&s| undecided[s]) {
        if mec[s] == NONE {
            of_state[s] = n_units;
            n_units += 1;
        } else {
            let c = mec[s] as usize;
            if c >= mec_unit.len() {
                mec_unit.resize(c + 1, NONE);
            }
            if mec_unit[c] == NONE {
                mec_unit[c] = n_units;
                n_units += 1;
            }
            of_state[s] = mec_unit[c];
        }
    }
    let mut count = vec![0usize; n_units as usize + 1];
    for s in (0..n).filter(|&s| undecided[s]) {
        let u = of_state[s] as usize;
        count[u + 1] += rows_of(m, s).filter(|&r| !allowed[r]).count();
    }
    for u in 0..n_units as usize {
        count[u + 1] += count[u];
    }
    let mut fill = count.clone();
    let mut rows = vec![0u32; count[n_units as usize]];
    for s in (0..n).filter(|&s| undecided[s]) {
        let u = of_state[s] as usize;
        for r in rows_of(m, s).filter(|&r| !allowed[r]) {
            rows[fill[u]] = r as u32;
            fill[u] += 1;
        }
    }
    Units {
        of_state,
        row_ptr: count,
        rows,
    }
}

#[inline]
fn dot(m: &MdpRef<'_>, q: Option<&Offsets>, r: usize, v: &[f64]) -> f64 {
    match q {
        Some(q) => row_dot_offsets(m, q, r, v),
        None => row_dot(m, r, v),
    }
}

/// Solves the problem: `lower`, `upper` (`n_states` each) receive the bounds, `policy`
/// (`n_states`) the input of a stationary policy whose value is at least `lower`
/// (0 where nothing is decided). `cancel` is called between iterations; returning
/// `true` aborts with [`CoreError::Interrupted`].
pub fn solve<P: PolicyInt>(
    m: &MdpRef<'_>,
    pb: &Unbounded<'_>,
    lower: &mut [f64],
    upper: &mut [f64],
    policy: &mut [P],
    cancel: &mut dyn FnMut() -> bool,
) -> CoreResult<Outcome> {
    check_structure(m)?;
    let n = m.n_states;
    if m.n_internal != 1 {
        return Err(CoreError::invalid(
            "horizon",
            format!(
                "an unbounded horizon needs an MDP without internal inputs (this one has \
                 {} per input): max-min over them is a stochastic game",
                m.n_internal
            ),
        ));
    }
    if !(pb.precision.is_finite() && pb.precision > 0.0) {
        return Err(CoreError::invalid(
            "precision",
            format!("need a finite number > 0, got {}", pb.precision),
        ));
    }
    crate::recursion::check_problem::<P>(
        pb.safe,
        pb.target,
        n,
        "one per state",
        crate::vi::max_inputs(m),
    )?;
    for (name, len) in [
        ("values", lower.len()),
        ("values", upper.len()),
        ("policy", policy.len()),
    ] {
        if len != n {
            return Err(CoreError::invalid(
                name,
                format!("output buffer has {len} entries, expected {n}"),
            ));
        }
    }
    let g = Graph::new(m)?;
    // fixed[s]: Some(value) where the graph analysis decides it; choice[s]: its row.
    let (one, zero, mut choice) = match pb.target {
        Some(target) => {
            let safe_only = |s: usize| pb.safe[s] && !target[s];
            let positive = g.backward(target, safe_only);
            let (one, choice) = prob1e(m, &g, pb.safe, target, &positive);
            let zero: Vec<bool> = positive.iter().map(|&p| !p).collect();
            (one, zero, choice)
        }
        None => {
            let (one, choice) = surely_safe(m, &g, pb.safe);
            let can_stay = g.backward(&one, |s| pb.safe[s]);
            let zero: Vec<bool> = can_stay.iter().map(|&p| !p).collect();
            (one, zero, choice)
        }
    };
    let undecided: Vec<bool> = (0..n).map(|s| !one[s] && !zero[s]).collect();
    let n_undecided = undecided.iter().filter(|&&u| u).count();
    let (mec, allowed) = if pb.target.is_some() {
        mecs(m, &undecided)
    } else {
        (vec![NONE; n], vec![false; m.indptr.len() - 1])
    };
    let n_mec_states = mec.iter().filter(|&&c| c != NONE).count();
    let mut mec_ids: Vec<u32> = mec.iter().copied().filter(|&c| c != NONE).collect();
    mec_ids.sort_unstable();
    mec_ids.dedup();
    let un = units(m, &undecided, &mec, &allowed);
    let n_units = un.row_ptr.len() - 1;
    let cols = encode_offsets(m, &zero);
    let cols = cols.as_ref();

    let init = |undec: f64| -> Vec<f64> {
        (0..n)
            .map(|s| {
                if undecided[s] {
                    undec
                } else if one[s] {
                    1.0
                } else {
                    0.0
                }
            })
            .collect()
    };
    let (mut lo, mut up) = (init(0.0), init(1.0));
    let (mut lo2, mut up2) = (lo.clone(), up.clone());
    let mut ulo = vec![0.0f64; n_units];
    let mut uup = vec![0.0f64; n_units];
    let gap_of = |lo: &[f64], up: &[f64]| -> f64 {
        lo.par_iter()
            .zip(up.par_iter())
            .zip(undecided.par_iter())
            .map(|((&l, &u), &d)| if d { u - l } else { 0.0 })
            .reduce(|| 0.0, f64::max)
    };
    let mut gap = gap_of(&lo, &up);
    let (mut iterations, mut stalled) = (0u64, false);
    while gap > pb.precision && iterations < pb.max_iterations {
        if cancel() {
            return Err(CoreError::Interrupted);
        }
        ulo.par_chunks_mut(CHUNK)
            .zip(uup.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(c, (ol, ou))| {
                for (k, (l, u)) in ol.iter_mut().zip(ou.iter_mut()).enumerate() {
                    let unit = c * CHUNK + k;
                    let (mut bl, mut bu) = (0.0f64, 0.0f64);
                    for &r in &un.rows[un.row_ptr[unit]..un.row_ptr[unit + 1]] {
                        bl = bl.max(dot(m, cols, r as usize, &lo));
                        bu = bu.max(dot(m, cols, r as usize, &up));
                    }
                    *l = bl.min(1.0);
                    *u = bu.min(1.0);
                }
            });
        lo2.par_iter_mut()
            .zip(up2.par_iter_mut())
            .enumerate()
            .for_each(|(s, (l, u))| {
                let k = un.of_state[s];
                if k != NONE {
                    *l = ulo[k as usize];
                    *u = uup[k as usize];
                }
            });
        iterations += 1;
        let new_gap = gap_of(&lo2, &up2);
        if lo2 == lo && up2 == up {
            stalled = new_gap > pb.precision;
        }
        std::mem::swap(&mut lo, &mut lo2);
        std::mem::swap(&mut up, &mut up2);
        gap = new_gap;
        if stalled {
            break;
        }
    }

    // Greedy exits with respect to the final lower bound; MEC states navigate to them.
    let mut best_row = vec![NONE; n_units];
    best_row
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, out)| {
            for (k, o) in out.iter_mut().enumerate() {
                let unit = c * CHUNK + k;
                let mut best = f64::NEG_INFINITY;
                for &r in &un.rows[un.row_ptr[unit]..un.row_ptr[unit + 1]] {
                    let v = dot(m, cols, r as usize, &lo);
                    if v > best {
                        best = v;
                        *o = r;
                    }
                }
            }
        });
    let mut queue: VecDeque<usize> = VecDeque::new();
    for s in (0..n).filter(|&s| undecided[s]) {
        let r = best_row[un.of_state[s] as usize];
        if r != NONE && g.row_state[r as usize] as usize == s {
            choice[s] = r;
            if mec[s] != NONE {
                queue.push_back(s);
            }
        }
    }
    while let Some(t) = queue.pop_front() {
        for &r in g.preds(t) {
            let s = g.row_state[r as usize] as usize;
            if allowed[r as usize] && mec[s] == mec[t] && choice[s] == NONE {
                choice[s] = r;
                queue.push_back(s);
            }
        }
    }
    for s in 0..n {
        lower[s] = lo[s];
        upper[s] = up[s];
        policy[s] = match choice[s] {
            NONE => P::default(),
            r => P::from_usize(r as usize - m.row_groups[s] as usize),
        };
    }
    Ok(Outcome {
        iterations,
        gap,
        converged: gap <= pb.precision,
        stalled,
        n_undecided,
        n_mecs: mec_ids.len(),
        n_mec_states,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// An MDP from rows given per state as lists of `(successor, probability)`.
    struct Owned {
        rg: Vec<i64>,
        ip: Vec<i64>,
        idx: Vec<u32>,
        dat: Vec<f64>,
    }

    fn owned(states: &[Vec<Vec<(u32, f64)>>]) -> Owned {
        let (mut rg, mut ip, mut idx, mut dat) = (vec![0i64], vec![0i64], vec![], vec![]);
        for rows in states {
            for row in rows {
                for &(j, p) in row {
                    idx.push(j);
                    dat.push(p);
                }
                ip.push(idx.len() as i64);
            }
            rg.push(ip.len() as i64 - 1);
        }
        Owned { rg, ip, idx, dat }
    }

    fn view(o: &Owned) -> MdpRef<'_> {
        MdpRef {
            n_states: o.rg.len() - 1,
            row_groups: &o.rg,
            indptr: &o.ip,
            indices: &o.idx,
            data: &o.dat,
            n_internal: 1,
        }
    }

    fn run(
        o: &Owned,
        safe: &[bool],
        target: Option<&[bool]>,
        precision: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<u8>, Outcome) {
        let m = view(o);
        let n = m.n_states;
        let (mut l, mut u, mut p) = (vec![0.0; n], vec![0.0; n], vec![0u8; n]);
        let pb = Unbounded {
            safe,
            target,
            precision,
            max_iterations: 1_000_000,
        };
        let out = solve(&m, &pb, &mut l, &mut u, &mut p, &mut || false).unwrap();
        (l, u, p, out)
    }

    /// Dense Gaussian elimination with partial pivoting: `A x = b`.
    fn gauss(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
        let n = b.len();
        for c in 0..n {
            let p = (c..n)
                .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
                .unwrap();
            a.swap(c, p);
            b.swap(c, p);
            let pivot = a[c].clone();
            for i in c + 1..n {
                let f = a[i][c] / pivot[c];
                for (x, p) in a[i][c..].iter_mut().zip(&pivot[c..]) {
                    *x -= f * p;
                }
                b[i] -= f * b[c];
            }
        }
        let mut x = vec![0.0; n];
        for c in (0..n).rev() {
            let s: f64 = (c + 1..n).map(|k| a[c][k] * x[k]).sum();
            x[c] = (b[c] - s) / a[c][c];
        }
        x
    }

    /// Probability of reaching `goal` in the Markov chain `p` (dense): 0 where the goal
    /// is unreachable, else the unique solution of `x = P x` with `x = 1` on the goal.
    fn chain_reach(p: &[Vec<f64>], goal: &[bool]) -> Vec<f64> {
        let n = goal.len();
        let mut can = goal.to_vec();
        loop {
            let next: Vec<bool> = (0..n)
                .map(|s| can[s] || (0..n).any(|j| p[s][j] > 0.0 && can[j]))
                .collect();
            if next == can {
                break;
            }
            can = next;
        }
        let free: Vec<usize> = (0..n).filter(|&s| can[s] && !goal[s]).collect();
        let mut a = vec![vec![0.0; free.len()]; free.len()];
        let mut b = vec![0.0; free.len()];
        for (i, &s) in free.iter().enumerate() {
            a[i][i] = 1.0;
            for (k, &j) in free.iter().enumerate() {
                a[i][k] -= p[s][j];
            }
            b[i] = (0..n).filter(|&j| goal[j]).map(|j| p[s][j]).sum();
        }
        let x = gauss(a, b);
        let mut out: Vec<f64> = goal.iter().map(|&g| g as u8 as f64).collect();
        for (i, &s) in free.iter().enumerate() {
            out[s] = x[i];
        }
        out
    }

    /// The induced chain of a memoryless deterministic policy (`choice[s]`: row offset),
    /// with the states in `absorb` made absorbing.
    fn chain(states: &[Vec<Vec<(u32, f64)>>], choice: &[usize], absorb: &[bool]) -> Vec<Vec<f64>> {
        let n = states.len();
        let mut p = vec![vec![0.0; n]; n];
        for s in 0..n {
            if absorb[s] {
                p[s][s] = 1.0;
            } else {
                for &(j, q) in &states[s][choice[s]] {
                    p[s][j as usize] += q;
                }
            }
        }
        p
    }

    /// Value of one policy: reach-avoid (`target`) or safety.
    fn policy_value(
        states: &[Vec<Vec<(u32, f64)>>],
        choice: &[usize],
        safe: &[bool],
        target: Option<&[bool]>,
    ) -> Vec<f64> {
        let n = states.len();
        match target {
            Some(t) => {
                let absorb: Vec<bool> = (0..n).map(|s| t[s] || !safe[s]).collect();
                chain_reach(&chain(states, choice, &absorb), t)
            }
            None => {
                let bad: Vec<bool> = safe.iter().map(|&x| !x).collect();
                let r = chain_reach(&chain(states, choice, &bad), &bad);
                r.iter().map(|&x| 1.0 - x).collect()
            }
        }
    }

    /// Max over every memoryless deterministic policy (optimal for both objectives).
    fn brute_force(
        states: &[Vec<Vec<(u32, f64)>>],
        safe: &[bool],
        target: Option<&[bool]>,
    ) -> Vec<f64> {
        let n = states.len();
        let mut best = vec![0.0f64; n];
        let mut choice = vec![0usize; n];
        loop {
            let v = policy_value(states, &choice, safe, target);
            for s in 0..n {
                best[s] = best[s].max(v[s]);
            }
            let mut s = 0;
            while s < n {
                choice[s] += 1;
                if choice[s] < states[s].len() {
                    break;
                }
                choice[s] = 0;
                s += 1;
            }
            if s == n {
                return best;
            }
        }
    }

    #[test]
    fn self_loop_end_component_is_collapsed() {
        // State 0: a = stay forever, b = 0.5 to the target 1, 0.5 to the trap 2.
        let st = vec![
            vec![vec![(0, 1.0)], vec![(1, 0.5), (2, 0.5)]],
            vec![vec![(1, 1.0)]],
            vec![vec![(2, 1.0)]],
        ];
        let o = owned(&st);
        let safe = [true, true, true];
        let target = [false, true, false];
        let (l, u, p, out) = run(&o, &safe, Some(&target), 1e-9);
        assert!(out.converged && out.n_mecs == 1 && out.n_mec_states == 1);
        // One exit and no other path: the quotient is solved in one step.
        assert_eq!(l[0], 0.5);
        assert_eq!(u[0], 0.5);
        assert_eq!(p[0], 1);
    }

    #[test]
    fn two_state_end_component_leaves_by_the_best_exit() {
        // 0 <-> 1 inside; exits: 0 -> (0.2 target 2, 0.5 to 1, 0.3 trap 3), 1 -> (0.3 target,
        // 0.7 trap). v = max(0.3, 0.2 + 0.5 v) = 0.4 for both.
        let st = vec![
            vec![vec![(1, 1.0)], vec![(1, 0.5), (2, 0.2), (3, 0.3)]],
            vec![vec![(0, 1.0)], vec![(2, 0.3), (3, 0.7)]],
            vec![vec![(2, 1.0)]],
            vec![vec![(3, 1.0)]],
        ];
        let o = owned(&st);
        let safe = [true; 4];
        let target = [false, false, true, false];
        let (l, u, p, out) = run(&o, &safe, Some(&target), 1e-10);
        assert!(out.converged && out.n_mecs == 1 && out.n_mec_states == 2);
        for s in 0..2 {
            assert!(l[s] <= 0.4 && 0.4 <= u[s] + 1e-15 && u[s] - l[s] <= 1e-10);
        }
        // 0 takes its exit, 1 walks back to 0.
        assert_eq!(&p[..2], &[1, 0]);
        let v = policy_value(&st, &[1, 0, 0, 0], &safe, Some(&target));
        assert!((v[0] - 0.4).abs() < 1e-12 && (v[1] - 0.4).abs() < 1e-12);
    }

    #[test]
    fn safety_graph_sets_and_a_loop_of_undecided_states() {
        // 0: stay (safe forever); 1: 0.9 -> 2, 0.1 -> unsafe 3; 2: 0.9 -> 1, 0.1 -> 0.
        let st = vec![
            vec![vec![(0, 1.0)]],
            vec![vec![(2, 0.9), (3, 0.1)]],
            vec![vec![(1, 0.9), (0, 0.1)]],
            vec![vec![(3, 1.0)]],
        ];
        let o = owned(&st);
        let safe = [true, true, true, false];
        let (l, u, _, out) = run(&o, &safe, None, 1e-12);
        let exact = brute_force(&st, &safe, None);
        // x1 = 0.9 x2, x2 = 0.9 x1 + 0.1: x1 = 0.09 / 0.19.
        assert!((exact[1] - 0.09 / 0.19).abs() < 1e-15);
        assert!(out.converged && out.n_undecided == 2);
        for s in 0..4 {
            assert!(l[s] <= exact[s] + 1e-15 && exact[s] <= u[s] + 1e-15);
            assert!(u[s] - l[s] <= 1e-12);
        }
        assert_eq!((l[0], u[0], l[3], u[3]), (1.0, 1.0, 0.0, 0.0));
    }

    #[test]
    fn refusals_name_the_argument() {
        let o = owned(&[vec![vec![(0, 1.0)]]]);
        let m = view(&o);
        let (mut l, mut u, mut p) = (vec![0.0], vec![0.0], vec![0u8]);
        for prec in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let pb = Unbounded {
                safe: &[true],
                target: None,
                precision: prec,
                max_iterations: 10,
            };
            let e = solve(&m, &pb, &mut l, &mut u, &mut p, &mut || false).unwrap_err();
            assert!(matches!(e, CoreError::InvalidArgument { ref arg, .. } if arg == "precision"));
        }
        let two = owned(&[vec![vec![(0, 1.0)], vec![(0, 1.0)]]]);
        let m2 = MdpRef {
            n_internal: 2,
            ..view(&two)
        };
        let pb = Unbounded {
            safe: &[true],
            target: None,
            precision: 1e-6,
            max_iterations: 10,
        };
        let e = solve(&m2, &pb, &mut l, &mut u, &mut p, &mut || false).unwrap_err();
        assert!(matches!(e, CoreError::InvalidArgument { ref arg, .. } if arg == "horizon"));
    }

    #[test]
    fn an_iteration_budget_reports_no_convergence_and_cancel_interrupts() {
        // 0: 0.5 stay, 0.25 to the unsafe 1, 0.25 to the surely safe 2; value 0.5.
        let st = vec![
            vec![vec![(0, 0.5), (1, 0.25), (2, 0.25)]],
            vec![vec![(1, 1.0)]],
            vec![vec![(2, 1.0)]],
        ];
        let o = owned(&st);
        let m = view(&o);
        let (mut l, mut u, mut p) = (vec![0.0; 3], vec![0.0; 3], vec![0u8; 3]);
        let safe = [true, false, true];
        let pb = Unbounded {
            safe: &safe,
            target: None,
            precision: 1e-9,
            max_iterations: 3,
        };
        let out = solve(&m, &pb, &mut l, &mut u, &mut p, &mut || false).unwrap();
        assert!(!out.converged && out.iterations == 3 && !out.stalled);
        // L_k = 0.5 (1 - 2^-k), U_k = 0.5 + 2^-(k+1): exact in binary.
        assert_eq!((l[0], u[0]), (0.4375, 0.5625));
        assert_eq!(out.gap, 0.125);
        let e = solve(&m, &pb, &mut l, &mut u, &mut p, &mut || true).unwrap_err();
        assert_eq!(e, CoreError::Interrupted);
        // A state the graph decides takes no iteration: 0 cannot reach 2 through safe states.
        let pb = Unbounded {
            target: Some(&[false, false, true]),
            safe: &[true, false, false],
            ..pb
        };
        let st = vec![
            vec![vec![(1, 0.5), (0, 0.5)]],
            vec![vec![(1, 1.0)]],
            vec![vec![(2, 1.0)]],
        ];
        let o = owned(&st);
        let out = solve(&view(&o), &pb, &mut l, &mut u, &mut p, &mut || false).unwrap();
        assert!(out.converged && out.iterations == 0 && out.n_undecided == 0);
        assert_eq!((l[0], u[0], l[2], u[2]), (0.0, 0.0, 1.0, 1.0));
    }

    /// Random MDPs of up to 6 states and 3 actions, rows of 1 to 3 successors.
    type Rows = Vec<Vec<Vec<(u32, f64)>>>;

    fn random_mdp() -> impl Strategy<Value = (Rows, Vec<bool>, Vec<bool>)> {
        (2usize..7).prop_flat_map(|n| {
            let row = (
                prop::collection::vec(0..n as u32, 1..4),
                prop::collection::vec(1u32..5, 3),
            )
                .prop_map(|(mut js, ws)| {
                    js.sort_unstable();
                    js.dedup();
                    let tot: u32 = ws[..js.len()].iter().sum();
                    js.iter()
                        .zip(&ws)
                        .map(|(&j, &w)| (j, w as f64 / tot as f64))
                        .collect::<Vec<_>>()
                });
            (
                prop::collection::vec(prop::collection::vec(row, 1..4), n),
                prop::collection::vec(prop::bool::weighted(0.8), n),
                prop::collection::vec(prop::bool::weighted(0.25), n),
            )
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]
        #[test]
        fn bounds_enclose_the_brute_force_optimum_and_the_policy_attains_the_lower_bound(
            (st, safe, target) in random_mdp()
        ) {
            let o = owned(&st);
            let n = st.len();
            for tgt in [None, Some(&target[..])] {
                let prec = 1e-9;
                let (l, u, p, out) = run(&o, &safe, tgt, prec);
                prop_assert!(out.converged);
                let exact = brute_force(&st, &safe, tgt);
                let choice: Vec<usize> = p.iter().map(|&x| x as usize).collect();
                let mine = policy_value(&st, &choice, &safe, tgt);
                for s in 0..n {
                    // 1e-12: rounding of the dense solves and of the iteration's sums.
                    prop_assert!(l[s] <= exact[s] + 1e-12, "s={} l={} exact={}", s, l[s], exact[s]);
                    prop_assert!(exact[s] <= u[s] + 1e-12, "s={} u={} exact={}", s, u[s], exact[s]);
                    prop_assert!(u[s] - l[s] <= prec);
                    prop_assert!(mine[s] >= l[s] - 1e-12, "s={} policy={} l={}", s, mine[s], l[s]);
                }
            }
        }
    }
}
