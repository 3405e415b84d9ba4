"""Safety and reach-avoid controllers on finite MDPs (docs/method.md §7): finite-horizon dynamic
programming with a time-varying optimal policy, and (``horizon=None``) the unbounded-horizon
problems with a stationary policy.

Safety over horizon T: ``V_T = 1_S``, ``V_k(x) = 1_S(x) · max_u min_w Σ_x' T(x'|x,u,w)
V_{k+1}(x')``. Reach-avoid: ``V_T = 1_G``, ``V_k = 1_G + 1_{S∖G} · max_u min_w Σ T V_{k+1}``.
The sink is never safe and never a target. Tie rule (both engines): the value is the
max; the policy is the smallest input whose value is ``>= max − 1e-12``.

Unbounded horizon (``horizon=None``): the maximal probability of ``G safe`` or of
``safe U target``, bracketed by interval iteration (Haddad & Monmege 2018; Baier et al.,
CAV 2017) after a graph pre-computation of the states with value 0 and 1 and, for
reach-avoid, the collapse of the maximal end components (the Rust module ``interval.rs``
documents the algorithms). It stops when ``max(upper − lower) <= precision``, never on
small successive differences, which bound nothing. The closeness theorems (``Thm_1a``) hold
over a finite horizon only, so an unbounded value is a statement about the finite MDP, not
about the concrete system.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ctabs import _core, _interrupt
from ctabs import _validation as _v
from ctabs.abstraction.mdp import FiniteMDP, default_memory_limit
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError, SolverError

__all__ = ["SynthesisResult", "safety", "reach_avoid", "TIE_TOL"]

#: Inputs within this of the best value count as optimal; the smallest index wins.
TIE_TOL = 1e-12

#: Default of ``precision`` (``horizon=None``): the largest ``upper − lower`` accepted.
PRECISION = 1e-6
#: Default of ``max_iterations`` (``horizon=None``).
MAX_ITERATIONS = 1_000_000

Engine = Literal["auto", "sparse", "structured"]
Keep = Literal["all", "initial"]
KEEP: tuple[Keep, ...] = ("all", "initial")
"""The values of ``keep``: every step's values, or only step 0's (the policy is always whole)."""


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    """Values and optimal policy of a finite-horizon problem (time-varying) or of an
    unbounded one (``horizon`` None: stationary, values bracketed).

    Attributes
    ----------
    values : ndarray of float64, shape (horizon + 1, n_states), or (1, n_states)
        ``values[k, x]``: the optimal probability from state ``x`` at step ``k``
        (``values[0]`` over the whole horizon, ``values[horizon]`` the terminal indicator).
        With ``keep == "initial"`` only ``values[0]`` is kept (shape ``(1, n_states)``).
        Unbounded horizon: shape ``(1, n_states)``, a lower bound on the optimal
        probability.
    policy : ndarray of unsigned int, shape (horizon, n_states)
        The input index (the u index; with internal inputs the input group) to apply in
        state ``x`` at step ``k``; 0 where nothing is to be decided (unsafe, target, sink).
        Always complete, whatever ``keep``. Unbounded horizon: shape ``(1, n_states)``, a
        stationary policy whose probability is at least ``values[0]``.
    engine : str
        The engine that ran: ``"sparse"`` (stored kernel) or ``"structured"``
        (shift-invariant separable convolution, no kernel needed).
    horizon : int or None
        None for the unbounded horizon.
    problem : str
        ``"safety"`` or ``"reach_avoid"``.
    keep : str
        ``"all"`` (every step's values) or ``"initial"`` (step 0 only; always for the
        unbounded horizon).
    upper : ndarray of float64, shape (1, n_states), or None
        Unbounded horizon: an upper bound on the optimal probability, with
        ``upper − values <= precision``. None for a finite horizon, whose values are exact
        up to rounding.
    """

    values: NDArray[np.float64]
    policy: NDArray[np.unsignedinteger]
    engine: str
    horizon: int | None
    problem: str
    keep: str = "all"
    upper: NDArray[np.float64] | None = None

    def __repr__(self) -> str:
        return (
            f"SynthesisResult(problem={self.problem!r}, horizon={self.horizon}, "
            f"engine={self.engine!r}, keep={self.keep!r}, n_states={self.values.shape[1]})"
        )


def _structured_applies(mdp: FiniteMDP) -> bool:
    if mdp.structure is None:
        return False
    return bool(importlib.import_module("ctabs.abstraction._structured").applies(mdp.structure))


def _resolve_engine(mdp: FiniteMDP, engine: object) -> str:
    """``"auto"``: the structured engine whenever it applies (same values to 1e-12 and
    the same policies as the stored kernel, tested; no kernel pass per step), else the
    stored kernel."""
    if engine not in ("auto", "sparse", "structured"):
        raise InvalidArgumentError(
            f"engine: need 'auto', 'sparse' or 'structured', got {engine!r}", "engine"
        )
    if engine == "sparse":
        if not mdp.materialized:
            raise InvalidArgumentError(
                "engine: 'sparse' needs a stored kernel (this MDP was built with "
                "materialize=False)",
                "engine",
            )
        return "sparse"
    if _structured_applies(mdp):
        return "structured"
    if engine == "auto" and mdp.materialized:
        return "sparse"
    if mdp.structure is None:
        raise InvalidArgumentError(
            "engine: the structured engine needs an MDP from build_mdp (mdp.structure is None)",
            "engine",
        )
    raise InvalidArgumentError(
        "engine: the structured engine does not apply to this MDP's structure"
        + ("" if mdp.materialized else " and no kernel is stored"),
        "engine",
    )


def _policy_bytes(mdp: FiniteMDP) -> int:
    if mdp.structure is not None:
        n_u = int(mdp.structure.n_inputs)
    else:
        n_u = int(mdp.n_inputs.max()) if mdp.n_states else 1
    return 1 if n_u <= 1 << 8 else 2 if n_u <= 1 << 16 else 4


def _solve_unbounded(
    mdp: FiniteMDP,
    s: NDArray[np.bool_],
    t: NDArray[np.bool_] | None,
    engine: object,
    precision: float,
    max_iterations: int,
) -> SynthesisResult:
    if engine not in ("auto", "sparse", "structured"):
        raise InvalidArgumentError(
            f"engine: need 'auto', 'sparse' or 'structured', got {engine!r}", "engine"
        )
    if engine == "structured":
        raise InvalidArgumentError(
            "engine: horizon=None runs on the stored kernel only (engine 'auto' or 'sparse')",
            "engine",
        )
    if not mdp.materialized:
        raise InvalidArgumentError(
            "mdp: horizon=None needs a stored kernel, and this MDP was built with "
            "materialize=False (build it with materialize=True)",
            "mdp",
        )
    if mdp.n_internal > 1:
        raise InvalidArgumentError(
            f"horizon: None (unbounded) is not supported for an MDP with internal inputs ŵ "
            f"({mdp.n_internal} per input): max over u of min over ŵ is then a stochastic "
            "game; give a finite horizon",
            "horizon",
        )
    # Predecessor rows (u32) and 16-bit column offsets per nonzero, the row table, and
    # four value vectors plus the outputs per state.
    need = 6 * mdp.nnz + 9 * mdp.n_choices + 64 * mdp.n_states
    limit = default_memory_limit()
    if need > limit:
        raise MemoryLimitError(
            f"horizon: the unbounded solver needs about {need / 2**30:.3g} GiB for "
            f"{mdp.n_states} states and {mdp.nnz} transitions, above the memory limit of "
            f"{limit / 2**30:.3g} GiB",
            need,
            limit,
        )
    lower, upper, policy, info = _core.interval_iteration(
        mdp.n_states,
        mdp.row_groups,
        mdp.indptr,
        mdp.indices,
        mdp.data,
        mdp.n_internal,
        s,
        t,
        precision,
        max_iterations,
    )
    if not info["converged"]:
        why = (
            "the bounds stopped moving (floating-point rounding): raise `precision`"
            if info["stalled"]
            else "raise `max_iterations` or `precision`"
        )
        raise SolverError(
            f"precision: interval iteration stopped after {info['iterations']} iterations "
            f"with max(upper - lower) = {info['gap']:.3g} > precision = {precision:.3g}; {why}"
        )
    return SynthesisResult(
        values=lower,
        policy=policy,
        engine="sparse",
        horizon=None,
        problem="safety" if t is None else "reach_avoid",
        keep="initial",
        upper=upper,
    )


def _solve(
    mdp: FiniteMDP,
    safe: ArrayLike,
    target: ArrayLike | None,
    horizon: object,
    engine: object,
    keep: object,
    precision: object = PRECISION,
    max_iterations: object = MAX_ITERATIONS,
) -> SynthesisResult:
    if not isinstance(mdp, FiniteMDP):
        raise InvalidArgumentError(f"mdp: need a ctabs.FiniteMDP, got {type(mdp).__name__}", "mdp")
    h = None if horizon is None else _v.horizon(horizon)
    kept = _v.choice(keep, "keep", KEEP)
    prec = _v.probability(precision, "precision")
    max_it = _v.integer(max_iterations, "max_iterations", minimum=1)
    if h is None:
        s = _v.mask(safe, "safe", mdp.n_states, sink=mdp.sink)
        t = None if target is None else _v.mask(target, "target", mdp.n_states, sink=mdp.sink)
        return _solve_unbounded(mdp, s, t, engine, prec, max_it)
    s = _v.mask(safe, "safe", mdp.n_states, sink=mdp.sink)
    t = None if target is None else _v.mask(target, "target", mdp.n_states, sink=mdp.sink)
    eng = _resolve_engine(mdp, engine)
    # The kept values (float64) plus the policy, stored in the smallest of uint8/16/32
    # that holds every input index (as both engines do); with keep="initial" the engines
    # hold three value rows (the structured engine's output and two scratch rows; the
    # sparse engine's pipelined schedules the same, its per-step sweeps two).
    rows = h + 1 if kept == "all" else 3
    need = rows * mdp.n_states * 8 + h * mdp.n_states * _policy_bytes(mdp)
    limit = default_memory_limit()
    if need > limit:
        raise MemoryLimitError(
            f"horizon: the value and policy arrays for horizon {h} and {mdp.n_states} states "
            f"(keep={kept!r}) need about {need / 2**30:.3g} GiB, above the memory limit of "
            f"{limit / 2**30:.3g} GiB",
            need,
            limit,
        )
    problem = "safety" if t is None else "reach_avoid"
    if eng == "structured":
        structured = importlib.import_module("ctabs.abstraction._structured")
        try:
            values, policy = structured.value_iteration(mdp.structure, s, t, h, keep=kept)
        except MemoryLimitError:
            # One buffer per distinct stencil can outgrow a stored kernel (many
            # internal inputs); "auto" then falls back to the kernel it has.
            if engine != "auto" or not mdp.materialized:
                raise
            eng = "sparse"
    if eng == "sparse":
        rg, ip, idx, dat = mdp.row_groups, mdp.indptr, mdp.indices, mdp.data
        values, policy = _core.value_iteration(
            mdp.n_states, rg, ip, idx, dat, mdp.n_internal, s, t, h, keep_all=kept == "all"
        )
    return SynthesisResult(
        values=values,
        policy=policy,
        engine=eng,
        horizon=h,
        problem=problem,
        keep=kept,
    )


@_interrupt.guarded
def safety(
    mdp: FiniteMDP,
    safe: ArrayLike,
    horizon: int | None,
    *,
    engine: Engine = "auto",
    keep: Keep = "all",
    precision: float = PRECISION,
    max_iterations: int = MAX_ITERATIONS,
) -> SynthesisResult:
    """Maximal probability of staying in ``safe`` at steps ``0 .. horizon`` (docs/method.md §7),
    or forever (``horizon=None``).

    ``V_T = 1_S``, ``V_k(x) = 1_S(x) max_u min_w Σ T(x'|x,u,w) V_{k+1}(x')``; equals
    Storm's ``1 − Pmin=? [F<=horizon !"safe"]``. With ``horizon=None``: Storm's
    ``Pmax=? [G "safe"]``, bracketed by interval iteration (see the module docstring).

    Parameters
    ----------
    mdp : FiniteMDP
    safe : array_like of bool, shape (n_states,)
        One entry per state, the sink included (the sink's entry is ignored: never safe).
    horizon : int or None
        Number of steps T >= 0, or None for the unbounded horizon: the result's
        ``values`` and ``upper`` (shape ``(1, n_states)``) bracket the optimal probability
        within ``precision``, and ``policy`` (shape ``(1, n_states)``) is a stationary
        policy that attains at least ``values``. Needs a stored kernel (``engine`` "auto"
        or "sparse") and an MDP without internal inputs.
    engine : {"auto", "sparse", "structured"}
        ``"auto"``: the structured engine whenever it applies (an MDP from
        :func:`ctabs.build_mdp`, whose ``structure`` is set: shift-form kernel, diagonal
        noise), else the stored kernel (``"sparse"``). Both give the same values within
        1e-12 and the same policies. Auto also falls back to the stored kernel if the
        structured engine's buffers would exceed the memory limit. ``"sparse"`` /
        ``"structured"`` force an engine (an error if it cannot run). The result's
        ``engine`` says which one ran.
    keep : {"all", "initial"}
        ``"all"``: ``values`` of every step, shape ``(horizon + 1, n_states)``.
        ``"initial"``: only step 0, shape ``(1, n_states)`` — the same numbers as row 0
        of ``"all"`` — holding at most three value rows instead of ``horizon + 1`` (10^7
        states at horizon 50: 0.24 GB instead of 4.1 GB). The policy is complete either way.
        Ignored for ``horizon=None`` (one row).
    precision : float
        ``horizon=None`` only: stop when ``max(upper − lower) <= precision``, in (0, 1).
    max_iterations : int
        ``horizon=None`` only: raise :class:`ctabs.SolverError` if the bounds are not
        within ``precision`` after this many iterations.

    Returns
    -------
    SynthesisResult
        ``values`` (horizon + 1, n_states) float64 (``keep="initial"``: (1, n_states)),
        ``values[0]`` the probability at step 0; ``policy`` (horizon, n_states), the input
        index per step and state; ``engine``, the engine that ran; ``keep``; ``upper``,
        the upper bound for ``horizon=None`` (else None).

    Notes
    -----
    The guarantee is for the finite MDP; for the concrete system it holds at the sampling
    instants only, for trajectories in the compact sets, minus the closeness bound of
    Theorem ``Thm_1a`` (docs/method.md §7). That bound holds over a finite horizon: an
    unbounded value (``horizon=None``) is a statement about the finite MDP only.
    """
    return _solve(mdp, safe, None, horizon, engine, keep, precision, max_iterations)


@_interrupt.guarded
def reach_avoid(
    mdp: FiniteMDP,
    target: ArrayLike,
    safe: ArrayLike,
    horizon: int | None,
    *,
    engine: Engine = "auto",
    keep: Keep = "all",
    precision: float = PRECISION,
    max_iterations: int = MAX_ITERATIONS,
) -> SynthesisResult:
    """Maximal probability of reaching ``target`` within ``horizon`` steps while staying in
    ``safe`` before (Storm's ``Pmax=? ["safe" U<=horizon "target"]``), or eventually
    (``horizon=None``: ``Pmax=? ["safe" U "target"]``).

    ``V_T = 1_G``, ``V_k = 1_G + 1_{S∖G} max_u min_w Σ T V_{k+1}``. Target states count as
    reached whether or not they are safe. Parameters (``engine``, ``keep``, ``precision``,
    ``max_iterations``) and result as in :func:`safety`. For ``horizon=None`` the
    end components among the undecided states are collapsed, and the stationary policy
    leaves each of them through its best exit.
    """
    if target is None:
        # None would silently turn the problem into safety (the engines' convention).
        raise InvalidArgumentError(
            "target: need a boolean mask over the states, got None (use ctabs.safety for a "
            "safety problem)",
            "target",
        )
    return _solve(mdp, safe, target, horizon, engine, keep, precision, max_iterations)
