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

With correlated noise (``structure.noise_cov`` set) the stencil is not separable: a
Bellman step is one dense d-dimensional stencil correlation per distinct fractional
offset (the stencils of ``build_mdp``'s kernel, computed once per MDP), then the same
max over inputs; the values agree with the stored kernel's to 1e-12 and the policies
are identical.

``ctabs.safety`` / ``ctabs.reach_avoid`` call :func:`applies` and :func:`value_iteration`
when ``engine="structured"``, and for ``engine="auto"`` whenever :func:`applies` holds.
"""

from __future__ import annotations

import threading
import weakref
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ctabs import _core
from ctabs import _validation as _v
from ctabs.control.synthesis import KEEP, Keep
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
    cov = getattr(structure, "noise_cov", None)
    if cov is not None:
        c = np.asarray(cov, dtype=float)
        return bool(c.shape == (grid.dim, grid.dim) and np.all(np.isfinite(c)))
    return bool(sigma.shape == (grid.dim,) and np.all(np.isfinite(sigma)) and np.all(sigma >= 0))


# One core plan per ShiftStructure, built on first use and dropped with the structure.
_PLANS: weakref.WeakKeyDictionary[Any, _core.StructuredPlan] = weakref.WeakKeyDictionary()
_PLANS_LOCK = threading.Lock()


def _check(structure: Any) -> None:
    if not applies(structure):
        raise InvalidArgumentError(
            "structure: the structured engine needs the ShiftStructure of an MDP built by "
            "ctabs.build_mdp (grid, inputs, diagonal noise_std)",
            "structure",
        )


def _build(structure: Any, memory_limit: int) -> _core.StructuredPlan:
    g = structure.grid
    shifts = np.ascontiguousarray(structure.shifts, dtype=float)
    cutoff, n_w = float(structure.cutoff), int(structure.n_internal)
    cov = getattr(structure, "noise_cov", None)
    if cov is None:
        sigma = np.ascontiguousarray(structure.noise_std, dtype=float)
        return _core.StructuredPlan(g._core, shifts, cutoff, n_w, sigma=sigma)
    c = np.ascontiguousarray(cov, dtype=float)
    return _core.StructuredPlan(g._core, shifts, cutoff, n_w, cov=c, memory_limit=memory_limit)


def _plan(structure: Any, memory_limit: int = 2**64 - 1) -> _core.StructuredPlan:
    """The core plan of ``structure``, kept for the next call on the same MDP.

    The plan depends only on the grid, the shifts, the noise, the cutoff and the number
    of internal inputs, all fixed in a ShiftStructure (frozen, read-only arrays); other
    structure-like objects get a fresh plan per call. ``memory_limit`` bounds only the
    building of a correlated plan: each value iteration checks its own limit against the
    plan's working memory.
    """
    _check(structure)
    from ctabs.abstraction.mdp import ShiftStructure

    if not isinstance(structure, ShiftStructure):
        return _build(structure, memory_limit)
    with _PLANS_LOCK:
        plan = _PLANS.get(structure)
    if plan is None:
        built = _build(structure, memory_limit)
        with _PLANS_LOCK:
            plan = _PLANS.setdefault(structure, built)
    return plan


def adopt(structure: Any, plan: _core.StructuredPlan) -> None:
    """Keep ``plan``, built for ``structure`` by the kernel builder, as its plan."""
    with _PLANS_LOCK:
        _PLANS.setdefault(structure, plan)


def plan_info(structure: Any) -> dict[str, int]:
    """The engine's plan: ``n_classes`` (distinct stencils: separable ones after
    whole-cell sharing, or the correlated ones), ``working_bytes`` (memory besides the
    outputs), ``n_cells``, and for separable noise ``separable_max`` (1 when the inputs
    form a box on the lattice, so the max over inputs runs as a separable filter, else 0)."""
    return dict(_plan(structure).info())


def value_iteration(
    structure: Any,
    safe: Any,
    target: Any,
    horizon: int,
    *,
    keep: Keep = "all",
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
    keep : {"all", "initial"}
        ``"all"``: values of every step, shape ``(horizon + 1, n_states)`` (the contract
        of ``ctabs.safety``). ``"initial"``: only step 0, shape ``(1, n_states)`` — the
        memory-saving path (two value buffers instead of ``horizon + 1``; 10^7 states ×
        horizon 50 is 4 GB of values otherwise). The policy is always complete.
    memory_limit : int, optional
        Bytes; default: ``ctabs.abstraction.mdp.default_memory_limit()``. The estimate covers the
        engine's buffers and the outputs.

    Returns
    -------
    values : ndarray of float64
    policy : ndarray, shape (horizon, n_states)
        Input index per state and step (uint8/16/32 by the number of inputs); 0 where
        nothing is decided (unsafe, target, sink). TIE RULE: smallest input within 1e-12
        of the max.
    """
    _check(structure)
    horizon = _v.horizon(horizon)
    kept = _v.choice(keep, "keep", KEEP)
    n_states = int(structure.grid.n_cells) + 1
    s = _v.mask(safe, "safe", n_states, sink=n_states - 1)
    t = None if target is None else _v.mask(target, "target", n_states, sink=n_states - 1)
    if memory_limit is None:
        from ctabs.abstraction.mdp import default_memory_limit

        limit = int(default_memory_limit())
    else:
        limit = int(memory_limit)
    keep_all = kept == "all"
    # The outputs' size is known from the arguments: refuse before a plan is built.
    n_inputs = int(np.shape(structure.shifts)[0]) // int(structure.n_internal)
    _core.check_structured_outputs(structure.grid._core, n_inputs, int(horizon), keep_all, limit)
    plan = _plan(structure, limit)
    values, policy = plan.value_iteration(s, t, int(horizon), keep_all=keep_all, memory_limit=limit)
    return values, policy
