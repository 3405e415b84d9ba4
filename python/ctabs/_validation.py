"""Argument checks shared by the public API: one place that decides what is valid.

Every check raises :class:`ctabs.InvalidArgumentError` whose message starts with the
argument's name and says what was expected and what was given. Conventions:

- ``bool`` is never a number (``True`` is not 1 cell, nor 1 path).
- Strings are never numbers, even when they look like one (``"3"``).
- Integers may be given as floats only when the value is integral (``1e6`` paths is
  ``1000000``); ``3.7`` is refused, never truncated.
- Real numbers are finite unless the check says otherwise.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ctabs.exceptions import InvalidArgumentError

__all__ = [
    "INT64_MAX",
    "as_matrix",
    "as_vector",
    "box",
    "choice",
    "integer",
    "integer_vector",
    "horizon",
    "mask",
    "positive",
    "probability",
    "real",
    "seed",
]

INT64_MAX = 2**63 - 1


def _fail(name: str, what: str) -> InvalidArgumentError:
    return InvalidArgumentError(f"{name}: {what}", name)


def _show(x: Any) -> str:
    """A short repr for messages (a huge array or string must not flood the error)."""
    r = repr(x)
    return r if len(r) <= 80 else r[:77] + "..."


def real(
    x: Any,
    name: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    finite: bool = True,
) -> float:
    """A real number (int, float or NumPy scalar; not bool, not a string) in a range.

    ``lo``/``hi`` bound it (open ends with ``lo_open``/``hi_open``); ``finite=False``
    admits ±inf (never NaN).
    """
    if isinstance(x, bool | np.bool_) or not isinstance(x, numbers.Real):
        if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iuf":
            x = x.item()
        else:
            raise _fail(name, f"need a number, got {_show(x)} ({type(x).__name__})")
    try:
        v = float(x)
    except OverflowError:
        raise _fail(name, f"{_show(x)} is too large for a float") from None
    if math.isnan(v):
        raise _fail(name, "need a number, got NaN")
    if finite and math.isinf(v):
        raise _fail(name, f"need a finite number, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _fail(name, f"need a number {'>' if lo_open else '>='} {lo!r}, got {v!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise _fail(name, f"need a number {'<' if hi_open else '<='} {hi!r}, got {v!r}")
    return v


def positive(x: Any, name: str, *, allow_zero: bool = False) -> float:
    """A finite number > 0 (>= 0 with ``allow_zero``)."""
    return real(x, name, lo=0.0, lo_open=not allow_zero)


def probability(x: Any, name: str, *, open_ends: bool = True) -> float:
    """A number in (0, 1) (``open_ends=False``: [0, 1])."""
    return real(x, name, lo=0.0, hi=1.0, lo_open=open_ends, hi_open=open_ends)


def integer(
    x: Any,
    name: str,
    *,
    minimum: int | None = None,
    maximum: int | None = INT64_MAX,
) -> int:
    """An integer (int, NumPy integer or integral float; not bool) in
    ``[minimum, maximum]``; the default maximum is int64's."""
    if isinstance(x, bool | np.bool_):
        raise _fail(name, f"need an integer, got {x!r} (a bool)")
    if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iuf":
        x = x.item()
    if isinstance(x, numbers.Integral):
        v = int(x)
    elif isinstance(x, numbers.Real):
        f = float(x)
        if not math.isfinite(f) or f != math.floor(f):
            raise _fail(name, f"need an integer, got {_show(x)}")
        v = int(f)
    else:
        raise _fail(name, f"need an integer, got {_show(x)} ({type(x).__name__})")
    if minimum is not None and v < minimum:
        raise _fail(name, f"need an integer >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise _fail(name, f"need an integer <= {maximum}, got {v}")
    return v


def horizon(x: Any, name: str = "horizon", *, minimum: int = 0) -> int:
    """A number of steps: an integer >= ``minimum`` (at most int64's maximum; the memory
    estimates refuse what cannot be stored)."""
    return integer(x, name, minimum=minimum)


def seed(x: Any, name: str = "seed") -> int | None:
    """A seed for :func:`numpy.random.default_rng`: None or an integer >= 0."""
    if x is None:
        return None
    return integer(x, name, minimum=0, maximum=None)


def choice(x: Any, name: str, options: Sequence[str]) -> str:
    """One of the names in ``options`` (exact match)."""
    if not isinstance(x, str) or x not in options:
        listed = ", ".join(repr(o) for o in options)
        raise _fail(name, f"need one of {listed}, got {_show(x)}")
    return x


def _numeric_array(x: Any, name: str) -> NDArray[np.float64]:
    """``x`` as a float64 array; strings, bools-as-numbers in object arrays, ragged or
    absurdly nested lists are refused with the argument's name."""
    try:
        raw = np.asarray(x)
    except (TypeError, ValueError, RecursionError) as e:
        raise _fail(name, f"not an array of numbers ({str(e)[:120]})") from None
    if raw.dtype.kind in "USV" or (raw.dtype.kind == "O" and _has_non_number(raw)):
        raise _fail(name, f"need numbers, got {_show(x)}")
    if raw.dtype.kind == "c":
        raise _fail(name, f"need real numbers, got complex values {_show(x)}")
    try:
        with np.errstate(over="raise"):
            return np.array(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, FloatingPointError) as e:
        raise _fail(name, f"not an array of numbers ({str(e)[:120]})") from None


def _has_non_number(a: NDArray[Any]) -> bool:
    return any(isinstance(v, bool | str | bytes) or not isinstance(v, numbers.Real) for v in a.flat)


def as_vector(x: Any, name: str, dim: int | None = None) -> NDArray[np.float64]:
    """A finite float64 vector (a scalar counts as length 1 unless ``dim`` is given)."""
    a = _numeric_array(x, name)
    if a.ndim == 0:
        a = np.full(dim if dim is not None else 1, float(a))
    if a.ndim != 1 or a.shape[0] == 0 or (dim is not None and a.shape[0] != dim):
        want = f"({dim},)" if dim is not None else "(n,) with n >= 1"
        raise _fail(name, f"need shape {want}, got {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise _fail(name, f"entry {int(bad[0])} is {float(a[bad[0]])!r}")
    return a


def as_matrix(x: Any, name: str, cols: int | None = None) -> NDArray[np.float64]:
    """A finite 2-D float64 array with ``cols`` columns (a vector counts as one row)."""
    a = _numeric_array(x, name)
    if a.ndim == 0 and cols in (None, 1):
        a = a.reshape(1, 1)
    elif a.ndim == 1 and cols == 1:
        # One coordinate per point: a flat list is a column of points.
        a = a[:, None]
    elif a.ndim == 1 and cols is not None and a.shape[0] == cols:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] == 0 or (cols is not None and a.shape[1] != cols):
        want = f"(n, {cols})" if cols is not None else "(n, m)"
        raise _fail(name, f"need shape {want}, got {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = (int(v) for v in bad[0])
        raise _fail(name, f"entry [{r}, {c}] is {float(a[r, c])!r}")
    return np.ascontiguousarray(a)


def integer_vector(
    x: Any,
    name: str,
    dim: int,
    *,
    minimum: int | None = None,
    maximum: int | None = INT64_MAX,
) -> NDArray[np.int64]:
    """``dim`` integers (a scalar is repeated), each checked as by :func:`integer`."""
    if isinstance(x, str | bytes):
        raise _fail(name, f"need {dim} integers, got {_show(x)}")
    try:
        raw = np.asarray(x, dtype=object)
    except (TypeError, ValueError, RecursionError) as e:
        raise _fail(name, f"need {dim} integers ({str(e)[:120]})") from None
    if raw.ndim == 0:
        raw = np.full(dim, raw.item(), dtype=object)
    if raw.shape != (dim,):
        raise _fail(name, f"need {dim} integers (one per axis), got shape {raw.shape}")
    out = []
    for j, v in enumerate(raw):
        try:
            out.append(integer(v, name, minimum=minimum, maximum=maximum))
        except InvalidArgumentError as e:
            raise _fail(name, f"entry {j}: {str(e)[len(name) + 2 :]}") from None
    bad = [j for j, v in enumerate(out) if v > INT64_MAX]
    if bad:
        raise _fail(name, f"entry {bad[0]} = {out[bad[0]]} exceeds int64")
    return np.array(out, dtype=np.int64)


def box(
    lower: Any, upper: Any, name: str, dim: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A non-empty finite box ``lower < upper`` per axis; ``name`` prefixes both ends."""
    lo = as_vector(lower, f"{name}.lower" if name else "lower", dim)
    up = as_vector(upper, f"{name}.upper" if name else "upper", lo.shape[0])
    empty = np.flatnonzero(~(up > lo))
    if empty.size:
        j = int(empty[0])
        n = f"{name}.upper" if name else "upper"
        raise _fail(
            n, f"the box is empty on axis {j} (lower = {float(lo[j])!r}, upper = {float(up[j])!r})"
        )
    return lo, up


def mask(x: Any, name: str, n: int) -> NDArray[np.bool_]:
    """A boolean array of shape ``(n,)`` (0/1 integers accepted, nothing else)."""
    if x is None:
        raise _fail(name, f"need a boolean array of shape ({n},), got None")
    try:
        a = np.asarray(x)
    except (TypeError, ValueError, RecursionError) as e:
        raise _fail(name, f"need a boolean array ({str(e)[:120]})") from None
    if a.dtype != np.bool_:
        if a.size and a.dtype.kind in "iuf" and np.all(np.isin(a, (0, 1))):
            a = a.astype(bool)
        else:
            raise _fail(name, f"need a boolean array, got dtype {a.dtype}")
    if a.shape != (n,):
        raise _fail(name, f"need shape ({n},), got {a.shape}")
    return np.ascontiguousarray(a)


def names(x: Iterable[Any], name: str) -> list[str]:
    """A list of strings."""
    out = list(x)
    for k, v in enumerate(out):
        if not isinstance(v, str):
            raise _fail(name, f"entry {k} is {_show(v)}, not a string")
    return out
