"""Shared LMI helpers: solve with Clarabel, accept only optimal answers, verify a posteriori.

The policy (stated once, used everywhere):

* Every LMI ``F(x) ⪯ 0`` is *solved* tightened, ``F(x) ⪯ −SOLVE_MARGIN · S`` with ``S`` a
  positive diagonal scaling of the matrix's blocks, so that the solver's own feasibility
  tolerance (Clarabel: 1e-8) cannot leave the returned point infeasible.
* The returned point is then *verified* with a dense symmetric eigenvalue computation on
  the scaled matrix: accepted iff ``λ_max(S^{-1/2} F S^{-1/2}) ≤ tol`` with
  ``tol = ROUNDING_FACTOR · n · u · ‖terms‖`` (``u`` = 2^-53, ``‖terms‖`` the sum of the
  norms of the matrices that were added up). This bounds LAPACK's eigenvalue error and
  the assembly's rounding, so an accepted inequality holds for the floating-point data up
  to rounding and nothing else.
* A solver status other than ``optimal`` (including ``optimal_inaccurate``) is an error.
* Data the solver cannot represent faithfully never reach it: every constant of the
  problem must be finite and at most ``DATA_LIMIT`` in magnitude (checked before the
  solve), and a failure inside the solver (an exception or a Rust panic) becomes a
  :class:`SolverError` naming the condition.
"""

from __future__ import annotations

import warnings
from typing import Any

import cvxpy as cp
import numpy as np

from ctabs.exceptions import ConditionError, InfeasibleError, SolverError

SOLVE_MARGIN = 1e-7
"""Relative tightening of every LMI handed to the solver."""

ROUNDING_FACTOR = 64.0
"""Multiplier of n·u·‖terms‖ in the verification tolerance."""

UNIT_ROUNDOFF = float(np.finfo(float).eps) / 2.0

DATA_LIMIT = 1e12
"""Largest magnitude of an LMI's data handed to Clarabel. Its feasibility tolerance is
1e-8 relative to the data's scale; beyond ~1e12 (with entries of order 1 beside them) the
interior-point iterates lose every significant digit of the small entries, and 1e308
overflows inside its PSD cone."""


def check_scale(condition: str, **data: Any) -> None:
    """Refuse model data (named arrays or numbers, None skipped) larger than
    ``DATA_LIMIT`` in magnitude before any LMI is formed from them.

    Raises
    ------
    SolverError
        Naming the condition, the offending datum and its magnitude.
    """
    for name, value in data.items():
        if value is None:
            continue
        a = np.asarray(value, dtype=float)
        if a.size == 0:
            continue
        if not np.all(np.isfinite(a)):
            raise SolverError(f"{condition}: {name} has NaN or infinite entries")
        worst = float(np.max(np.abs(a)))
        if worst > DATA_LIMIT:
            raise SolverError(
                f"{condition}: {name} reaches a magnitude of {worst:.3g}, beyond "
                f"{DATA_LIMIT:.0e}: the LMIs formed from it would be beyond what Clarabel "
                "solves reliably (or overflow); rescale the model's units (state, input, "
                "time) so its matrices and bounds are moderate"
            )


def check_data(problem: cp.Problem, condition: str, what: str) -> None:
    """Refuse a problem whose constants are non-finite or larger than ``DATA_LIMIT``.

    Raises
    ------
    SolverError
        Naming the condition, the largest magnitude found and the remedy.
    """
    worst = 0.0
    for c in problem.constants():
        v = c.value
        if v is None:
            continue
        data = v.data if hasattr(v, "tocoo") else np.asarray(v, dtype=float)
        if data.size == 0:
            continue
        if not np.all(np.isfinite(data)):
            raise SolverError(
                f"{condition}: the data of {what} contain NaN or infinite values (the "
                "model's matrices or bounds overflow in floating point); rescale the model"
            )
        worst = max(worst, float(np.max(np.abs(data))))
    if worst > DATA_LIMIT:
        raise SolverError(
            f"{condition}: the data of {what} reach a magnitude of {worst:.3g}, beyond "
            f"{DATA_LIMIT:.0e}, where Clarabel's tolerances are meaningless; rescale the "
            "model's units (state, input, time) so its matrices and bounds are moderate"
        )


