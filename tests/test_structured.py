"""The structured engine against the sparse engine and an independent NumPy
computation: same values to 1e-12, same policies (TIE RULE), on random 1- to 3-D grids,
on- and off-lattice inputs, deterministic and Gaussian axes, safety and reach-avoid,
with and without adversarial internal inputs."""

from __future__ import annotations

import itertools
import re

import ctabs
import numpy as np
import pytest
from ctabs.abstraction import _structured
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError
from scipy.special import ndtr


def names(ei, arg):
    """The error names the argument, as an attribute and in its message."""
    assert ei.value.argument == arg, (ei.value.argument, arg)
    assert re.search(rf"(?<!\w){re.escape(arg)}(?!\w)", str(ei.value)), (arg, str(ei.value))


def _random_case(seed: int):
    rng = np.random.default_rng(seed)
    dim = 1 + seed % 3
    counts = rng.integers(2, 8 if dim < 3 else 6, size=dim)
    lower = rng.uniform(-3, 3, size=dim)
    upper = lower + rng.uniform(0.5, 4.0, size=dim)
    grid = ctabs.Grid(lower, upper, counts=counts)
    eta = grid.widths
    sigma = np.where(rng.random(dim) < 0.3, 0.0, rng.uniform(0.1, 1.5, size=dim) * eta)
    n_u = int(rng.integers(1, 6))
    on_lattice = rng.random() < 0.5
    k = rng.integers(-2, 3, size=(n_u, dim)).astype(float)
    frac = 0.0 if on_lattice else rng.random((n_u, dim))
    inputs = (k + frac) * eta
    kw = {}
    if rng.random() < 0.4:
        p = int(rng.integers(1, 3))
        n_w = int(rng.integers(2, 4))
        kw["D_tilde"] = rng.uniform(-1, 1, size=(dim, p)) * eta[:, None]
        kw["w_points"] = rng.uniform(-1, 1, size=(n_w, p))
    cutoff = [1e-12, 1e-6, 1e-3][seed % 3]
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=cutoff, **kw)
    n = mdp.n_states
    safe = rng.random(n) < 0.8
    safe[-1] = False
    target = rng.random(n) < 0.2
    target[-1] = False
    return mdp, safe, target


@pytest.mark.parametrize("seed", range(120))
def test_structured_matches_sparse(seed):
    mdp, safe, target = _random_case(seed)
    h = 1 + seed % 7
    for tgt in (None, target):
        if tgt is None:
            a = ctabs.safety(mdp, safe, h, engine="sparse")
            b = ctabs.safety(mdp, safe, h, engine="structured")
        else:
            a = ctabs.reach_avoid(mdp, tgt, safe, h, engine="sparse")
            b = ctabs.reach_avoid(mdp, tgt, safe, h, engine="structured")
        assert (a.engine, b.engine) == ("sparse", "structured")
        assert b.values.shape == a.values.shape and b.policy.shape == a.policy.shape
        np.testing.assert_allclose(b.values, a.values, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.policy, a.policy)


def _numpy_kernel(grid, shifts, sigma, cutoff):
    """Independent dense kernel: per axis SciPy normal CDF differences (or Π of the mean),
    the TRUNCATION RULE, then the tensor product; (n_cells, n_choices, n_cells)."""
    dim = grid.dim
    per_axis = []
    for j in range(dim):
        n = int(grid.counts[j])
        lo = grid.lower[j] + np.arange(n) * grid.widths[j]
        hi = np.append(lo[1:], grid.upper[j])
        centre = grid.lower[j] + (np.arange(n) + 0.5) * grid.widths[j]
        P = np.zeros((shifts.shape[0], n, n))
        for c in range(shifts.shape[0]):
            m = centre + shifts[c, j]
            if sigma[j] == 0:
                inside = (m >= grid.lower[j]) & (m <= grid.upper[j])
                k = np.minimum(np.floor((m - grid.lower[j]) / grid.widths[j]), n - 1)
                for i in np.flatnonzero(inside):
                    P[c, i, int(k[i])] = 1.0
            else:
                p = ndtr((hi[None, :] - m[:, None]) / sigma[j]) - ndtr(
                    (lo[None, :] - m[:, None]) / sigma[j]
                )
                p[p < cutoff] = 0.0
                P[c] = p
        per_axis.append(P)
    n_cells = grid.n_cells
    T = np.zeros((n_cells, shifts.shape[0], n_cells))
    for c in range(shifts.shape[0]):
        K = per_axis[0][c]
        for j in range(1, dim):
            K = np.kron(K, per_axis[j][c])
        T[:, c, :] = K
    return T


