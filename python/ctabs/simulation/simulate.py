"""Closed-loop Monte Carlo simulation of the concrete network with refined controllers.

Every subsystem's abstraction runs its synthesized policy (``Eq:1``); the concrete
subsystem is driven by the interface ``Eq_405a`` (docs/method.md §8) and the concrete network is
the interconnected SDE ``dξ = (Aξ + Bν + Dw + b) dt + G dW`` with ``w = M ζ2``.

Over a sampling period the interface freezes ``ξ̂(k), ŵ(k), ξ(kτ), w(kτ)``, so the
closed loop is a linear SDE with constant forcing::

    dξ = (A_cl ξ + B ν_k + b) dt + G dW,
    A_cl = blkdiag(A + BK) + blkdiag(D − BH) M blkdiag(C2),

which is integrated exactly (matrix exponential, exact Gaussian increments) over each of
``substeps`` equal sub-intervals. When ``D = BH`` (``Con_3``) the coupling term vanishes
and the exponential is taken per distinct subsystem; otherwise one network exponential
is used. ``method="euler"`` instead integrates the network SDE literally with
Euler–Maruyama, evaluating ``ν(t)`` and ``w(t) = M ζ2(t)`` at every step: an
independent implementation, used in the tests to check the exact one.

The paths run in chunks that fit a memory budget (:func:`chunk_sizes`); every block of
:data:`PATH_BLOCK` paths draws its randomness from its own generator, seeded by
``numpy.random.SeedSequence(seed).spawn``, so the result depends on ``paths`` and
``seed`` only, however the paths are chunked or distributed (docs/distributed.md).

The parts of a chunk (``ctabs.simulation._closed_loop``): the network layout, a stepper per
integrator, the specification monitor and the recorder; :func:`run_chunk` is the loop
over sampling periods and sub-steps that calls them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from ctabs import _interrupt
from ctabs import _validation as _v
from ctabs.control.refine import AbstractController, Interface
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError
from ctabs.simulation._closed_loop import Chunk as _Chunk
from ctabs.simulation._closed_loop import (
    NetworkLayout,
    Normal,
    Recorder,
    Stepper,
    SubStep,
    abstract_successor,
    concrete_inputs,
    exact_discretization,
    make_monitor,
    make_stepper,
)
from ctabs.simulation._closed_loop import mm as _mm

__all__ = [
    "PATH_BLOCK",
    "GroupSpec",
    "MonteCarloPlan",
    "SimulationResult",
    "exact_discretization",
    "merge_chunks",
    "plan_monte_carlo",
    "run_chunk",
    "run_monte_carlo",
    "simulate_closed_loop",
]

#: Paths per block of random streams: block b draws from its own generator, seeded by
#: ``SeedSequence(seed).spawn(n_blocks)[b]``. Chunks are runs of whole blocks, so every
#: path sees the same random numbers however the paths are chunked or distributed.
PATH_BLOCK = 256

#: At most this many blocks per chunk (16384 paths), whatever the memory allows: more
#: chunks than workers keep a cluster busy, and the chunking changes no number.
MAX_CHUNK_BLOCKS = 64


@dataclass
class GroupSpec:
    """The subsystems of one class of identical subsystems and how they are controlled.

    Attributes
    ----------
    subsystem : AffineSubsystem-like
        Has ``A, B, C1, C2, D, G, b``.
    interface : Interface
    controller : AbstractController
    members : ndarray of int
        Indices of the subsystems in the network.
    safe : (lower, upper)
        Safe box of the external output ζ1 (concrete specification).
    X : (lower, upper)
        The compact state set X where the guarantee is claimed.
    safe_abs : (lower, upper)
        The ε-deflated safe box the abstract controller was synthesized for (on Ĉ1 ξ̂).
    target, target_abs : (lower, upper) or None
        Reach-avoid target (concrete and deflated).
    monitor : ctabs.control.automaton.SpecMonitor, optional
        ``kind = "automaton"``: carries the automaton state along each subsystem's run,
        driven by the concrete outputs (the policy is applied at that state), and the set
        of states the abstraction's robust labels allow.
    """

    subsystem: Any
    interface: Interface
    controller: AbstractController
    members: np.ndarray
    safe: tuple[np.ndarray, np.ndarray]
    X: tuple[np.ndarray, np.ndarray]
    safe_abs: tuple[np.ndarray, np.ndarray]
    target: tuple[np.ndarray, np.ndarray] | None = None
    target_abs: tuple[np.ndarray, np.ndarray] | None = None
    monitor: Any = None


@dataclass
class SimulationResult:
    """What the Monte Carlo run observed.

    Events are evaluated at the sampling instants ``kτ, k = 0..T_d`` (what the guarantee
    covers) unless named ``*_continuous`` (every sub-step, for information).
    """

    paths: int
    horizon: int
    tau: float
    substeps: int
    method: str
    seed: int | None
    # (n_trace, T+1) for the first n_trace paths (``trace_paths``, default all):
    # ||ζ(kτ) − ζ̂(k)||₂ over the stacked outputs, and its largest |coordinate|
    distance: np.ndarray
    distance_inf: np.ndarray
    concrete_ok: np.ndarray  # (paths,) bool: concrete specification met (safety/reach-avoid)
    concrete_ok_continuous: np.ndarray  # (paths,) also safe at every sub-step
    abstract_ok: np.ndarray  # (paths,) the abstraction met the deflated specification
    abstract_sink: np.ndarray  # (paths,) some abstraction left X̂
    in_X: np.ndarray  # (paths,) every concrete state stayed in its X at every kτ
    times_fine: np.ndarray  # (T*substeps+1,)
    record_xi: np.ndarray  # (n_record, T*substeps+1, n) representative subsystem
    record_x_hat: np.ndarray  # (n_record, T+1, n)
    record_index: int
    # (n_record, T*substeps, m): the concrete input ν at the start of every sub-step of
    # the representative subsystem (held over the sub-step in the figure)
    record_nu: np.ndarray | None = None
    nu_stats: list[dict[str, Any]] = field(default_factory=list)  # per group
    seconds: float = 0.0
    # (paths,): sup_k of the two distances over every path (what the ε curve needs)
    distance_sup: np.ndarray | None = None
    distance_inf_sup: np.ndarray | None = None
    chunks: int = 1  # how many chunks of paths the run was split into (memory)
    estimate_bytes: int = 0  # the memory estimate of the chunked run's peak

    def __repr__(self) -> str:
        return (
            f"SimulationResult(paths={self.paths}, horizon={self.horizon}, tau={self.tau:g}, "
            f"substeps={self.substeps}, method={self.method!r}, seed={self.seed}, "
            f"concrete_ok={int(np.sum(self.concrete_ok))}/{self.paths}, "
            f"seconds={self.seconds:.3g})"
        )

    def close_count(self, eps: float) -> int:
        """Paths with ``sup_k ||ζ(kτ) − ζ̂(k)|| < ε``."""
        return int(np.sum(self.sup("2") < eps))

    def close_count_inf(self, eps: float) -> int:
        """Paths with every output coordinate within ε at every sampling instant."""
        return int(np.sum(self.sup("inf") < eps))

    def sup(self, norm: str = "2") -> np.ndarray:
        """Per path ``sup_k`` of the distance in ``norm`` (``"2"`` or ``"inf"``), (paths,)."""
        norm = _v.choice(norm, "norm", ("2", "inf"))
        sup = self.distance_inf_sup if norm == "inf" else self.distance_sup
        if sup is None:
            return (self.distance_inf if norm == "inf" else self.distance).max(axis=1)
        return sup


def monte_carlo_bytes(
    *,
    paths: int,
    horizon: int,
    substeps: int,
    n_states: int,
    n_noise: int,
    n_coupling: int,
    n_inputs: int,
    n_subsystems: int,
    n_record: int,
    record_dim: int,
    nu_sample_paths: int = 200,
) -> int:
    """Bytes the closed-loop Monte Carlo of :func:`simulate_closed_loop` holds at its peak.

    Per path: about ten float64 arrays of the network's state (state, abstract state,
    forcing, next state and their temporaries), three of its noise and two of its coupled
    outputs, the two distance traces over the horizon and the int8 bookkeeping per
    subsystem. Besides: the recorded trajectories of the plotted paths (every sub-step)
    and the kept input samples (float32, every sub-step, kept twice while concatenated).
    Python ints: no overflow, a huge argument gives a huge estimate.

    Parameters
    ----------
    paths, horizon, substeps : int
    n_states, n_noise, n_coupling, n_inputs : int
        Σ n_i, Σ r_i, Σ q2_i and Σ m_i over the network.
    n_subsystems : int
    n_record, record_dim : int
        Paths recorded for the figure and the dimension of the recorded subsystem.
    nu_sample_paths : int
    """
    per_path = 8 * (10 * n_states + 3 * n_noise + 2 * n_coupling + 2 * (horizon + 1))
    per_path += 6 * n_subsystems
    n_rec = min(n_record, paths)
    record = 8 * n_rec * ((horizon * substeps + 1) + (horizon + 1)) * record_dim
    nu = 2 * 4 * min(nu_sample_paths, paths) * horizon * substeps * n_inputs
    return paths * per_path + record + nu


def _kept_bytes(paths: int, horizon: int, trace_paths: int) -> int:
    """Bytes of what the run keeps for every path after its chunk is done: the two sup
    distances (float64), five flags, and the distance traces of the first trace paths."""
    return paths * (2 * 8 + 5) + 2 * 8 * min(trace_paths, paths) * (horizon + 1)


def chunk_sizes(
    limit: int | None = None,
    trace_paths: int | None = None,
    min_chunks: int = 1,
    **sizes: int,
) -> tuple[list[int], int]:
    """Split ``sizes["paths"]`` into chunks of whole :data:`PATH_BLOCK` blocks that fit.

    The chunk is the largest run of blocks whose :func:`monte_carlo_bytes`, plus what the
    run keeps for every path, stays within ``limit`` (default
    ``ctabs.abstraction.mdp.default_memory_limit()``), and at most a ``min_chunks``-th of
    the blocks (so that many workers get one each). It depends on the sizes, the limit
    and ``min_chunks`` only; the chunking changes no number of the run.

    Returns
    -------
    sizes : list of int
        Paths per chunk, in order.
    estimate : int
        The estimated peak bytes with chunks of the first size.

    Raises
    ------
    MemoryLimitError
        When not even one block of paths fits, naming ``paths`` and ``substeps`` and the
        estimate.
    """
    if limit is None:
        from ctabs.abstraction.mdp import default_memory_limit

        limit = default_memory_limit()
    paths = int(sizes["paths"])
    horizon = int(sizes["horizon"])
    kept = _kept_bytes(paths, horizon, paths if trace_paths is None else int(trace_paths))

    def need(n: int) -> int:
        return monte_carlo_bytes(**{**sizes, "paths": n}) + kept

    n_blocks = -(-paths // PATH_BLOCK)
    first = min(paths, PATH_BLOCK)
    if need(first) > limit:
        est = need(paths) if paths > first else need(first)
        raise MemoryLimitError(
            f"paths/substeps: the closed-loop Monte Carlo with paths = {paths} and "
            f"substeps = {sizes['substeps']} over {horizon} periods needs about "
            f"{need(first) / 2**30:.4g} GiB ({need(first)} bytes) even in chunks of {first} "
            f"paths (about {est / 2**30:.4g} GiB in one), above the memory limit of "
            f"{limit / 2**30:.4g} GiB; lower paths or substeps",
            need(first),
            limit,
        )
    # lo blocks fit; find the most that do
    lo, hi = 1, min(n_blocks, MAX_CHUNK_BLOCKS, -(-n_blocks // max(1, min_chunks)))
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if need(min(paths, mid * PATH_BLOCK)) <= limit:
            lo = mid
        else:
            hi = mid - 1
    per = min(paths, lo * PATH_BLOCK)
    out = [per] * (paths // per)
    if paths % per:
        out.append(paths % per)
    return out, need(per)


def check_monte_carlo_memory(
    limit: int | None = None, trace_paths: int | None = None, **sizes: int
) -> int:
    """Refuse a Monte Carlo of which not even one chunk of :data:`PATH_BLOCK` paths fits
    in ``limit`` (default ``ctabs.abstraction.mdp.default_memory_limit()``); returns the estimated
    peak of the chunked run (:func:`chunk_sizes`).

    Raises
    ------
    MemoryLimitError
        Naming ``paths`` and ``substeps`` and the estimate.
    """
    return chunk_sizes(limit, trace_paths, **sizes)[1]


@dataclass
class MonteCarloPlan:
    """Everything a chunk of the Monte Carlo needs, fixed before any path runs.

    Picklable, so that chunks can run in other processes (``ctabs.app.distributed``). The
    chunk ``c`` covers paths ``starts[c] : starts[c] + sizes[c]`` and draws from the
    generators of the blocks ``block_seeds[starts[c] // PATH_BLOCK : ...]``.
    ``layout`` places every subsystem in the network's stacked vectors, ``stepper``
    integrates the concrete network over a sub-step (``method``); ``xi0``, ``xh0`` are the
    initial states per group and ``rep_g``, ``rep_local`` the recorded subsystem's group
    and index in it.
    """

    groups: list[GroupSpec]
    layout: NetworkLayout
    stepper: Stepper
    xi0: list[np.ndarray]
    xh0: list[np.ndarray]
    paths: int
    horizon: int
    tau: float
    substeps: int
    method: str
    kind: str
    seed: int | None
    n_record: int
    nu_sample_paths: int
    trace_paths: int
    representative: int
    rep_g: int
    rep_local: int
    sizes: list[int]
    starts: list[int]
    block_seeds: list[np.random.SeedSequence]
    estimate_bytes: int
    memory_limit: int | None = None

    @property
    def n_chunks(self) -> int:
        return len(self.sizes)

    @property
    def M(self) -> Any:
        """The coupling ``w = M ζ2`` (CSR)."""
        return self.layout.M

    @property
    def coupled(self) -> bool:
        """``D ≠ BH`` under a nonzero coupling: one network exponential."""
        return self.layout.coupled


def plan_monte_carlo(
    groups: Sequence[GroupSpec],
    M: sp.spmatrix,
    x0: Sequence[np.ndarray],
    x_hat0: Sequence[np.ndarray],
    *,
    tau: float,
    horizon: int,
    paths: int,
    seed: int | None = 0,
    substeps: int = 1,
    method: str = "exact",
    kind: str = "safety",
    n_record: int = 20,
    representative: int = 0,
    nu_sample_paths: int = 200,
    trace_paths: int | None = None,
    memory_limit: int | None = None,
    min_chunks: int = 1,
) -> MonteCarloPlan:
    """Validate the arguments of :func:`simulate_closed_loop`, discretize the closed
    loop and split the paths into chunks that fit ``memory_limit``, at least
    ``min_chunks`` of them where there are that many blocks of paths (one per worker
    thread of a cluster; the chunking changes no number)."""
    method = _v.choice(method, "method", ("exact", "euler"))
    kind = _v.choice(kind, "kind", ("safety", "reach_avoid", "automaton"))
    if kind == "automaton" and any(g.monitor is None for g in groups):
        raise InvalidArgumentError(
            "groups: kind 'automaton' needs a specification monitor in every group", "groups"
        )
    paths = _v.integer(paths, "paths", minimum=1)
    horizon = _v.horizon(horizon)
    substeps = _v.integer(substeps, "substeps", minimum=1)
    tau = _v.positive(tau, "tau")
    seed = _v.seed(seed)
    n_record = _v.integer(n_record, "n_record", minimum=0)
    nu_sample_paths = _v.integer(nu_sample_paths, "nu_sample_paths", minimum=0)
    min_chunks = _v.integer(min_chunks, "min_chunks", minimum=1)
    representative = _v.integer(representative, "representative", minimum=0)
    trace_paths = (
        paths if trace_paths is None else _v.integer(trace_paths, "trace_paths", minimum=0)
    )
    if memory_limit is not None:
        from ctabs.abstraction.mdp import _memory_limit

        memory_limit = _memory_limit(memory_limit)
    if len(x0) != len(x_hat0):
        raise InvalidArgumentError(
            f"x_hat0: {len(x_hat0)} abstract initial states for {len(x0)} subsystems", "x_hat0"
        )
    if representative >= len(x0):
        raise InvalidArgumentError(
            f"representative: need a subsystem index below {len(x0)}, got {representative}",
            "representative",
        )
    layout = NetworkLayout.build(groups, M, len(x0))
    sizes, estimate = chunk_sizes(
        memory_limit,
        trace_paths,
        min_chunks,
        paths=paths,
        horizon=horizon,
        substeps=substeps,
        n_states=layout.n_states,
        n_noise=layout.n_noise,
        n_coupling=layout.n_coupling,
        n_inputs=layout.n_inputs,
        n_subsystems=layout.n_subsystems,
        n_record=n_record,
        record_dim=layout.subsystems[representative].A.shape[0],
        nu_sample_paths=nu_sample_paths,
    )
    stepper = make_stepper(method, layout, [g.subsystem for g in groups], tau / substeps)
    xi0, xh0 = [], []
    for d, grp in zip(layout.groups, groups, strict=True):
        x0g = np.stack([np.asarray(x0[i], dtype=float) for i in d.members])
        xh0g = np.stack([np.asarray(x_hat0[i], dtype=float) for i in d.members])
        q, _, _ = grp.controller.quantize(xh0g)
        xi0.append(x0g)
        xh0.append(np.asarray(q, dtype=float))
    rep_g = int(layout.owner[representative])
    rep_local = int(np.nonzero(layout.groups[rep_g].members == representative)[0][0])
    # seed None: fresh entropy, drawn once here so that every chunk shares it
    block_seeds = np.random.SeedSequence(seed).spawn(-(-paths // PATH_BLOCK))
    return MonteCarloPlan(
        groups=list(groups),
        layout=layout,
        stepper=stepper,
        xi0=xi0,
        xh0=xh0,
        paths=paths,
        horizon=horizon,
        tau=tau,
        substeps=substeps,
        method=method,
        kind=kind,
        seed=seed,
        n_record=n_record,
        nu_sample_paths=nu_sample_paths,
        trace_paths=trace_paths,
        representative=representative,
        rep_g=rep_g,
        rep_local=rep_local,
        sizes=sizes,
        starts=np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int).tolist(),
        block_seeds=block_seeds,
        estimate_bytes=estimate,
        memory_limit=memory_limit,
    )


def _block_normal(plan: MonteCarloPlan, index: int) -> Normal:
    """Standard normals ``(paths of chunk index, *tail)``, each :data:`PATH_BLOCK` block of
    paths from its own stream (``plan.block_seeds``)."""
    start, Np = plan.starts[index], plan.sizes[index]
    b0 = start // PATH_BLOCK
    nb = -(-Np // PATH_BLOCK)
    gens = [np.random.default_rng(s) for s in plan.block_seeds[b0 : b0 + nb]]
    bsz = [min(PATH_BLOCK, Np - j * PATH_BLOCK) for j in range(nb)]

    def normal(tail: tuple[int, ...]) -> np.ndarray:
        if nb == 1:
            return gens[0].standard_normal((Np, *tail))
        return np.concatenate(
            [g.standard_normal((k, *tail)) for g, k in zip(gens, bsz, strict=True)]
        )

    return normal


def run_chunk(
    plan: MonteCarloPlan, index: int, progress: Callable[[int], Any] | None = None
) -> _Chunk:
    """Simulate chunk ``index`` of ``plan``: a pure function of its arguments.

    Parameters
    ----------
    plan : MonteCarloPlan
    index : int
    progress : callable, optional
        Called with 1 after each sampling period.
    """
    import time

    t_start = time.perf_counter()
    groups, layout, stepper = plan.groups, plan.layout, plan.stepper
    start, Np = plan.starts[index], plan.sizes[index]
    T, substeps = plan.horizon, plan.substeps
    normal = _block_normal(plan, index)
    xi = [np.broadcast_to(x, (Np, *x.shape)).copy() for x in plan.xi0]
    xh = [np.broadcast_to(x, (Np, *x.shape)).copy() for x in plan.xh0]
    monitor = make_monitor(plan.kind, groups, Np)
    rec = Recorder(
        groups,
        n_paths=Np,
        start=start,
        horizon=T,
        substeps=substeps,
        n_record=plan.n_record,
        nu_sample_paths=plan.nu_sample_paths,
        trace_paths=plan.trace_paths,
        rep_g=plan.rep_g,
        rep_local=plan.rep_local,
        n_hat=plan.xh0[plan.rep_g].shape[-1],
    )

    def outputs(C: Sequence[np.ndarray]) -> list[np.ndarray]:
        return [_mm(x, Cg) for x, Cg in zip(xi, C, strict=True)]

    C1 = [grp.subsystem.C1 for grp in groups]
    C2 = [grp.subsystem.C2 for grp in groups]

    def abstract_instant(g: int, inside: np.ndarray) -> np.ndarray:
        """Report group g's abstraction at the current instant; its outputs C1 P ξ̂."""
        rec.sink(inside)
        y_hat = _mm(xh[g], layout.groups[g].C1P)
        monitor.abstract(g, y_hat, inside)
        return y_hat

    def sampling_instant(k: int, y_hat: list[np.ndarray]) -> None:
        y = outputs(C1)
        rec.instant(k, y, y_hat, xi, xh)
        monitor.sample(k, y)
        monitor.substep(y)

    sunk = []
    y_hat = []
    for g, grp in enumerate(groups):
        inside0 = grp.controller.state_index(xh[g]) < grp.controller.grid.n_cells
        sunk.append(~inside0)
        y_hat.append(abstract_instant(g, inside0))
    sampling_instant(0, y_hat)
    rec.state(0, xi)

    for k in range(T):
        # the abstract inputs and the interface's part frozen over [kτ, (k+1)τ)
        nu_hat = []
        for g, grp in enumerate(groups):
            ix = grp.controller.state_index(xh[g])
            ix[sunk[g]] = grp.controller.grid.n_cells
            q = monitor.policy_state(g)
            nu_hat.append(
                grp.controller.abstract_input(k, ix)
                if q is None
                else grp.controller.abstract_input(k, ix, q)
            )
        w_hat = layout.coupling([_mm(xh[g], d.C2P) for g, d in enumerate(layout.groups)], Np)
        w_k = layout.coupling(outputs(C2), Np)
        frozen = [
            grp.interface.sampled_part(xi[g].copy(), xh[g], w_k[g], w_hat[g])
            for g, grp in enumerate(groups)
        ]
        for j in range(substeps):
            # w(t) = M ζ2(t) at the sub-step: needed by ν(t) (and by the Euler drift)
            w_t = layout.coupling(outputs(C2), Np) if j else w_k
            nus = concrete_inputs(groups, layout, xi, frozen, w_t)
            rec.inputs(k * substeps + j, nus)
            stepper.advance(xi, SubStep(frozen, nus, w_k, w_t), normal)
            rec.state(k * substeps + j + 1, xi)
            if j < substeps - 1 and monitor.reads_substeps:
                monitor.substep(outputs(C1))
        y_hat = []
        for g, grp in enumerate(groups):
            xh[g], inside = abstract_successor(grp.controller, xh[g], nu_hat[g], w_hat[g], normal)
            # once in the sink the MDP stays there
            sunk[g] |= ~inside
            y_hat.append(abstract_instant(g, ~sunk[g]))
        sampling_instant(k + 1, y_hat)
        if progress is not None:
            progress(1)

    return rec.finish(index, monitor.outcome(), time.perf_counter() - t_start)


def merge_chunks(
    plan: MonteCarloPlan, chunks: Sequence[_Chunk], seconds: float = 0.0
) -> SimulationResult:
    """Merge the chunks of ``plan`` (in any order) into one :class:`SimulationResult`.

    Exact: per-path arrays are concatenated in path order, minima and maxima reduced;
    the input percentiles come from the samples of the first ``nu_sample_paths`` paths
    of the run, whichever chunks hold them.
    """
    by = sorted(chunks, key=lambda c: c.index)
    if [c.index for c in by] != list(range(plan.n_chunks)):
        raise InvalidArgumentError(
            f"chunks: need one result for each of the {plan.n_chunks} chunks, got "
            f"{sorted(c.index for c in by)}",
            "chunks",
        )

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(c, name) for c in by], axis=0)

    groups = plan.groups
    T, substeps = plan.horizon, plan.substeps
    nu_stats = []
    n_nu = min(plan.nu_sample_paths, plan.paths)
    for g, grp in enumerate(groups):
        allnu = np.concatenate([c.nu_samples[g] for c in by], axis=0)
        pct = {}
        for pc in (0.1, 1, 5, 50, 95, 99, 99.9):
            pct[str(pc)] = np.percentile(allnu, pc, axis=0).tolist() if allnu.size else []
        nu_stats.append(
            {
                "members": int(len(grp.members)),
                "min": np.minimum.reduce([c.nu_min[g] for c in by]).tolist(),
                "max": np.maximum.reduce([c.nu_max[g] for c in by]).tolist(),
                "max_norm": max(c.nu_norm_max[g] for c in by),
                "percentiles": pct,
                "percentile_paths": n_nu,
            }
        )
    return SimulationResult(
        paths=plan.paths,
        horizon=T,
        tau=plan.tau,
        substeps=substeps,
        method=plan.method,
        seed=plan.seed,
        distance=cat("trace2"),
        distance_inf=cat("tracei"),
        concrete_ok=cat("concrete_ok"),
        concrete_ok_continuous=cat("concrete_ok_continuous"),
        abstract_ok=cat("abstract_ok"),
        abstract_sink=cat("abstract_sink"),
        in_X=cat("in_X"),
        times_fine=np.arange(T * substeps + 1) * (plan.tau / substeps),
        record_xi=cat("rec_xi"),
        record_x_hat=cat("rec_xh"),
        record_index=plan.representative,
        record_nu=cat("rec_nu"),
        nu_stats=nu_stats,
        seconds=seconds,
        distance_sup=cat("sup2"),
        distance_inf_sup=cat("supi"),
        chunks=plan.n_chunks,
        estimate_bytes=plan.estimate_bytes,
    )


