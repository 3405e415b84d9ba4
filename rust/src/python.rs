//! The one binding module: converts arrays and errors, releases the GIL around heavy
//! calls, and contains no numerics of its own.

use numpy::ndarray::Dimension;
use numpy::{
    IntoPyArray, PyArray1, PyArrayMethods, PyReadonlyArray, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyKeyboardInterrupt;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::error::{try_with_capacity, try_zeroed, CoreError};
use crate::grid::Grid;
use crate::kernel::{self, KernelSpec, KernelStats};
use crate::mdp::{self, MdpRef, SparseMdp};
use crate::vi::{self, PolicyInt, Problem};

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
            CoreError::MemoryLimit {
                estimate_bytes,
                limit_bytes,
                ..
            } => {
                let cls = exc.getattr("MemoryLimitError")?;
                PyErr::from_value(cls.call1((msg.clone(), estimate_bytes, limit_bytes))?)
            }
            CoreError::AllocationFailed { bytes, .. } => {
                let cls = exc.getattr("MemoryLimitError")?;
                PyErr::from_value(cls.call1((msg.clone(), bytes, 0u64))?)
            }
            CoreError::Interrupted => PyKeyboardInterrupt::new_err(msg.clone()),
        })
    })();
    built.unwrap_or_else(|e| e)
}

fn slice<'a, T: numpy::Element, D: Dimension>(
    a: &'a PyReadonlyArray<'_, T, D>,
    name: &str,
) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| {
        pyo3::exceptions::PyValueError::new_err(format!("`{name}` must be C-contiguous"))
    })
}

fn opt_slice<'a, T: numpy::Element>(
    a: &'a Option<PyReadonlyArray1<'_, T>>,
    name: &str,
) -> PyResult<Option<&'a [T]>> {
    a.as_ref().map(|a| slice(a, name)).transpose()
}

/// The grid of Π (`grid::Grid`), validated once at construction. `ctabs.Grid` holds one,
/// and every binding that works on a grid takes it, so no call rebuilds or re-checks it.
#[pyclass(name = "Grid", module = "ctabs._core", frozen)]
struct PyGrid {
    grid: Grid,
}

#[pymethods]
impl PyGrid {
    #[new]
    fn new(
        py: Python<'_>,
        lower: PyReadonlyArray1<'_, f64>,
        upper: PyReadonlyArray1<'_, f64>,
        counts: PyReadonlyArray1<'_, u64>,
    ) -> PyResult<Self> {
        let mut cnt = Vec::with_capacity(counts.len());
        for &c in slice(&counts, "counts")? {
            cnt.push(usize::try_from(c).map_err(|_| {
                to_pyerr(
                    py,
                    CoreError::invalid("counts", format!("{c} cells do not fit in usize")),
                )
            })?);
        }
        Grid::new(slice(&lower, "lower")?, slice(&upper, "upper")?, &cnt)
            .map(|grid| PyGrid { grid })
            .map_err(|e| to_pyerr(py, e))
    }

    #[getter]
    fn dim(&self) -> usize {
        self.grid.dim()
    }

    #[getter]
    fn n_cells(&self) -> usize {
        self.grid.n_cells
    }

    /// Flat index of Π(x) for each row of `points` (float64, C order, `(n, dim)`);
    /// `n_cells` (the sink) for rows outside the closed box.
    fn index_of<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let d = self.grid.dim();
        if points.shape()[1] != d {
            return Err(to_pyerr(
                py,
                CoreError::invalid(
                    "points",
                    format!("need shape (n, {d}), got {:?}", points.shape()),
                ),
            ));
        }
        let x = slice(&points, "points")?;
        let g = &self.grid;
        let flat = py
            .detach(|| -> Result<Vec<i64>, CoreError> {
                let mut out = try_with_capacity(x.len() / d, "the cell indices")?;
                out.extend(x.chunks_exact(d).map(|p| g.index_of(p) as i64));
                Ok(out)
            })
            .map_err(|e| to_pyerr(py, e))?;
        Ok(flat.into_pyarray(py))
    }

    /// Centres of the flat cells `flat` (each in `0..n_cells`), shape `(n, dim)`: the
    /// representatives Π maps to.
    fn center_of<'py>(
        &self,
        py: Python<'py>,
        flat: PyReadonlyArray1<'py, i64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let g = &self.grid;
        let f = slice(&flat, "flat")?;
        let (n, d) = (f.len(), g.dim());
        let out = py
            .detach(|| -> Result<Vec<f64>, CoreError> {
                let mut out = try_with_capacity(n.saturating_mul(d), "the cell centres")?;
                for &k in f {
                    let mut rem = usize::try_from(k)
                        .ok()
                        .filter(|&k| k < g.n_cells)
                        .ok_or_else(|| {
                            CoreError::invalid(
                                "flat",
                                format!("index {k} outside 0..{}", g.n_cells - 1),
                            )
                        })?;
                    for (j, &st) in g.strides.iter().enumerate() {
                        out.push(g.axis_center(j, rem / st));
                        rem %= st;
                    }
                }
                Ok(out)
            })
            .map_err(|e| to_pyerr(py, e))?;
        Ok(PyArray1::from_vec(py, out).reshape([n, d])?.into_any())
    }
}

