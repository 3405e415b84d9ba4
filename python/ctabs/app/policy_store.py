"""A store of the per-class policies: one ``.npy`` file per class in a directory
(docs/distributed.md, "What is kept where").

A class's MDP task writes its policy there itself (:func:`write_policy`: a temporary
file in the same directory, renamed into place, so a retried task never leaves a
half-written file) and returns a :class:`PolicyRef` (path, shape, dtype, bytes) instead
of the array. :class:`ctabs.control.refine.AbstractController` maps a referenced policy
read-only (``numpy.load(..., mmap_mode="r")``) and pickles only the reference, so a
Monte Carlo chunk on another process maps the file and reads the entries of the cells
its paths visit, one step's row at a time (:meth:`PolicyRef.row`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctabs.exceptions import CtabsError, InvalidArgumentError

__all__ = ["PolicyRef", "PolicyStore", "write_policy"]

#: The file the client writes into a store for the workers to read back
#: (:func:`ctabs.app.distributed.check_store`).
TOKEN_FILE = ".ctabs-store-token"


@dataclass(frozen=True)
class PolicyRef:
    """Where a policy lives in a store: ``path`` (an ``.npy`` file), its ``shape``
    (``T × n_states``, ``× n_q`` for an automaton specification), ``dtype`` (NumPy's
    string, e.g. ``"|u1"``), ``nbytes`` and the byte ``offset`` of its data in the file.
    Pickles to these numbers only."""

    path: str
    shape: tuple[int, ...]
    dtype: str
    nbytes: int
    offset: int
    # the temporary store's lifetime handle (client side only; never pickled)
    owner: Any = field(default=None, compare=False, repr=False)

    def __reduce__(self) -> Any:
        return (PolicyRef, (self.path, self.shape, self.dtype, self.nbytes, self.offset))

    def _missing(self, exc: OSError) -> CtabsError:
        return InvalidArgumentError(
            f"store: cannot read the policy file {self.path} ({exc.strerror or exc}); the "
            "policy store must be on a path every worker and the client see",
            "store",
        )

    def open(self) -> np.ndarray:
        """The whole policy, mapped read-only: no page is read until it is indexed."""
        try:
            arr = np.load(self.path, mmap_mode="r", allow_pickle=False)
        except OSError as exc:
            raise self._missing(exc) from None
        if arr.shape != tuple(self.shape) or arr.dtype != np.dtype(self.dtype):
            raise InvalidArgumentError(
                f"store: the policy file {self.path} holds {arr.dtype} {arr.shape}, not the "
                f"{np.dtype(self.dtype)} {tuple(self.shape)} its task wrote (was the store "
                "changed during the run?)",
                "store",
            )
        return arr

    def row(self, k: int) -> np.ndarray:
        """Step ``k``'s row of the policy, mapped on its own: the caller's indexing reads
        only the pages of the entries it takes, and dropping the row unmaps them (its
        pages stay in the page cache, which the kernel reclaims)."""
        per = int(np.prod(self.shape[1:], dtype=np.int64)) * np.dtype(self.dtype).itemsize
        try:
            return np.memmap(
                self.path,
                dtype=np.dtype(self.dtype),
                mode="r",
                offset=self.offset + int(k) * per,
                shape=tuple(self.shape[1:]),
            )
        except OSError as exc:
            raise self._missing(exc) from None


def write_policy(directory: str | os.PathLike[str], index: int, policy: np.ndarray) -> PolicyRef:
    """Write ``policy`` as ``directory/class<index>.npy`` atomically and return its
    reference.

    The array goes to a temporary file in the same directory, flushed to disk, then
    renamed over the final name (``os.replace``): a reader sees the old file or the
    whole new one, a task that fails mid-write removes its temporary file, and a task
    run again (its worker died) writes the same bytes under the same name.
    """
    d = Path(directory)
    policy = np.ascontiguousarray(policy)
    final = d / f"class{int(index)}.npy"
    fd, tmp = tempfile.mkstemp(prefix=f".class{int(index)}.", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.lib.format.write_array(fh, policy, allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
            size = fh.tell()
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return PolicyRef(
        str(final.resolve()),
        tuple(int(s) for s in policy.shape),
        policy.dtype.str,
        int(policy.nbytes),
        int(size - policy.nbytes),
    )


def _read_token(path: str) -> str | None:
    try:
        return (Path(path) / TOKEN_FILE).read_text(encoding="utf-8")
    except OSError:
        return None


def see_store(path: str, token: str) -> str | None:
    """On a worker: None when it reads ``token`` in the store ``path`` and can create a
    file there, else why not."""
    got = _read_token(path)
    if got != token:
        return "it does not find the token file the client wrote there"
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"it cannot create a file there ({exc.strerror or exc})"
    return None


class PolicyStore:
    """The directory one run writes its policies to.

    ``PolicyStore(path)``: a fresh subdirectory ``run-<id>`` of ``path`` (created if
    missing), kept after the run: the run's controllers map its files.
    :meth:`temporary`: a fresh directory removed once nothing maps it any more (the run's
    controllers are gone) or at the interpreter's exit. Either is removed if the run
    fails.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        if not isinstance(path, str | os.PathLike):
            raise InvalidArgumentError(
                f"store: need a directory path, got {type(path).__name__}", "store"
            )
        root = Path(path).expanduser()
        try:
            root.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix="run-", dir=root)).resolve()
        except OSError as exc:
            raise InvalidArgumentError(
                f"store: cannot create a directory in {root} ({exc.strerror or exc})", "store"
            ) from exc
        self.temporary = False
        self._finalizer: Any = None

    @classmethod
    def temporary_in(
        cls, parent: str | os.PathLike[str] | None = None, prefix: str = "ctabs-policies-"
    ) -> PolicyStore:
        """A temporary store in ``parent`` (default the system's temporary directory)."""
        self = cls.__new__(cls)
        self.path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent)).resolve()
        self.temporary = True
        self._finalizer = weakref.finalize(self, shutil.rmtree, str(self.path), True)
        return self

    def discard(self) -> None:
        """Remove the store's directory now (a failed run)."""
        if self._finalizer is not None:
            self._finalizer()
        else:
            shutil.rmtree(self.path, ignore_errors=True)

    def write_token(self) -> str:
        """Write a fresh token file for the workers to read; returns the token."""
        token = uuid.uuid4().hex
        (self.path / TOKEN_FILE).write_text(token, encoding="utf-8")
        return token

    def remove_partial(self) -> None:
        """Remove temporary files left by tasks whose worker died mid-write."""
        for p in self.path.glob(".class*.tmp"):
            with contextlib.suppress(OSError):
                p.unlink()

    def own(self, ref: PolicyRef) -> PolicyRef:
        """``ref`` holding this store alive (a temporary store outlives its users)."""
        return PolicyRef(ref.path, ref.shape, ref.dtype, ref.nbytes, ref.offset, owner=self)

    def __repr__(self) -> str:
        kind = "temporary" if self.temporary else "kept"
        return f"PolicyStore({str(self.path)!r}, {kind})"
