"""Ctrl-C that is not lost.

Python ignores an exception raised inside a garbage-collector callback ("Exception
ignored in ..."), and Hypothesis or dask.distributed's client keep such callbacks: a
SIGINT whose handler runs there would be swallowed and the call would finish as if
nothing had happened. While a long call runs (the CLI's run, and the public functions
wrapped by :func:`guarded`), the handler therefore also records the interrupt: the Rust
kernels' cancel checks read the record, the long stages call :func:`check` between
their steps, and the outermost guarded call raises ``KeyboardInterrupt`` when it returns
at the latest.
"""

from __future__ import annotations

import functools
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import ParamSpec, TypeVar

from ctabs import _core

_INTERRUPTED = threading.Event()
_active = False  # a guard is installed (main thread only)

_P = ParamSpec("_P")
_R = TypeVar("_R")


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a SIGINT arrived under :func:`sigint_guard`."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


def _handler(signum: int, frame: FrameType | None) -> None:
    _INTERRUPTED.set()
    _core._set_interrupted(True)
    raise KeyboardInterrupt


def _clear() -> None:
    _INTERRUPTED.clear()
    _core._set_interrupted(False)


@contextmanager
def sigint_guard() -> Iterator[None]:
    """Record SIGINT (and raise ``KeyboardInterrupt`` as usual) while the block runs.

    A no-op outside the main thread (signal handlers belong to it), inside another guard,
    and where the caller installed a SIGINT handler of its own (it stays in charge). A
    block that completes although a SIGINT was recorded raises ``KeyboardInterrupt``.
    """
    global _active
    if (
        _active
        or threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    _clear()
    previous = signal.signal(signal.SIGINT, _handler)
    _active = True
    try:
        yield
        check()  # a Ctrl-C that the block lost
    finally:
        _active = False
        signal.signal(signal.SIGINT, previous)
        _clear()


def guarded(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """``fn`` run under :func:`sigint_guard` (for the public long-running calls)."""

    @functools.wraps(fn)
    def call(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with sigint_guard():
            return fn(*args, **kwargs)

    return call
