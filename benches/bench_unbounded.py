"""Unbounded-horizon safety and reach-avoid (``horizon=None``) on an n × n grid abstraction,
against Storm.

The MDP: ``build_mdp`` on [0, 4] × [−1, 1] with n × n cells, five inputs (rest, or three
cells along an axis) and Gaussian noise (σ half a cell per axis; cutoff 1e-10), the safe
set the centred 80 % box, the target the centred 30 % box. Reports the median wall clock
of ctabs' interval iteration (graph pre-computation included) and of Storm's
``Pmax=? [G "safe"]`` and ``Pmax=? ["safe" U "target"]``, with its default solver and
with its sound interval iteration (absolute precision 1e-6 everywhere), and how far
Storm's values lie outside ctabs' bounds. On this abstraction unbounded safety is 0
everywhere (the truncated tails go to the sink), so its solve is the graph
pre-computation alone.

Usage: ``python benches/bench_unbounded.py [--n 250] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import ctabs
import numpy as np


def grid_mdp(n: int) -> tuple[ctabs.FiniteMDP, np.ndarray, np.ndarray]:
    grid = ctabs.Grid([0.0, -1.0], [4.0, 1.0], counts=[n, n])
    w = grid.widths
    inputs = np.array([[0, 0], [3, 0], [-3, 0], [0, 3], [0, -3]]) * w
    mdp = ctabs.build_mdp(grid, inputs, noise_std=0.5 * w, cutoff=1e-10)
    c = (grid.centers() - grid.lower) / (grid.upper - grid.lower)
    safe = np.append(np.all(np.abs(c - 0.5) <= 0.4, axis=1), False)
    target = np.append(np.all(np.abs(c - 0.5) <= 0.15, axis=1), False)
    return mdp, safe, target


def median_time(f, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=250)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    mdp, safe, target = grid_mdp(args.n)
    print(f"grid {args.n}², {mdp.n_states} states, {mdp.n_choices} choices, {mdp.nnz} nnz")

    import stormpy
    import stormpy.environments

    with tempfile.TemporaryDirectory() as d:
        path = mdp.to_drn(Path(d) / "grid.drn", safe=safe, target=target)
        model = stormpy.build_model_from_drn(str(path))
    for what, formula, solve in (
        ("safety", 'Pmax=? [G "safe"]', lambda: ctabs.safety(mdp, safe, None)),
        (
            "reach-avoid",
            'Pmax=? ["safe" U "target"]',
            lambda: ctabs.reach_avoid(mdp, target, safe, None),
        ),
    ):
        t, r = median_time(solve, args.repeat)
        gap = float(np.max(r.upper - r.values))
        print(f"{what}: ctabs {t:.3f} s (median of {args.repeat}), gap {gap:.2e}")
        prop = stormpy.parse_properties(formula)[0]
        for name, env in (
            ("default", stormpy.environments.Environment()),
            ("sound interval iteration", stormpy.environments.sound()),
        ):
            mm = env.solver().min_max()
            if name != "default":
                mm.method = stormpy.environments.MinMaxMethod.INTERVAL_ITERATION
            mm.precision = stormpy.Rational(1e-6)
            mm.relative_termination_criterion = False
            t, res = median_time(
                lambda env=env, prop=prop: stormpy.model_checking(
                    model, prop, only_initial_states=False, environment=env
                ),
                args.repeat,
            )
            v = np.array(res.get_value_vector())
            out = max(float(np.max(r.values[0] - v)), float(np.max(v - r.upper[0])), 0.0)
            print(f"{what}: Storm {name} {t:.3f} s, {out:.2e} outside ctabs' bounds")


if __name__ == "__main__":
    main()
