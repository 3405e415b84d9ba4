"""Shared test helpers: Hypothesis profile, Storm model construction, an independent
NumPy value iteration."""

from __future__ import annotations

from collections.abc import Callable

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


def interrupted_by_ctrl_c(call: Callable[[], object], after: float = 0.3) -> bool:
    """Run ``call`` while SIGINT is sent to this process ``after`` seconds in; True iff it
    ended in ``KeyboardInterrupt``.

    A Python-level SIGINT handler that runs inside a garbage-collector callback (Hypothesis
    installs one for the whole session) has its ``KeyboardInterrupt`` dropped ("Exception
    ignored in ..."), so the handler may fire without interrupting anything. The collector
    is therefore off during the call, and while the call still runs a lost signal is sent
    again (every ``after`` seconds): what this checks is that the engine stops on a
    SIGINT that reaches it, not the interpreter's delivery.
    """
    import gc
    import os
    import signal
    import threading

    running = threading.Event()
    armed = threading.Event()

    def handler(signum: int, frame: object) -> None:
        if armed.is_set():
            armed.clear()
            raise KeyboardInterrupt

    def fire() -> None:
        while not done.wait(after):
            if running.is_set():
                armed.set()
                os.kill(os.getpid(), signal.SIGINT)

    done = threading.Event()
    previous = signal.signal(signal.SIGINT, handler)
    was_enabled = gc.isenabled()
    gc.disable()
    t = threading.Thread(target=fire, daemon=True)
    running.set()
    t.start()
    try:
        call()
    except KeyboardInterrupt:
        return True
    finally:
        running.clear()
        armed.clear()
        done.set()
        t.join()
        signal.signal(signal.SIGINT, previous)
        if was_enabled:
            gc.enable()
    return False
