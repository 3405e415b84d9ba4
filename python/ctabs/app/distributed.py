"""Run the pipeline's independent tasks on a Dask cluster (docs/distributed.md).

Only imported when a ``dask.distributed.Client`` is given (``ctabs.run_model(model,
client=...)``, ``ctabs run FILE --workers N`` or ``--scheduler ADDRESS``): the in-process
run never imports Dask.

Tasks are what is independent: the certificate of each distinct subsystem per mode, each
distinct subsystem's MDP build + value iteration + reachable ``||ν̂||``, the Monte Carlo's
chunks of paths, the closeness queries (each method's bound at ε, the inverse queries for
ε and κ̃) and the bound-vs-ε curves. The composition stays one step in the client. Every task is a
pure function of its arguments under a key fixed by the run, submitted with
``retries=2``: a task whose worker dies is run again elsewhere and gives the same result.

What comes back to the client is only what the run needs: per class a reference to its
policy, which the task wrote to the run's policy store (:mod:`ctabs.app.policy_store`, a
directory every worker and the client see; :func:`check_store` checks that before the
first task), and a few numbers; the MDP kernels and value arrays stay on the workers and
are dropped with their task. The Monte Carlo's plan carries the references, and a chunk
maps one class's policy row of one step at a time (:func:`policy_row_bytes`). Per Monte
Carlo chunk: two float64 and five flags per path, the distance traces of the first paths,
the recorded paths and input samples.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ctabs import _interrupt
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError

__all__ = [
    "automaton_states",
    "check_mdp_memory",
    "check_plan",
    "check_store",
    "connect",
    "local_cluster",
    "map_tasks",
    "mdp_task_bytes",
    "monte_carlo",
    "policy_bytes",
    "policy_row_bytes",
    "worker_budget",
]

#: Times a task is retried when its worker dies (Dask's ``retries``).
RETRIES = 2


def _require() -> Any:
    try:
        import dask.distributed as dd
    except ImportError as exc:  # pragma: no cover - the test extra installs it
        raise InvalidArgumentError(
            "client: distributed runs need Dask: pip install 'ctabs[distributed]'", "client"
        ) from exc
    return dd


def local_cluster(n_workers: int) -> tuple[Any, Any]:
    """A ``LocalCluster`` of ``n_workers`` worker processes (one thread each) and its
    client; close both when done (client first)."""
    if isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1:
        raise InvalidArgumentError(f"workers: need an int >= 1, got {n_workers!r}", "workers")
    dd = _require()
    # ":0": the scheduler's HTTP server on a free port (None still binds 8787, which a
    # second cluster on the machine would find taken)
    cluster = dd.LocalCluster(
        n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    return cluster, dd.Client(cluster)


def connect(address: str) -> Any:
    """A client of the running Dask scheduler at ``address`` (e.g. ``tcp://host:8786``)."""
    dd = _require()
    try:
        return dd.Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise InvalidArgumentError(
            f"scheduler: cannot reach a Dask scheduler at {address!r} ({exc})", "scheduler"
        ) from exc


def _workers(client: Any) -> dict[str, Any]:
    workers = client.scheduler_info().get("workers", {})
    if not workers:
        client.wait_for_workers(1, timeout=60)
        workers = client.scheduler_info().get("workers", {})
    if not workers:
        raise InvalidArgumentError("client: the Dask cluster has no workers", "client")
    return workers


def worker_threads(client: Any) -> int:
    """Threads of all the cluster's workers (tasks that can run side by side)."""
    return max(1, sum(max(1, int(w.get("nthreads") or 1)) for w in _workers(client).values()))


def worker_budget(client: Any, memory_limit: int | None = None) -> int:
    """Bytes one task may use: the smallest worker memory limit divided by its threads
    (tasks on one worker run side by side), at most ``memory_limit``. A worker without
    a limit counts as 80 % of this machine's memory."""
    from ctabs.abstraction.mdp import default_memory_limit

    per = []
    for w in _workers(client).values():
        limit = int(w.get("memory_limit") or 0) or default_memory_limit()
        per.append(limit // max(1, int(w.get("nthreads") or 1)))
    budget = min(per)
    return budget if memory_limit is None else min(budget, int(memory_limit))


def mdp_task_bytes(
    counts: Sequence[int],
    widths: Sequence[float],
    n_inputs: int,
    n_internal: int,
    noise_std: Sequence[float] | None,
    cutoff: float,
    horizon: int,
    n_q: int = 1,
) -> int:
    """Estimated peak bytes of one class's MDP task (build, value iteration, reachable
    ``||ν̂||``).

    The kernel stores per nonzero a float64 probability and a u32 column, per choice a
    u64 row offset; a choice's successors span, per axis, the cells within the Gaussian
    tail the cutoff keeps (``σ sqrt(2 ln(2/cutoff))`` either side, the whole axis without
    a cutoff) plus one, and one cell on an axis without noise. The reachability pass
    holds a SciPy copy of the kernel (int64 indices: 16 bytes per nonzero); the value
    iteration keeps ``T + 1`` float64 value rows and ``T`` policy rows, each ``n_q`` times
    for an automaton specification with ``n_q`` states (the product's values and
    policies), and the larger of the sparse engine's column layouts (16-bit offsets: 2
    bytes per nonzero, a u32 base, length and reach per choice, a dead-state flag per
    state; the shared stencils of grid kernels take 12 bytes per choice). An
    upper estimate for a dense kernel, not a measurement.
    """
    counts = [int(c) for c in counts]
    n_cells = math.prod(counts)
    sigma = [0.0] * len(counts) if noise_std is None else [float(s) for s in noise_std]
    support = 1
    for c, w, s in zip(counts, widths, sigma, strict=True):
        if s > 0 and cutoff > 0:
            k = math.sqrt(2.0 * math.log(2.0 / cutoff))
            support *= min(c, 2 * math.ceil(k * s / float(w)) + 2)
        elif s > 0:
            support *= c
    n_choices = n_cells * int(n_inputs) * int(n_internal) + 1
    nnz = n_choices * (support + 1)
    kernel = 12 * nnz + 8 * (n_choices + n_cells + 2)
    scipy_copy = 16 * nnz + 8 * n_choices
    n_states = n_cells + 1
    policy = 1 if n_inputs <= 1 << 8 else 2 if n_inputs <= 1 << 16 else 4
    vi = (8 * (horizon + 1) * n_states + policy * horizon * n_states) * int(n_q)
    offsets = 2 * nnz + 12 * n_choices + n_states
    return kernel + scipy_copy + vi + offsets


def automaton_states(model: Any) -> int:
    """States of the model's automaton (1 for safety and reach-avoid): the product's
    policies and values carry one layer per automaton state."""
    aut = getattr(getattr(model, "spec", None), "automaton", None)
    return 1 if aut is None else len(aut.states)


def _row_bytes(c: Any, n_q: int) -> int:
    """Bytes of one step of a class's policy: ``n_states × n_q`` entries in the smallest
    unsigned int that holds the input indices."""
    from ctabs.app.pipeline import _make_grid

    grid = c.grid if c.grid is not None else _make_grid(c.model)
    n_inputs = int(c.model.abstraction.inputs.shape[0])
    item = 1 if n_inputs <= 1 << 8 else 2 if n_inputs <= 1 << 16 else 4
    return item * (int(np.prod(np.asarray(grid.counts))) + 1) * int(n_q)


def policy_bytes(classes: Sequence[Any], horizon: int, n_q: int = 1) -> int:
    """Bytes of every class's policy (``T × n_states`` in the smallest unsigned int that
    holds the input indices, times the automaton's states for an automaton
    specification): what the run's policy store holds on disk. No process holds them
    all: the client and the Monte Carlo map the files (:func:`policy_row_bytes`)."""
    return sum(int(horizon) * _row_bytes(c, n_q) for c in classes)


def policy_row_bytes(classes: Sequence[Any], n_q: int = 1) -> int:
    """The most bytes of policy a Monte Carlo chunk has mapped at once: the largest
    class's row of one step (``n_states × n_q`` entries). A chunk maps one row at a time,
    reads the entries of the cells its paths are in and unmaps it; the pages it read stay
    in the page cache, which the kernel reclaims (they are clean copies of the file)."""
    return max((_row_bytes(c, n_q) for c in classes), default=0)


def _class_estimate(c: Any, horizon: int, n_internal: int, n_q: int = 1) -> int:
    from ctabs.app.pipeline import _make_grid

    ab = c.model.abstraction
    grid = c.grid if c.grid is not None else _make_grid(c.model)
    return mdp_task_bytes(
        np.asarray(grid.counts).tolist(),
        np.asarray(grid.widths, dtype=float).tolist(),
        int(ab.inputs.shape[0]),
        n_internal,
        None if ab.noise_std is None else np.asarray(ab.noise_std).tolist(),
        float(ab.cutoff),
        horizon,
        n_q,
    )


def check_mdp_memory(
    client: Any,
    classes: Sequence[Any],
    horizon: int,
    n_internal: dict[int, int] | None = None,
    memory_limit: int | None = None,
    n_q: int = 1,
) -> int:
    """Refuse a plan whose largest MDP task exceeds :func:`worker_budget`; returns the
    largest estimate (:func:`mdp_task_bytes`).

    Raises
    ------
    MemoryLimitError
        Naming the class, the estimate and the worker's budget.
    """
    budget = worker_budget(client, memory_limit)
    worst, which = 0, None
    for c in classes:
        ab = c.model.abstraction
        n_w = (n_internal or {}).get(c.index)
        if n_w is None:
            n_w = 1 if ab.w_points is None else int(np.asarray(ab.w_points).shape[0])
        need = _class_estimate(c, horizon, n_w, n_q)
        if need > worst:
            worst, which = need, c
    if which is not None and worst > budget:
        raise MemoryLimitError(
            f"client: the MDP task of class {which.index} (build, value iteration over "
            f"{horizon} steps, reachability) needs about {worst / 2**30:.4g} GiB "
            f"({worst} bytes), above the {budget / 2**30:.4g} GiB a worker has per task; "
            "use workers with more memory, fewer threads per worker or a coarser grid",
            worst,
            budget,
        )
    return worst


def check_plan(
    client: Any,
    model: Any,
    *,
    paths: int | None = None,
    simulate: bool = True,
    memory_limit: int | None = None,
) -> dict[str, int]:
    """The memory per task of a distributed run, checked before anything runs.

    Returns ``{"worker_budget", "mdp_task", "policies", "policy_mapped",
    "monte_carlo_chunk"}`` in bytes: ``policies`` is what the run's policy store holds
    on disk (:func:`policy_bytes`; no process holds it), a Monte Carlo task maps at most
    one class's policy row at a time (``policy_mapped``, :func:`policy_row_bytes`) and
    holds its chunk of paths, sized to fit what that row leaves of the budget.

    Raises
    ------
    MemoryLimitError
        When an MDP task, or one policy row and one Monte Carlo chunk of the smallest
        size, would not fit a worker (the message names the estimate; the row is
        smaller than the MDP task that wrote it).
    """
    from ctabs.app.pipeline import _classes, _monte_carlo_sizes
    from ctabs.simulation.simulate import chunk_sizes

    budget = worker_budget(client, memory_limit)
    classes = _classes(model)
    T = model.spec.horizon
    n_q = automaton_states(model)
    out = {
        "worker_budget": budget,
        "mdp_task": check_mdp_memory(client, classes, T, None, budget, n_q),
    }
    out["policies"] = policy_bytes(classes, T, n_q)
    out["policy_mapped"] = policy_row_bytes(classes, n_q)
    out["monte_carlo_chunk"] = 0
    if simulate:
        # below the MDP task's estimate, which holds the whole policy: it fits
        row = out["policy_mapped"]
        sizes = _monte_carlo_sizes(model, paths)
        out["monte_carlo_chunk"] = chunk_sizes(budget - row, **sizes)[1]
    return out


def check_store(client: Any, store: Any) -> None:
    """Refuse a policy store that a worker cannot see, before the first task.

    The client writes a token file into ``store`` (a
    :class:`~ctabs.app.policy_store.PolicyStore`); every worker must read it back and be
    able to create a file there.

    Raises
    ------
    InvalidArgumentError
        Naming ``store``, the directory and the first worker that cannot see it.
    """
    from ctabs.app.policy_store import see_store

    token = store.write_token()
    _workers(client)
    seen = client.run(see_store, str(store.path), token)
    for addr in sorted(seen):
        why = seen[addr]
        if why is not None:
            raise InvalidArgumentError(
                f"store: the worker {addr} cannot see the policy store {store.path}: {why}; "
                "give a store on a path that every worker and the client see (a shared "
                "file system), e.g. ctabs run FILE --store DIR",
                "store",
            )


def _identity(x: Any) -> Any:
    return x


def _shared(client: Any, obj: Any, name: str) -> Any:
    """A future holding ``obj`` for the tasks that share it: a task whose argument is
    ``obj`` (key ``ctabs-shared-<name>``), not ``client.scatter``. Scattered data has no
    recipe, so a worker that dies with it can leave its dependents cancelled
    (dask/distributed#3149); a task the scheduler can run again."""
    import warnings

    with warnings.catch_warnings():
        # a large argument (the Monte Carlo plan) is meant to travel in the task
        warnings.filterwarnings("ignore", message=".*[Ll]arge.*")
        return client.submit(_identity, obj, key=f"ctabs-shared-{name}", pure=False)


def _call(fn: Callable[..., Any], errors: Any, *args: Any) -> Any:
    """``fn(*args)``, returning an exception of the types ``errors`` instead of raising
    it (a deterministic failure: retrying it would fail the same way)."""
    if errors is None:
        return fn(*args)
    try:
        return fn(*args)
    except errors as exc:
        return exc


def map_tasks(
    client: Any,
    fn: Callable[..., Any],
    args: Sequence[tuple[Any, ...]],
    bar: Any,
    name: str,
    errors: Any = None,
) -> list[Any]:
    """``[fn(*a) for a in args]`` as tasks on ``client``, in order.

    Arguments shared by several tasks (the same object) become one task each
    (:func:`_shared`), so a worker fetches and deserializes them once and its tasks share
    them. Each task has the key ``ctabs-<name>-<k>-<run>`` and ``retries=2``; ``bar``
    counts the finished tasks. With ``errors`` (exception types) a task that raises one
    returns it instead. Ctrl-C cancels the tasks and re-raises.
    """
    dd = _require()
    if not args:
        return []
    run = uuid.uuid4().hex[:12]
    seen: dict[int, tuple[Any, int]] = {}
    for a in args:
        for v in a:
            if not isinstance(v, int | float | str | bool | type(None)):
                obj, n = seen.get(id(v), (v, 0))
                seen[id(v)] = (obj, n + 1)
    shared_f = {
        key: _shared(client, obj, f"{name}-{j}-{run}")
        for j, (key, (obj, n)) in enumerate(seen.items())
        if n > 1
    }
    futures: list[Any] = []
    try:
        for i, a in enumerate(args):
            call = [shared_f.get(id(v), v) for v in a]
            futures.append(
                client.submit(
                    _call, fn, errors, *call, key=f"ctabs-{name}-{i}-{run}", retries=RETRIES
                )
            )
        for _ in dd.as_completed(futures):
            bar.update(1)
            _interrupt.check()
        return list(client.gather(futures))
    except KeyboardInterrupt:
        client.cancel(futures + list(shared_f.values()), force=True)
        raise


def monte_carlo(client: Any, plan: Any, bar: Any) -> Any:
    """The chunks of a :class:`~ctabs.simulation.simulate.MonteCarloPlan` as tasks, merged exactly
    (:func:`~ctabs.simulation.simulate.merge_chunks`): the same result as in this process."""
    from ctabs.simulation.simulate import merge_chunks, run_chunk

    dd = _require()
    run = uuid.uuid4().hex[:12]
    plan_f = _shared(client, plan, f"mc-{run}")
    futures: list[Any] = []
    try:
        futures = [
            client.submit(run_chunk, plan_f, c, key=f"ctabs-mc-{c}-{run}", retries=RETRIES)
            for c in range(plan.n_chunks)
        ]
        for _ in dd.as_completed(futures):
            bar.update(1)
            _interrupt.check()
        chunks = client.gather(futures)
    except KeyboardInterrupt:
        client.cancel([*futures, plan_f], force=True)
        raise
    return merge_chunks(plan, chunks)