/// A `CoreError` naming `inputs` when the shifts do not have one coordinate per axis.
fn check_shift_dim(py: Python<'_>, shifts: &PyReadonlyArray2<'_, f64>, d: usize) -> PyResult<()> {
    if shifts.shape()[1] != d {
        return Err(to_pyerr(
            py,
            CoreError::invalid(
                "inputs",
                format!(
                    "shifts have {} coordinates, the grid {d}",
                    shifts.shape()[1]
                ),
            ),
        ));
    }
    Ok(())
}

/// The dict `build_kernel` / `build_affine_kernel` return: the stats and, when the
/// kernel was materialized, its CSR arrays.
fn kernel_dict<'py>(
    py: Python<'py>,
    st: &KernelStats,
    m: Option<SparseMdp>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("n_states", st.n_states)?;
    d.set_item("n_choices", st.n_choices)?;
    d.set_item("nnz", st.nnz)?;
    d.set_item("dropped_mass", st.dropped_mass)?;
    d.set_item("bytes", st.bytes)?;
    if let Some(m) = m {
        let as_i64 = |v: &[usize], what: &str| -> PyResult<Vec<i64>> {
            let mut out = try_with_capacity(v.len(), what).map_err(|e| to_pyerr(py, e))?;
            out.extend(v.iter().map(|&x| x as i64));
            Ok(out)
        };
        let rg = as_i64(&m.row_groups, "the kernel's row groups")?;
        let ip = as_i64(&m.indptr, "the kernel's row pointers")?;
        d.set_item("row_groups", rg.into_pyarray(py))?;
        d.set_item("indptr", ip.into_pyarray(py))?;
        d.set_item("indices", m.indices.into_pyarray(py))?;
        d.set_item("data", m.data.into_pyarray(py))?;
    }
    Ok(d)
}

/// A Ctrl-C that `ctabs._interrupt`'s handler recorded. The handler may have run inside a
/// garbage-collector callback, where Python drops its `KeyboardInterrupt`: the kernels'
/// cancel checks read this flag besides the pending signals, so they stop anyway.
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Sets or clears the recorded Ctrl-C (`ctabs._interrupt`; not part of the API).
#[doc(hidden)]
#[pyfunction]
fn _set_interrupted(flag: bool) {
    INTERRUPTED.store(flag, std::sync::atomic::Ordering::SeqCst);
}

/// Runs `f` with the GIL released, handing it a cancel callback that re-attaches to check
/// for Ctrl-C; a pending Python signal error wins over the core result.
fn detach_cancellable<F>(py: Python<'_>, f: F) -> PyResult<()>
where
    F: Send + FnOnce(&mut dyn FnMut() -> bool) -> Result<(), CoreError>,
{
    let mut pending: Option<PyErr> = None;
    let res = py.detach(|| {
        let mut cancel = || {
            if INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst) {
                pending = Some(PyKeyboardInterrupt::new_err(()));
                return true;
            }
            Python::attach(|py| match py.check_signals() {
                Ok(()) => false,
                Err(e) => {
                    pending = Some(e);
                    true
                }
            })
        };
        f(&mut cancel)
    });
    if let Some(e) = pending {
        return Err(e);
    }
    res.map_err(|e| to_pyerr(py, e))
}

/// True iff the symmetric CSR matrix (lower, upper or full storage) is positive
/// definite, i.e. faer's sparse Cholesky factorization succeeds.
#[pyfunction]
fn sparse_llt_check(
    py: Python<'_>,
    n: usize,
    indptr: PyReadonlyArray1<'_, i64>,
    indices: PyReadonlyArray1<'_, i64>,
    data: PyReadonlyArray1<'_, f64>,
) -> PyResult<bool> {
    let (p, i, d) = (
        slice(&indptr, "indptr")?,
        slice(&indices, "indices")?,
        slice(&data, "data")?,
    );
    py.detach(|| crate::sparse::sparse_llt_check(n, p, i, d))
        .map_err(|e| to_pyerr(py, e))
}

