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

use crate::error::{try_filled, try_with_capacity, CoreError};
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

fn grid_of(
    py: Python<'_>,
    lower: &PyReadonlyArray1<'_, f64>,
    upper: &PyReadonlyArray1<'_, f64>,
    counts: &PyReadonlyArray1<'_, u64>,
) -> PyResult<Grid> {
    let counts: Vec<usize> = slice(counts, "counts")?
        .iter()
        .map(|&c| c as usize)
        .collect();
    Grid::new(slice(lower, "lower")?, slice(upper, "upper")?, &counts).map_err(|e| to_pyerr(py, e))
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

/// Runs `f` with the GIL released, handing it a cancel callback that re-attaches to check
/// for Ctrl-C; a pending Python signal error wins over the core result.
fn detach_cancellable<F>(py: Python<'_>, f: F) -> PyResult<()>
where
    F: Send + FnOnce(&mut dyn FnMut() -> bool) -> Result<(), CoreError>,
{
    let mut pending: Option<PyErr> = None;
    let res = py.detach(|| {
        let mut cancel = || {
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
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
    materialize: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let grid = grid_of(py, &lower, &upper, &counts)?;
    if shifts.shape()[1] != grid.dim() {
        return Err(to_pyerr(
            py,
            CoreError::invalid(
                "inputs",
                format!(
                    "shifts have {} coordinates, the grid {}",
                    shifts.shape()[1],
                    grid.dim()
                ),
            ),
        ));
    }
    let shifts = slice(&shifts, "shifts")?;
    let sigma = slice(&sigma, "sigma")?;
    let spec = KernelSpec {
        grid: &grid,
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
    let mut values: Vec<f64> = Vec::new();
    values.try_reserve_exact(nv).map_err(|_| too_big("value"))?;
    values.resize(nv, 0.0);
    let mut policy: Vec<P> = Vec::new();
    let np_ = h.checked_mul(n).ok_or_else(|| too_big("policy"))?;
    policy
        .try_reserve_exact(np_)
        .map_err(|_| too_big("policy"))?;
    policy.resize(np_, P::default());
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
                    format!("{layout:?} is not auto, plain, runs or offsets"),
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
    let mut lower = try_filled(n, 0.0f64, what).map_err(|e| to_pyerr(py, e))?;
    let mut upper = try_filled(n, 0.0f64, what).map_err(|e| to_pyerr(py, e))?;
    let mut policy = try_filled(n, P::default(), what).map_err(|e| to_pyerr(py, e))?;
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
    m.add_function(wrap_pyfunction!(structured_plan, m)?)?;
    m.add_function(wrap_pyfunction!(structured_value_iteration, m)?)?;
    m.add_function(wrap_pyfunction!(build_affine_kernel, m)?)?;
    add_correlated(m)?;
    m.add_function(wrap_pyfunction!(_triad, m)?)?;
    m.add_function(wrap_pyfunction!(_read_stream, m)?)?;
    Ok(())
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

// ==== bindings of the structured engine and the affine kernels ====

#[allow(clippy::too_many_arguments)]
fn structured_plan_of(
    py: Python<'_>,
    lower: &PyReadonlyArray1<'_, f64>,
    upper: &PyReadonlyArray1<'_, f64>,
    counts: &PyReadonlyArray1<'_, u64>,
    shifts: &PyReadonlyArray2<'_, f64>,
    sigma: &PyReadonlyArray1<'_, f64>,
    cutoff: f64,
    n_internal: usize,
) -> PyResult<crate::structured::Plan> {
    let grid = grid_of(py, lower, upper, counts)?;
    let d = grid.dim();
    let bad = |msg: String| to_pyerr(py, CoreError::invalid("inputs", msg));
    if shifts.shape()[1] != d {
        return Err(bad(format!(
            "shifts have {} coordinates, the grid {d}",
            shifts.shape()[1]
        )));
    }
    let n_ch = shifts.shape()[0];
    if n_internal == 0 || n_ch % n_internal != 0 {
        return Err(bad(format!(
            "{n_ch} choices are not a multiple of n_internal = {n_internal}"
        )));
    }
    let sigma = slice(sigma, "noise_std")?;
    if sigma.len() != d {
        return Err(to_pyerr(
            py,
            CoreError::invalid("noise_std", format!("need {d} values, got {}", sigma.len())),
        ));
    }
    let sh = slice(shifts, "shifts")?;
    let axes = crate::structured::Axis1d::from_grid(&grid, sigma);
    py.detach(|| crate::structured::Plan::new(axes, sh, n_ch / n_internal, n_internal, cutoff))
        .map_err(|e| to_pyerr(py, e))
}

/// Plans the structured engine: `{n_classes, working_bytes, n_cells, separable_max}`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn structured_plan<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    n_internal: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let plan = structured_plan_of(
        py, &lower, &upper, &counts, &shifts, &sigma, cutoff, n_internal,
    )?;
    let d = PyDict::new(py);
    d.set_item("n_classes", plan.n_classes())?;
    d.set_item("working_bytes", plan.working_bytes())?;
    d.set_item("n_cells", plan.n_cells())?;
    d.set_item("separable_max", plan.separable_max() as usize)?;
    Ok(d)
}

fn run_structured<'py, P: PolicyInt + numpy::Element>(
    py: Python<'py>,
    plan: &crate::structured::Plan,
    safe: &[bool],
    target: Option<&[bool]>,
    horizon: usize,
    keep_all: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let n = plan.n_cells() + 1;
    let rows = if keep_all { horizon + 1 } else { 1 };
    let what = "the structured value iteration's outputs";
    let err = |e| to_pyerr(py, e);
    let too_big = || {
        err(CoreError::AllocationFailed {
            bytes: u64::MAX,
            what: what.into(),
        })
    };
    let mut values =
        try_filled(rows.checked_mul(n).ok_or_else(too_big)?, 0.0f64, what).map_err(err)?;
    let mut policy = try_filled(
        horizon.checked_mul(n).ok_or_else(too_big)?,
        P::default(),
        what,
    )
    .map_err(err)?;
    detach_cancellable(py, |cancel| {
        plan.run(
            safe,
            target,
            horizon,
            &mut values,
            keep_all,
            &mut policy,
            cancel,
        )
    })?;
    let v = PyArray1::from_vec(py, values).reshape([rows, n])?;
    let p = PyArray1::from_vec(py, policy).reshape([horizon, n])?;
    Ok((v.into_any(), p.into_any()))
}

/// Structured (shift-invariant, no stored kernel) safety / reach-avoid value iteration.
///
/// `shifts`: (n_inputs * n_internal, dim) total shifts ν̂ + D̃ŵ, u-major. Returns
/// `(values, policy)` like `value_iteration`; with `keep_all=False` only step 0 of the
/// values is kept (shape (1, n_states)).
#[pyfunction]
#[pyo3(signature = (lower, upper, counts, shifts, sigma, cutoff, n_internal, safe, target, horizon, keep_all=true, memory_limit=u64::MAX))]
#[allow(clippy::too_many_arguments)]
fn structured_value_iteration<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    safe: PyReadonlyArray1<'py, bool>,
    target: Option<PyReadonlyArray1<'py, bool>>,
    horizon: usize,
    keep_all: bool,
    memory_limit: u64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    // The outputs' size is known from the arguments: refuse before the plan allocates its
    // operators (each about the size of an axis times the stencil).
    let n = counts
        .as_slice()
        .map(|c| c.iter().fold(1u64, |a, &k| a.saturating_mul(k)))
        .unwrap_or(0)
        .saturating_add(1);
    let n_u = shifts.shape()[0] / n_internal.max(1);
    let pol_bytes: u64 = if n_u <= 1 << 8 {
        1
    } else if n_u <= 1 << 16 {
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
    // One class array of the grid's size at least.
    let lower_bound = outputs.saturating_add(n.saturating_mul(8));
    CoreError::check_limit(lower_bound, memory_limit, || {
        format!("structured value iteration (horizon {horizon}, {n} states)")
    })
    .map_err(|e| to_pyerr(py, e))?;
    let plan = structured_plan_of(
        py, &lower, &upper, &counts, &shifts, &sigma, cutoff, n_internal,
    )?;
    let safe = slice(&safe, "safe")?;
    let target = opt_slice(&target, "target")?;
    let need = plan.working_bytes().saturating_add(outputs);
    if need > memory_limit {
        return Err(to_pyerr(
            py,
            CoreError::MemoryLimit {
                estimate_bytes: need,
                limit_bytes: memory_limit,
                what: format!(
                    "structured value iteration ({} classes, horizon {horizon}, {} values kept)",
                    plan.n_classes(),
                    if keep_all { "all" } else { "step-0" }
                ),
            },
        ));
    }
    if n_u <= 1 << 8 {
        run_structured::<u8>(py, &plan, safe, target, horizon, keep_all)
    } else if n_u <= 1 << 16 {
        run_structured::<u16>(py, &plan, safe, target, horizon, keep_all)
    } else {
        run_structured::<u32>(py, &plan, safe, target, horizon, keep_all)
    }
}

/// Builds the kernel of `x' = Ã x + B̃ u + c + R̃ς` (diagonal noise, per-axis σ) on the
/// grid. Returns a dict like `build_kernel` (with the CSR arrays).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_affine_kernel<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    a_tilde: PyReadonlyArray2<'py, f64>,
    b_tilde: PyReadonlyArray2<'py, f64>,
    inputs: PyReadonlyArray2<'py, f64>,
    c: PyReadonlyArray1<'py, f64>,
    sigma: PyReadonlyArray1<'py, f64>,
    cutoff: f64,
    memory_limit: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let grid = grid_of(py, &lower, &upper, &counts)?;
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
    let spec = crate::affine::AffineSpec {
        grid: &grid,
        a: slice(&a_tilde, "A_tilde")?,
        b: slice(&b_tilde, "B_tilde")?,
        inputs: slice(&inputs, "inputs")?,
        m,
        c: slice(&c, "c")?,
        sigma: slice(&sigma, "noise_std")?,
        cutoff,
    };
    let (mdp, st) = py
        .detach(|| crate::affine::build(&spec, memory_limit))
        .map_err(|e| to_pyerr(py, e))?;
    kernel_dict(py, &st, Some(mdp))
}

// ==== correlated noise (stencil.rs) ====

#[allow(clippy::too_many_arguments)]
fn corr_plan_of(
    py: Python<'_>,
    lower: &PyReadonlyArray1<'_, f64>,
    upper: &PyReadonlyArray1<'_, f64>,
    counts: &PyReadonlyArray1<'_, u64>,
    shifts: &PyReadonlyArray2<'_, f64>,
    cov: &PyReadonlyArray2<'_, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
) -> PyResult<crate::stencil::CorrPlan> {
    let grid = grid_of(py, lower, upper, counts)?;
    let d = grid.dim();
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
    if cov.shape() != [d, d] {
        return Err(to_pyerr(
            py,
            CoreError::invalid("R_tilde", format!("need a {d} x {d} covariance")),
        ));
    }
    let spec = crate::stencil::CorrSpec {
        grid: &grid,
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
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    memory_limit: u64,
    materialize: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let plan = corr_plan_of(
        py,
        &lower,
        &upper,
        &counts,
        &shifts,
        &cov,
        cutoff,
        n_internal,
        memory_limit,
    )?;
    let m = if materialize {
        Some(
            py.detach(|| plan.materialize(memory_limit))
                .map_err(|e| to_pyerr(py, e))?,
        )
    } else {
        None
    };
    kernel_dict(py, &plan.stats, m)
}

/// Plans the correlated structured engine: `{n_classes, working_bytes, n_cells}`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn correlated_structured_plan<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    n_internal: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let plan = corr_plan_of(
        py,
        &lower,
        &upper,
        &counts,
        &shifts,
        &cov,
        cutoff,
        n_internal,
        u64::MAX,
    )?;
    let d = PyDict::new(py);
    d.set_item("n_classes", plan.stencils.len())?;
    d.set_item("working_bytes", plan.working_bytes())?;
    d.set_item("n_cells", plan.n_cells)?;
    Ok(d)
}

fn run_correlated<'py, P: PolicyInt + numpy::Element>(
    py: Python<'py>,
    plan: &crate::stencil::CorrPlan,
    safe: &[bool],
    target: Option<&[bool]>,
    horizon: usize,
    keep_all: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let n = plan.n_cells + 1;
    let rows = if keep_all { horizon + 1 } else { 1 };
    let what = "the structured value iteration's outputs";
    let err = |e| to_pyerr(py, e);
    let too_big = || {
        err(CoreError::AllocationFailed {
            bytes: u64::MAX,
            what: what.into(),
        })
    };
    let mut values =
        try_filled(rows.checked_mul(n).ok_or_else(too_big)?, 0.0f64, what).map_err(err)?;
    let mut policy = try_filled(
        horizon.checked_mul(n).ok_or_else(too_big)?,
        P::default(),
        what,
    )
    .map_err(err)?;
    detach_cancellable(py, |cancel| {
        plan.run(
            safe,
            target,
            horizon,
            &mut values,
            keep_all,
            &mut policy,
            cancel,
        )
    })?;
    let v = PyArray1::from_vec(py, values).reshape([rows, n])?;
    let p = PyArray1::from_vec(py, policy).reshape([horizon, n])?;
    Ok((v.into_any(), p.into_any()))
}

/// Structured value iteration with correlated noise (dense non-separable stencils, no
/// stored kernel). Arguments and results as `structured_value_iteration`, with `cov`
/// (`R̃R̃ᵀ`, dim × dim) in place of `sigma`.
#[pyfunction]
#[pyo3(signature = (lower, upper, counts, shifts, cov, cutoff, n_internal, safe, target, horizon, keep_all=true, memory_limit=u64::MAX))]
#[allow(clippy::too_many_arguments)]
fn correlated_value_iteration<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    shifts: PyReadonlyArray2<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    n_internal: usize,
    safe: PyReadonlyArray1<'py, bool>,
    target: Option<PyReadonlyArray1<'py, bool>>,
    horizon: usize,
    keep_all: bool,
    memory_limit: u64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let plan = corr_plan_of(
        py,
        &lower,
        &upper,
        &counts,
        &shifts,
        &cov,
        cutoff,
        n_internal,
        memory_limit,
    )?;
    let n = plan.n_cells as u64 + 1;
    let n_u = plan.n_choices / plan.n_internal;
    let pol_bytes: u64 = if n_u <= 1 << 8 {
        1
    } else if n_u <= 1 << 16 {
        2
    } else {
        4
    };
    let rows = if keep_all {
        (horizon as u64).saturating_add(1)
    } else {
        1
    };
    let need = rows
        .saturating_mul(n)
        .saturating_mul(8)
        .saturating_add((horizon as u64).saturating_mul(n).saturating_mul(pol_bytes))
        .saturating_add(plan.working_bytes());
    CoreError::check_limit(need, memory_limit, || {
        format!(
            "structured value iteration with correlated noise ({} stencils, horizon {horizon})",
            plan.stencils.len()
        )
    })
    .map_err(|e| to_pyerr(py, e))?;
    let safe = slice(&safe, "safe")?;
    let target = opt_slice(&target, "target")?;
    if n_u <= 1 << 8 {
        run_correlated::<u8>(py, &plan, safe, target, horizon, keep_all)
    } else if n_u <= 1 << 16 {
        run_correlated::<u16>(py, &plan, safe, target, horizon, keep_all)
    } else {
        run_correlated::<u32>(py, &plan, safe, target, horizon, keep_all)
    }
}