def run_monte_carlo(
    plan: MonteCarloPlan, progress: Callable[[int], Any] | None = None
) -> SimulationResult:
    """Run the chunks of ``plan`` one after the other in this process and merge them."""
    import time

    t0 = time.perf_counter()
    chunks = [run_chunk(plan, c, progress) for c in range(plan.n_chunks)]
    return merge_chunks(plan, chunks, time.perf_counter() - t0)


@_interrupt.guarded
def simulate_closed_loop(
    groups: Sequence[GroupSpec],
    M: sp.spmatrix,
    x0: Sequence[np.ndarray],
    x_hat0: Sequence[np.ndarray],
    *,
    tau: float,
    horizon: int,
    paths: int,
    seed: int | None = 0,
    substeps: int = 1,
    method: str = "exact",
    kind: str = "safety",
    n_record: int = 20,
    representative: int = 0,
    nu_sample_paths: int = 200,
    trace_paths: int | None = None,
    memory_limit: int | None = None,
    progress: Callable[[int], Any] | None = None,
) -> SimulationResult:
    """Simulate the closed-loop network ``paths`` times over ``T_d = horizon`` periods.

    The paths run in chunks that fit ``memory_limit``, in order; each block of
    :data:`PATH_BLOCK` paths draws from its own generator (``SeedSequence(seed).spawn``),
    so the result depends on ``paths`` and ``seed`` only, not on the chunking.

    Parameters
    ----------
    groups : sequence of GroupSpec
        One per class of identical subsystems; their ``members`` partition 0..N-1.
    M : sparse matrix, (Σp_i, Σq2_i)
        Coupling ``w = M ζ2`` (``M̂ = M``, ``Con_2a``).
    x0, x_hat0 : sequence of ndarray
        Initial concrete and abstract states per subsystem (ξ̂(0) must be a cell centre
        or is quantized by Π).
    tau, horizon : float, int
        Sampling time τ and horizon T_d.
    paths, seed : int
        Number of Monte Carlo paths and the seed of the generators.
    substeps : int
        Sub-intervals per sampling period (exact at every sub-step; Euler–Maruyama step
        for ``method="euler"``).
    method : {"exact", "euler"}
    kind : {"safety", "reach_avoid", "automaton"}
        ``"automaton"``: every group carries a ``monitor`` (ctabs.control.automaton.SpecMonitor).
    n_record, representative : int
        How many paths (the first ones) of which subsystem to keep for the trajectory
        figure.
    nu_sample_paths : int
        Paths (the first ones) whose inputs ν(t) are kept for the percentiles (min/max
        use all paths).
    trace_paths : int, optional
        Paths (the first ones) whose distance traces over time are kept in
        ``distance``/``distance_inf``; default all. The sup over time of every path is
        kept in ``distance_sup``/``distance_inf_sup`` either way.
    memory_limit : int, optional
        Bytes the run may hold (default ``ctabs.abstraction.mdp.default_memory_limit()``): sets the
        chunk size.
    progress : callable, optional
        Called with 1 after each sampling period of each chunk.

    Returns
    -------
    SimulationResult

    Raises
    ------
    MemoryLimitError
        When not even one block of paths fits in ``memory_limit``.
    """
    import time

    t0 = time.perf_counter()
    plan = plan_monte_carlo(
        groups,
        M,
        x0,
        x_hat0,
        tau=tau,
        horizon=horizon,
        paths=paths,
        seed=seed,
        substeps=substeps,
        method=method,
        kind=kind,
        n_record=n_record,
        representative=representative,
        nu_sample_paths=nu_sample_paths,
        trace_paths=trace_paths,
        memory_limit=memory_limit,
    )
    res = run_monte_carlo(plan, progress)
    res.seconds = time.perf_counter() - t0
    return res
