"""Ctrl-C that is not lost.

Python ignores an exception raised inside a garbage-collector callback ("Exception
ignored in ..."), and dask.distributed runs one in the client's process: a SIGINT that
lands there would be swallowed and the run would finish as if nothing had happened. The
CLI's handler therefore also records the interrupt, and the long stages call
:func:`check` between their steps.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

_INTERRUPTED = threading.Event()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a SIGINT arrived under :func:`sigint_guard`."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


def _handler(signum: int, frame: FrameType | None) -> None:
    _INTERRUPTED.set()
    raise KeyboardInterrupt


@contextmanager
def sigint_guard() -> Iterator[None]:
    """Record SIGINT (and raise ``KeyboardInterrupt`` as usual) while the block runs; the
    main thread only, as signal handlers must be."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _INTERRUPTED.clear()
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _INTERRUPTED.clear()