fn add_correlated(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(build_correlated_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(correlated_structured_plan, m)?)?;
    m.add_function(wrap_pyfunction!(correlated_value_iteration, m)?)?;
    m.add_function(wrap_pyfunction!(build_affine_correlated_kernel, m)?)?;
    Ok(())
}

/// Builds the kernel of `x' = Ã x + B̃ u + c + R̃ς` with a correlated covariance `cov`
/// (`R̃R̃ᵀ`, dim × dim): one stencil per row. Returns a dict like `build_kernel`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn build_affine_correlated_kernel<'py>(
    py: Python<'py>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    counts: PyReadonlyArray1<'py, u64>,
    a_tilde: PyReadonlyArray2<'py, f64>,
    b_tilde: PyReadonlyArray2<'py, f64>,
    inputs: PyReadonlyArray2<'py, f64>,
    c: PyReadonlyArray1<'py, f64>,
    cov: PyReadonlyArray2<'py, f64>,
    cutoff: f64,
    memory_limit: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let grid = grid_of(py, &lower, &upper, &counts)?;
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
    let spec = crate::affine::AffineSpec {
        grid: &grid,
        a: slice(&a_tilde, "A_tilde")?,
        b: slice(&b_tilde, "B_tilde")?,
        inputs: slice(&inputs, "inputs")?,
        m,
        c: slice(&c, "c")?,
        sigma: &[],
        cutoff,
    };
    let cov = slice(&cov, "R_tilde")?;
    let (mdp, st) = py
        .detach(|| crate::stencil::build_affine(&spec, cov, memory_limit))
        .map_err(|e| to_pyerr(py, e))?;
    kernel_dict(py, &st, Some(mdp))
}
