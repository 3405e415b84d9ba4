"""Private compiled core of ctabs (Rust, pyo3). Use the public API in ``ctabs``."""

from typing import Any, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "__version__",
    "Grid",
    "StructuredPlan",
    "check_structured_outputs",
    "build_kernel",
    "sparse_llt_check",
    "validate_csr",
    "value_iteration",
    "interval_iteration",
    "write_model",
    "build_affine_kernel",
    "build_correlated_kernel",
    "build_affine_correlated_kernel",
    "_triad",
    "_read_stream",
    "_sparse_simd",
    "_set_interrupted",
]
__version__: str

@final
class Grid:
    def __new__(
        cls,
        lower: NDArray[np.float64],
        upper: NDArray[np.float64],
        counts: NDArray[np.uint64],
    ) -> Grid: ...
    @property
    def dim(self) -> int: ...
    @property
    def n_cells(self) -> int: ...
    def index_of(self, points: NDArray[np.float64]) -> NDArray[np.int64]: ...
    def center_of(self, flat: NDArray[np.int64]) -> NDArray[np.float64]: ...

@final
class StructuredPlan:
    def __new__(
        cls,
        grid: Grid,
        shifts: NDArray[np.float64],
        cutoff: float,
        n_internal: int,
        sigma: NDArray[np.float64] | None = None,
        cov: NDArray[np.float64] | None = None,
        memory_limit: int = ...,
    ) -> StructuredPlan: ...
    def info(self) -> dict[str, int]: ...
    def value_iteration(
        self,
        safe: NDArray[np.bool_],
        target: NDArray[np.bool_] | None,
        horizon: int,
        keep_all: bool = True,
        memory_limit: int = ...,
    ) -> tuple[NDArray[np.float64], NDArray[np.unsignedinteger]]: ...

def check_structured_outputs(
    grid: Grid, n_inputs: int, horizon: int, keep_all: bool, memory_limit: int
) -> None: ...
def sparse_llt_check(
    n: int,
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float64],
) -> bool: ...
def build_kernel(
    grid: Grid,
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
def build_affine_kernel(
    grid: Grid,
    a_tilde: NDArray[np.float64],
    b_tilde: NDArray[np.float64],
    inputs: NDArray[np.float64],
    c: NDArray[np.float64],
    sigma: NDArray[np.float64],
    cutoff: float,
    memory_limit: int,
) -> dict[str, Any]: ...
def build_correlated_kernel(
    grid: Grid,
    shifts: NDArray[np.float64],
    cov: NDArray[np.float64],
    cutoff: float,
    n_internal: int,
    memory_limit: int,
    materialize: bool,
) -> dict[str, Any]: ...
def build_affine_correlated_kernel(
    grid: Grid,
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
def _sparse_simd(on: bool) -> bool: ...
def _set_interrupted(flag: bool) -> None: ...
