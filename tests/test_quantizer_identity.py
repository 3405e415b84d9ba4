"""Π is implemented once, in Rust (``grid::axis_cell``): the sparse kernels, the affine
kernels and the structured engine call it, and so does ``ctabs.Grid.index_of`` through the
compiled grid. A point that one path puts in a different cell than another would make the
MDP describe another abstraction than the one the controller runs, so the paths must agree
bit for bit, on cell faces too. What stays in Python is the grid's geometry (``axis_edges``,
``axis_centers``, ``centers``): the faces are checked here against the compiled Π, the
centres in tests/test_grid.py against the compiled centres.

The kernels' quantizer is reached through the compiled module: a deterministic kernel has
one successor per row, and that successor is Rust's Π of the row's mean. The means are
computed here with the same floating-point operations as in Rust (a cell centre plus a
shift for ``build_mdp``; the input itself for ``build_affine_mdp`` with Ã = 0, B̃ = I,
c = 0, where every product and sum is exact), so both sides quantize the same doubles.
"""

from __future__ import annotations

import ctabs
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

_FINITE = {"allow_nan": False, "allow_infinity": False}


@st.composite
def grids(draw: st.DrawFn) -> ctabs.Grid:
    dim = draw(st.integers(1, 3))
    lower = [draw(st.floats(-1e3, 1e3, **_FINITE)) for _ in range(dim)]
    length = [draw(st.floats(1e-3, 1e3, **_FINITE)) for _ in range(dim)]
    upper = [lo + ln for lo, ln in zip(lower, length, strict=True)]
    cap = {1: 40, 2: 12, 3: 6}[dim]
    counts = [draw(st.integers(1, cap)) for _ in range(dim)]
    return ctabs.Grid(lower, upper, counts=counts)


def _faces(g: ctabs.Grid, j: int) -> np.ndarray:
    """The faces lower + k·width of axis j, computed as the Rust core computes them, the
    box's faces, and their floating-point neighbours on both sides."""
    k = np.arange(int(g.counts[j]) + 1, dtype=float)
    f = np.concatenate([g.lower[j] + k * g.widths[j], [g.lower[j], g.upper[j]]])
    return np.concatenate([f, np.nextafter(f, -np.inf), np.nextafter(f, np.inf)])


def _points(g: ctabs.Grid, rng: np.random.Generator, n: int) -> np.ndarray:
    """n points, each coordinate a face (or a neighbour of one), a random point of the box,
    or a point just outside it."""
    cols = []
    for j in range(g.dim):
        faces = _faces(g, j)
        span = g.upper[j] - g.lower[j]
        pool = np.concatenate(
            [
                faces,
                rng.uniform(g.lower[j], g.upper[j], size=faces.size),
                [g.lower[j] - 0.25 * span, g.upper[j] + 0.25 * span],
            ]
        )
        cols.append(rng.choice(pool, size=n))
    return np.stack(cols, axis=1)


def _successors(mdp: ctabs.FiniteMDP, n_rows: int) -> np.ndarray:
    """The one successor of each of the first n_rows rows of a deterministic MDP."""
    A, _ = mdp.to_scipy()
    A = A.tocsr()[:n_rows]
    assert np.all(np.diff(A.indptr) == 1), "a deterministic row has exactly one successor"
    assert np.all(A.data == 1.0)
    return A.indices.astype(np.int64)


@given(grids(), st.integers(0, 2**32 - 1))
def test_affine_kernel_quantizer_is_the_python_one(g: ctabs.Grid, seed: int) -> None:
    """Rust's Π (through the affine kernels' axes) of arbitrary points, faces and their
    neighbours included, equals ctabs.Grid.index_of."""
    rng = np.random.default_rng(seed)
    pts = _points(g, rng, 60)
    mdp = ctabs.build_affine_mdp(
        g, np.zeros((g.dim, g.dim)), np.eye(g.dim), pts, c=np.zeros(g.dim), noise_std=0.0
    )
    # every cell's rows map the inputs alone (Ã = 0): check the first cell's
    rust = _successors(mdp, pts.shape[0])
    python = np.asarray(g.index_of(pts), dtype=np.int64)
    np.testing.assert_array_equal(rust, python)


@given(grids(), st.integers(0, 2**32 - 1))
def test_shift_kernel_quantizer_is_the_python_one(g: ctabs.Grid, seed: int) -> None:
    """Rust's Π in the shift-form kernel (centre + ν̂) equals ctabs.Grid.index_of of the
    same sums, for shifts by whole and half cells (onto the faces, where rounding decides)
    and random ones."""
    rng = np.random.default_rng(seed)
    k = rng.integers(-2 * int(g.counts.max()), 2 * int(g.counts.max()) + 1, size=(8, g.dim))
    half_cells = 0.5 * k * g.widths
    wiggle = rng.uniform(-1.0, 1.0, size=(4, g.dim)) * g.widths * rng.choice([1e-15, 1.0])
    shifts = np.concatenate([np.zeros((1, g.dim)), half_cells, wiggle])
    mdp = ctabs.build_mdp(g, shifts, noise_std=np.zeros(g.dim))
    rust = _successors(mdp, g.n_cells * shifts.shape[0]).reshape(g.n_cells, shifts.shape[0])
    means = g.centers()[:, None, :] + shifts[None, :, :]
    python = np.asarray(g.index_of(means.reshape(-1, g.dim)), dtype=np.int64)
    np.testing.assert_array_equal(rust, python.reshape(g.n_cells, shifts.shape[0]))


def test_faces_are_tested() -> None:
    """The point sets above do reach the cases where the division rounds across a face:
    on this grid, lower + k·width divided back gives k − 1 + something for some face k, and
    both quantizers still put the face in cell k."""
    g = ctabs.Grid([0.3], [1.0], counts=[7])
    faces = g.lower[0] + np.arange(7) * g.widths[0]
    naive = np.floor((faces - g.lower[0]) / g.widths[0]).astype(np.int64)
    assert np.any(naive != np.arange(7))  # the plain formula misplaces some face
    pts = faces[:, None]
    mdp = ctabs.build_affine_mdp(g, [[0.0]], [[1.0]], pts, noise_std=0.0)
    np.testing.assert_array_equal(_successors(mdp, 7), np.arange(7))
    np.testing.assert_array_equal(g.index_of(pts), np.arange(7))


@given(grids())
def test_python_faces_are_the_faces_of_the_compiled_quantizer(g: ctabs.Grid) -> None:
    """Grid.axis_edges (NumPy) gives the faces where the compiled Π changes cell: face k is
    the first point of cell k, its lower neighbour is in cell k − 1, and the box's upper
    face is in the last cell."""
    mid = g.centers()[0]
    for j in range(g.dim):
        e = g.axis_edges(j)
        n = int(g.counts[j])

        def cell(xs: np.ndarray, j: int = j) -> np.ndarray:
            pts = np.tile(mid, (xs.size, 1))
            pts[:, j] = xs
            flat = g.index_of(pts)
            assert np.all(flat < g.n_cells)
            return np.asarray(g.multi_index(flat), dtype=np.int64).reshape(-1, g.dim)[:, j]

        np.testing.assert_array_equal(cell(e[:n]), np.arange(n))
        np.testing.assert_array_equal(cell(np.nextafter(e[1:n], -np.inf)), np.arange(n - 1))
        np.testing.assert_array_equal(cell(e[n:]), [n - 1])
        outside = np.tile(mid, (2, 1))
        outside[:, j] = [np.nextafter(e[0], -np.inf), np.nextafter(e[n], np.inf)]
        np.testing.assert_array_equal(g.index_of(outside), [g.n_cells, g.n_cells])
