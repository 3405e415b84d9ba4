"""Progress bars for the long steps (``tqdm.auto``: widgets in notebooks, text bars on
terminals), silenced by ``--quiet``; elsewhere one log line per finished step."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["Progress"]


class _NullBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str) -> None:
        pass


class Progress:
    """Factory of progress bars; all are no-ops when ``quiet``.

    Bars go to stderr so that stdout stays the command's result. In a Jupyter notebook
    they are ``tqdm.auto`` widgets; on a terminal tqdm bars that stay as a log of the
    finished steps; when stderr is neither (a log file, CI) carriage-return animations
    would only clutter it, so every step logs one INFO line on the ``ctabs`` logger when
    it is done (the command's ``-q`` hides them, ``-v`` adds debug diagnostics).
    """

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet

    @contextmanager
    def bar(self, desc: str, total: int | None = None, unit: str = "it") -> Iterator[Any]:
        if self.quiet:
            yield _NullBar()
            return
        notebook = _in_notebook()
        if not notebook and not _isatty():
            t0 = time.perf_counter()
            yield _NullBar()
            _log.info("%s: done (%.2f s)", desc, time.perf_counter() - t0)
            return
        import os

        from tqdm.auto import tqdm

        try:
            width = os.get_terminal_size(sys.stderr.fileno()).columns
        except (OSError, ValueError, AttributeError):
            width = 0
        # a terminal that reports no width (some ptys) would get empty bars
        size: dict[str, Any] = {"dynamic_ncols": True} if width > 0 else {"ncols": 100, "nrows": 20}
        if total is None:
            # a single step: its name and the elapsed time, not an iteration count
            size["bar_format"] = "{desc}: {elapsed}"
        with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=True, **size) as b:
            yield b

    def note(self, message: str) -> None:
        """A one-line status message: an INFO record of the ``ctabs`` logger (nothing
        when quiet)."""
        if not self.quiet:
            _log.info("%s", message)


_log = logging.getLogger("ctabs")


def _in_notebook() -> bool:
    """Inside a Jupyter kernel (where tqdm.auto draws widgets)."""
    ip = sys.modules.get("IPython")
    if ip is None or "ipykernel" not in sys.modules:
        return False
    try:
        shell = ip.get_ipython()
    except Exception:  # noqa: BLE001 - any failure means: not a notebook
        return False
    return shell is not None and type(shell).__name__ == "ZMQInteractiveShell"


def _isatty() -> bool:
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):
        return False
