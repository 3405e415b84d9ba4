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
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ctabs.boxes import Box
from ctabs.exceptions import InvalidArgumentError

__all__ = [
    "INT64_MAX",
    "as_box",
    "as_matrix",
    "as_vector",
    "box",
    "choice",
    "finite",
    "integer",
    "index_array",
    "integer_vector",
    "horizon",
    "mask",
    "matrix",
    "positive",
    "probability",
    "real",
    "seed",
    "MAX_DEPTH",
    "MAX_MAGNITUDE",
    "toml_array",
    "toml_box",
    "toml_integer",
    "toml_matrix",
    "toml_number",
    "toml_per_axis",
    "toml_positive",
    "toml_vector",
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


def finite(a: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    """``a`` itself, once every entry is checked finite."""
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InvalidArgumentError(
            f"{name} has a NaN or infinite entry at index {tuple(int(i) for i in bad)} "
            f"(value {a[tuple(bad)]!r})",
            argument=name,
        )
    return a


def matrix(
    x: Any,
    name: str,
    rows: int | None = None,
    cols: int | None = None,
    *,
    scalar_identity: bool = False,
) -> NDArray[np.float64]:
    """A finite 2-D float64 array with ``rows`` rows and ``cols`` columns (None: any).

    A scalar is a 1×1 matrix, or with ``scalar_identity`` that multiple of the identity
    of the (square) shape. A 1-D array is a column when its length is ``rows`` (``G ∈ R^n``
    as the paper writes it, b), else a row when it is ``cols`` (C1, C2 of a scalar
    output), else a column.
    """
    arr = _numeric_array(x, name)
    if arr.ndim == 0:
        if scalar_identity and rows is not None and rows == cols:
            arr = float(arr) * np.eye(rows)
        else:
            arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        if rows is not None and arr.shape[0] == rows and rows != 1:
            arr = arr.reshape(rows, 1)
        elif cols is not None and arr.shape[0] == cols:
            arr = arr.reshape(1, cols)
        else:
            arr = arr.reshape(-1, 1)
    elif arr.ndim != 2:
        raise InvalidArgumentError(
            f"{name} must be a matrix, got an array with {arr.ndim} dimensions", argument=name
        )
    if rows is not None and arr.shape[0] != rows:
        raise InvalidArgumentError(
            f"{name} has {arr.shape[0]} rows, expected {rows} (shape {arr.shape})", argument=name
        )
    if cols is not None and arr.shape[1] != cols:
        raise InvalidArgumentError(
            f"{name} has {arr.shape[1]} columns, expected {cols} (shape {arr.shape})",
            argument=name,
        )
    return finite(arr, name)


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
    lower: Any, upper: Any, name: str, dim: int | None = None, *, degenerate: bool = False
) -> Box:
    """A finite box with ``lower < upper`` per axis (``degenerate=True``: ``lower <= upper``,
    so a point is a box); ``name`` prefixes both ends (``name.lower``, ``name.upper``)."""
    lo = as_vector(lower, f"{name}.lower" if name else "lower", dim)
    up = as_vector(upper, f"{name}.upper" if name else "upper", lo.shape[0])
    empty = np.flatnonzero(up < lo if degenerate else ~(up > lo))
    if empty.size:
        j = int(empty[0])
        n = f"{name}.upper" if name else "upper"
        raise _fail(
            n, f"the box is empty on axis {j} (lower = {float(lo[j])!r}, upper = {float(up[j])!r})"
        )
    return Box(lo, up)


def as_box(value: Any, name: str, dim: int) -> Box:
    """A closed finite box in R^dim given as a :class:`~ctabs.boxes.Box` or a pair
    ``(lower, upper)``; an end of length 1 (or a scalar) is repeated on every axis. Every
    error names ``name`` itself (the ends are not arguments of their own)."""
    if value is None:
        raise _fail(name, "need a box (lower, upper), got None")
    if isinstance(value, Box):
        lo_in, hi_in = value.lower, value.upper
    else:
        try:
            lo_in, hi_in = value
        except (TypeError, ValueError):
            raise _fail(name, f"need a box (lower, upper), got {_show(value)}") from None
    ends = []
    for which, end in (("lower", lo_in), ("upper", hi_in)):
        a = np.atleast_1d(_numeric_array(end, name)).reshape(-1)
        if a.shape[0] == 1 and dim > 1:
            a = np.full(dim, a[0])
        if a.shape[0] != dim:
            raise _fail(name, f"the {which} end has length {a.shape[0]}, expected {dim}")
        if not np.all(np.isfinite(a)):
            raise _fail(name, f"the {which} end is not finite (a box must be compact)")
        ends.append(a)
    lo, hi = ends
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        k = int(bad[0])
        raise _fail(name, f"lower[{k}] = {lo[k]} > upper[{k}] = {hi[k]}")
    return Box(lo, hi)


def mask(x: Any, name: str, n: int, *, sink: int | None = None) -> NDArray[np.bool_]:
    """A boolean array of shape ``(n,)`` (0/1 integers accepted, nothing else), copied.

    A mask over an MDP's states gives its ``sink``: that entry of the copy is cleared (the
    sink is never safe and never a target)."""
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
        per_state = " (one entry per state, the sink included)" if sink is not None else ""
        raise _fail(name, f"need shape ({n},){per_state}, got {a.shape}")
    out = np.array(a, dtype=bool, order="C")
    if sink is not None:
        out[sink] = False
    return out


def index_array(x: Any, name: str) -> NDArray[np.int64]:
    """A 1-D array of integers (any integer dtype that fits int64), as int64."""
    a = np.asarray(x)
    if a.ndim != 1:
        raise _fail(name, f"need a 1-D array, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise _fail(name, f"need integers, got dtype {a.dtype}")
    if a.dtype == np.uint64 and a.size and a.max() > INT64_MAX:
        raise _fail(name, "entries exceed int64")
    return np.ascontiguousarray(a.astype(np.int64))


def names(x: Iterable[Any], name: str) -> list[str]:
    """A list of strings."""
    out = list(x)
    for k, v in enumerate(out):
        if not isinstance(v, str):
            raise _fail(name, f"entry {k} is {_show(v)}, not a string")
    return out


# ----------------------------------------------------------------------------------------
# Values read from a data file (the model file's TOML).
#
# A file is held to a stricter and differently worded standard than a Python argument:
# TOML has integers, so an integral float is not an integer here; its numbers feed LMIs
# and cell counts, so their magnitude is bounded; and the messages say "must be ...",
# naming the dotted key. Each check takes ``fail(key, why)``, which builds the exception
# (ctabs.app.modelfile passes one that adds the file's path and raises ModelFileError);
# :func:`_fail` gives an InvalidArgumentError.

Fail = Callable[[str, str], Exception]

# Largest magnitude of a number in a model file. Its matrices, boxes and constants feed
# LMIs (Clarabel's tolerances are relative, see ctabs.certificates._lmi.DATA_LIMIT) and
# products such as cell counts and Lipschitz constants; beyond this, float64 loses the small entries
# or overflows downstream. Rescale the units instead.
MAX_MAGNITUDE = 1e12

# Deepest list nesting the reader walks (a matrix is 2 levels; the TOML parser itself
# is recursive, so a file nested thousands deep is refused as too deep).
MAX_DEPTH = 32


def toml_number(fail: Fail, value: Any, key: str) -> float:
    """A finite number of magnitude at most :data:`MAX_MAGNITUDE` (not bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise fail(key, f"must be a number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:
        raise fail(key, f"{value} is too large (at most {MAX_MAGNITUDE:g})") from None
    if not math.isfinite(v):
        raise fail(key, f"must be finite, got {v}")
    if abs(v) > MAX_MAGNITUDE:
        raise fail(
            key, f"{v:g} is too large in magnitude (at most {MAX_MAGNITUDE:g}; rescale the units)"
        )
    return v


def toml_positive(fail: Fail, value: Any, key: str) -> float:
    """A number > 0, as :func:`toml_number`."""
    v = toml_number(fail, value, key)
    if v <= 0:
        raise fail(key, f"must be > 0, got {v}")
    return v


def toml_integer(fail: Fail, value: Any, key: str, minimum: int | None = None) -> int:
    """A TOML integer (not a float, not bool) >= ``minimum``, within int64."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise fail(key, f"must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise fail(key, f"must be >= {minimum}, got {value}")
    if value > INT64_MAX:
        raise fail(key, f"{value} is beyond the 64-bit integer range")
    return int(value)


def toml_array(fail: Fail, value: Any, key: str) -> NDArray[np.float64]:
    """A numeric array from a number or a (nested) list; rectangular and finite."""
    # Iterative, so a deeply nested list is refused by its depth, not by Python's stack.
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, list):
            if depth >= MAX_DEPTH:
                raise fail(key, f"lists nested more than {MAX_DEPTH} deep (a matrix has 2)")
            stack.extend((x, depth + 1) for x in v)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise fail(key, f"entries must be numbers, got {str(v)[:60]!r}")
        else:
            toml_number(fail, v, key)
    try:
        arr = np.array(value, dtype=float)
    except ValueError:
        raise fail(key, "rows have different lengths (not a rectangular array)") from None
    if arr.dtype == object:
        raise fail(key, "rows have different lengths (not a rectangular array)")
    if not np.all(np.isfinite(arr)):
        raise fail(key, "entries must be finite")
    return arr


def toml_matrix(
    fail: Fail, value: Any, key: str, rows: int | None, cols: int | None
) -> NDArray[np.float64]:
    """A matrix of shape ``(rows, cols)`` (None: any); a number is 1 × 1, and a flat list
    is a column when ``rows`` is its length (as the paper writes G ∈ Rⁿ), else a row."""
    arr = toml_array(fail, value, key)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1) if (rows is not None and arr.shape[0] == rows) else arr[None]
    if arr.ndim != 2:
        raise fail(key, f"must be a matrix, got {arr.ndim} dimensions")
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        want = f"({rows if rows is not None else '?'}, {cols if cols is not None else '?'})"
        raise fail(key, f"wrong shape {arr.shape}, expected {want}")
    return arr