/// Builds (or, with `materialize=False`, only plans) the diagonal-noise kernel.
///
/// Returns a dict with `n_states, n_choices, nnz, dropped_mass, bytes` and, when
/// materialized, `row_groups, indptr` (int64), `indices` (uint32), `data` (float64).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_kernel<'py>(
    py: Python<'py>,
    grid: PyRef<'py, PyGrid>,
    shifts: PyReadonlyArray2<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
    materialize: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let grid = &grid.grid;
    check_shift_dim(py, &shifts, grid.dim())?;
    let shifts = slice(&shifts, "shifts")?;
    let sigma = slice(&sigma, "sigma")?;
    let spec = KernelSpec {
        grid,
        shifts,
        sigma,
        cutoff,
        n_internal,
    };
    let out = py
        .detach(|| -> Result<_, CoreError> {
            if materialize {
                let (m, st) = kernel::build(spec, memory_limit)?;
                Ok((Some(m), st))
            } else {
                Ok((None, kernel::plan(spec, memory_limit)?.stats))
            }
        })
        .map_err(|e| to_pyerr(py, e))?;
    let (m, st) = out;
    kernel_dict(py, &st, m)
}

#[allow(clippy::too_many_arguments)]
fn mdp_ref<'a>(
    n_states: usize,
    row_groups: &'a PyReadonlyArray1<'_, i64>,
    indptr: &'a PyReadonlyArray1<'_, i64>,
    indices: &'a PyReadonlyArray1<'_, u32>,
    data: &'a PyReadonlyArray1<'_, f64>,
    n_internal: usize,
) -> PyResult<MdpRef<'a>> {
    Ok(MdpRef {
        n_states,
        row_groups: slice(row_groups, "row_groups")?,
        indptr: slice(indptr, "indptr")?,
        indices: slice(indices, "indices")?,
        data: slice(data, "data")?,
        n_internal,
    })
}

/// Validates user CSR data (shapes, indices in range, probabilities, row sums).
#[pyfunction]
fn validate_csr(
    py: Python<'_>,
    n_states: usize,
    row_groups: PyReadonlyArray1<'_, i64>,
    indptr: PyReadonlyArray1<'_, i64>,
    indices: PyReadonlyArray1<'_, u32>,
    data: PyReadonlyArray1<'_, f64>,
    n_internal: usize,
) -> PyResult<()> {
    let m = mdp_ref(n_states, &row_groups, &indptr, &indices, &data, n_internal)?;
    py.detach(|| mdp::validate(&m)).map_err(|e| to_pyerr(py, e))
}

fn run_vi<'py, P: PolicyInt + numpy::Element>(
    py: Python<'py>,
    m: &MdpRef<'_>,
    pb: &Problem<'_>,
    layout: vi::Layout,
    keep_all: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let n = m.n_states;
    let h = pb.horizon;
    let rows = if keep_all { h + 1 } else { 1 };
    // A huge horizon must raise, not abort the interpreter on a failed allocation.
    let too_big = |what: &str| {
        to_pyerr(
            py,
            CoreError::AllocationFailed {
                bytes: ((h as u64).saturating_add(1)).saturating_mul((n as u64).saturating_mul(8)),
                what: format!("the {what} array for `horizon` = {h}"),
            },
        )
    };
    let nv = rows.checked_mul(n).ok_or_else(|| too_big("value"))?;
    let mut values: Vec<f64> = try_zeroed(nv, "").map_err(|_| too_big("value"))?;
    let np_ = h.checked_mul(n).ok_or_else(|| too_big("policy"))?;
    let mut policy: Vec<P> = try_zeroed(np_, "").map_err(|_| too_big("policy"))?;
    detach_cancellable(py, |cancel| {
        vi::value_iteration_keep(m, pb, layout, keep_all, &mut values, &mut policy, cancel)
    })?;
    let v = PyArray1::from_vec(py, values).reshape([rows, n])?;
    let p = PyArray1::from_vec(py, policy).reshape([h, n])?;
    Ok((v.into_any(), p.into_any()))
}

