"""Distributed benchmark (see benches/README.md, section "Distributed").

A heterogeneous network of distinct 2-D subsystems, run in this process and on a Dask
``LocalCluster`` of worker processes, with the per-task cost breakdown and the on-paper
estimate for a larger network on a larger cluster:

    python benches/bench_distributed.py                              # 200 classes, ~10^5 cells
    python benches/bench_distributed.py --classes 20 --cells 1e4     # smoke check
    python benches/bench_distributed.py --json out.json --repeat 3

Subsystem i: ``dξ = (A_i ξ + ν) dt + G dW`` with ``A_i = [[-a_i, w_i], [-w_i, -a_i]]``
(a_i, w_i distinct per i, so every subsystem is its own class), fully actuated (B = I),
no internal signals (D̃ = 0, the abstractions decouple), X = X̂ = [-1, 1]², a grid of
about ``--cells`` cells, 9 inputs (the whole-cell shifts {-1, 0, 1}²), abstraction noise
σ = 0.3 η per axis with cutoff 1e-9, safety of [-0.9, 0.9]² for ``--horizon`` steps.

Per-task costs come from a third, instrumented in-process run: each task function is
wrapped to time it and to measure the bytes it moves by pickling (protocol 5, as Dask
does) its arguments and its result. Arguments shared by several tasks of a stage (the
model, the Monte Carlo plan, a closeness) reach each worker once and are counted
apart ("shared"). No number of the run depends on the instrumentation.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import platform
import re
import statistics
import sys
import time
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SIGMA_CELLS = 0.3
CUTOFF = 1e-9
N_INPUTS = 9


def model_text(classes: int, cells: float, horizon: int, paths: int) -> str:
    """The benchmark network as model-file text (``classes`` distinct subsystems)."""
    n = max(2, round(math.sqrt(cells)))
    eta = 2.0 / n
    over = []
    for i in range(classes):
        a = 0.5 + i / classes
        w = 0.2 + 0.3 * ((i * 7919) % classes) / classes
        over.append(
            f"[[network.override]]\nindex = {i}\nA = [[{-a:.9g}, {w:.9g}], [{-w:.9g}, {-a:.9g}]]\n"
        )
    return f"""
