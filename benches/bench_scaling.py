"""Scaling benchmarks (see benches/README.md, section "Scale").

Every measurement runs in its own subprocess, so its peak memory (``ru_maxrss``) is its own.

    python benches/bench_scaling.py grid3d [--sizes 1e5,1e6,1e7,1e8] [--horizon 50]
    python benches/bench_scaling.py small    # structured vs sparse vs Storm, where they fit
    python benches/bench_scaling.py rooms    # room temperature: monolithic vs compositional
    python benches/bench_scaling.py ring [--sizes 10,100,1000,10000,100000]
    python benches/bench_scaling.py all

Workload of ``grid3d``/``small``: the unit cube, n cells per axis, 27 inputs = the whole-cell
shifts {-1, 0, 1}^3, σ = 0.6 η per axis (with cutoff 1e-12 each 1-D row keeps ±4 cells, a
9×9×9 stencil), safety of the box [0.1, 0.9]^3, horizon 50. "Cell updates" = states ×
inputs × steps; "nnz/s" = the stored kernel's nonzeros (counted by build_mdp even when it is
not stored) × steps / time, i.e. the rate the sparse engine would need to match.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SIGMA_CELLS = 0.6
CUTOFF = 1e-12


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _cube(n: int):
    import ctabs

    grid = ctabs.Grid(np.zeros(3), np.ones(3), counts=np.full(3, n))
    eta = grid.widths
    inputs = np.array(list(itertools.product([-1, 0, 1], repeat=3)), float) * eta
    axis = (np.arange(n) + 0.5) / n
    inside = (axis > 0.1) & (axis < 0.9)
    safe = np.append((inside[:, None, None] & inside[None, :, None] & inside).ravel(), False)
    return grid, inputs, SIGMA_CELLS * eta, safe


def _median(f, repeat: int):
    ts, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


# ---------------------------------------------------------------- children (one per run)


def child_grid3d(n: int, horizon: int, keep: str, repeat: int) -> dict:
    import ctabs
    from ctabs.abstraction import _structured

    grid, inputs, sigma, safe = _cube(n)
    t = time.perf_counter()
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=CUTOFF, materialize=False)
    t_plan = time.perf_counter() - t
    # plan_info builds the engine's plan, which every value iteration below reuses
    t = time.perf_counter()
    info = _structured.plan_info(mdp.structure)
    t_structured_plan = time.perf_counter() - t
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    t_vi, (values, policy) = _median(
        lambda: _structured.value_iteration(mdp.structure, safe, None, horizon, keep=keep),
        repeat,
    )
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime) / repeat
    N = grid.n_cells
    centre = int(grid.index_of(np.full((1, 3), 0.5))[0])
    return {
        "n": n,
        "states": N + 1,
        "nnz_equiv": mdp.nnz,
        "classes": info["n_classes"],
        "separable_max": info["separable_max"],
        "t_plan": t_plan,
        "t_structured_plan": t_structured_plan,
        "t_vi": t_vi,
        "cpu_s": cpu,
        "load": os.getloadavg()[0],
        "cell_updates_per_s": N * 27 * horizon / t_vi,
        "state_steps_per_s": N * horizon / t_vi,
        "nnz_per_s": mdp.nnz * horizon / t_vi,
        "keep": keep,
        "v0_centre": float(values[0][centre]),
        "repeat": repeat,
        "peak_gib": _rss_gib(),
    }


def _storm_time(mdp, safe, horizon: int, tmp: Path) -> tuple[float, float, np.ndarray]:
    import stormpy

    path = tmp / "m.drn"
    t = time.perf_counter()
    mdp.to_drn(path, safe=safe)
    model = stormpy.build_model_from_drn(str(path))
    t_load = time.perf_counter() - t
    prop = stormpy.parse_properties(f'Pmin=? [F<={horizon} !"safe"]')[0]
    t = time.perf_counter()
    res = stormpy.model_checking(model, prop, only_initial_states=False)
    t_check = time.perf_counter() - t
    path.unlink()
    return t_load, t_check, 1.0 - np.array(res.get_value_vector())


def child_small(n: int, horizon: int, engines: str, repeat: int) -> dict:
    import ctabs

    grid, inputs, sigma, safe = _cube(n)
    out: dict = {"n": n, "states": grid.n_cells + 1}
    t = time.perf_counter()
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=CUTOFF)
    out["t_build"] = time.perf_counter() - t
    out["nnz"] = mdp.nnz
    out["build_nnz_per_s"] = mdp.nnz / out["t_build"]
    res = {}
    for eng in ("sparse", "structured"):
        t_vi, r = _median(lambda e=eng: ctabs.safety(mdp, safe, horizon, engine=e), repeat)
        out[f"t_{eng}"] = t_vi
        out[f"{eng}_nnz_per_s"] = mdp.nnz * horizon / t_vi
        res[eng] = r
    out["max_diff_structured_sparse"] = float(
        np.abs(res["sparse"].values - res["structured"].values).max()
    )
    out["policy_equal"] = bool(np.array_equal(res["sparse"].policy, res["structured"].policy))
    if "storm" in engines:
        with tempfile.TemporaryDirectory() as d:
            t_load, t_check, v = _storm_time(mdp, safe, horizon, Path(d))
        out["t_storm_load"] = t_load
        out["t_storm"] = t_check
        out["storm_nnz_per_s"] = mdp.nnz * horizon / t_check
        out["max_diff_storm"] = float(np.abs(v - res["sparse"].values[0]).max())
    out["peak_gib"] = _rss_gib()
    return out


# Room noise of the room-temperature family. The case study's G = 0.5 (σ = 0.158 per step,
# about one cell of X̂ = [20, 21] split 6 ways) makes every 5-D row dense: 6^5 = 7776 nonzeros,
# 2.2·10^9 in all, 24 GiB — beyond this machine. G = 0.05 keeps 2–3 cells per axis.
ROOM_G = 0.05


def _room_model(R: int, tau: float = 0.1):
    """R rooms on a ring (the case study's parameters), heaters in rooms 0 and R // 2 with 6 levels
    each (36 inputs). Mean map: the exact discretization of the drift (e^{Aτ}, ∫e^{As}ds);
    noise: Euler–Maruyama G√τ per axis (diagonal — the exact covariance has correlations
    of relative size ~ητ that build_affine_mdp refuses)."""
    from scipy.linalg import expm

    a, eta, theta_Th, b, G = -0.105, 0.05, 0.5, -0.005, ROOM_G
    A = a * np.eye(R)
    for i in range(R):
        A[i, (i + 1) % R] += eta
        A[i, (i - 1) % R] += eta
    heaters = [0, R // 2]
    B = np.zeros((R, 2))
    for k, h in enumerate(heaters):
        B[h, k] = theta_Th
    # [A I; 0 0] trick for ∫_0^τ e^{As} ds
    M = np.zeros((2 * R, 2 * R))
    M[:R, :R] = A
    M[:R, R:] = np.eye(R)
    E = expm(M * tau)
    Ad, S = E[:R, :R], E[:R, R:]
    levels = np.linspace(0.0, 1.0, 6)
    U = np.array(list(itertools.product(levels, repeat=2)))
    return Ad, S @ B, S @ np.full(R, b), np.full(R, G * np.sqrt(tau)), U


def child_rooms(R: int, route: str, horizon: int, repeat: int) -> dict:
    import ctabs

    out: dict = {"rooms": R, "route": route}
    if route == "monolithic":
        Ad, Bd, c, sig, U = _room_model(R)
        grid = ctabs.Grid(np.full(R, 20.0), np.full(R, 21.0), counts=np.full(R, 6))

        def build():
            return ctabs.build_affine_mdp(grid, Ad, Bd, U, c=c, noise_std=sig, cutoff=CUTOFF)

        t_build, mdp = _median(build, repeat)
        safe = np.append(np.ones(grid.n_cells, bool), False)
        t_syn, r = _median(lambda: ctabs.safety(mdp, safe, horizon), repeat)
        centre = int(grid.index_of(np.full((1, R), 20.5))[0])
        out.update(
            states=mdp.n_states,
            inputs=len(U),
            nnz=mdp.nnz,
            t_build=t_build,
            t_synthesis=t_syn,
            v0=float(r.values[0][centre]),
            engine=r.engine,
        )
    elif route == "compositional":
        # R one-dimensional rooms, D̃ = 0 (decoupled, docs/method.md §7: the network's abstract
        # safety probability is the product), each built and solved separately.
        import ctabs

        grid = ctabs.Grid([20.0], [21.0], counts=[6])
        levels = np.linspace(-2, 3, 6)[:, None] * grid.widths  # 6 whole-cell shifts
        sig = [ROOM_G * np.sqrt(0.1)]
        safe = np.append(np.ones(6, bool), False)

        def build_all():
            return [ctabs.build_mdp(grid, levels, noise_std=sig, cutoff=CUTOFF) for _ in range(R)]

        t_build, mdps = _median(build_all, repeat)
        t_syn, rs = _median(lambda: [ctabs.safety(m, safe, horizon) for m in mdps], repeat)
        out.update(
            states=f"{R} × 7",
            inputs="6 each",
            nnz=sum(m.nnz for m in mdps),
            t_build=t_build,
            t_synthesis=t_syn,
            v0=float(np.prod([r.values[0][2] for r in rs])),
            engine=rs[0].engine,
        )
    else:  # the whole compositional pipeline (certificates, bounds, MDPs, synthesis)
        model = _ring_model(R, counts=6)
        t, res = _median(lambda: ctabs.run_model(model, simulate=False), repeat)
        out.update(t_total=t, timings=res.data.get("timings"))
    out["peak_gib"] = _rss_gib()
    return out


def _ring_model(N: int, counts: int | None = None):
    import ctabs

    text = (ROOT / "examples" / "rooms100.toml").read_text()
    text = re.sub(r"count = 100 \}", f"count = {N} }}", text)
    if counts is not None:
        text = re.sub(r"counts = \[101\]", f"counts = [{counts}]", text)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(text)
    try:
        return ctabs.load_model(f.name)
    finally:
        os.unlink(f.name)


def child_ring(N: int, repeat: int) -> dict:
    import ctabs

    t = time.perf_counter()
    model = _ring_model(N)
    t_load = time.perf_counter() - t
    t_run, res = _median(lambda: ctabs.run_model(model, simulate=False), repeat)
    return {
        "N": N,
        "t_load": t_load,
        "t_run": t_run,
        "per_room_us": 1e6 * t_run / N,
        "timings": res.data.get("timings"),
        "peak_gib": _rss_gib(),
    }


# ---------------------------------------------------------------- driver


def _spawn(*args: str) -> dict:
    cmd = [sys.executable, __file__, "_child", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr else str(p.returncode)}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _fmt(x, nd=3) -> str:
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def run_grid3d(sizes: list[float], horizon: int, keep: str | None = None) -> list[dict]:
    rows = []
    print(
        "| states | equiv. nnz | classes | plan (s) | VI (s) | state-steps/s | cell updates/s "
        "| nnz/s | peak GiB |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for s in sizes:
        n = round(s ** (1 / 3))
        k = keep or ("all" if (n**3) * (horizon + 1) * 8 < 6 * 2**30 else "initial")
        repeat = 3 if n**3 <= 2e6 else 1
        r = _spawn("grid3d", str(n), str(horizon), k, str(repeat))
        rows.append(r)
        if "error" in r:
            print(f"| {n}^3 | error: {r['error']} |")
            continue
        print(
            f"| {r['states']:,} ({n}^3) | {r['nnz_equiv']:.3g} | {r['classes']}"
            f"{' (separable max)' if r['separable_max'] else ''} | "
            f"{r['t_plan']:.2f} | {r['t_vi']:.2f} | {r['state_steps_per_s']:.3g} | "
            f"{r['cell_updates_per_s']:.3g} | "
            f"{r['nnz_per_s']:.3g} | {r['peak_gib']:.2f} (values: {k}) | "
            f"CPU {r['cpu_s']:.1f} s, load {r['load']:.1f} |",
            flush=True,
        )
    return rows


def run_small(horizon: int) -> list[dict]:
    rows = []
    for n, eng in ((12, "storm"), (16, "storm"), (22, "")):
        r = _spawn("small", str(n), str(horizon), eng or "none", "3")
        rows.append(r)
        print(json.dumps(r), flush=True)
    return rows


def run_rooms(horizon: int) -> list[dict]:
    rows = []
    for R in (3, 5):
        for route in ("monolithic", "compositional", "pipeline"):
            r = _spawn("rooms", str(R), route, str(horizon), "3")
            rows.append(r)
            print(json.dumps(r), flush=True)
    return rows


def run_ring(sizes: list[int]) -> list[dict]:
    rows = []
    for N in sizes:
        r = _spawn("ring", str(N), "3" if N <= 1000 else "1")
        rows.append(r)
        print(json.dumps(r), flush=True)
    return rows


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_child":
        kind, *a = argv[1:]
        if kind == "grid3d":
            out = child_grid3d(int(a[0]), int(a[1]), a[2], int(a[3]))
        elif kind == "small":
            out = child_small(int(a[0]), int(a[1]), a[2], int(a[3]))
        elif kind == "rooms":
            out = child_rooms(int(a[0]), a[1], int(a[2]), int(a[3]))
        else:
            out = child_ring(int(a[0]), int(a[1]))
        print(json.dumps(out, default=float))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("what", choices=["grid3d", "small", "rooms", "ring", "all"])
    ap.add_argument("--sizes", default=None)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--keep", choices=["all", "initial"], default=None)
    args = ap.parse_args(argv)
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S')}, {os.cpu_count()} cores", flush=True)
    if args.what in ("grid3d", "all"):
        sizes = [float(s) for s in (args.sizes or "1e5,1e6,1e7,1e8").split(",")]
        run_grid3d(sizes, args.horizon, args.keep)
    if args.what in ("small", "all"):
        run_small(args.horizon)
    if args.what in ("rooms", "all"):
        run_rooms(12)
    if args.what in ("ring", "all"):
        sizes = [int(float(s)) for s in (args.sizes or "10,100,1000,10000,100000").split(",")]
        run_ring(sizes)


if __name__ == "__main__":
    main()