def _numpy_vi(T, n_w, safe, target, horizon):
    n_cells, n_ch, _ = T.shape
    n_u = n_ch // n_w
    V = np.zeros((horizon + 1, n_cells + 1))
    pol = np.zeros((horizon, n_cells + 1), dtype=np.int64)
    hit = safe if target is None else target
    V[horizon, :n_cells] = hit[:n_cells]
    for k in range(horizon - 1, -1, -1):
        q = (T @ V[k + 1, :n_cells]).reshape(n_cells, n_u, n_w).min(axis=2)
        best = q.max(axis=1)
        arg = np.argmax(q >= best[:, None] - 1e-12, axis=1)
        v = np.where(safe[:n_cells], np.clip(best, 0, 1), 0.0)
        a = np.where(safe[:n_cells], arg, 0)
        if target is not None:
            v = np.where(target[:n_cells], 1.0, v)
            a = np.where(target[:n_cells], 0, a)
        V[k, :n_cells] = v
        pol[k, :n_cells] = a
    return V, pol


@pytest.mark.parametrize("seed", range(40))
def test_structured_matches_independent_numpy(seed):
    mdp, safe, target = _random_case(1000 + seed)
    st = mdp.structure
    T = _numpy_kernel(st.grid, st.shifts, st.noise_std, st.cutoff)
    h = 4
    tgt = None if seed % 2 else target
    V, pol = _numpy_vi(T, st.n_internal, safe, tgt, h)
    values, policy = _structured.value_iteration(st, safe, tgt, h)
    np.testing.assert_allclose(values, V, rtol=0, atol=1e-10)
    # policies compared where the runner-up is clearly apart (SciPy's CDF differences
    # carry 1e-16 absolute errors, which can move a near-tie across the 1e-12 window)
    assert np.mean(policy == pol) > 0.99


def _lattice_case(n, lower, sigma_cells, inputs_cells, dim=3):
    grid = ctabs.Grid(np.full(dim, lower), np.full(dim, lower + 1.0), counts=np.full(dim, n))
    eta = grid.widths
    inputs = np.array(inputs_cells, dtype=float) * eta
    return grid, inputs, sigma_cells * eta


def test_shared_stencils_on_a_larger_grid_match_sparse():
    # 27 whole-cell inputs share one convolution (read at index offsets) near the origin.
    # Far from it (lower = 317.25, σ = 0.033) the cell centres' rounding moves the stored
    # kernel's probabilities by ~1e-12, more than the sharing check tolerates: the engine
    # then keeps 27 separate stencils, and must still agree with the stored kernel.
    shifts = list(itertools.product([-1, 0, 1], repeat=3))
    for lower, classes in ((0.0, 1), (317.25, 27)):
        grid, inputs, sigma = _lattice_case(18, lower, 0.6, shifts)
        mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma)
        info = _structured.plan_info(mdp.structure)
        assert info["n_classes"] == classes
        c = grid.centers()
        safe = np.append(np.all(np.abs(c - (lower + 0.5)) < 0.4, axis=1), False)
        a = ctabs.safety(mdp, safe, 12, engine="sparse")
        b = ctabs.safety(mdp, safe, 12, engine="structured")
        np.testing.assert_allclose(b.values, a.values, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.policy, a.policy)
        assert b.values[0].max() > 0.5  # the instance is not trivial