[model]
name = "hetero2d"
[options]
tau = 0.1
[subsystems.s]
A = [[-1.0, 0.2], [-0.2, -1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
C1 = [[1.0, 0.0], [0.0, 1.0]]
G = [[0.05, 0.0], [0.0, 0.05]]
X = {{ lower = [-1.0, -1.0], upper = [1.0, 1.0] }}
X_hat = {{ lower = [-1.0, -1.0], upper = [1.0, 1.0] }}
x0 = [0.1, -0.1]
[network]
members = [{{ template = "s", count = {classes} }}]
[abstraction]
counts = [{n}, {n}]
inputs = {{ max = [{eta:.17g}, {eta:.17g}] }}
noise_std = [{SIGMA_CELLS * eta:.17g}, {SIGMA_CELLS * eta:.17g}]
cutoff = {CUTOFF:g}
[certificate]
kappa_tilde = 10.0
[spec]
safe = {{ lower = [-0.9, -0.9], upper = [0.9, 0.9] }}
horizon = {horizon}
eps = 0.3
[simulation]
paths = {paths}
seed = 1
substeps = 1
plot_paths = 5
""" + "".join(over)


def load(classes: int, cells: float, horizon: int, paths: int) -> Any:
    from ctabs.app.modelfile import parse_model

    return parse_model(tomllib.loads(model_text(classes, cells, horizon, paths)), "hetero2d")


def numbers(d: dict[str, Any]) -> dict[str, Any]:
    """results.json without timings and host fields (what two identical runs share)."""
    d = {k: v for k, v in d.items() if k not in ("timings", "provenance")}
    if "monte_carlo" in d:
        d["monte_carlo"] = {k: v for k, v in d["monte_carlo"].items() if k != "seconds"}
    d["classes"] = [
        {k: v for k, v in c.items() if k not in ("seconds_build", "seconds_value_iteration")}
        for c in d["classes"]
    ]
    return d


#: Pickled bytes of a :class:`ctabs.app.policy_store.PolicyRef` (path, shape, dtype, sizes),
#: about; a path of 100 characters.
REF_BYTES = 250


def _size(obj: Any) -> int:
    return len(pickle.dumps(obj, protocol=5))


class _Recorder:
    """Wraps task functions: per call its seconds, its result's pickled size and the ids
    and sizes of its arguments (to tell shared arguments from per-task ones)."""

    def __init__(self) -> None:
        self.calls: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.arg_size: dict[int, int] = {}
        self._keep: list[Any] = []  # keeps the arguments alive: their ids stay unique

    def wrap(self, stage: Any, fn: Any) -> Any:
        def wrapped(*args: Any, **kw: Any) -> Any:
            t0 = time.perf_counter()
            out = fn(*args, **kw)
            dt = time.perf_counter() - t0
            ids = []
            for a in args:
                if not isinstance(a, int | float | str | bool | type(None)):
                    if id(a) not in self.arg_size:
                        self.arg_size[id(a)] = _size(a)
                        self._keep.append(a)
                    ids.append(id(a))
            small = sum(
                _size(a) for a in args if isinstance(a, int | float | str | bool | type(None))
            )
            name = stage(args) if callable(stage) else stage
            self.calls[name].append(
                {"seconds": dt, "ids": ids, "small": small, "result": _size(out), "out": out}
            )
            return out

        return wrapped

    def table(self) -> dict[str, dict[str, Any]]:
        """Per stage: tasks, median seconds, median bytes to the worker (per-task
        arguments) and back (the result), and the shared bytes (sent once per worker)."""
        out = {}
        for name, calls in self.calls.items():
            count: dict[int, int] = defaultdict(int)
            for c in calls:
                for i in set(c["ids"]):
                    count[i] += 1
            shared = {i for i, n in count.items() if n > 1 and len(calls) > 1}
            to_worker = [
                c["small"] + sum(self.arg_size[i] for i in c["ids"] if i not in shared)
                for c in calls
            ]
            out[name] = {
                "tasks": len(calls),
                "seconds_median": statistics.median(c["seconds"] for c in calls),
                "seconds_total": sum(c["seconds"] for c in calls),
                "bytes_to_worker_median": int(statistics.median(to_worker)),
                "bytes_to_client_median": int(statistics.median(c["result"] for c in calls)),
                "bytes_shared": sum(self.arg_size[i] for i in shared),
            }
        return out


def instrumented_run(model: Any) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """One in-process run with every task function wrapped (see :class:`_Recorder`)."""
    import ctabs
    import ctabs.app.pipeline as pl
    import ctabs.simulation.simulate as sim

    rec = _Recorder()
    saved = (pl._synthesize, pl._solve_class, pl._query, sim.run_chunk)
    pl._synthesize = rec.wrap(lambda a: f"certificate ({a[2]})", pl._synthesize)
    pl._solve_class = rec.wrap("mdp", pl._solve_class)
    pl._query = rec.wrap(lambda a: f"closeness query: {a[0]}", pl._query)
    sim.run_chunk = rec.wrap("monte carlo chunk", sim.run_chunk)
    from ctabs.app.policy_store import PolicyStore

    store = PolicyStore.temporary_in()
    try:
        # with a store, as a distributed run: the MDP tasks return references and the
        # Monte Carlo's plan carries no policy
        res = ctabs.run_model(model, store=store)
    finally:
        pl._synthesize, pl._solve_class, pl._query, sim.run_chunk = saved
    table = rec.table()
    # the MDP task's parts, from the seconds it reports
    mdp = rec.calls["mdp"]
    for part, key in (
        ("mdp: build", "seconds_build"),
        ("mdp: value iteration", "seconds_value_iteration"),
        ("mdp: reachable ν̂", "seconds_reachable"),
    ):
        table[part] = {
            "tasks": len(mdp),
            "seconds_median": statistics.median(c["out"][key] for c in mdp),
            "seconds_total": sum(c["out"][key] for c in mdp),
        }
    facts = {
        "nnz_median": int(statistics.median(c["out"]["mdp"]["nnz"] for c in mdp)),
        "n_states_median": int(statistics.median(c["out"]["mdp"]["n_states"] for c in mdp)),
        "policy_bytes_median": int(statistics.median(c["out"]["policy"].nbytes for c in mdp)),
        "paths": int(res.simulation.paths),
        "chunks": int(res.simulation.chunks),
        "chunk_paths": int(max(len(c["out"].sup2) for c in rec.calls["monte carlo chunk"])),
    }
    return table, facts


def timed(model: Any, client: Any = None) -> tuple[float, dict[str, Any]]:
    import ctabs

    t0 = time.perf_counter()
    res = ctabs.run_model(model, client=client)
    return time.perf_counter() - t0, res.to_dict()


def on_paper(
    table: dict[str, dict[str, Any]],
    *,
    cells_measured: int,
    nnz_measured: int,
    horizon: int,
    classes: int = 10_000,
    cells: int = 1_000_000,
    workers: int = 100,
    paths: int = 100_000,
    worker_memory: int = 16 * 2**30,
) -> dict[str, Any]:
    """The same model at ``classes`` distinct subsystems of ``cells`` cells each on
    ``workers`` single-threaded workers, from the measured per-task costs.

    Scaling assumptions: the certificate does not depend on the grid (a 2-D SDP); the MDP
    build, the value iteration and the reachable-ν̂ pass are linear in the kernel's
    nonzeros times the horizon, and the nonzeros in the cells (the same σ/η); a Monte
    Carlo path costs in proportion to the network's size (subsystems), at the measured
    cost per path and subsystem. Memory per worker: :func:`ctabs.app.distributed.mdp_task_bytes`
    for one MDP task, and the Monte Carlo chunk's estimate (``chunk_sizes``) plus one
    class's policy row of one step, the most a chunk maps at once (the policies are in the
    run's store, docs/distributed.md). The plan sent to each worker: the measured plan
    without its policies, per class, plus a reference (:data:`REF_BYTES`) per class.
    """
    from ctabs.app.distributed import mdp_task_bytes
    from ctabs.simulation.simulate import PATH_BLOCK, chunk_sizes

    n = round(math.sqrt(cells))
    eta = 2.0 / n
    mdp_bytes = mdp_task_bytes(
        [n, n], [eta, eta], N_INPUTS, 1, [SIGMA_CELLS * eta] * 2, CUTOFF, horizon
    )
    scale = cells / cells_measured  # nonzeros per cell are the same at the same σ/η
    nnz = nnz_measured * scale
    n_states = n * n + 1
    policy_bytes = horizon * n_states  # uint8: 9 inputs
    policies = classes * policy_bytes
    row = n_states  # one step of one class's policy: what a chunk maps at once
    sizes = dict(
        paths=paths,
        horizon=horizon,
        substeps=1,
        n_states=2 * classes,
        n_noise=2 * classes,
        n_coupling=0,
        n_inputs=2 * classes,
        n_subsystems=classes,
        n_record=5,
        record_dim=2,
    )
    # the chunk in what one mapped policy row leaves of the worker, at most a
    # workers-th of the blocks (as run_model chunks on a cluster of single-threaded workers)
    chunk_paths, chunk_bytes = chunk_sizes(worker_memory - row, 10_000, workers, **sizes)
    mc = table["monte carlo chunk"]
    mc_per_path_sub = mc["seconds_total"] / (mc["paths"] * mc["subsystems"])
    cert_s = (
        table["certificate (sound)"]["seconds_median"]
        + table["certificate (paper)"]["seconds_median"]
    )
    mdp_s = table["mdp"]["seconds_median"] * scale
    mc_s = [mc_per_path_sub * p * classes for p in chunk_paths]
    tasks = {
        "certificates": 2 * classes,
        "mdp": classes,
        "monte_carlo_chunks": len(chunk_paths),
    }
    # greedy list scheduling of equal tasks: ceil(tasks / workers) rounds per stage
    wall = (
        math.ceil(classes / workers) * cert_s
        + math.ceil(classes / workers) * mdp_s
        + math.ceil(len(chunk_paths) / workers) * max(mc_s)
    )
    # chunks of one block of paths each (the chunking changes no number): all workers busy
    n_blocks = -(-paths // PATH_BLOCK)
    wall_blocks = (
        math.ceil(classes / workers) * (cert_s + mdp_s)
        + math.ceil(n_blocks / workers) * mc_per_path_sub * PATH_BLOCK * classes
    )
    mdp_back = REF_BYTES + 200  # the policy's reference and a few numbers
    # the measured plan less its policies, per class (interfaces, grids, initial states)
    per_class = (mc["bytes_shared"] - mc["policy_bytes"]) / mc["subsystems"]
    plan = classes * (per_class + REF_BYTES)
    moved = {
        "mdp_results_to_client": classes * mdp_back,
        "policies_to_store": policies,
        "plan_to_each_worker": plan,
        "plan_to_all_workers": workers * plan,
        # a chunk reads a page of each class's row per path and step at most
        "store_reads_per_chunk_max": min(policies, horizon * chunk_paths[0] * classes * 4096),
        "chunk_results_to_client": paths * (mc["bytes_to_client_per_path"]),
    }
    return {
        "classes": classes,
        "cells": cells,
        "workers": workers,
        "paths": paths,
        "horizon": horizon,
        "worker_memory": worker_memory,
        "tasks": tasks,
        "nnz_per_mdp": nnz,
        "memory_mdp_task": mdp_bytes,
        "memory_policies": policies,
        "memory_mc_chunk": chunk_bytes,
        "memory_policy_mapped": row,
        "memory_mc_worker": chunk_bytes + row,
        "mc_fits_worker": chunk_bytes + row <= worker_memory,
        "memory_mdp_stage_fits_worker": mdp_bytes <= worker_memory,
        "mc_chunk_paths": chunk_paths[0],
        "bytes_moved": moved,
        "seconds_certificate_pair": cert_s,
        "seconds_mdp": mdp_s,
        "seconds_mc_chunk": max(mc_s),
        "wall_seconds": wall,
        "wall_seconds_block_chunks": wall_blocks,
    }


def _b(x: float) -> str:
    """Bytes, human-readable (binary units)."""
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(x) >= k:
            return f"{x / k:.3g} {unit}"
    return f"{x:.0f} B"


def _stage_table(out: dict[str, Any]) -> list[str]:
    """Per-stage seconds (results.json ``timings``), medians over the timed runs."""
    runs_in, runs_d = out.get("in_process_stages") or [], out.get("distributed_stages") or []
    if not runs_in or not runs_d:
        return []
    names = [k for k in runs_in[0] if all(k in r for r in runs_in + runs_d)]
    L = [
        "",
        f"| stage (results.json `timings`) | in-process median s | `--workers {out['workers']}` "
        "median s | ratio |",
        "|---|---|---|---|",
    ]
    for k in names:
        a = statistics.median(r[k] for r in runs_in)
        b = statistics.median(r[k] for r in runs_d)
        L.append(f"| {k} | {a:.3g} | {b:.3g} | {a / b if b > 0 else math.inf:.2f}× |")
    return L


def markdown(out: dict[str, Any]) -> str:
    """The tables of benches/README.md ("Distributed") from a result of this script."""
    L = [
        "| run | median (s) | runs (s) |",
        "|---|---|---|",
        f"| in-process | {out['in_process_median']:.1f} | "
        + ", ".join(f"{t:.1f}" for t in out["in_process_seconds"])
        + " |",
        f"| `--workers {out['workers']}` | {out['distributed_median']:.1f} | "
        + ", ".join(f"{t:.1f}" for t in out["distributed_seconds"])
        + " |",
        "",
        f"Ratio in-process / {out['workers']} workers: **{out['ratio']:.2f}×**; identical "
        f"numbers: {out['identical_numbers']}. Load average before / after: "
        + " / ".join(f"{v[0]:.1f}" for v in (out["load_average_before"], out["load_average_after"]))
        + ".",
    ]
    L += _stage_table(out)
    L += [
        "",
        "| task | tasks | median s | total s | to worker (median) | to client (median) "
        "| shared, once per worker |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in out["per_task"].items():
        L.append(
            f"| {name} | {r['tasks']} | {r['seconds_median']:.3g} | {r['seconds_total']:.3g} | "
            + (
                f"{_b(r['bytes_to_worker_median'])} | {_b(r['bytes_to_client_median'])} | "
                f"{_b(r['bytes_shared'])} |"
                if "bytes_to_worker_median" in r
                else "(in the mdp task) | | |"
            )
        )
    p = out["on_paper"]
    mv = p["bytes_moved"]
    L += [
        "",
        f"| on paper: {p['classes']} classes × {p['cells']:.0e} cells, {p['workers']} workers "
        f"of {_b(p['worker_memory'])}, H = {p['horizon']}, {p['paths']} paths | |",
        "|---|---|",
        f"| tasks | {p['tasks']['certificates']} certificates, {p['tasks']['mdp']} MDP tasks, "
        f"{p['tasks']['monte_carlo_chunks']} Monte Carlo chunks of {p['mc_chunk_paths']} paths |",
        f"| nonzeros per MDP | {p['nnz_per_mdp']:.3g} |",
        f"| memory: one MDP task (`mdp_task_bytes`) | {_b(p['memory_mdp_task'])} |",
        f"| policies (on disk, in the store; no process holds them) | {_b(p['memory_policies'])} |",
        f"| memory: one Monte Carlo chunk (`chunk_sizes`) + one mapped policy row | "
        f"{_b(p['memory_mc_chunk'])} + {_b(p['memory_policy_mapped'])} |",
        f"| bytes moved: MDP results (references) to the client | "
        f"{_b(mv['mdp_results_to_client'])} |",
        f"| bytes moved: policies written to the store | {_b(mv['policies_to_store'])} |",
        f"| bytes moved: the plan to every worker | {_b(mv['plan_to_all_workers'])} |",
        f"| bytes read from the store per chunk (at most) | "
        f"{_b(mv['store_reads_per_chunk_max'])} |",
        f"| bytes moved: chunk results to the client | {_b(mv['chunk_results_to_client'])} |",
        f"| seconds: certificate pair / MDP task / Monte Carlo chunk | "
        f"{p['seconds_certificate_pair']:.3g} / {p['seconds_mdp']:.3g} / "
        f"{p['seconds_mc_chunk']:.3g} |",
        f"| expected wall time (chunks as run_model sizes them) | {p['wall_seconds']:.0f} s |",
        f"| expected wall time (chunks of one block of 256 paths) | "
        f"{p['wall_seconds_block_chunks']:.0f} s |",
    ]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--classes", type=int, default=200)
    ap.add_argument("--cells", type=float, default=1e5)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--paths", type=int, default=32768)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--timed-from",
        type=Path,
        default=None,
        help="take the timed runs from the log of an earlier run; run the rest",
    )
    ap.add_argument(
        "--markdown", type=Path, default=None, help="print the README tables of a result JSON"
    )
    a = ap.parse_args(argv)
    if a.markdown is not None:
        print(markdown(json.loads(a.markdown.read_text())))
        return 0

    import ctabs
    from ctabs.app.distributed import local_cluster

    model = load(a.classes, a.cells, a.horizon, a.paths)
    load0 = os.getloadavg()
    print(f"{a.classes} classes, {a.cells:g} cells, H = {a.horizon}, {a.paths} paths", flush=True)

    t_in, t_dist, ref, same = [], [], None, True
    stages_in: list[dict[str, float]] = []
    stages_dist: list[dict[str, float]] = []
    if a.timed_from is not None:
        # the timed runs of an earlier, interrupted run of this script (its printed log)
        text = a.timed_from.read_text()
        t_in = [float(x) for x in re.findall(r"^in-process: ([0-9.]+) s", text, re.M)]
        found = re.findall(r"^\d+ workers: ([0-9.]+) s \(identical numbers: (\w+)\)", text, re.M)
        t_dist = [float(x) for x, _ in found]
        same = all(f == "True" for _, f in found)
    for _ in range(a.repeat if a.timed_from is None else 0):
        t, ref = timed(model)
        t_in.append(t)
        stages_in.append(ref["timings"])
        print(f"in-process: {t:.2f} s", flush=True)
    cluster, client = local_cluster(a.workers)
    try:
        # imported before the clock starts
        worker_ctabs = sorted(set(client.run(lambda: __import__("ctabs").__file__).values()))
        for _ in range(a.repeat if a.timed_from is None else 0):
            t, got = timed(model, client)
            t_dist.append(t)
            stages_dist.append(got["timings"])
            same = same and numbers(got) == numbers(ref)
            print(f"{a.workers} workers: {t:.2f} s (identical numbers: {same})", flush=True)
        from ctabs.app.distributed import check_plan

        plan = check_plan(client, model)
    finally:
        client.close()
        cluster.close()
    load1 = os.getloadavg()

    table, facts = instrumented_run(model)
    mc = table["monte carlo chunk"]
    mc["paths"] = facts["paths"]
    mc["subsystems"] = a.classes
    mc["bytes_to_client_per_path"] = mc["bytes_to_client_median"] / facts["chunk_paths"]
    mc["policy_bytes"] = 0  # the plan was measured with a store: it holds no policy
    cells_measured = facts["n_states_median"] - 1
    paper = on_paper(
        table, cells_measured=cells_measured, nnz_measured=facts["nnz_median"], horizon=a.horizon
    )
    out = {
        "command": "python benches/bench_distributed.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "ctabs": ctabs.__version__,
            "ctabs_path": ctabs.__file__,
            "worker_ctabs_path": worker_ctabs,
        },
        "timed_from": None if a.timed_from is None else str(a.timed_from),
        "load_average_before": load0,
        "load_average_after": load1,
        "classes": a.classes,
        "cells": cells_measured,
        "horizon": a.horizon,
        "paths": a.paths,
        "workers": a.workers,
        "in_process_seconds": t_in,
        "distributed_seconds": t_dist,
        "in_process_median": statistics.median(t_in),
        "distributed_median": statistics.median(t_dist),
        "ratio": statistics.median(t_in) / statistics.median(t_dist),
        "identical_numbers": same,
        "in_process_timings": None if ref is None else ref["timings"],
        # results.json's per-stage seconds of every timed run (the stages of run_model)
        "in_process_stages": stages_in,
        "distributed_stages": stages_dist,
        "plan": plan,
        "facts": facts,
        "per_task": table,
        "on_paper": paper,
    }
    print(json.dumps({k: v for k, v in out.items() if k != "per_task"}, indent=1, default=str))
    for name, row in table.items():
        print(f"{name:32s} {json.dumps(row)}")
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