def toml_vector(fail: Fail, value: Any, key: str, length: int | None) -> NDArray[np.float64]:
    """A list of ``length`` numbers (None: any); a number is a list of one."""
    arr = toml_array(fail, value, key)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise fail(key, f"must be a list of numbers, got {arr.ndim} dimensions")
    if length is not None and arr.shape[0] != length:
        raise fail(key, f"wrong length {arr.shape[0]}, expected {length}")
    return arr


def toml_per_axis(fail: Fail, value: Any, key: str, n: int) -> NDArray[np.float64]:
    """One number per axis of R^n; a single number is repeated on every axis."""
    arr = toml_vector(fail, value, key, None)
    if arr.shape[0] == 1 and n > 1:
        arr = np.repeat(arr, n)
    if arr.shape[0] != n:
        raise fail(key, f"wrong length {arr.shape[0]}, expected {n}")
    return arr


def toml_box(fail: Fail, lower: Any, upper: Any, key: str, dim: int) -> Box:
    """The ends of a closed box ``key.lower <= key.upper`` in R^dim (a point is a box)."""
    lo = toml_vector(fail, lower, f"{key}.lower", dim)
    hi = toml_vector(fail, upper, f"{key}.upper", dim)
    bad = np.nonzero(lo > hi)[0]
    if bad.size:
        j = int(bad[0])
        raise fail(key, f"lower > upper on axis {j} ({lo[j]} > {hi[j]})")
    return Box(lo, hi)
