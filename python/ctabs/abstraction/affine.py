"""Finite MDPs of general affine dynamics ``x' = Ã x + B̃ u + c + R̃ς``.

The shift-form abstraction ``Eq:1`` (``Π(x + ν̂ + D̃ŵ + R̃ς)``, :func:`ctabs.build_mdp`)
covers the compositional route, where every subsystem is abstracted on its own. A
monolithic model — several coupled rooms in one subsystem, as the room-temperature
benchmarks of other tools ship them — has rows that differ per state: the successor's
mean ``Ã x̂ + B̃ u + c`` depends on the whole cell centre ``x̂``. This module builds that
kernel on a grid, with the same exact per-axis Gaussian cell integration and the same
TRUNCATION RULE as ``build_mdp`` (1-D probabilities below ``cutoff`` dropped on their
axis, the dropped mass sent to the sink, never renormalized), so safety values computed
on it stay lower bounds for the abstraction.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ctabs import _core, _interrupt
from ctabs import _validation as _v
from ctabs._validation import _numeric_array
from ctabs.abstraction.grid import Grid, as_matrix, as_vector
from ctabs.abstraction.mdp import FiniteMDP, _memory_limit
from ctabs.exceptions import InvalidArgumentError

__all__ = ["build_affine_mdp"]

# Relative size of an off-diagonal covariance entry accepted as zero (as build_mdp).
_CORRELATION_TOL = 1e-12


def _noise(
    noise_std: ArrayLike | None, R_tilde: ArrayLike | None, dim: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """The per-axis σ and, when R̃R̃ᵀ is not diagonal, the covariance (else None)."""
    if noise_std is not None and R_tilde is not None:
        raise InvalidArgumentError("give at most one of `noise_std` and `R_tilde`", "R_tilde")
    if R_tilde is not None:
        R = as_matrix(R_tilde, "R_tilde")
        if R.shape[0] != dim:
            raise InvalidArgumentError(f"R_tilde: need shape ({dim}, r), got {R.shape}", "R_tilde")
        cov = R @ R.T
        d = np.sqrt(np.diag(cov))
        off = np.abs(cov - np.diag(np.diag(cov)))
        if not np.all(np.isfinite(cov)):
            raise InvalidArgumentError("R_tilde: R_tilde R_tilde^T is not finite", "R_tilde")
        if np.any(off > _CORRELATION_TOL * np.outer(d, d)):
            return d, np.ascontiguousarray((cov + cov.T) / 2)
        return d, None
    if noise_std is None:
        return np.zeros(dim), None
    s = as_vector(noise_std, "noise_std", dim)
    if np.any(s < 0):
        j = int(np.flatnonzero(s < 0)[0])
        raise InvalidArgumentError(
            f"noise_std: axis {j} has a negative standard deviation {float(s[j])!r}", "noise_std"
        )
    return s, None


@_interrupt.guarded
def build_affine_mdp(
    grid: Grid,
    A_tilde: ArrayLike,
    B_tilde: ArrayLike,
    inputs: ArrayLike,
    c: ArrayLike | None = None,
    noise_std: ArrayLike | None = None,
    cutoff: float = 1e-12,
    memory_limit: int | None = None,
    *,
    R_tilde: ArrayLike | None = None,
) -> FiniteMDP:
    """The finite MDP of ``x' = Ã x + B̃ u + c + R̃ς``, ς ~ N(0, I), on ``grid``.

    Row of (cell x̂, input u): the successor ``Π(Ã x̂ + B̃ u + c + R̃ς)`` (x̂ the cell
    centre, Π the grid's quantizer, outside the box -> the sink), cell probabilities the
    product over axes of ``Φ((hi − m_j)/σ_j) − Φ((lo − m_j)/σ_j)`` (erfc form, exact),
    with the TRUNCATION RULE of :func:`ctabs.build_mdp`. States ``0 .. n_cells − 1`` are
    the cells (flat index), state ``n_cells`` the absorbing sink; each cell has one
    choice per input, in the order of ``inputs``.

    Parameters
    ----------
    grid : Grid
    A_tilde : array_like, shape (dim, dim)
        Ã (for the room benchmarks the exact discretization ``e^{Aτ}``).
    B_tilde : array_like, shape (dim, m)
    inputs : array_like, shape (n_u, m)
        The finite input set (each row one input u).
    c : array_like, shape (dim,), optional
        Constant offset (default 0).
    noise_std : array_like, shape (dim,) or scalar, optional
        Per-axis σ_j of ``R̃ς`` (0: deterministic on that axis). Default: no noise.
    cutoff : float
        1-D probabilities below this are dropped on their axis (mass to the sink).
    memory_limit : int, optional
        Bytes; default 80 % of the machine's memory. The kernel is counted exactly
        first; above the limit a :class:`MemoryLimitError` states the estimate.
    R_tilde : array_like, shape (dim, r), optional (keyword)
        Instead of ``noise_std``: R̃. A non-diagonal R̃R̃ᵀ (correlated noise) is
        integrated as in ``build_mdp`` (rectangle probabilities of a correlated Gaussian,
        each a lower bound; blocks of at most 3 correlated axes), with one stencil per
        row since the affine kernel is not shift-invariant; ``dropped_mass`` is then an
        upper bound (docs/method.md "Correlated noise").

    Returns
    -------
    FiniteMDP
        With ``sink = grid.n_cells``, ``dropped_mass`` the largest mass a row loses to
        truncation, and ``structure = None`` (rows are not shift-invariant: the sparse
        engine runs on it).
    """
    if not isinstance(grid, Grid):
        raise InvalidArgumentError(f"grid: need a ctabs.Grid, got {type(grid).__name__}", "grid")
    dim = grid.dim
    A = as_matrix(A_tilde, "A_tilde", dim)
    if A.shape != (dim, dim):
        raise InvalidArgumentError(f"A_tilde: need shape ({dim}, {dim}), got {A.shape}", "A_tilde")
    Bt = _numeric_array(B_tilde, "B_tilde")
    if Bt.ndim == 1 and Bt.shape[0] == dim:
        Bt = Bt[:, None]
    B = as_matrix(Bt, "B_tilde")
    if B.shape[0] != dim:
        raise InvalidArgumentError(f"B_tilde: need shape ({dim}, m), got {B.shape}", "B_tilde")
    m = B.shape[1]
    U = _numeric_array(inputs, "inputs")
    if U.ndim == 1 and m == 1:
        U = U[:, None]
    U = as_matrix(U, "inputs", m)
    cv = np.zeros(dim) if c is None else as_vector(c, "c", dim)
    sigma, cov = _noise(noise_std, R_tilde, dim)
    cutoff = _v.real(cutoff, "cutoff", lo=0.0, hi=1.0, hi_open=True)
    limit = _memory_limit(memory_limit)
    if cov is not None:
        out = _core.build_affine_correlated_kernel(
            grid._core,
            np.ascontiguousarray(A),
            np.ascontiguousarray(B),
            np.ascontiguousarray(U),
            np.ascontiguousarray(cv),
            cov,
            float(cutoff),
            limit,
        )
        return _finite_mdp(out, grid)
    out = _core.build_affine_kernel(
        grid._core,
        np.ascontiguousarray(A),
        np.ascontiguousarray(B),
        np.ascontiguousarray(U),
        np.ascontiguousarray(cv),
        np.ascontiguousarray(sigma, dtype=float),
        float(cutoff),
        limit,
    )
    return _finite_mdp(out, grid)


def _finite_mdp(out: dict[str, Any], grid: Grid) -> FiniteMDP:
    return FiniteMDP(
        n_states=out["n_states"],
        n_choices=out["n_choices"],
        nnz=out["nnz"],
        row_groups=out["row_groups"],
        indptr=out["indptr"],
        indices=out["indices"],
        data=out["data"],
        n_internal=1,
        sink=grid.n_cells,
        dropped_mass=out["dropped_mass"],
        grid=grid,
        structure=None,
    )
