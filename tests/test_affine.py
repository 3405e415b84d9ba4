"""General affine kernels x' = Ã x + B̃ u + c + R̃ς against an independent SciPy
computation, the shift kernel, a factorization identity, and Monte Carlo."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError
from scipy.special import ndtr
from scipy.stats import binomtest


def _scipy_kernel(grid, A, B, U, c, sigma, cutoff):
    """Dense (n_cells * n_u, n_cells + 1) kernel from SciPy's normal CDF, TRUNCATION RULE
    per axis, products, the rest to the sink column."""
    dim, n_cells = grid.dim, grid.n_cells
    centres = grid.centers()
    K = np.zeros((n_cells * len(U), n_cells + 1))
    edges = []
    for j in range(dim):
        lo = grid.lower[j] + np.arange(grid.counts[j]) * grid.widths[j]
        hi = np.append(lo[1:], grid.upper[j])
        edges.append((lo, hi))
    for s in range(n_cells):
        for iu, u in enumerate(U):
            mean = A @ centres[s] + B @ u + c
            row = np.ones(1)
            for j in range(dim):
                lo, hi = edges[j]
                if sigma[j] == 0:
                    p = np.zeros(grid.counts[j])
                    if grid.lower[j] <= mean[j] <= grid.upper[j]:
                        k = min(
                            int(np.floor((mean[j] - grid.lower[j]) / grid.widths[j])), len(p) - 1
                        )
                        p[k] = 1.0
                else:
                    p = ndtr((hi - mean[j]) / sigma[j]) - ndtr((lo - mean[j]) / sigma[j])
                    p[p < cutoff] = 0.0
                row = np.kron(row, p)
            r = s * len(U) + iu
            K[r, :n_cells] = row
            K[r, n_cells] = max(0.0, 1.0 - row.sum())
    return K


def _random_affine(seed):
    rng = np.random.default_rng(seed)
    dim = 1 + seed % 3
    counts = rng.integers(2, 7, size=dim)
    lower = rng.uniform(-2, 2, size=dim)
    grid = ctabs.Grid(lower, lower + rng.uniform(1, 3, size=dim), counts=counts)
    A = np.eye(dim) * rng.uniform(0.6, 1.0) + rng.uniform(-0.15, 0.15, size=(dim, dim))
    m = int(rng.integers(1, 3))
    B = rng.uniform(-0.5, 0.5, size=(dim, m))
    U = rng.uniform(-1, 1, size=(int(rng.integers(1, 5)), m))
    c = rng.uniform(-0.3, 0.3, size=dim)
    sigma = np.where(rng.random(dim) < 0.25, 0.0, rng.uniform(0.05, 0.6, size=dim) * grid.widths)
    cutoff = [1e-12, 1e-5, 1e-2][seed % 3]
    return grid, A, B, U, c, sigma, cutoff


@pytest.mark.parametrize("seed", range(40))
def test_kernel_matches_scipy(seed):
    grid, A, B, U, c, sigma, cutoff = _random_affine(seed)
    mdp = ctabs.build_affine_mdp(grid, A, B, U, c=c, noise_std=sigma, cutoff=cutoff)
    M, rg = mdp.to_scipy()
    n_u = len(U)
    assert mdp.n_states == grid.n_cells + 1 and mdp.sink == grid.n_cells
    np.testing.assert_array_equal(rg[: grid.n_cells + 1], np.arange(grid.n_cells + 1) * n_u)
    K = _scipy_kernel(grid, A, B, U, c, sigma, cutoff)
    dense = M.toarray()
    np.testing.assert_allclose(dense[: grid.n_cells * n_u], K, rtol=0, atol=2e-13)
    # the sink is absorbing; every row sums to 1 with it
    np.testing.assert_array_equal(dense[-1], np.eye(mdp.n_states)[-1])
    np.testing.assert_allclose(dense.sum(axis=1), 1.0, atol=1e-12)
    assert mdp.structure is None and mdp.dropped_mass >= 0


@pytest.mark.parametrize(
    "grid, nu, sigma, cutoff",
    [
        (
            ctabs.Grid([0.0, -1.0], [1.0, 1.0], counts=[5, 8]),
            [[0.0, 0.0], [0.2, 0.25], [-0.13, -0.5]],
            [0.1, 0.0],
            1e-12,
        ),
        # found by search: at cell (20, 10) axis 0 keeps 1 + 2^-52 and axis 1 keeps
        # 1 - 2^-53, whose product rounds to 1; the shift kernel caps each axis at 1 and
        # gives the row a (zero) sink entry, the affine kernel used to multiply uncapped
        (
            ctabs.Grid([0.0, 0.0], [1.1629423559672432, 0.7873837941898374], counts=[23, 11]),
            [[-0.061595030448033605, -0.38920915390282557]],
            [0.01962688529314514, 0.03178848151310725],
            1e-12,
        ),
    ],
)
def test_identity_dynamics_equal_the_shift_kernel(grid, nu, sigma, cutoff):
    nu = np.asarray(nu)
    a = ctabs.build_affine_mdp(grid, np.eye(2), np.eye(2), nu, noise_std=sigma, cutoff=cutoff)
    b = ctabs.build_mdp(grid, nu, noise_std=sigma, cutoff=cutoff)
    # the same kernel entry for entry, stored zeros included
    for name in ("row_groups", "indptr", "indices", "data"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.dropped_mass == b.dropped_mass


def test_decoupled_rooms_factorize():
    # Two uncoupled rooms with independent noise and a product input set: the monolithic
    # safety value on a product safe set equals the product of the rooms' values
    # (the kernel and the max over a product of inputs both factorize).
    a, b, sig = [0.9, 0.8], [0.3, 0.5], [0.3, 0.4]
    levels = [np.array([0.0, 0.5, 1.0]), np.array([0.0, 1.0])]
    grids = [ctabs.Grid([19.0], [22.0], counts=[6]), ctabs.Grid([18.0], [23.0], counts=[5])]
    c = [2.0, 3.5]
    rooms, masks = [], []
    for i in range(2):
        mdp = ctabs.build_affine_mdp(
            grids[i], [[a[i]]], [[b[i]]], levels[i][:, None], c=[c[i]], noise_std=[sig[i]]
        )
        inner = np.zeros(grids[i].n_cells + 1, bool)
        inner[1:-2] = True  # the cells but the first and the last
        masks.append(inner[:-1])
        rooms.append(ctabs.safety(mdp, inner, 6).values[0][:-1])
    g2 = ctabs.Grid([19.0, 18.0], [22.0, 23.0], counts=[6, 5])
    U = np.array([[p, q] for p in levels[0] for q in levels[1]])
    mono = ctabs.build_affine_mdp(g2, np.diag(a), np.diag(b), U, c=c, noise_std=sig)
    safe = np.append(np.outer(masks[0], masks[1]).ravel(), False)
    v = ctabs.safety(mono, safe, 6).values[0][:-1]
    np.testing.assert_allclose(v, np.outer(rooms[0], rooms[1]).ravel(), rtol=0, atol=1e-12)
    assert 0.05 < v.max() < 0.99  # the instance is not trivial


def test_monte_carlo_row():
    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[4, 4])
    A = np.array([[0.8, 0.15], [-0.1, 0.9]])
    B = np.array([[0.1], [0.05]])
    sigma = np.array([0.12, 0.2])
    mdp = ctabs.build_affine_mdp(grid, A, B, [[1.0]], c=[0.05, 0.0], noise_std=sigma)
    row = mdp.to_scipy()[0].toarray()[6]  # cell 6, the only input
    rng = np.random.default_rng(5)
    n = 200_000
    x = grid.centers()[6]
    pts = (A @ x + B[:, 0] + [0.05, 0.0]) + rng.standard_normal((n, 2)) * sigma
    idx = grid.index_of(pts)
    counts = np.bincount(idx, minlength=mdp.n_states)
    for s in range(mdp.n_states):
        # two-sided exact binomial test per successor, Bonferroni over 17 successors
        assert binomtest(int(counts[s]), n, row[s]).pvalue > 1e-3 / 17


def test_errors_name_the_argument():
    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[3, 3])
    A, B, U = np.eye(2), np.eye(2), np.zeros((1, 2))
    with pytest.raises(InvalidArgumentError) as e:
        ctabs.build_affine_mdp(grid, A, B, U, R_tilde=[[1.0, 0.0], [np.inf, 1.0]])
    assert e.value.argument == "R_tilde"
    g4 = ctabs.Grid([0.0] * 4, [1.0] * 4, counts=[2] * 4)
    with pytest.raises(InvalidArgumentError) as e:
        R4 = np.tril(np.full((4, 4), 0.1))
        ctabs.build_affine_mdp(g4, np.eye(4), np.eye(4), np.zeros((1, 4)), R_tilde=R4)
    assert e.value.argument == "R_tilde" and "at most 3" in str(e.value)
    with pytest.raises(InvalidArgumentError) as e:
        ctabs.build_affine_mdp(grid, np.eye(3), B, U)
    assert e.value.argument == "A_tilde"
    with pytest.raises(InvalidArgumentError) as e:
        ctabs.build_affine_mdp(grid, A, B, np.zeros((1, 3)))
    assert e.value.argument == "inputs"
    with pytest.raises(InvalidArgumentError) as e:
        ctabs.build_affine_mdp(grid, A, B, U, noise_std=[0.1, -0.1])
    assert e.value.argument == "noise_std"
    with pytest.raises(InvalidArgumentError) as e:
        ctabs.build_affine_mdp(grid, A, B, U, c=[np.nan, 0.0])
    assert e.value.argument == "c"
    with pytest.raises(MemoryLimitError) as e:
        ctabs.build_affine_mdp(grid, A, B, U, noise_std=0.3, memory_limit=100)
    assert e.value.estimate_bytes > 100
    # a diagonal R_tilde is accepted and equals noise_std
    r = ctabs.build_affine_mdp(grid, A, B, U, R_tilde=np.diag([0.1, 0.2]))
    s = ctabs.build_affine_mdp(grid, A, B, U, noise_std=[0.1, 0.2])
    np.testing.assert_array_equal(r.to_scipy()[0].toarray(), s.to_scipy()[0].toarray())
