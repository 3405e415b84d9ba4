"""Correlated noise (docs/method.md "Correlated noise"): the cost of building a kernel
with a non-diagonal R̃R̃ᵀ against the diagonal kernel with the same marginals.

Run: ``python benches/bench_correlated.py [--repeats 5]``. Prints a Markdown table: per
case the median wall-clock time of ``build_mdp`` (stored kernel) for the correlated and
the diagonal noise, their nnz, the plan alone (``materialize=False``: for the correlated
noise this is the stencils' rectangle probabilities), and the median time of a 20-step
structured value iteration with the correlated stencils (no stored kernel).

Cases: 2-D (100 × 100 cells, 9 lattice inputs, σ = 1.5 η, ρ = 0.6) and 3-D (20³ cells,
7 inputs, σ = η, correlations 0.6 / 0.3 / −0.2), cutoff 1e-12.
"""

from __future__ import annotations

import argparse
import statistics
import time

import ctabs
import numpy as np


def _cases() -> list[tuple[str, ctabs.Grid, np.ndarray, np.ndarray]]:
    g2 = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[100, 100])
    e = 0.01
    u2 = np.array([[i * e, j * e] for i in (-1, 0, 1) for j in (-1, 0, 1)])
    R2 = np.linalg.cholesky(np.array([[1.0, 0.6], [0.6, 1.0]])) * 1.5 * e
    g3 = ctabs.Grid([0.0] * 3, [1.0] * 3, counts=[20] * 3)
    e = 1.0 / 20
    u3 = np.vstack([np.zeros(3), np.eye(3) * e, -np.eye(3) * e])
    C3 = np.array([[1.0, 0.6, 0.3], [0.6, 1.0, -0.2], [0.3, -0.2, 1.0]])
    R3 = np.linalg.cholesky(C3) * e
    return [("2-D, 10^4 cells", g2, u2, R2), ("3-D, 8·10^3 cells", g3, u3, R3)]


def _median(f, repeats: int) -> tuple[float, object]:
    ts, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    print(
        "| case | correlated build (s) | nnz | diagonal build (s) | nnz | ratio | "
        "correlated plan only (s) | diagonal plan only (s) | "
        "structured VI, 20 steps, correlated (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, g, u, R in _cases():
        sd = np.sqrt(np.sum(R**2, axis=1))
        tc, mc = _median(lambda g=g, u=u, R=R: ctabs.build_mdp(g, u, R_tilde=R), a.repeats)
        td, md = _median(lambda g=g, u=u, sd=sd: ctabs.build_mdp(g, u, noise_std=sd), a.repeats)
        tpc, lazy = _median(
            lambda g=g, u=u, R=R: ctabs.build_mdp(g, u, R_tilde=R, materialize=False), a.repeats
        )
        tpd, _ = _median(
            lambda g=g, u=u, sd=sd: ctabs.build_mdp(g, u, noise_std=sd, materialize=False),
            a.repeats,
        )
        assert isinstance(lazy, ctabs.FiniteMDP)
        safe = np.append(np.ones(g.n_cells, bool), False)
        tv, _ = _median(lambda lazy=lazy, safe=safe: ctabs.safety(lazy, safe, 20), a.repeats)
        assert isinstance(mc, ctabs.FiniteMDP) and isinstance(md, ctabs.FiniteMDP)
        print(
            f"| {name} | {tc:.3g} | {mc.nnz:.3g} | {td:.3g} | {md.nnz:.3g} | "
            f"{tc / td:.2g} | {tpc:.3g} | {tpd:.3g} | {tv:.3g} |"
        )


if __name__ == "__main__":
    main()
