"""Private compiled core of ctabs (Rust, pyo3). Use the public API in ``ctabs``."""

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "__version__",
    "build_kernel",
    "sparse_llt_check",
    "validate_csr",
    "value_iteration",
    "interval_iteration",
    "write_model",
    "build_affine_kernel",
    "structured_plan",
    "structured_value_iteration",
    "build_correlated_kernel",
    "correlated_structured_plan",
    "correlated_value_iteration",
    "build_affine_correlated_kernel",
    "_triad",
    "_read_stream",
]
__version__: str

def sparse_llt_check(
    n: int,
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float64],
) -> bool: ...
def build_kernel(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    sigma: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
    memory_limit: int,
    materialize: bool,
) -> dict[str, Any]: ...
def validate_csr(
    n_states: int,
    row_groups: NDArray[np.int64],
    indptr: NDArray[np.int64],
    indices: NDArray[np.uint32],
    data: NDArray[np.float64],
    n_internal: int,
) -> None: ...
def value_iteration(
    n_states: int,
    row_groups: NDArray[np.int64],
    indptr: NDArray[np.int64],
    indices: NDArray[np.uint32],
    data: NDArray[np.float64],
    n_internal: int,
    safe: NDArray[np.bool_],
    target: NDArray[np.bool_] | None,
    horizon: int,
    layout: str = "auto",
    keep_all: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.unsignedinteger]]: ...
def interval_iteration(
    n_states: int,
    row_groups: NDArray[np.int64],
    indptr: NDArray[np.int64],
    indices: NDArray[np.uint32],
    data: NDArray[np.float64],
    n_internal: int,
    safe: NDArray[np.bool_],
    target: NDArray[np.bool_] | None,
    precision: float,
    max_iterations: int,
) -> tuple[
    NDArray[np.float64], NDArray[np.float64], NDArray[np.unsignedinteger], dict[str, Any]
]: ...
def write_model(
    path: str,
    fmt: str,
    n_states: int,
    row_groups: NDArray[np.int64],
    indptr: NDArray[np.int64],
    indices: NDArray[np.uint32],
    data: NDArray[np.float64],
    labels: list[tuple[str, NDArray[np.bool_]]],
) -> None: ...
def structured_plan(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    sigma: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
) -> dict[str, int]: ...
def structured_value_iteration(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    sigma: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
    safe: NDArray[np.bool_],
    target: NDArray[np.bool_] | None,
    horizon: int,
    keep_all: bool = True,
    memory_limit: int = ...,
) -> tuple[NDArray[np.float64], NDArray[np.unsignedinteger]]: ...
def build_affine_kernel(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    a_tilde: NDArray[np.float64],
    b_tilde: NDArray[np.float64],
    inputs: NDArray[np.float64],
    c: NDArray[np.float64],
    sigma: NDArray[np.float64],
    cutoff: float,
    memory_limit: int,
) -> dict[str, Any]: ...
def build_correlated_kernel(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    cov: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
    memory_limit: int,
    materialize: bool,
) -> dict[str, Any]: ...
def correlated_structured_plan(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    cov: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
) -> dict[str, int]: ...
def correlated_value_iteration(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    shifts: NDArray[np.float64],
    cov: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
    safe: NDArray[np.bool_],
    target: NDArray[np.bool_] | None,
    horizon: int,
    keep_all: bool = True,
    memory_limit: int = ...,
) -> tuple[NDArray[np.float64], NDArray[np.unsignedinteger]]: ...
def build_affine_correlated_kernel(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    counts: NDArray[np.uint64],
    a_tilde: NDArray[np.float64],
    b_tilde: NDArray[np.float64],
    inputs: NDArray[np.float64],
    c: NDArray[np.float64],
    cov: NDArray[np.float64],
    cutoff: float,
    memory_limit: int,
) -> dict[str, Any]: ...
def _triad(n: int, threads: int, reps: int) -> list[float]: ...
def _read_stream(n: int, threads: int, reps: int) -> list[float]: ...
