//! Finite MDPs in the layout of Storm and PRISM: one CSR row per choice, the rows of a
//! state contiguous (row groups), column indices `u32` (half the bandwidth of `u64`;
//! value iteration is memory bound), probabilities `f64`.

use crate::error::{CoreError, CoreResult};
use rayon::prelude::*;

/// Tolerance on `|Σ_row p − 1|` accepted from user data.
pub const ROW_SUM_TOL: f64 = 1e-9;

/// A finite MDP. State `s` owns rows `row_groups[s] .. row_groups[s+1]`; with
/// `n_internal > 1` they are grouped further into inputs of `n_internal` consecutive
/// rows each (one row per internal input, docs/method.md §7: max over inputs of min over internal
/// inputs).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMdp {
    pub n_states: usize,
    pub row_groups: Vec<usize>,
    pub indptr: Vec<usize>,
    pub indices: Vec<u32>,
    pub data: Vec<f64>,
    pub n_internal: usize,
}

/// Borrowed view of the CSR arrays, as handed over from NumPy without copying.
#[derive(Debug, Clone, Copy)]
pub struct MdpRef<'a> {
    pub n_states: usize,
    pub row_groups: &'a [i64],
    pub indptr: &'a [i64],
    pub indices: &'a [u32],
    pub data: &'a [f64],
    pub n_internal: usize,
}

impl SparseMdp {
    pub fn n_choices(&self) -> usize {
        self.indptr.len() - 1
    }
    pub fn nnz(&self) -> usize {
        self.data.len()
    }

    /// The row groups and row pointers as the i64 arrays an [`MdpRef`] borrows (NumPy's
    /// layout); with [`SparseMdp::view`], how Rust callers (tests, benches) run the engines
    /// on a kernel they built.
    pub fn offsets64(&self) -> (Vec<i64>, Vec<i64>) {
        (
            self.row_groups.iter().map(|&x| x as i64).collect(),
            self.indptr.iter().map(|&x| x as i64).collect(),
        )
    }

    /// A borrowed view with the offsets from [`SparseMdp::offsets64`].
    pub fn view<'a>(&'a self, offsets: &'a (Vec<i64>, Vec<i64>)) -> MdpRef<'a> {
        MdpRef {
            n_states: self.n_states,
            row_groups: &offsets.0,
            indptr: &offsets.1,
            indices: &self.indices,
            data: &self.data,
            n_internal: self.n_internal,
        }
    }
}

/// Checks the structure of the arrays (cheap: O(states + choices) plus a parallel scan of
/// the column indices), so the value iteration may index without bounds checks.
pub fn check_structure(m: &MdpRef<'_>) -> CoreResult<()> {
    check_rows(m)?;
    check_indices(m)
}

/// [`check_structure`] without the scan of the column indices ([`check_indices`]): the
/// value iteration fuses that scan into its encoding of the columns, which reads them
/// anyway.
pub(crate) fn check_rows(m: &MdpRef<'_>) -> CoreResult<()> {
    let n_choices = m.indptr.len().checked_sub(1).ok_or_else(|| {
        CoreError::invalid("indptr", "must have at least one entry (n_choices + 1)")
    })?;
    if m.n_states == 0 {
        return Err(CoreError::invalid(
            "row_groups",
            "the MDP needs at least one state",
        ));
    }
    if m.n_states > u32::MAX as usize {
        return Err(CoreError::invalid(
            "row_groups",
            format!("{} states exceed the u32 column index range", m.n_states),
        ));
    }
    if m.n_internal == 0 {
        return Err(CoreError::invalid("n_internal", "must be at least 1"));
    }
    if m.row_groups.len() != m.n_states + 1 {
        return Err(CoreError::invalid(
            "row_groups",
            format!(
                "length {} != n_states + 1 = {}",
                m.row_groups.len(),
                m.n_states + 1
            ),
        ));
    }
    if m.row_groups[0] != 0 || m.row_groups[m.n_states] != n_choices as i64 {
        return Err(CoreError::invalid(
            "row_groups",
            format!(
                "must start at 0 and end at the number of rows {} (got {} .. {})",
                n_choices, m.row_groups[0], m.row_groups[m.n_states]
            ),
        ));
    }
    for s in 0..m.n_states {
        let k = m.row_groups[s + 1] - m.row_groups[s];
        if k <= 0 {
            return Err(CoreError::invalid(
                "row_groups",
                format!("state {s} has no choice (every state needs at least one row)"),
            ));
        }
        if k as usize % m.n_internal != 0 {
            return Err(CoreError::invalid(
                "n_internal",
                format!(
                    "state {s} has {k} choices, not a multiple of n_internal = {}",
                    m.n_internal
                ),
            ));
        }
    }
    if m.indices.len() != m.data.len() {
        return Err(CoreError::invalid(
            "indices",
            format!("length {} != len(data) = {}", m.indices.len(), m.data.len()),
        ));
    }
    if m.indptr[0] != 0 || m.indptr[n_choices] != m.data.len() as i64 {
        return Err(CoreError::invalid(
            "indptr",
            format!(
                "must start at 0 and end at nnz = {} (got {} .. {})",
                m.data.len(),
                m.indptr[0],
                m.indptr[n_choices]
            ),
        ));
    }
    if let Some(r) = m.indptr.windows(2).position(|w| w[1] < w[0]) {
        return Err(CoreError::invalid(
            "indptr",
            format!("decreases at row {r}"),
        ));
    }
    Ok(())
}

