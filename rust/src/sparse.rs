//! Positive-definiteness check of a large sparse symmetric matrix by faer's sparse
//! Cholesky factorization. Used to certify `-(Con_1a matrix) - margin·I ≻ 0` for
//! networks too large for a dense eigenvalue computation.

use crate::error::{CoreError, CoreResult};
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::linalg::LltError;
use faer::sparse::{SparseColMat, Triplet};
use faer::Side;

/// Checks the CSR arrays of an `n × n` matrix and returns its lower-triangle triplets.
///
/// Entries strictly above the diagonal are ignored when the lower triangle holds any
/// off-diagonal entry (a full symmetric matrix); when only the upper triangle is given
/// it is mirrored, so lower, upper and full storage all work.
fn lower_triplets(
    n: usize,
    indptr: &[i64],
    indices: &[i64],
    data: &[f64],
) -> CoreResult<Vec<Triplet<usize, usize, f64>>> {
    if indptr.len() != n + 1 {
        return Err(CoreError::invalid(
            "indptr",
            format!("length {} != n + 1 = {}", indptr.len(), n + 1),
        ));
    }
    if indices.len() != data.len() {
        return Err(CoreError::invalid(
            "indices",
            format!("length {} != len(data) = {}", indices.len(), data.len()),
        ));
    }
    if indptr[0] != 0 || indptr[n] as usize != indices.len() || indptr[n] < 0 {
        return Err(CoreError::invalid(
            "indptr",
            format!(
                "must start at 0 and end at len(indices) = {} (got {} .. {})",
                indices.len(),
                indptr[0],
                indptr[n]
            ),
        ));
    }
    if let Some(k) = indptr.windows(2).position(|w| w[1] < w[0]) {
        return Err(CoreError::invalid(
            "indptr",
            format!("decreases at row {k}"),
        ));
    }
    if let Some(k) = data.iter().position(|v| !v.is_finite()) {
        return Err(CoreError::invalid(
            "data",
            format!("entry {k} is {}", data[k]),
        ));
    }
    let mut lower = Vec::with_capacity(data.len());
    let mut upper = Vec::new();
    let mut has_strict_lower = false;
    for i in 0..n {
        for k in indptr[i] as usize..indptr[i + 1] as usize {
            let j = indices[k];
            if j < 0 || j as usize >= n {
                return Err(CoreError::invalid(
                    "indices",
                    format!("entry {k} = {j} is outside 0..{n}"),
                ));
            }
            let j = j as usize;
            if j <= i {
                has_strict_lower |= j < i;
                lower.push(Triplet::new(i, j, data[k]));
            } else {
                upper.push(Triplet::new(j, i, data[k]));
            }
        }
    }
    if !has_strict_lower {
        lower.extend(upper);
    }
    Ok(lower)
}

/// True iff the symmetric matrix given in CSR form (lower triangle, upper triangle or
/// both) is positive definite, i.e. its sparse Cholesky factorization succeeds.
///
/// Duplicate entries are summed. The factorization fails on a non-positive pivot, which
/// is exactly the case of a matrix that is not positive definite (up to rounding: a
/// matrix whose smallest eigenvalue is of the order of machine epsilon times its norm can
/// go either way, so callers subtract a margin first).
pub fn sparse_llt_check(
    n: usize,
    indptr: &[i64],
    indices: &[i64],
    data: &[f64],
) -> CoreResult<bool> {
    if n == 0 {
        return Err(CoreError::invalid("n", "must be positive"));
    }
    let triplets = lower_triplets(n, indptr, indices, data)?;
    let mat = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
        .map_err(|e| CoreError::invalid("indices", format!("cannot build the matrix: {e:?}")))?;
    // A structurally missing diagonal entry is a zero pivot: not positive definite.
    let symbolic = SymbolicLlt::try_new(mat.symbolic(), Side::Lower).map_err(|e| {
        CoreError::invalid("indices", format!("symbolic factorization failed: {e:?}"))
    })?;
    match Llt::try_new_with_symbolic(symbolic, mat.as_ref(), Side::Lower) {
        Ok(_) => Ok(true),
        Err(LltError::Numeric(_)) => Ok(false),
        Err(LltError::Generic(e)) => Err(CoreError::MemoryLimit {
            estimate_bytes: 0,
            limit_bytes: 0,
            what: format!("the sparse Cholesky factorization ({e:?})"),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn csr(dense: &[Vec<f64>]) -> (Vec<i64>, Vec<i64>, Vec<f64>) {
        let mut indptr = vec![0i64];
        let mut indices = vec![];
        let mut data = vec![];
        for row in dense {
            for (j, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    indices.push(j as i64);
                    data.push(v);
                }
            }
            indptr.push(indices.len() as i64);
        }
        (indptr, indices, data)
    }

    /// Tridiagonal `a` on the diagonal, -1 off it: eigenvalues a - 2 cos(kπ/(n+1)).
    fn tridiag(n: usize, a: f64, lower_only: bool) -> Vec<Vec<f64>> {
        let mut m = vec![vec![0.0; n]; n];
        for i in 0..n {
            m[i][i] = a;
            if i > 0 {
                m[i][i - 1] = -1.0;
            }
            if i + 1 < n && !lower_only {
                m[i][i + 1] = -1.0;
            }
        }
        m
    }

    #[test]
    fn matches_closed_form_eigenvalues() {
        let n = 50;
        let lam_min = |a: f64| a - 2.0 * (std::f64::consts::PI / (n as f64 + 1.0)).cos();
        for &a in &[2.0, 1.999, 2.01, 3.0, 1.0] {
            for &lower in &[true, false] {
                let (p, i, d) = csr(&tridiag(n, a, lower));
                assert_eq!(
                    sparse_llt_check(n, &p, &i, &d).unwrap(),
                    lam_min(a) > 0.0,
                    "a={a}"
                );
            }
        }
    }

    #[test]
    fn upper_only_is_mirrored() {
        let n = 20;
        let mut m = tridiag(n, 1.5, false);
        for (i, row) in m.iter_mut().enumerate() {
            for v in row.iter_mut().take(i) {
                *v = 0.0;
            }
        }
        let (p, i, d) = csr(&m);
        // 1.5 - 2cos(π/21) < 0: indefinite; ignoring the mirror would see a diagonal matrix.
        assert!(!sparse_llt_check(n, &p, &i, &d).unwrap());
    }

    /// The argument an `InvalidArgument` error names (panics on anything else).
    fn invalid_arg<T: std::fmt::Debug>(r: CoreResult<T>) -> String {
        match r {
            Err(CoreError::InvalidArgument { arg, reason }) => {
                assert!(!reason.is_empty());
                arg
            }
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn rejects_bad_input() {
        let e = invalid_arg(sparse_llt_check(2, &[0, 1], &[0], &[1.0]));
        assert_eq!(e, "indptr");
        let e = invalid_arg(sparse_llt_check(2, &[0, 1, 2], &[0, 5], &[1.0, 1.0]));
        assert_eq!(e, "indices");
        let e = invalid_arg(sparse_llt_check(2, &[0, 1, 2], &[0, 1], &[1.0, f64::NAN]));
        assert_eq!(e, "data");
        assert_eq!(invalid_arg(sparse_llt_check(0, &[0], &[], &[])), "n");
    }
}