/// Finite-horizon safety (`target=None`) or reach-avoid value iteration.
///
/// Returns `(values, policy)`: float64 `(horizon + 1, n_states)` (with `keep_all=False`
/// only step 0, `(1, n_states)`) and the smallest of uint8/uint16/uint32 that holds every
/// input index, `(horizon, n_states)`.
#[pyfunction]
#[pyo3(signature = (n_states, row_groups, indptr, indices, data, n_internal, safe, target, horizon, layout="auto", keep_all=true))]
#[allow(clippy::too_many_arguments)]
fn value_iteration<'py>(
    py: Python<'py>,
    n_states: usize,
    row_groups: PyReadonlyArray1<'py, i64>,
    indptr: PyReadonlyArray1<'py, i64>,
    indices: PyReadonlyArray1<'py, u32>,
    data: PyReadonlyArray1<'py, f64>,
    n_internal: usize,
    safe: PyReadonlyArray1<'py, bool>,
    target: Option<PyReadonlyArray1<'py, bool>>,
    horizon: usize,
    layout: &str,
    keep_all: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let layout = match layout {
        "auto" => vi::Layout::Auto,
        "plain" => vi::Layout::Plain,
        "runs" => vi::Layout::Runs,
        "offsets" => vi::Layout::Offsets,
        "pipelined" => vi::Layout::Pipelined,
        "stencils" => vi::Layout::Stencils,
        "stencils_pipelined" => vi::Layout::StencilsPipelined,
        _ => {
            return Err(to_pyerr(
                py,
                CoreError::invalid(
                    "layout",
                    format!(
                        "{layout:?} is not one of auto, plain, runs, offsets, pipelined, \
                         stencils, stencils_pipelined"
                    ),
                ),
            ))
        }
    };
    let m = mdp_ref(n_states, &row_groups, &indptr, &indices, &data, n_internal)?;
    let safe = slice(&safe, "safe")?;
    let target = opt_slice(&target, "target")?;
    let pb = Problem {
        safe,
        target,
        horizon,
    };
    // Only sizes the policy type; the structure is validated inside the value iteration.
    let k = vi::max_inputs(&m);
    if k <= 1 << 8 {
        run_vi::<u8>(py, &m, &pb, layout, keep_all)
    } else if k <= 1 << 16 {
        run_vi::<u16>(py, &m, &pb, layout, keep_all)
    } else {
        run_vi::<u32>(py, &m, &pb, layout, keep_all)
    }
}

/// `(lower, upper, policy, info)` of `interval_iteration`.
type Bracket<'py> = (
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyDict>,
);

fn run_interval<'py, P: PolicyInt + numpy::Element>(
    py: Python<'py>,
    m: &MdpRef<'_>,
    pb: &crate::interval::Unbounded<'_>,
) -> PyResult<Bracket<'py>> {
    let n = m.n_states;
    let what = "the unbounded solver's outputs";
    let mut lower = try_zeroed(n, what).map_err(|e| to_pyerr(py, e))?;
    let mut upper = try_zeroed(n, what).map_err(|e| to_pyerr(py, e))?;
    let mut policy: Vec<P> = try_zeroed(n, what).map_err(|e| to_pyerr(py, e))?;
    let mut outcome = None;
    detach_cancellable(py, |cancel| {
        outcome = Some(crate::interval::solve(
            m,
            pb,
            &mut lower,
            &mut upper,
            &mut policy,
            cancel,
        )?);
        Ok(())
    })?;
    let d = PyDict::new(py);
    if let Some(o) = outcome {
        d.set_item("iterations", o.iterations)?;
        d.set_item("gap", o.gap)?;
        d.set_item("converged", o.converged)?;
        d.set_item("stalled", o.stalled)?;
        d.set_item("n_undecided", o.n_undecided)?;
        d.set_item("n_mecs", o.n_mecs)?;
        d.set_item("n_mec_states", o.n_mec_states)?;
    }
    let l = PyArray1::from_vec(py, lower).reshape([1, n])?;
    let u = PyArray1::from_vec(py, upper).reshape([1, n])?;
    let p = PyArray1::from_vec(py, policy).reshape([1, n])?;
    Ok((l.into_any(), u.into_any(), p.into_any(), d))
}

/// Unbounded-horizon safety (`target=None`) or reach-avoid by interval iteration.
///
/// Returns `(lower, upper, policy, info)`: float64 `(1, n_states)` bounds, a stationary
/// policy `(1, n_states)` in the smallest of uint8/uint16/uint32 that holds every input
/// index, and a dict `iterations, gap, converged, stalled, n_undecided, n_mecs,
/// n_mec_states`.
#[pyfunction]
#[pyo3(signature = (n_states, row_groups, indptr, indices, data, n_internal, safe, target, precision, max_iterations))]
#[allow(clippy::too_many_arguments)]
fn interval_iteration<'py>(
    py: Python<'py>,
    n_states: usize,
    row_groups: PyReadonlyArray1<'py, i64>,
    indptr: PyReadonlyArray1<'py, i64>,
    indices: PyReadonlyArray1<'py, u32>,
    data: PyReadonlyArray1<'py, f64>,
    n_internal: usize,
    safe: PyReadonlyArray1<'py, bool>,
    target: Option<PyReadonlyArray1<'py, bool>>,
    precision: f64,
    max_iterations: u64,
) -> PyResult<Bracket<'py>> {
    let m = mdp_ref(n_states, &row_groups, &indptr, &indices, &data, n_internal)?;
    let pb = crate::interval::Unbounded {
        safe: slice(&safe, "safe")?,
        target: opt_slice(&target, "target")?,
        precision,
        max_iterations,
    };
    // Only sizes the policy type; the structure is validated inside the solver.
    let k = vi::max_inputs(&m);
    if k <= 1 << 8 {
        run_interval::<u8>(py, &m, &pb)
    } else if k <= 1 << 16 {
        run_interval::<u16>(py, &m, &pb)
    } else {
        run_interval::<u32>(py, &m, &pb)
    }
}