/// The rest of [`check_structure`] after [`check_rows`]: every column index is a state.
pub(crate) fn check_indices(m: &MdpRef<'_>) -> CoreResult<()> {
    let n = m.n_states as u32;
    // A vectorized max per chunk, and the position only on failure: the per-element
    // `position_any` ran at a quarter of the memory bandwidth, about one value-iteration
    // step's time on 5·10^7 nonzeros, paid by every call.
    let in_range = m
        .indices
        .par_chunks(1 << 16)
        .all(|c| c.iter().fold(0u32, |a, &j| a.max(j)) < n);
    if in_range {
        return Ok(());
    }
    if let Some(k) = m.indices.par_iter().position_any(|&j| j >= n) {
        return Err(CoreError::invalid(
            "indices",
            format!(
                "entry {k} = {} is not a state (n_states = {})",
                m.indices[k], m.n_states
            ),
        ));
    }
    Ok(())
}

/// Full validation of user-supplied data: structure, finite non-negative probabilities,
/// rows summing to 1 within [`ROW_SUM_TOL`].
pub fn validate(m: &MdpRef<'_>) -> CoreResult<()> {
    check_structure(m)?;
    if let Some(k) = m
        .data
        .par_iter()
        .position_any(|&p| !(p.is_finite() && p >= 0.0))
    {
        return Err(CoreError::invalid(
            "data",
            format!("entry {k} = {} is not a probability", m.data[k]),
        ));
    }
    let bad = (0..m.indptr.len() - 1).into_par_iter().find_any(|&r| {
        let s: f64 = m.data[m.indptr[r] as usize..m.indptr[r + 1] as usize]
            .iter()
            .sum();
        (s - 1.0).abs() > ROW_SUM_TOL
    });
    if let Some(r) = bad {
        let s: f64 = m.data[m.indptr[r] as usize..m.indptr[r + 1] as usize]
            .iter()
            .sum();
        return Err(CoreError::invalid(
            "data",
            format!("row {r} sums to {s:.17} (must be 1 within {ROW_SUM_TOL:e})"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An out-of-range column is found and named wherever it sits among many chunks of
    /// the chunked range check, and an in-range MDP passes.
    #[test]
    fn index_range_check_names_the_entry() {
        let n = 300_000usize;
        let rg: Vec<i64> = (0..=n as i64).collect();
        let ip: Vec<i64> = (0..=n as i64).collect();
        let dat = vec![1.0; n];
        let good: Vec<u32> = (0..n as u32).rev().collect();
        let m = |idx: &[u32]| -> CoreResult<()> {
            check_structure(&MdpRef {
                n_states: n,
                row_groups: &rg,
                indptr: &ip,
                indices: idx,
                data: &dat,
                n_internal: 1,
            })
        };
        assert_eq!(m(&good), Ok(()));
        for k in [0, 65_535, 65_536, 200_001, n - 1] {
            let mut bad = good.clone();
            bad[k] = n as u32;
            let e = m(&bad).unwrap_err();
            let msg = format!("{e}");
            assert!(
                matches!(&e, CoreError::InvalidArgument { arg, .. } if arg == "indices"),
                "{e:?}"
            );
            assert!(
                msg.contains(&format!("entry {k} = {n} is not a state")),
                "{msg}"
            );
        }
    }
}