def test_half_cell_deterministic_shifts_are_not_merged_wrongly():
    # Deterministic axis, shifts of exactly half a cell: the successor sits on a cell
    # face, where Π's rounding decides; sharing must reproduce it bit for bit.
    grid = ctabs.Grid([0.1], [1.3], counts=[12])
    inputs = np.array([[-0.05], [0.05], [0.15], [0.25], [-0.15]])
    mdp = ctabs.build_mdp(grid, inputs)
    safe = np.ones(mdp.n_states, bool)
    safe[[0, 5, 12]] = False
    a = ctabs.safety(mdp, safe, 6, engine="sparse")
    b = ctabs.safety(mdp, safe, 6, engine="structured")
    np.testing.assert_array_equal(b.values, a.values)
    np.testing.assert_array_equal(b.policy, a.policy)


def test_unmaterialized_mdp_runs_structured_and_saves_memory():
    grid, inputs, sigma = _lattice_case(10, 0.0, 0.8, [[0, 0, 0], [1, 0, 0], [0, -1, 1]])
    full = ctabs.build_mdp(grid, inputs, noise_std=sigma)
    lazy = ctabs.build_mdp(grid, inputs, noise_std=sigma, materialize=False)
    safe = np.append(np.ones(grid.n_cells, bool), False)
    r = ctabs.safety(lazy, safe, 5)
    assert r.engine == "structured"
    ref = ctabs.safety(full, safe, 5, engine="sparse")
    np.testing.assert_allclose(r.values, ref.values, rtol=0, atol=1e-12)
    v0, pol = _structured.value_iteration(lazy.structure, safe, None, 5, keep="initial")
    assert v0.shape == (1, lazy.n_states)
    np.testing.assert_array_equal(v0[0], r.values[0])
    np.testing.assert_array_equal(pol, r.policy)


def test_values_are_monotone_and_bounded():
    grid, inputs, sigma = _lattice_case(9, 0.0, 1.2, [[0, 0, 0], [1, 1, 0], [-1, 0, 1]])
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, materialize=False)
    safe = np.append(np.ones(grid.n_cells, bool), False)
    r = ctabs.safety(mdp, safe, 8)
    assert np.all((r.values >= 0) & (r.values <= 1))
    # safety values decrease as the remaining horizon grows (step 0 has the most steps)
    assert np.all(np.diff(r.values, axis=0) >= -1e-15)


def test_errors_name_the_argument():
    grid, inputs, sigma = _lattice_case(4, 0.0, 0.5, [[0, 0, 0]])
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, materialize=False)
    safe = np.ones(mdp.n_states, bool)
    with pytest.raises(InvalidArgumentError) as e:
        _structured.value_iteration(mdp.structure, safe[:-1], None, 3)
    names(e, "safe")
    with pytest.raises(InvalidArgumentError) as e:
        _structured.value_iteration(mdp.structure, safe, None, -1)
    names(e, "horizon")
    with pytest.raises(InvalidArgumentError) as e:
        _structured.value_iteration(mdp.structure, safe, None, 3, keep="some")
    names(e, "keep")
    with pytest.raises(MemoryLimitError) as e:
        _structured.value_iteration(mdp.structure, safe, None, 3, memory_limit=1000)
    assert e.value.estimate_bytes > 1000
    assert not _structured.applies(None)
    with pytest.raises(InvalidArgumentError) as e:
        _structured.value_iteration(None, safe, None, 3)
    names(e, "structure")