def rounding_tol(n: int, ref_norm: float) -> float:
    """Tolerance that covers eigenvalue and assembly rounding for an ``n × n`` matrix."""
    return ROUNDING_FACTOR * max(int(n), 1) * UNIT_ROUNDOFF * float(ref_norm)


def sym(A: np.ndarray) -> np.ndarray:
    """The symmetric part (removes solver asymmetry at rounding level)."""
    A = np.asarray(A, dtype=float)
    return 0.5 * (A + A.T)


def solve(problem: cp.Problem, condition: str, what: str) -> None:
    """Solve ``problem`` with Clarabel; only an ``optimal`` status passes.

    Raises
    ------
    InfeasibleError
        The solver proved infeasibility (``condition`` names the LMI).
    SolverError
        Any other non-optimal status, or the solver failed.
    """
    check_data(problem, condition, what)
    try:
        with warnings.catch_warnings():
            # an inaccurate answer is rejected below by its status; no need to warn too
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=cp.CLARABEL)
    except (KeyboardInterrupt, SystemExit, GeneratorExit):
        raise
    except BaseException as exc:  # noqa: BLE001 - a Rust panic in Clarabel is a BaseException
        raise SolverError(
            f"{condition}: Clarabel failed while solving {what}: {type(exc).__name__}: "
            f"{str(exc)[:200]}"
        ) from exc
    status = problem.status
    if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        raise InfeasibleError(
            f"{condition} is infeasible: Clarabel proved that {what} has no solution "
            f"(status {status!r})",
            condition=condition,
        )
    if status != cp.OPTIMAL:
        raise SolverError(
            f"{condition}: Clarabel returned status {status!r} for {what}; only 'optimal' "
            f"answers are accepted"
        )


def max_eig(A: np.ndarray) -> float:
    """Largest eigenvalue of a symmetric matrix (``-inf`` for an empty one)."""
    A = np.asarray(A, dtype=float)
    if A.size == 0:
        return float("-inf")
    return float(np.linalg.eigvalsh(sym(A))[-1])


def scaled(A: np.ndarray, scale_diag: np.ndarray | None) -> np.ndarray:
    """``S^{-1/2} A S^{-1/2}`` for a positive diagonal ``S``."""
    if scale_diag is None:
        return sym(A)
    s = 1.0 / np.sqrt(np.asarray(scale_diag, dtype=float))
    return sym(A) * s[:, None] * s[None, :]


def verify_nsd(
    A: np.ndarray,
    condition: str,
    what: str,
    *,
    ref_norm: float,
    scale_diag: np.ndarray | None = None,
    from_solver: bool = True,
    extra: str = "",
) -> float:
    """Verify ``A ⪯ 0`` a posteriori; return ``λ_max`` of the scaled matrix.

    Parameters
    ----------
    A : ndarray
        The assembled matrix ``F(x)`` of the LMI ``F(x) ⪯ 0``.
    condition, what : str
        The paper's name of the condition and a phrase for the message.
    ref_norm : float
        Sum of norms of the terms added to form ``A`` (before scaling).
    scale_diag : ndarray, optional
        Positive diagonal ``S`` of the block scaling.
    from_solver : bool
        A failed check of a solver answer is a :class:`SolverError`, of a user-given
        matrix a :class:`ConditionError`.
    """
    As = scaled(A, scale_diag)
    lam = max_eig(As)
    smin = 1.0 if scale_diag is None else float(np.min(scale_diag))
    tol = rounding_tol(As.shape[0], ref_norm / smin)
    if lam > tol:
        msg = (
            f"{condition} fails a posteriori: the largest eigenvalue of the (scaled) matrix "
            f"of {what} is {lam:.6g} > tolerance {tol:.3g} (it must be <= 0){extra}"
        )
        if from_solver:
            raise SolverError(msg + "; the solver's answer is inaccurate")
        raise ConditionError(msg, condition=condition)
    return lam


def value(x: Any) -> np.ndarray:
    """A cvxpy variable's value as a float array."""
    v = x.value
    if v is None:
        raise SolverError("solver returned no value for a variable")
    return np.asarray(v, dtype=float)
