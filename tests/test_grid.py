"""The quantization Π (``eq:Pi_delta``): cells, centres, δ, the sink index, index round trips."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st


@st.composite
def grids(draw):
    dim = draw(st.integers(1, 4))
    lower = [draw(st.floats(-100, 100)) for _ in range(dim)]
    length = [draw(st.floats(1e-3, 50)) for _ in range(dim)]
    counts = [draw(st.integers(1, 9)) for _ in range(dim)]
    return ctabs.Grid(lower, np.add(lower, length), counts=counts)


@given(
    grids(),
    st.integers(0, 2**31),
    st.lists(st.floats(0.0, 1.0, exclude_max=True), min_size=4, max_size=4),
)
def test_every_point_of_a_cell_maps_to_the_cell(g, k, frac):
    flat = k % g.n_cells
    m = g.multi_index(flat)
    edges = [g.axis_edges(j) for j in range(g.dim)]
    # A point of [lo, hi) of each axis (the lower face included).
    x = np.array(
        [edges[j][m[j]] + frac[j] * (edges[j][m[j] + 1] - edges[j][m[j]]) for j in range(g.dim)]
    )
    x = np.minimum(x, [np.nextafter(edges[j][m[j] + 1], -np.inf) for j in range(g.dim)])
    assert g.index_of(x) == flat
    c = g.centers()[flat]
    np.testing.assert_allclose(c, [(edges[j][m[j]] + edges[j][m[j] + 1]) / 2 for j in range(g.dim)])
    # δ up to rounding: a few ulps of the coordinates and of the norms themselves (at the
    # lower corner ‖x − c‖ and δ = ½‖η‖ are equal in exact arithmetic and are computed
    # differently; seen: x = 0, a difference of one ulp of δ)
    tol = 8 * np.finfo(float).eps * max(float(np.abs(x).max()), g.delta)
    assert np.linalg.norm(x - c) <= g.delta + tol


@given(grids(), st.integers(0, 2**31))
def test_delta_is_attained_at_the_lower_corner(g, k):
    flat = k % g.n_cells
    m = g.multi_index(flat)
    corner = np.array([g.axis_edges(j)[m[j]] for j in range(g.dim)])
    assert g.index_of(corner) == flat
    dist = np.linalg.norm(corner - g.centers()[flat])
    assert dist == pytest.approx(
        g.delta, rel=1e-12, abs=8 * np.finfo(float).eps * np.abs(corner).max()
    )
    assert g.delta == pytest.approx(0.5 * np.linalg.norm((g.upper - g.lower) / g.counts))


@given(grids(), st.integers(0, 3), st.floats(1e-9, 10.0))
def test_outside_the_closed_box_is_the_sink(g, j, eps):
    j %= g.dim
    x = g.centers()[:1].copy()
    x[0, j] = g.upper[j] + eps * (g.upper[j] - g.lower[j])
    assert g.index_of(x)[0] == g.n_cells
    x[0, j] = g.lower[j] - eps * (g.upper[j] - g.lower[j])
    assert g.index_of(x)[0] == g.n_cells
    # The upper face belongs to the last cell.
    x[0, j] = g.upper[j]
    assert g.multi_index(g.index_of(x)[0])[j] == g.counts[j] - 1


@given(grids())
def test_flat_and_multi_index_round_trip_in_c_order(g):
    flat = np.arange(g.n_cells)
    m = g.multi_index(flat)
    assert np.array_equal(g.flat_index(m), flat)
    assert np.array_equal(m, np.stack(np.unravel_index(flat, tuple(g.counts)), axis=1))
    assert np.array_equal(g.index_of(g.centers()), flat)
    assert g.centers().shape == (g.n_cells, g.dim)


def test_widths_and_counts():
    g = ctabs.Grid([20.0], [21.0], widths=0.1)
    assert g.counts.tolist() == [10] and g.widths[0] == pytest.approx(0.1)
    g2 = ctabs.Grid([0, 0], [1, 2], counts=[4, 5])
    assert g2.n_cells == 20 and g2.dim == 2 and g2.counts.dtype == np.int64
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctabs.Grid([0.0], [1.0], widths=0.3)
    assert e.value.argument == "widths"


@given(grids(), st.integers(0, 2**31))
def test_a_grid_pickles_with_its_compiled_grid(g, k):
    # Dask sends grids to its workers by pickle; the copy must quantize as the original.
    import copy
    import pickle

    h = pickle.loads(pickle.dumps(g))
    assert h == g and hash(h) == hash(g) and h is not g
    for a in ("lower", "upper", "widths", "counts"):
        assert np.array_equal(getattr(h, a), getattr(g, a))
        assert getattr(h, a).dtype == getattr(g, a).dtype
    assert (h.dim, h.n_cells, h.delta) == (g.dim, g.n_cells, g.delta)
    assert h._core.n_cells == g.n_cells and h._core.dim == g.dim
    pts = np.random.default_rng(k).uniform(g.lower - 1, g.upper + 1, size=(50, g.dim))
    assert np.array_equal(h.index_of(pts), g.index_of(pts))
    assert np.array_equal(copy.deepcopy(g).index_of(pts), g.index_of(pts))


@given(grids())
def test_centres_of_every_cell_agree_bit_for_bit(g):
    # centers() (NumPy, per axis) and center_of (the compiled grid's centres, the ones its
    # kernels shift) are two computations of Π's representatives: they must be identical.
    flat = np.arange(g.n_cells)
    np.testing.assert_array_equal(g.center_of(flat), g.centers())
    for j in range(g.dim):
        got = g.center_of(flat)[:, j]
        np.testing.assert_array_equal(np.unique(got), g.axis_centers(j))
    assert g.center_of(np.int64(g.n_cells - 1)).shape == (g.dim,)
    assert g.center_of(flat.reshape(-1, 1)).shape == (g.n_cells, 1, g.dim)


def test_index_of_and_center_of_refuse_bad_points():
    g = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[2, 3])
    for bad, arg in [
        (np.zeros((4, 3)), "points"),
        ([[0.0, np.nan]], "points"),
        ([["a", "b"]], "points"),
    ]:
        with pytest.raises(ctabs.InvalidArgumentError) as e:
            g.index_of(bad)
        assert e.value.argument == arg
    for bad in ([6], [-1], [0.5]):
        with pytest.raises(ctabs.InvalidArgumentError) as e:
            g.center_of(np.asarray(bad))
        assert e.value.argument == "flat"
    # an empty batch is an empty answer, not an error
    assert g.index_of(np.zeros((0, 2))).shape == (0,)