def test_memory_is_linear_in_states_not_in_nonzeros():
    # 60^3 cells × 27 inputs × a 9^3 stencil: the stored kernel would hold ~4e9 nonzeros
    # (~50 GB); the structured engine needs a few arrays of the grid's size.
    import resource

    shifts = list(itertools.product([-1, 0, 1], repeat=3))
    grid, inputs, sigma = _lattice_case(60, 0.0, 0.6, shifts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, materialize=False)
    assert mdp.nnz > 3e9
    info = _structured.plan_info(mdp.structure)
    assert info["working_bytes"] < 4 * 8 * 64**3
    safe = np.append(np.ones(grid.n_cells, bool), False)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB
    values, policy = _structured.value_iteration(mdp.structure, safe, None, 3)
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
    outputs = values.nbytes + policy.nbytes
    assert grown < outputs + 2 * info["working_bytes"] + 64 * 2**20
    assert 0 < values[0].max() <= 1


def test_ctrl_c_interrupts_between_steps():
    from conftest import interrupted_by_ctrl_c

    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[1000, 1000])
    eta = grid.widths
    inputs = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]]) * eta
    mdp = ctabs.build_mdp(grid, inputs, noise_std=0.6 * eta, materialize=False)
    safe = np.append(np.ones(grid.n_cells, bool), False)
    # Several seconds of steps (10^6 cells); the interrupt comes after 0.3 s.
    assert interrupted_by_ctrl_c(lambda: ctabs.safety(mdp, safe, 500, keep="initial"))


def _box_case(windows, counts, sigma_cells, seed, lower=0.0):
    """Whole-cell inputs forming a box: per axis the offsets ``range(lo, lo + m)`` for
    ``(lo, m)`` in ``windows`` (or an explicit list), listed in a shuffled order with a
    duplicate, so the TIE RULE's index order is not the lattice order."""
    rng = np.random.default_rng(seed)
    dim = len(counts)
    grid = ctabs.Grid(np.full(dim, lower), np.full(dim, lower + 1.0), counts=np.array(counts))
    sets = [list(w) if isinstance(w, list) else list(range(w[0], w[0] + w[1])) for w in windows]
    pts = np.array(list(itertools.product(*sets)), dtype=float)
    pts = np.vstack([pts, pts[rng.integers(len(pts))]])
    pts = pts[rng.permutation(len(pts))]
    mdp = ctabs.build_mdp(grid, pts * grid.widths, noise_std=np.array(sigma_cells) * grid.widths)
    n = mdp.n_states
    safe = rng.random(n) < 0.85
    safe[-1] = False
    target = rng.random(n) < 0.1
    target[-1] = False
    return mdp, safe, target


BOX_CASES = [
    # 1-D: the separable max needs two axes, the engine must fall back and still agree
    ([(-1, 3)], [40], [0.6], 0),
    ([(-2, 4)], [5], [0.0], 0),
    # 2-D: odd and even windows, van Herk (>= 4 consecutive offsets), a gapped set,
    # windows wider than the axis (5 offsets on 4 cells), a deterministic axis (ties)
    ([(-1, 3), (-1, 3)], [30, 20], [0.6, 0.6], 1),
    ([(-2, 4), (0, 2)], [25, 9], [0.5, 0.9], 1),
    ([(-1, 2), (-3, 6)], [20, 17], [0.7, 0.0], 1),
    ([[-2, 0, 2], (-2, 5)], [18, 4], [0.4, 0.8], 1),
    ([(0, 1), (-1, 3)], [6, 2], [0.0, 0.0], 1),
    # 3-D: the 27-input cube, an even/odd mix, everything deterministic (values 0/1: ties)
    ([(-1, 3)] * 3, [12, 10, 9], [0.6] * 3, 1),
    ([(-1, 2), (-2, 5), (0, 3)], [14, 8, 6], [0.5, 0.0, 1.1], 1),
    ([(-1, 3)] * 3, [7, 6, 5], [0.0] * 3, 1),
]


