"""Progress bars for the long steps (tqdm), silenced by ``--quiet``."""

from __future__ import annotations

import sys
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

    Bars go to stderr so that stdout stays the command's result.
    """

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet

    @contextmanager
    def bar(self, desc: str, total: int | None = None, unit: str = "it") -> Iterator[Any]:
        if self.quiet:
            yield _NullBar()
            return
        from tqdm import tqdm

        with tqdm(
            total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True
        ) as b:
            yield b

    def note(self, message: str) -> None:
        """A one-line status message on stderr (nothing when quiet)."""
        if not self.quiet:
            print(message, file=sys.stderr, flush=True)
