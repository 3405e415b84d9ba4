"""A Ctrl-C whose handler runs inside a garbage-collector callback (where Python drops the
``KeyboardInterrupt``: Hypothesis and dask.distributed's client keep such callbacks) still
stops the public long-running calls: the guard records it, the Rust kernels' cancel checks
read the record, and the outermost call raises at the latest when it returns."""

from __future__ import annotations

import gc
import signal
import sys

import ctabs
import numpy as np
import pytest
from _models import parse_text
from ctabs import _core, _interrupt
from test_distributed import _hetero_text


def _ctrl_c_inside_a_gc_callback() -> list[BaseException]:
    """Deliver SIGINT so that its Python handler runs inside a GC callback; returns the
    exceptions Python reported as unraisable (the dropped ``KeyboardInterrupt``)."""
    dropped: list[BaseException] = []
    hook = sys.unraisablehook

    def callback(phase: str, info: dict) -> None:
        if phase == "start":
            gc.callbacks.remove(callback)
            signal.raise_signal(signal.SIGINT)
            for _ in range(1000):  # bytecode: the eval loop runs the pending handler here
                pass

    sys.unraisablehook = lambda u: dropped.append(u.exc_value)
    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook
        if callback in gc.callbacks:
            gc.callbacks.remove(callback)
    return dropped


def test_python_drops_a_keyboardinterrupt_raised_in_a_gc_callback():
    # the premise: without a guard the Ctrl-C is gone after the collection
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    dropped = _ctrl_c_inside_a_gc_callback()
    assert [type(e) for e in dropped] == [KeyboardInterrupt]


def test_a_lost_ctrl_c_stops_run_model(monkeypatch):
    import ctabs.app.pipeline as pipeline

    model = parse_text(_hetero_text(n=2, paths=100), "two.toml")
    real = pipeline._bound
    seen: list[list[BaseException]] = []

    def bound_then_ctrl_c(*args, **kw):
        out = real(*args, **kw)
        seen.append(_ctrl_c_inside_a_gc_callback())
        return out

    monkeypatch.setattr(pipeline, "_bound", bound_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        ctabs.run_model(model)
    assert [type(e) for e in seen[0]] == [KeyboardInterrupt]  # the handler's own was dropped
    # the record does not outlive the call: the next run completes
    monkeypatch.undo()
    assert ctabs.run_model(model, simulate=False).guarantee is not None
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _mdp():
    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[20, 20])
    return ctabs.build_mdp(grid, np.zeros((2, 2)), noise_std=0.02)


def _sparse(mdp, horizon):
    s = np.ones(mdp.n_states, bool)
    return _core.value_iteration(
        mdp.n_states, mdp.row_groups, mdp.indptr, mdp.indices, mdp.data, 1, s, None, horizon
    )


def test_the_kernels_stop_on_a_recorded_ctrl_c():
    mdp = _mdp()
    ref = _sparse(mdp, 5)
    _core._set_interrupted(True)
    try:
        with pytest.raises(KeyboardInterrupt):
            _sparse(mdp, 5)
    finally:
        _core._set_interrupted(False)
    values, policy = _sparse(mdp, 5)
    np.testing.assert_array_equal(values, ref[0])
    np.testing.assert_array_equal(policy, ref[1])


def test_a_ctrl_c_lost_before_a_kernel_stops_the_kernel():
    mdp = _mdp()
    safe = np.ones(mdp.n_states, bool)
    with _interrupt.sigint_guard():
        dropped = _ctrl_c_inside_a_gc_callback()
        assert [type(e) for e in dropped] == [KeyboardInterrupt]
        # nested guard (ctabs.safety's own) keeps the record: the engine stops
        with pytest.raises(KeyboardInterrupt):
            ctabs.safety(mdp, safe, 5, engine="sparse")
        with pytest.raises(KeyboardInterrupt):
            _interrupt.check()
        _interrupt._clear()
    assert ctabs.safety(mdp, safe, 5, engine="sparse").values.shape == (6, mdp.n_states)


def test_a_handler_of_the_callers_own_stays_in_charge():
    calls = []

    def mine(signum, frame):
        calls.append(signum)

    previous = signal.signal(signal.SIGINT, mine)
    try:
        mdp = _mdp()
        seen = []
        with _interrupt.sigint_guard():
            seen.append(signal.getsignal(signal.SIGINT))
        res = ctabs.safety(mdp, np.ones(mdp.n_states, bool), 3, engine="sparse")
        signal.raise_signal(signal.SIGINT)
        assert seen == [mine] and calls == [signal.SIGINT]
        assert res.values.shape == (4, mdp.n_states)
        assert signal.getsignal(signal.SIGINT) is mine
    finally:
        signal.signal(signal.SIGINT, previous)
