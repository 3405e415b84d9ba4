"""The one type for an axis-aligned box: the compact sets X, X̂, Ŵ, the safe and target
sets and the atomic propositions are all :class:`Box` inside the package.

Public functions keep accepting ``(lower, upper)`` pairs; they turn them into a Box with
:func:`ctabs._validation.as_box` (or :func:`ctabs._validation.box` when the ends come as
two arguments), which is where a box given by a user is checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ctabs.exceptions import InvalidArgumentError

__all__ = ["Box"]


def _end(x: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        a = np.array(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidArgumentError(f"{name}: need an array of numbers", name) from None
    if np.any(np.isnan(a)):
        raise InvalidArgumentError(
            f"{name}: entry {int(np.flatnonzero(np.isnan(a))[0])} is NaN", name
        )
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Box:
    """The closed box ``[lower, upper] = {x : lower <= x <= upper}`` in R^dim.

    Frozen: the ends are read-only float64 vectors of one length, never NaN. A box with
    ``lower > upper`` on some axis is the empty set (``empty``); it arises from
    :meth:`shrink` (the abstract specification ``Eq_17`` deflates the safe set by ε) and is
    never accepted from a user (:func:`ctabs._validation.as_box` refuses it).

    Parameters
    ----------
    lower, upper : array_like of float, shape (dim,)
    """

    lower: NDArray[np.float64]
    upper: NDArray[np.float64]

    def __post_init__(self) -> None:
        lo = _end(self.lower, "lower")
        hi = _end(self.upper, "upper")
        if lo.shape != hi.shape:
            raise InvalidArgumentError(
                f"upper: the ends of a box need one length, got {lo.size} and {hi.size}", "upper"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return bool(
            np.array_equal(self.lower, other.lower) and np.array_equal(self.upper, other.upper)
        )

    def __hash__(self) -> int:
        return hash((self.lower.tobytes(), self.upper.tobytes()))

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    @property
    def empty(self) -> bool:
        return bool(np.any(self.lower > self.upper))

    def as_tuple(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return (self.lower, self.upper)

    def shrink(self, eps: float) -> Box:
        """The box deflated by ``eps`` on every coordinate (may be empty); ``eps < 0``
        inflates it."""
        return Box(self.lower + eps, self.upper - eps)

    def grow(self, eps: float) -> Box:
        """The box inflated by ``eps`` on every coordinate."""
        return Box(self.lower - eps, self.upper + eps)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Boolean mask over the leading axes of ``points`` (last axis = coordinates)."""
        x = np.asarray(points)
        return np.asarray(np.all((x >= self.lower) & (x <= self.upper), axis=-1))

    def to_dict(self) -> dict[str, list[float]]:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist()}
