"""The shift-invariant structured value-iteration engine (docs/method.md §2, §7).

For the shift-form abstraction ``Π(x + ν̂ + D̃ŵ + R̃ς)`` (eq. ``Eq:1``) with diagonal
noise, a kernel row is the tensor product of one 1-D row per axis, and away from the
boundary it depends only on ``x' − x − ν̂ − D̃ŵ``. A Bellman step is then a separable
convolution of the value array (per input shift, axis by axis, zero outside the grid —
exact, because mass leaving the grid goes to the sink, whose value is 0) followed by a
max over inputs (min over internal inputs). No kernel is stored: memory is O(states)
per distinct stencil plus the outputs.

The TRUNCATION RULE and TIE RULE are those of the stored kernel (``build_mdp``): 1-D
probabilities below ``cutoff`` are dropped on their axis (their mass goes to the sink);
the value is the max over inputs, the policy the smallest input within 1e-12 of it.
Inputs that differ by whole cells share one convolution (read at an index offset); that
sharing is accepted only after checking every real row against its directly computed
counterpart, so both engines agree to 1e-12 (the differences are the few-ulp rounding of
the cell centres).

``ctabs.safety`` / ``ctabs.reach_avoid`` call :func:`applies` and :func:`value_iteration`
when ``engine="structured"``, and for ``engine="auto"`` whenever :func:`applies` holds.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ctabs import _core
from ctabs.exceptions import InvalidArgumentError

__all__ = ["applies", "plan_info", "value_iteration"]


def applies(structure: Any) -> bool:
    """Whether the structured engine can run on ``structure`` (an ``mdp.structure``).

    It needs a grid, the input shifts and per-axis (diagonal) noise; ``build_mdp`` records
    a structure only in that case, so any non-None structure with those fields applies.
    """
    if structure is None:
        return False
    try:
        grid = structure.grid
        shifts = np.asarray(structure.shifts, dtype=float)
        sigma = np.asarray(structure.noise_std, dtype=float)
    except AttributeError:
        return False
    if grid is None or shifts.ndim != 2 or shifts.shape[1] != grid.dim:
        return False
    return bool(sigma.shape == (grid.dim,) and np.all(np.isfinite(sigma)) and np.all(sigma >= 0))


_Args = tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.uint64],
    NDArray[np.float64],
    NDArray[np.float64],
    float,
    int,
]


def _args(structure: Any) -> _Args:
    if not applies(structure):
        raise InvalidArgumentError(
            "structure: the structured engine needs the ShiftStructure of an MDP built by "
            "ctabs.build_mdp (grid, inputs, diagonal noise_std)",
            "structure",
        )
    g = structure.grid
    return (
        np.ascontiguousarray(g.lower, dtype=float),
        np.ascontiguousarray(g.upper, dtype=float),
        np.ascontiguousarray(g.counts, dtype=np.uint64),
        np.ascontiguousarray(structure.shifts, dtype=float),
        np.ascontiguousarray(structure.noise_std, dtype=float),
        float(structure.cutoff),
        int(structure.n_internal),
    )


def plan_info(structure: Any) -> dict[str, int]:
    """The engine's plan: ``n_classes`` (distinct separable stencils after whole-cell
    sharing), ``working_bytes`` (memory besides the outputs), ``n_cells``, and
    ``separable_max`` (1 when the inputs form a box on the lattice, so the max over inputs
    runs as a separable filter, else 0)."""
    return dict(_core.structured_plan(*_args(structure)))


def _mask(m: Any, n_states: int, name: str) -> NDArray[np.bool_]:
    a = np.asarray(m)
    if a.shape != (n_states,):
        raise InvalidArgumentError(
            f"{name}: need a boolean mask of shape ({n_states},) (one entry per state, the "
            f"sink included), got shape {a.shape}",
            name,
        )
    if a.dtype != np.bool_:
        if not np.all((a == 0) | (a == 1)):
            raise InvalidArgumentError(f"{name}: entries must be boolean (0/1)", name)
        a = a.astype(bool)
    a = a.copy()
    a[n_states - 1] = False  # the sink is never safe nor a target
    return np.ascontiguousarray(a)


def value_iteration(
    structure: Any,
    safe: Any,
    target: Any,
    horizon: int,
    *,
    keep_values: Literal["all", "initial"] = "all",
    memory_limit: int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.unsignedinteger]]:
    """Safety (``target=None``) or reach-avoid value iteration without a stored kernel.

    Parameters
    ----------
    structure : ShiftStructure
        ``mdp.structure`` of an MDP from ``ctabs.build_mdp``.
    safe, target : array_like of bool, shape (n_cells + 1,)
        Masks over the states (the sink, last, is never safe nor a target).
    horizon : int
    keep_values : {"all", "initial"}
        ``"all"``: values of every step, shape ``(horizon + 1, n_states)`` (the contract
        of ``ctabs.safety``). ``"initial"``: only step 0, shape ``(1, n_states)`` — the
        memory-saving path (two value buffers instead of ``horizon + 1``; 10^7 states ×
        horizon 50 is 4 GB of values otherwise). The policy is always complete.
    memory_limit : int, optional
        Bytes; default: ``ctabs.mdp.default_memory_limit()``. The estimate covers the
        engine's buffers and the outputs.

    Returns
    -------
    values : ndarray of float64
    policy : ndarray, shape (horizon, n_states)
        Input index per state and step (uint8/16/32 by the number of inputs); 0 where
        nothing is decided (unsafe, target, sink). TIE RULE: smallest input within 1e-12
        of the max.
    """
    args = _args(structure)
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 0:
        raise InvalidArgumentError(f"horizon: need an int >= 0, got {horizon!r}", "horizon")
    if keep_values not in ("all", "initial"):
        raise InvalidArgumentError(
            f"keep_values: need 'all' or 'initial', got {keep_values!r}", "keep_values"
        )
    n_states = int(structure.grid.n_cells) + 1
    s = _mask(safe, n_states, "safe")
    t = None if target is None else _mask(target, n_states, "target")
    if memory_limit is None:
        from ctabs.mdp import default_memory_limit

        limit = int(default_memory_limit())
    else:
        limit = int(memory_limit)
    values, policy = _core.structured_value_iteration(
        *args, s, t, int(horizon), keep_all=keep_values == "all", memory_limit=limit
    )
    return values, policy