/// Writes Storm's DRN (`fmt="drn"`) or PRISM's `.tra` (`fmt="tra"`); `labels` maps label
/// names to boolean masks (DRN only).
#[pyfunction]
#[pyo3(signature = (path, fmt, n_states, row_groups, indptr, indices, data, labels))]
#[allow(clippy::too_many_arguments)]
fn write_model(
    py: Python<'_>,
    path: &str,
    fmt: &str,
    n_states: usize,
    row_groups: PyReadonlyArray1<'_, i64>,
    indptr: PyReadonlyArray1<'_, i64>,
    indices: PyReadonlyArray1<'_, u32>,
    data: PyReadonlyArray1<'_, f64>,
    labels: Vec<(String, PyReadonlyArray1<'_, bool>)>,
) -> PyResult<()> {
    let m = mdp_ref(n_states, &row_groups, &indptr, &indices, &data, 1)?;
    let mut lab: Vec<(String, &[bool])> = Vec::with_capacity(labels.len());
    for (name, mask) in &labels {
        lab.push((name.clone(), slice(mask, name)?));
    }
    let res = match fmt {
        "drn" => py.detach(|| crate::export::write_drn(path, &m, &lab)),
        "tra" => {
            py.detach(|| crate::export::write_tra(path, &m, crate::export::TraHeader::PrismCounts))
        }
        "tra_storm" => py.detach(|| {
            crate::export::write_tra(path, &m, crate::export::TraHeader::StormModelType)
        }),
        _ => Err(CoreError::invalid("fmt", format!("unknown format {fmt:?}"))),
    };
    res.map_err(|e| to_pyerr(py, e))
}

#[pymodule]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(sparse_llt_check, m)?)?;
    m.add_function(wrap_pyfunction!(build_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(validate_csr, m)?)?;
    m.add_function(wrap_pyfunction!(value_iteration, m)?)?;
    m.add_function(wrap_pyfunction!(interval_iteration, m)?)?;
    m.add_function(wrap_pyfunction!(write_model, m)?)?;
    m.add_class::<PyGrid>()?;
    m.add_class::<PyStructuredPlan>()?;
    m.add_function(wrap_pyfunction!(check_structured_outputs, m)?)?;
    m.add_function(wrap_pyfunction!(build_affine_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(build_correlated_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(build_affine_correlated_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(_triad, m)?)?;
    m.add_function(wrap_pyfunction!(_read_stream, m)?)?;
    m.add_function(wrap_pyfunction!(_sparse_simd, m)?)?;
    m.add_function(wrap_pyfunction!(_set_interrupted, m)?)?;
    Ok(())
}

/// Lets the sparse engine use its SIMD row kernel (`True`, the default) or the scalar one;
/// returns the previous setting. Same bits either way (benches/bench_roofline.py; not part
/// of the API).
#[doc(hidden)]
#[pyfunction]
fn _sparse_simd(on: bool) -> bool {
    vi::set_simd(on)
}

/// Seconds of each repetition of a STREAM triad on three float64 arrays of `n` entries
/// with `threads` threads (benches/bench_roofline.py; not part of the API).
#[doc(hidden)]
#[pyfunction]
fn _triad(py: Python<'_>, n: usize, threads: usize, reps: usize) -> PyResult<Vec<f64>> {
    py.detach(|| crate::roofline::triad(n, threads, reps))
        .map_err(pyo3::exceptions::PyRuntimeError::new_err)
}

/// Seconds of each repetition of a read-only sum over `n` float64 with `threads` threads
/// (benches/bench_roofline.py; not part of the API).
#[doc(hidden)]
#[pyfunction]
fn _read_stream(py: Python<'_>, n: usize, threads: usize, reps: usize) -> PyResult<Vec<f64>> {
    py.detach(|| crate::roofline::read(n, threads, reps))
        .map_err(pyo3::exceptions::PyRuntimeError::new_err)
}

// ==== the structured engines (structured.rs, stencil.rs) ====

/// The plan of one structured engine: separable (diagonal noise) or correlated.
enum PlanKind {
    Separable(crate::structured::Plan),
    Correlated(crate::stencil::CorrPlan),
}

/// The structured engine's plan of one shift-form MDP: its operators or stencils and
/// their sharing, built once and reused by every value iteration on that MDP. It depends
/// on the grid, the total shifts, the noise (`sigma`, or the covariance `cov` when
/// correlated), the cutoff and `n_internal` only; nothing a value iteration passes
/// changes it.
#[pyclass(name = "StructuredPlan", module = "ctabs._core", frozen)]
struct PyStructuredPlan {
    plan: PlanKind,
    n_inputs: usize,
}

impl PyStructuredPlan {
    fn n_cells(&self) -> usize {
        match &self.plan {
            PlanKind::Separable(p) => p.n_cells(),
            PlanKind::Correlated(p) => p.n_cells,
        }
    }

    fn working_bytes(&self) -> u64 {
        match &self.plan {
            PlanKind::Separable(p) => p.working_bytes(),
            PlanKind::Correlated(p) => p.working_bytes(),
        }
    }
}

#[pymethods]
impl PyStructuredPlan {
    /// `shifts`: (n_inputs * n_internal, dim) total shifts ν̂ + D̃ŵ, u-major. Give exactly
    /// one of `sigma` (per-axis standard deviations) and `cov` (`R̃R̃ᵀ`, dim × dim);
    /// `memory_limit` bounds the correlated stencils.
    #[new]
    #[pyo3(signature = (grid, shifts, cutoff, n_internal, sigma=None, cov=None, memory_limit=u64::MAX))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        grid: PyRef<'_, PyGrid>,
        shifts: PyReadonlyArray2<'_, f64>,
        cutoff: f64,
        n_internal: usize,
        sigma: Option<PyReadonlyArray1<'_, f64>>,
        cov: Option<PyReadonlyArray2<'_, f64>>,
        memory_limit: u64,
    ) -> PyResult<Self> {
        let grid = &grid.grid;
        let d = grid.dim();
        let n_ch = shifts.shape()[0];
        let plan = match (sigma, cov) {
            (Some(sigma), None) => {
                check_shift_dim(py, &shifts, d)?;
                if n_internal == 0 || n_ch % n_internal != 0 {
                    return Err(to_pyerr(
                        py,
                        CoreError::invalid(
                            "inputs",
                            format!(
                                "{n_ch} choices are not a multiple of n_internal = {n_internal}"
                            ),
                        ),
                    ));
                }
                let sigma = slice(&sigma, "noise_std")?;
                if sigma.len() != d {
                    return Err(to_pyerr(
                        py,
                        CoreError::invalid(
                            "noise_std",
                            format!("need {d} values, got {}", sigma.len()),
                        ),
                    ));
                }
                let sh = slice(&shifts, "shifts")?;
                let axes = crate::truncation::Axis1d::from_grid(grid, sigma);
                PlanKind::Separable(
                    py.detach(|| {
                        crate::structured::Plan::new(
                            axes,
                            sh,
                            n_ch / n_internal,
                            n_internal,
                            cutoff,
                        )
                    })
                    .map_err(|e| to_pyerr(py, e))?,
                )
            }
            (None, Some(cov)) => PlanKind::Correlated(corr_plan_of(
                py,
                grid,
                &shifts,
                &cov,
                cutoff,
                n_internal,
                memory_limit,
            )?),
            _ => {
                return Err(to_pyerr(
                    py,
                    CoreError::invalid("noise_std", "give exactly one of `sigma` and `cov`"),
                ))
            }
        };
        let n_inputs = match &plan {
            PlanKind::Separable(_) => n_ch / n_internal,
            PlanKind::Correlated(p) => p.n_choices / p.n_internal,
        };
        Ok(PyStructuredPlan { plan, n_inputs })
    }

    /// `{n_classes, working_bytes, n_cells}` and, for separable noise, `separable_max`
    /// (1 when the max over inputs runs as a separable filter).
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        match &self.plan {
            PlanKind::Separable(p) => {
                d.set_item("n_classes", p.n_classes())?;
                d.set_item("separable_max", p.separable_max() as usize)?;
            }
            PlanKind::Correlated(p) => d.set_item("n_classes", p.stencils.len())?,
        }
        d.set_item("working_bytes", self.working_bytes())?;
        d.set_item("n_cells", self.n_cells())?;
        Ok(d)
    }

    /// Safety (`target=None`) or reach-avoid value iteration without a stored kernel.
    ///
    /// Returns `(values, policy)` like `value_iteration`; with `keep_all=False` only
    /// step 0 of the values is kept (shape (1, n_states)).
    #[pyo3(signature = (safe, target, horizon, keep_all=true, memory_limit=u64::MAX))]
    fn value_iteration<'py>(
        &self,
        py: Python<'py>,
        safe: PyReadonlyArray1<'py, bool>,
        target: Option<PyReadonlyArray1<'py, bool>>,
        horizon: usize,
        keep_all: bool,
        memory_limit: u64,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let outputs = structured_outputs(
            self.n_cells(),
            self.n_inputs,
            horizon,
            keep_all,
            memory_limit,
        )
        .map_err(|e| to_pyerr(py, e))?;
        let need = self.working_bytes().saturating_add(outputs);
        CoreError::check_limit(need, memory_limit, || match &self.plan {
            PlanKind::Separable(p) => format!(
                "structured value iteration ({} classes, horizon {horizon}, {} values kept)",
                p.n_classes(),
                if keep_all { "all" } else { "step-0" }
            ),
            PlanKind::Correlated(p) => format!(
                "structured value iteration with correlated noise ({} stencils, horizon \
                 {horizon})",
                p.stencils.len()
            ),
        })
        .map_err(|e| to_pyerr(py, e))?;
        let safe = slice(&safe, "safe")?;
        let target = opt_slice(&target, "target")?;
        let k = self.n_inputs;
        if k <= 1 << 8 {
            self.run::<u8>(py, safe, target, horizon, keep_all)
        } else if k <= 1 << 16 {
            self.run::<u16>(py, safe, target, horizon, keep_all)
        } else {
            self.run::<u32>(py, safe, target, horizon, keep_all)
        }
    }
}

impl PyStructuredPlan {
    fn run<'py, P: PolicyInt + numpy::Element>(
        &self,
        py: Python<'py>,
        safe: &[bool],
        target: Option<&[bool]>,
        horizon: usize,
        keep_all: bool,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let n = self.n_cells() + 1;
        let rows = if keep_all { horizon + 1 } else { 1 };
        let what = "the structured value iteration's outputs";
        let err = |e| to_pyerr(py, e);
        let too_big = || {
            err(CoreError::AllocationFailed {
                bytes: u64::MAX,
                what: what.into(),
            })
        };
        let mut values = try_zeroed(rows.checked_mul(n).ok_or_else(too_big)?, what).map_err(err)?;
        let mut policy: Vec<P> =
            try_zeroed(horizon.checked_mul(n).ok_or_else(too_big)?, what).map_err(err)?;
        let plan = &self.plan;
        detach_cancellable(py, |cancel| match plan {
            PlanKind::Separable(p) => p.run(
                safe,
                target,
                horizon,
                &mut values,
                keep_all,
                &mut policy,
                cancel,
            ),
            PlanKind::Correlated(p) => p.run(
                safe,
                target,
                horizon,
                &mut values,
                keep_all,
                &mut policy,
                cancel,
            ),
        })?;
        let v = PyArray1::from_vec(py, values).reshape([rows, n])?;
        let p = PyArray1::from_vec(py, policy).reshape([horizon, n])?;
        Ok((v.into_any(), p.into_any()))
    }
}

