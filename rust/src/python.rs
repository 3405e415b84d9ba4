//! The one binding module: converts arrays and errors, releases the GIL around heavy
//! calls, and contains no numerics of its own.

use pyo3::exceptions::PyKeyboardInterrupt;
use pyo3::prelude::*;

use crate::error::CoreError;

/// Maps a core error onto the `ctabs.exceptions` hierarchy.
fn to_pyerr(py: Python<'_>, err: CoreError) -> PyErr {
    let msg = err.to_string();
    let built = (|| -> PyResult<PyErr> {
        let exc = py.import("ctabs.exceptions")?;
        Ok(match err {
            CoreError::InvalidArgument { arg, .. } => {
                let cls = exc.getattr("InvalidArgumentError")?;
                PyErr::from_value(cls.call1((msg.clone(), arg))?)
            }
            CoreError::MemoryLimit { estimate_bytes, limit_bytes, .. } => {
                let cls = exc.getattr("MemoryLimitError")?;
                PyErr::from_value(cls.call1((msg.clone(), estimate_bytes, limit_bytes))?)
            }
            CoreError::Interrupted => PyKeyboardInterrupt::new_err(msg.clone()),
        })
    })();
    built.unwrap_or_else(|e| e)
}

/// True iff the symmetric CSR matrix (lower, upper or full storage) is positive
/// definite, i.e. faer's sparse Cholesky factorization succeeds.
#[pyfunction]
fn sparse_llt_check(
    py: Python<'_>,
    n: usize,
    indptr: numpy::PyReadonlyArray1<'_, i64>,
    indices: numpy::PyReadonlyArray1<'_, i64>,
    data: numpy::PyReadonlyArray1<'_, f64>,
) -> PyResult<bool> {
    let (p, i, d) = (indptr.as_slice()?, indices.as_slice()?, data.as_slice()?);
    py.detach(|| crate::sparse::sparse_llt_check(n, p, i, d)).map_err(|e| to_pyerr(py, e))
}

#[pymodule]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(sparse_llt_check, m)?)?;
    Ok(())
}