@pytest.mark.parametrize("case", range(len(BOX_CASES)))
def test_box_inputs_match_sparse(case):
    windows, counts, sigma_cells, separable = BOX_CASES[case]
    for seed in range(3):
        mdp, safe, target = _box_case(windows, counts, sigma_cells, 10 * case + seed)
        info = _structured.plan_info(mdp.structure)
        assert (info["n_classes"], info["separable_max"]) == (1, separable)
        h = 3 + seed
        for tgt in (None, target):
            if tgt is None:
                a = ctabs.safety(mdp, safe, h, engine="sparse")
                b = ctabs.safety(mdp, safe, h, engine="structured")
            else:
                a = ctabs.reach_avoid(mdp, tgt, safe, h, engine="sparse")
                b = ctabs.reach_avoid(mdp, tgt, safe, h, engine="structured")
            assert b.engine == "structured"
            np.testing.assert_allclose(b.values, a.values, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(b.policy, a.policy)
            if tgt is None:
                assert a.values[0].max() > 0  # not all zero
    if sigma_cells == [0.0] * len(counts):
        # deterministic: every value is 0 or 1, so most states tie across many inputs and
        # the policy is the smallest tied index (TIE RULE), which the comparison checked
        assert set(np.unique(b.values)) <= {0.0, 1.0}
        assert np.mean(b.policy[0] == 0) < 1  # and not trivially input 0 everywhere


def test_box_inputs_with_internal_inputs_fall_back():
    # the min over internal inputs sits between the convolution and the max: not separable
    grid, inputs, sigma = _lattice_case(
        8, 0.0, 0.6, list(itertools.product([-1, 0, 1], repeat=2)), 2
    )
    mdp = ctabs.build_mdp(
        grid, inputs, noise_std=sigma, D_tilde=np.diag(grid.widths)[:, :1], w_points=[[-1], [1]]
    )
    assert _structured.plan_info(mdp.structure)["separable_max"] == 0
    safe = np.append(np.ones(grid.n_cells, bool), False)
    safe[:8] = False
    a = ctabs.safety(mdp, safe, 4, engine="sparse")
    b = ctabs.safety(mdp, safe, 4, engine="structured")
    np.testing.assert_allclose(b.values, a.values, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.policy, a.policy)


@pytest.mark.parametrize("correlated", [False, True])
def test_the_plan_is_built_once_per_mdp_and_reused(correlated):
    import gc
    import pickle
    import weakref

    grid, inputs, sigma = _lattice_case(6, 0.0, 0.7, [[0, 0], [1, 0], [0.5, -0.3]], dim=2)
    R = np.array([[1.0, 0.0], [0.6, 0.8]]) * sigma[0]
    kw = {"R_tilde": R} if correlated else {"noise_std": sigma}
    mdp = ctabs.build_mdp(grid, inputs, **kw)
    st = mdp.structure
    assert (st.noise_cov is not None) == correlated
    safe = np.append(np.ones(grid.n_cells, bool), False)
    target = np.zeros(mdp.n_states, bool)
    target[3] = True
    plan = _structured._plan(st)
    r = ctabs.safety(mdp, safe, 4, engine="structured")
    ra = ctabs.reach_avoid(mdp, target, safe, 4, engine="structured")
    assert _structured._plan(st) is plan
    # A reused plan gives what the stored kernel gives, call after call.
    for res, tgt in ((r, None), (ra, target)):
        if tgt is None:
            sparse = ctabs.safety(mdp, safe, 4, engine="sparse")
        else:
            sparse = ctabs.reach_avoid(mdp, tgt, safe, 4, engine="sparse")
        np.testing.assert_allclose(res.values, sparse.values, rtol=0, atol=1e-12)
        again, _ = _structured.value_iteration(st, safe, tgt, 4)
        np.testing.assert_array_equal(again, res.values)
    # The plan is not pickled: a copy of the structure builds its own, with the same numbers.
    st2 = pickle.loads(pickle.dumps(st))
    assert _structured._plan(st2) is not plan
    np.testing.assert_array_equal(_structured.value_iteration(st2, safe, None, 4)[0], r.values)
    # The cache does not keep an MDP alive.
    alive = weakref.ref(st)
    del mdp, st, r, ra
    gc.collect()
    assert alive() is None
