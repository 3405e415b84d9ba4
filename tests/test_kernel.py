"""The transition kernel of ``Eq:1`` against an independent computation with SciPy's
normal distribution (cell probabilities as CDF/SF differences, truncation rule applied
independently), plus deterministic kernels against Grid.index_of."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.stats import norm


def reference_axis(grid: ctabs.Grid, j: int, mean: float, sigma: float, cutoff: float):
    """Kept 1-D cell probabilities (dict cell -> p) and the in-box mass on axis j."""
    e = grid.axis_edges(j)
    lo, hi = e[:-1], e[1:]
    if sigma == 0.0:
        inside = grid.lower[j] <= mean <= grid.upper[j]
        if not inside:
            return {}, 0.0
        # The cell whose [lo, hi) holds the mean; the upper face belongs to the last cell.
        i = int(np.searchsorted(e[1:-1], mean, side="right"))
        return {i: 1.0}, 1.0
    # SF differences right of the mean, CDF differences left of it: both accurate there.
    p = np.where(
        lo >= mean,
        norm.sf(lo, mean, sigma) - norm.sf(hi, mean, sigma),
        norm.cdf(hi, mean, sigma) - norm.cdf(lo, mean, sigma),
    )
    keep = (p >= cutoff) & (p > 0)
    a, b = grid.lower[j], grid.upper[j]
    inside = (
        norm.sf(a, mean, sigma) - norm.sf(b, mean, sigma)
        if a >= mean
        else norm.cdf(b, mean, sigma) - norm.cdf(a, mean, sigma)
    )
    return {int(i): float(p[i]) for i in np.flatnonzero(keep)}, float(inside)


def reference_row(grid, flat, shift, sigma, cutoff):
    """Dense row over n_states (sink last) and the mass dropped by truncation alone."""
    c = grid.center_of(flat)
    axes = [reference_axis(grid, j, c[j] + shift[j], sigma[j], cutoff) for j in range(grid.dim)]
    row = np.zeros(grid.n_cells + 1)
    mesh = [np.array(list(a[0].keys()), dtype=np.int64) for a in axes]
    vals = [np.array(list(a[0].values())) for a in axes]
    if all(m.size for m in mesh):
        idx = np.stack(np.meshgrid(*mesh, indexing="ij"), axis=-1).reshape(-1, grid.dim)
        pv = np.prod(np.stack(np.meshgrid(*vals, indexing="ij"), axis=-1).reshape(-1, grid.dim), 1)
        row[grid.flat_index(idx)] = pv
    kept = np.prod([sum(a[0].values()) for a in axes])
    inside = np.prod([a[1] for a in axes])
    row[-1] = max(1.0 - row[:-1].sum(), 0.0)
    return row, max(inside - kept, 0.0)


@st.composite
def problems(draw):
    dim = draw(st.integers(1, 3))
    counts = [draw(st.integers(1, 6)) for _ in range(dim)]
    lower = [draw(st.floats(-3, 3)) for _ in range(dim)]
    length = [draw(st.floats(0.5, 4)) for _ in range(dim)]
    grid = ctabs.Grid(lower, np.add(lower, length), counts=counts)
    n_u = draw(st.integers(1, 3))
    inputs = np.array(
        [[draw(st.floats(-2, 2)) for _ in range(dim)] for _ in range(n_u)], dtype=float
    )
    sigma = np.array(
        [draw(st.sampled_from([0.0, 0.05, 0.3, 1.0, 3.0])) for _ in range(dim)], dtype=float
    )
    cutoff = draw(st.sampled_from([0.0, 1e-12, 1e-6, 1e-2]))
    return grid, inputs, sigma, cutoff


@given(problems())
def test_kernel_matches_scipy(p):
    grid, inputs, sigma, cutoff = p
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=cutoff)
    A, rg = mdp.to_scipy()
    n_u = inputs.shape[0]
    assert mdp.n_states == grid.n_cells + 1 and mdp.sink == grid.n_cells
    assert np.array_equal(rg[:-1], np.arange(grid.n_cells + 1) * n_u)
    assert rg[-1] == grid.n_cells * n_u + 1
    dropped = 0.0
    for s in range(grid.n_cells):
        for iu in range(n_u):
            ref, drop = reference_row(grid, s, inputs[iu], sigma, cutoff)
            dropped = max(dropped, drop)
            got = A[s * n_u + iu].toarray().ravel()
            # Same support, except where SciPy underflows to 0 a little earlier than
            # erfc (subnormal numbers, far below any probability that matters).
            differ = (got[:-1] > 0) != (ref[:-1] > 0)
            assert np.all(np.maximum(got[:-1], ref[:-1])[differ] < 1e-290), (s, iu)
            np.testing.assert_allclose(got[:-1], ref[:-1], rtol=1e-12, atol=1e-300)
            assert abs(got[-1] - ref[-1]) < 1e-14
            assert abs(got.sum() - 1.0) < 1e-14
    # The sink: absorbing self-loops.
    assert A[-1, mdp.sink] == 1.0 and A[-1].nnz == 1
    assert mdp.dropped_mass == pytest.approx(dropped, abs=1e-14)
    assert mdp.nnz == A.nnz


@given(problems())
def test_deterministic_successor_is_pi_of_the_mean(p):
    grid, inputs, _, _ = p
    mdp = ctabs.build_mdp(grid, inputs)
    A, _ = mdp.to_scipy()
    centers = grid.centers()
    for iu, u in enumerate(inputs):
        succ = grid.index_of(centers + u)
        rows = A[np.arange(grid.n_cells) * inputs.shape[0] + iu]
        assert np.all(np.diff(rows.indptr) == 1)
        assert np.array_equal(rows.indices, succ)
        assert np.all(rows.data == 1.0)
    assert mdp.dropped_mass == 0.0


def test_internal_inputs_are_u_major_and_match_the_shift():
    grid = ctabs.Grid([0.0, 0.0], [3.0, 2.0], counts=[6, 4])
    inputs = np.array([[0.0, 0.0], [0.5, -0.25]])
    D = np.array([[1.0], [0.5]])
    w = np.array([[-0.3], [0.0], [0.4]])
    mdp = ctabs.build_mdp(grid, inputs, noise_std=[0.2, 0.1], D_tilde=D, w_points=w)
    assert mdp.n_internal == 3 and mdp.n_choices == grid.n_cells * 6 + 3
    A, rg = mdp.to_scipy()
    for s in (0, 7, 23):
        for iu in range(2):
            for iw in range(3):
                shift = inputs[iu] + D @ w[iw]
                ref, _ = reference_row(grid, s, shift, np.array([0.2, 0.1]), 1e-12)
                got = A[rg[s] + iu * 3 + iw].toarray().ravel()
                np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    assert np.all(A[rg[-2] : rg[-1]].indices == mdp.sink)


def test_orthogonal_R_tilde_equals_noise_std(rng):
    grid = ctabs.Grid([0.0, -1.0, 0.0], [2.0, 1.0, 1.0], counts=[5, 4, 3])
    sigma = np.array([0.3, 0.2, 0.5])
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    # Rows of diag(σ) Q are orthogonal, so R̃R̃ᵀ = diag(σ²) up to rounding.
    R = np.diag(sigma) @ Q
    inputs = np.array([[0.1, 0.0, -0.2], [0.0, 0.3, 0.0]])
    a = ctabs.build_mdp(grid, inputs, R_tilde=R).to_scipy()[0]
    b = ctabs.build_mdp(grid, inputs, noise_std=sigma).to_scipy()[0]
    assert (a != 0).nnz == (b != 0).nnz
    np.testing.assert_allclose(a.toarray(), b.toarray(), rtol=1e-12, atol=1e-15)


def test_plan_without_materializing_reports_the_same_counts():
    grid = ctabs.Grid([0.0, 0.0], [5.0, 5.0], counts=[20, 20])
    inputs = np.array([[0.0, 0.0], [0.25, 0.0], [0.0, -0.5]])
    full = ctabs.build_mdp(grid, inputs, noise_std=0.3, cutoff=1e-9)
    lazy = ctabs.build_mdp(grid, inputs, noise_std=0.3, cutoff=1e-9, materialize=False)
    assert not lazy.materialized and lazy.structure is not None
    assert (lazy.nnz, lazy.n_choices, lazy.n_states) == (full.nnz, full.n_choices, full.n_states)
    assert lazy.dropped_mass == full.dropped_mass > 0
    with pytest.raises(ctabs.InvalidArgumentError, match="materialize"):
        lazy.to_scipy()


def test_memory_limit_states_the_estimate():
    grid = ctabs.Grid([0.0, 0.0], [5.0, 5.0], counts=[30, 30])
    inputs = np.zeros((2, 2))
    plan = ctabs.build_mdp(grid, inputs, noise_std=0.4, materialize=False)
    # 12 bytes per nonzero, indptr and row groups twice (usize, then the int64 copy).
    need = 12 * plan.nnz + 16 * (plan.n_choices + plan.n_states + 2)
    with pytest.raises(ctabs.MemoryLimitError) as e:
        ctabs.build_mdp(grid, inputs, noise_std=0.4, memory_limit=need - 1)
    assert e.value.estimate_bytes == need and e.value.limit_bytes == need - 1
    assert f"({need} bytes)" in str(e.value) and f"({need - 1} bytes)" in str(e.value)
    ctabs.build_mdp(grid, inputs, noise_std=0.4, memory_limit=need)


def test_tail_probabilities_keep_relative_accuracy():
    # A cell 20σ away: Φ differences would round to 0, the erfc form keeps ~1e-89.
    grid = ctabs.Grid([0.0], [30.0], counts=[30])
    mdp = ctabs.build_mdp(grid, [[0.0]], noise_std=0.5, cutoff=0.0)
    A, _ = mdp.to_scipy()
    row = A[0].toarray().ravel()  # mean 0.5, cell 10 = [10, 11) is 19σ..21σ away
    ref = norm.sf(10.0, 0.5, 0.5) - norm.sf(11.0, 0.5, 0.5)
    assert ref > 0 and row[10] == pytest.approx(ref, rel=1e-12, abs=0)
