"""Shared test helpers: Hypothesis profile, Storm model construction, an independent
NumPy value iteration."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ctabs", deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ctabs")


def numpy_value_iteration(
    mdp: ctabs.FiniteMDP,
    safe: np.ndarray,
    target: np.ndarray | None,
    horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Textbook dynamic programming with SciPy CSR products, written independently of the
    Rust code: values and the tie-rule policy (smallest input within 1e-12 of the max)."""
    A, rg = mdp.to_scipy()
    n = mdp.n_states
    ni = mdp.n_internal
    safe = np.asarray(safe, bool).copy()
    if mdp.sink is not None:
        safe[mdp.sink] = False
    tgt = np.zeros(n, bool) if target is None else np.asarray(target, bool).copy()
    if mdp.sink is not None:
        tgt[mdp.sink] = False
    V = np.zeros((horizon + 1, n))
    P = np.zeros((horizon, n), dtype=np.int64)
    V[horizon] = tgt if target is not None else safe
    counts = np.diff(rg)
    for k in range(horizon - 1, -1, -1):
        q = A @ V[k + 1]  # one value per choice
        for s in range(n):
            if tgt[s]:
                V[k, s] = 1.0
                continue
            if not safe[s]:
                continue
            rows = q[rg[s] : rg[s + 1]].reshape(counts[s] // ni, ni)
            g = rows.min(axis=1)
            best = g.max()
            V[k, s] = min(max(best, 0.0), 1.0)
            P[k, s] = int(np.flatnonzero(g >= best - 1e-12)[0])
    return V, P


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