/// Bytes of a structured value iteration's outputs (the values kept and the policy),
/// refused when they and one class array of the grid's size exceed `memory_limit`.
fn structured_outputs(
    n_cells: usize,
    n_inputs: usize,
    horizon: usize,
    keep_all: bool,
    memory_limit: u64,
) -> Result<u64, CoreError> {
    let n = (n_cells as u64).saturating_add(1);
    let pol_bytes: u64 = if n_inputs <= 1 << 8 {
        1
    } else if n_inputs <= 1 << 16 {
        2
    } else {
        4
    };
    let rows = if keep_all {
        (horizon as u64).saturating_add(1)
    } else {
        1
    };
    let outputs = rows
        .saturating_mul(n)
        .saturating_mul(8)
        .saturating_add((horizon as u64).saturating_mul(n).saturating_mul(pol_bytes));
    CoreError::check_limit(
        outputs.saturating_add(n.saturating_mul(8)),
        memory_limit,
        || format!("structured value iteration (horizon {horizon}, {n} states)"),
    )?;
    Ok(outputs)
}

/// Refuses a structured value iteration whose outputs alone exceed `memory_limit`, before
/// its plan (whose operators are about an axis times the stencil each) is built.
#[pyfunction]
fn check_structured_outputs(
    py: Python<'_>,
    grid: PyRef<'_, PyGrid>,
    n_inputs: usize,
    horizon: usize,
    keep_all: bool,
    memory_limit: u64,
) -> PyResult<()> {
    structured_outputs(grid.grid.n_cells, n_inputs, horizon, keep_all, memory_limit)
        .map(|_| ())
        .map_err(|e| to_pyerr(py, e))
}

