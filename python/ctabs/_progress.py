"""Progress bars for the long steps (tqdm), silenced by ``--quiet``."""

from __future__ import annotations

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

    Bars go to stderr so that stdout stays the command's result. On a terminal they are
    tqdm bars that stay as a log of the finished steps; when stderr is not a terminal
    (a log file, CI) carriage-return animations would only clutter it, so every step
    prints one line when it is done.
    """

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet

    @contextmanager
    def bar(self, desc: str, total: int | None = None, unit: str = "it") -> Iterator[Any]:
        if self.quiet:
            yield _NullBar()
            return
        if not _isatty():
            t0 = time.perf_counter()
            yield _NullBar()
            print(f"ctabs: {desc}: done ({time.perf_counter() - t0:.2f} s)", file=sys.stderr)
            return
        import os

        from tqdm import tqdm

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
        """A one-line status message on stderr (nothing when quiet)."""
        if not self.quiet:
            print(message, file=sys.stderr, flush=True)


def _isatty() -> bool:
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):
        return False
