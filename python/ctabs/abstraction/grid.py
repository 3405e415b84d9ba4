"""The quantization Π of ``Eq:1`` (eq. ``eq:Pi_delta``): a uniform rectilinear grid."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ctabs import _core
from ctabs import _validation as v
from ctabs._validation import as_matrix, as_vector
from ctabs.boxes import Box
from ctabs.exceptions import InvalidArgumentError

__all__ = ["Grid", "as_matrix", "as_vector"]

# Python ints and the Rust core both index states with 32 bits.
_MAX_CELLS = 2**32 - 2


# (upper - lower) / widths must be this close to an integer for `widths` to be accepted.
_WIDTH_REL_TOL = 1e-9


class Grid:
    """Uniform grid on the box ``[lower, upper]`` with cell centres as representatives.

    Cell ``i`` on axis ``j`` is ``[lower_j + i η_j, lower_j + (i+1) η_j)``; the box's upper
    face belongs to the last cell, so every point of the closed box has a cell. Cells are
    numbered in row-major (C) order, last axis fastest; points outside the box map to the
    sink index ``n_cells``.

    Parameters
    ----------
    lower, upper : array_like, shape (dim,)
        The box X̂ (finite, ``lower < upper`` on every axis).
    widths : array_like, shape (dim,) or float, optional
        Cell widths η. ``(upper - lower) / widths`` must be an integer on every axis (within
        a relative 1e-9); the widths are then recomputed as ``(upper - lower) / counts``.
    counts : array_like of int, shape (dim,) or int, optional
        Number of cells per axis. Give exactly one of ``widths`` and ``counts``.

    Attributes
    ----------
    lower, upper, widths : ndarray of float64, shape (dim,)
    counts : ndarray of int64, shape (dim,)
    dim, n_cells : int
    delta : float
        ``δ = sup_x ||Π(x) − x||₂ = ½ ||η||₂`` (half the cell diagonal, attained at a
        corner; the paper's cell diameter is twice this).
    """

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        widths: ArrayLike | None = None,
        counts: ArrayLike | None = None,
    ) -> None:
        b = v.box(lower, upper, "")
        lo, up = b.lower, b.upper
        dim = b.dim
        if (widths is None) == (counts is None):
            raise InvalidArgumentError("give exactly one of `widths` and `counts`", "widths")
        if widths is not None:
            w = as_vector(widths, "widths", dim)
            bad = np.flatnonzero(~(w > 0))
            if bad.size:
                j = int(bad[0])
                raise InvalidArgumentError(
                    f"widths: axis {j} has width {float(w[j])!r} <= 0", "widths"
                )
            with np.errstate(over="ignore"):
                ratio = (up - lo) / w
            huge = np.flatnonzero(~(ratio <= _MAX_CELLS + 0.5))
            if huge.size:
                j = int(huge[0])
                raise InvalidArgumentError(
                    f"widths: on axis {j} a width of {float(w[j])!r} gives "
                    f"{float(ratio[j]):.4g} cells, more than the {_MAX_CELLS} states a grid "
                    "can index",
                    "widths",
                )
            n = np.rint(ratio)
            tol = _WIDTH_REL_TOL * np.maximum(ratio, 1)
            off = np.flatnonzero((np.abs(ratio - n) > tol) | (n < 1))
            if off.size:
                j = int(off[0])
                raise InvalidArgumentError(
                    f"widths: on axis {j} the box length {float(up[j] - lo[j])!r} is not a whole "
                    f"number of cells of width {float(w[j])!r} ({float(ratio[j])!r}); "
                    "pass `counts` instead",
                    "widths",
                )
            cnt = n.astype(np.int64)
        else:
            cnt = v.integer_vector(counts, "counts", dim, minimum=1)
        total = 1
        for k in cnt:
            total *= int(k)
        if total > _MAX_CELLS:
            raise InvalidArgumentError(
                f"counts: {total} cells exceed the 32-bit state index range "
                f"(at most {_MAX_CELLS} cells)",
                "counts",
            )
        self.lower: NDArray[np.float64] = lo
        self.upper: NDArray[np.float64] = up
        self.counts: NDArray[np.int64] = cnt
        # Same formula as the Rust core (grid.rs), so both sides see the same edges.
        self.widths: NDArray[np.float64] = (up - lo) / cnt
        self.dim: int = dim
        self.n_cells: int = total
        self.delta: float = 0.5 * float(np.sqrt(np.sum(self.widths**2)))
        for a in (self.lower, self.upper, self.counts, self.widths):
            a.flags.writeable = False
        # The compiled grid, validated once: Π (`index_of`) and every kernel and engine of
        # the core run on it.
        self._core: _core.Grid = _core.Grid(
            np.ascontiguousarray(lo), np.ascontiguousarray(up), cnt.astype(np.uint64)
        )

    def __reduce__(self) -> tuple[type[Grid], tuple[Any, ...]]:
        # The compiled grid does not pickle; the constructor rebuilds it (Dask sends grids
        # to its workers).
        return (type(self), (self.lower, self.upper, None, self.counts))

    def __repr__(self) -> str:
        return (
            f"Grid(lower={self.lower.tolist()}, upper={self.upper.tolist()}, "
            f"counts={self.counts.tolist()})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return (
            np.array_equal(self.lower, other.lower)
            and np.array_equal(self.upper, other.upper)
            and np.array_equal(self.counts, other.counts)
        )

    def __hash__(self) -> int:
        return hash((self.lower.tobytes(), self.upper.tobytes(), self.counts.tobytes()))

    @property
    def box(self) -> Box:
        """The gridded box ``[lower, upper]``."""
        return Box(self.lower, self.upper)

    @property
    def strides(self) -> NDArray[np.int64]:
        """Flat-index step of one cell along each axis (C order)."""
        s = np.ones(self.dim, dtype=np.int64)
        for j in range(self.dim - 2, -1, -1):
            s[j] = s[j + 1] * self.counts[j + 1]
        return s

    def axis_edges(self, j: int) -> NDArray[np.float64]:
        """The ``counts[j] + 1`` cell faces on axis ``j`` (the last one is ``upper[j]``)."""
        e = self.lower[j] + np.arange(self.counts[j] + 1) * self.widths[j]
        e[-1] = self.upper[j]
        return e

    def axis_centers(self, j: int) -> NDArray[np.float64]:
        """Cell centres on axis ``j``."""
        return self.lower[j] + (np.arange(self.counts[j]) + 0.5) * self.widths[j]

    def centers(self) -> NDArray[np.float64]:
        """Cell centres, shape ``(n_cells, dim)``, row ``i`` the centre of flat cell ``i``."""
        axes = [self.axis_centers(j) for j in range(self.dim)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def index_of(self, points: ArrayLike) -> NDArray[np.int64]:
        """Flat index of Π(x) for each point; ``n_cells`` (the sink) outside the closed box.

        Parameters
        ----------
        points : array_like, shape (n, dim) or (dim,)

        Returns
        -------
        ndarray of int64, shape (n,) (or a 0-d array for a single point)
        """
        p = v._numeric_array(points, "points")
        single = p.ndim == 1
        if single:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] != self.dim:
            raise InvalidArgumentError(
                f"points: need shape (n, {self.dim}), got {np.shape(points)}", "points"
            )
        if np.isnan(p).any():
            raise InvalidArgumentError("points: contains NaN", "points")
        # The core's one quantizer (grid::axis_cell), the one the kernels and engines use.
        flat = self._core.index_of(np.ascontiguousarray(p))
        return flat[0] if single else flat

    def flat_index(self, multi: ArrayLike) -> NDArray[np.int64]:
        """Flat index of multi-indices, shape ``(n, dim)`` or ``(dim,)``."""
        m = np.asarray(multi)
        if m.shape[-1:] != (self.dim,) or not np.issubdtype(m.dtype, np.integer):
            raise InvalidArgumentError(
                f"multi: need integers of shape (n, {self.dim}), got {m.shape} {m.dtype}", "multi"
            )
        if np.any(m < 0) or np.any(m >= self.counts):
            raise InvalidArgumentError("multi: index outside the grid", "multi")
        return np.asarray(m @ self.strides, dtype=np.int64)

    def multi_index(self, flat: ArrayLike) -> NDArray[np.int64]:
        """Multi-indices of flat indices; shape ``(n, dim)`` (or ``(dim,)``)."""
        f = np.asarray(flat)
        if not np.issubdtype(f.dtype, np.integer):
            raise InvalidArgumentError(f"flat: need integers, got {f.dtype}", "flat")
        if np.any(f < 0) or np.any(f >= self.n_cells):
            raise InvalidArgumentError(f"flat: index outside 0..{self.n_cells - 1}", "flat")
        return np.stack(np.unravel_index(f, tuple(int(c) for c in self.counts)), axis=-1).astype(
            np.int64
        )

    def center_of(self, flat: ArrayLike) -> NDArray[np.float64]:
        """Centres of the given flat cells, shape ``flat.shape + (dim,)``: the values of Π."""
        f = np.asarray(flat)
        if not np.issubdtype(f.dtype, np.integer):
            raise InvalidArgumentError(f"flat: need integers, got {f.dtype}", "flat")
        if np.any(f < 0) or np.any(f >= self.n_cells):
            raise InvalidArgumentError(f"flat: index outside 0..{self.n_cells - 1}", "flat")
        # The core's centres (grid::Grid::axis_center), the ones its kernels shift.
        c = self._core.center_of(np.ascontiguousarray(f.reshape(-1), dtype=np.int64))
        return c.reshape(f.shape + (self.dim,))