// ==== the affine kernels (affine.rs) ====

/// The checked arguments of the affine kernels; `sigma` is empty for correlated noise.
#[allow(clippy::too_many_arguments)]
fn affine_spec<'a>(
    py: Python<'_>,
    grid: &'a Grid,
    a_tilde: &'a PyReadonlyArray2<'_, f64>,
    b_tilde: &'a PyReadonlyArray2<'_, f64>,
    inputs: &'a PyReadonlyArray2<'_, f64>,
    c: &'a PyReadonlyArray1<'_, f64>,
    sigma: &'a [f64],
    cutoff: f64,
) -> PyResult<crate::affine::AffineSpec<'a>> {
    let m = b_tilde.shape()[1];
    if inputs.shape()[1] != m {
        return Err(to_pyerr(
            py,
            CoreError::invalid(
                "inputs",
                format!("inputs have {} columns, B_tilde has {m}", inputs.shape()[1]),
            ),
        ));
    }
    Ok(crate::affine::AffineSpec {
        grid,
        a: slice(a_tilde, "A_tilde")?,
        b: slice(b_tilde, "B_tilde")?,
        inputs: slice(inputs, "inputs")?,
        m,
        c: slice(c, "c")?,
        sigma,
        cutoff,
    })
}

/// Builds the kernel of `x' = Ã x + B̃ u + c + R̃ς` (diagonal noise, per-axis σ) on the
/// grid. Returns a dict like `build_kernel` (with the CSR arrays).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_affine_kernel<'py>(
    py: Python<'py>,
    grid: PyRef<'py, PyGrid>,
    a_tilde: PyReadonlyArray2<'py, f64>,
    b_tilde: PyReadonlyArray2<'py, f64>,
    inputs: PyReadonlyArray2<'py, f64>,
    c: PyReadonlyArray1<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    memory_limit: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let sigma = slice(&sigma, "noise_std")?;
    let spec = affine_spec(
        py, &grid.grid, &a_tilde, &b_tilde, &inputs, &c, sigma, cutoff,
    )?;
    let (mdp, st) = py
        .detach(|| crate::affine::build(&spec, memory_limit))
        .map_err(|e| to_pyerr(py, e))?;
    kernel_dict(py, &st, Some(mdp))
}

/// Builds the kernel of `x' = Ã x + B̃ u + c + R̃ς` with a correlated covariance `cov`
/// (`R̃R̃ᵀ`, dim × dim): one stencil per row. Returns a dict like `build_kernel`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_affine_correlated_kernel<'py>(
    py: Python<'py>,
    grid: PyRef<'py, PyGrid>,
    a_tilde: PyReadonlyArray2<'py, f64>,
    b_tilde: PyReadonlyArray2<'py, f64>,
    inputs: PyReadonlyArray2<'py, f64>,
    c: PyReadonlyArray1<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    memory_limit: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let spec = affine_spec(py, &grid.grid, &a_tilde, &b_tilde, &inputs, &c, &[], cutoff)?;
    let cov = slice(&cov, "R_tilde")?;
    let (mdp, st) = py
        .detach(|| crate::stencil::build_affine(&spec, cov, memory_limit))
        .map_err(|e| to_pyerr(py, e))?;
    kernel_dict(py, &st, Some(mdp))
}

// ==== correlated noise (stencil.rs) ====

fn corr_plan_of(
    py: Python<'_>,
    grid: &Grid,
    shifts: &PyReadonlyArray2<'_, f64>,
    cov: &PyReadonlyArray2<'_, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
) -> PyResult<crate::stencil::CorrPlan> {
    let d = grid.dim();
    check_shift_dim(py, shifts, d)?;
    if cov.shape() != [d, d] {
        return Err(to_pyerr(
            py,
            CoreError::invalid("R_tilde", format!("need a {d} x {d} covariance")),
        ));
    }
    let spec = crate::stencil::CorrSpec {
        grid,
        shifts: slice(shifts, "shifts")?,
        cov: slice(cov, "R_tilde")?,
        cutoff,
        n_internal,
    };
    py.detach(|| crate::stencil::CorrPlan::new(&spec, memory_limit))
        .map_err(|e| to_pyerr(py, e))
}

/// Builds (or, with `materialize=False`, only plans) the correlated-noise kernel; `cov`
/// is `R̃R̃ᵀ` (dim × dim). Returns a dict like `build_kernel`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_correlated_kernel<'py>(
    py: Python<'py>,
    grid: PyRef<'py, PyGrid>,
    shifts: PyReadonlyArray2<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
    materialize: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let plan = corr_plan_of(
        py,
        &grid.grid,
        &shifts,
        &cov,
        cutoff,
        n_internal,
        memory_limit,
    )?;
    if materialize {
        let m = py
            .detach(|| plan.materialize(memory_limit))
            .map_err(|e| to_pyerr(py, e))?;
        return kernel_dict(py, &plan.stats, Some(m));
    }
    // the engine's plan is what was just built: handed over so that it is not built again
    let d = kernel_dict(py, &plan.stats, None)?;
    let n_inputs = plan.n_choices / plan.n_internal;
    let held = PyStructuredPlan {
        plan: PlanKind::Correlated(plan),
        n_inputs,
    };
    d.set_item("plan", Py::new(py, held)?)?;
    Ok(d)
}
