"""Value iteration against an independent NumPy/SciPy dynamic programme (conftest), on
random user MDPs and on abstractions with adversarial internal inputs."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from conftest import numpy_value_iteration
from hypothesis import given
from hypothesis import strategies as st


@st.composite
def random_mdps(draw):
    """A random MDP from CSR arrays, with n_internal internal inputs per input."""
    n = draw(st.integers(1, 8))
    ni = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    rg = [0]
    indptr = [0]
    indices: list[int] = []
    data: list[float] = []
    for _ in range(n):
        n_in = int(rng.integers(1, 4))
        for _ in range(n_in * ni):
            k = int(rng.integers(1, n + 1))
            cols = np.sort(rng.choice(n, size=k, replace=False))
            # Coarse probabilities make exact ties (and tie-rule decisions) common.
            w = rng.integers(1, 4, size=k).astype(float)
            indices.extend(cols.tolist())
            data.extend((w / w.sum()).tolist())
            indptr.append(len(indices))
        rg.append(rg[-1] + n_in * ni)
    mdp = ctabs.FiniteMDP.from_csr(indptr, indices, data, rg, n_internal=ni)
    safe = rng.random(n) < 0.7
    target = rng.random(n) < 0.3
    return mdp, safe, target, draw(st.integers(0, 6))


@given(random_mdps())
def test_safety_matches_numpy(p):
    mdp, safe, _, h = p
    r = ctabs.safety(mdp, safe, h)
    V, P = numpy_value_iteration(mdp, safe, None, h)
    assert r.values.shape == (h + 1, mdp.n_states) and r.values.dtype == np.float64
    assert r.policy.shape == (h, mdp.n_states) and r.policy.dtype.kind == "u"
    np.testing.assert_allclose(r.values, V, rtol=0, atol=1e-13)
    # The tie rule makes the policy unique, so it must agree exactly.
    assert np.array_equal(r.policy, P)
    assert r.engine == "sparse" and r.horizon == h and r.problem == "safety"


@given(random_mdps())
def test_reach_avoid_matches_numpy(p):
    mdp, safe, target, h = p
    r = ctabs.reach_avoid(mdp, target, safe, h)
    V, P = numpy_value_iteration(mdp, safe, target, h)
    np.testing.assert_allclose(r.values, V, rtol=0, atol=1e-13)
    assert np.array_equal(r.policy, P)


@given(random_mdps())
def test_monotone_in_horizon_and_in_unit_interval(p):
    mdp, safe, target, h = p
    s = ctabs.safety(mdp, safe, h).values
    ra = ctabs.reach_avoid(mdp, target, safe, h).values
    assert np.all((s >= 0) & (s <= 1)) and np.all((ra >= 0) & (ra <= 1))
    # values[k] has horizon - k steps to go: safety decreases, reach-avoid increases with it.
    assert np.all(np.diff(s, axis=0) >= -1e-12)
    assert np.all(np.diff(ra, axis=0) <= 1e-12)
    # Time-invariant MDP: the horizon-h run's tail equals a shorter run.
    if h >= 1:
        s1 = ctabs.safety(mdp, safe, h - 1).values
        np.testing.assert_array_equal(s[1:], s1)


def test_adversarial_internal_inputs_on_an_abstraction():
    grid = ctabs.Grid([0.0, 0.0], [4.0, 3.0], counts=[8, 6])
    inputs = np.array([[0.0, 0.0], [0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]])
    D = np.array([[0.6], [0.3]])
    w = np.array([[-1.0], [0.0], [1.0]])
    mdp = ctabs.build_mdp(grid, inputs, noise_std=[0.3, 0.2], D_tilde=D, w_points=w)
    c = grid.centers()
    safe = np.append((np.abs(c[:, 0] - 2) < 1.6) & (np.abs(c[:, 1] - 1.5) < 1.2), False)
    target = np.append(np.linalg.norm(c - [2.0, 1.5], axis=1) < 0.6, False)
    # The structured engine agrees with the kernel to 1e-12 (rounding of shared stencils).
    for eng, tol in (("sparse", 1e-13), ("structured", 1e-12)):
        for tgt in (None, target):
            r = (
                ctabs.safety(mdp, safe, 12, engine=eng)
                if tgt is None
                else ctabs.reach_avoid(mdp, tgt, safe, 12, engine=eng)
            )
            assert r.engine == eng
            V, P = numpy_value_iteration(mdp, safe, tgt, 12)
            np.testing.assert_allclose(r.values, V, rtol=0, atol=tol)
            assert np.array_equal(r.policy, P)
            assert r.policy.max() < inputs.shape[0]
    # The adversary only hurts: more internal inputs cannot raise the value.
    calm = ctabs.build_mdp(grid, inputs, noise_std=[0.3, 0.2], D_tilde=D, w_points=w[1:2])
    assert np.all(ctabs.safety(calm, safe, 12).values >= ctabs.safety(mdp, safe, 12).values)


def test_sink_mask_entry_is_ignored_and_horizon_zero():
    grid = ctabs.Grid([0.0], [1.0], counts=[4])
    mdp = ctabs.build_mdp(grid, [[0.0]], noise_std=0.1)
    safe = np.ones(mdp.n_states, bool)
    r = ctabs.safety(mdp, safe, 0)
    assert r.values.shape == (1, 5) and r.policy.shape == (0, 5)
    assert r.values[0, mdp.sink] == 0.0 and np.all(r.values[0, :4] == 1.0)


def test_policy_dtype_grows_with_the_number_of_inputs():
    n_in = 300
    mdp = ctabs.FiniteMDP.from_csr(
        np.arange(n_in + 1), np.zeros(n_in, np.int64), np.ones(n_in), [0, n_in]
    )
    r = ctabs.safety(mdp, [True], 2)
    assert r.policy.dtype == np.uint16 and np.all(r.policy == 0)


def test_ctrl_c_interrupts_between_steps():
    from conftest import interrupted_by_ctrl_c

    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[200, 200])
    mdp = ctabs.build_mdp(grid, np.zeros((8, 2)), noise_std=0.004)
    safe = np.ones(mdp.n_states, bool)
    # About 5 s of work here (8e6 nonzeros per step); the interrupt comes after 0.3 s.
    assert interrupted_by_ctrl_c(lambda: ctabs.safety(mdp, safe, 1000, engine="sparse"))


def test_value_arrays_beyond_the_memory_limit_are_refused():
    mdp = ctabs.FiniteMDP.from_csr([0, 1], [0], [1.0], [0, 1])
    with pytest.raises(ctabs.MemoryLimitError, match="horizon"):
        ctabs.safety(mdp, [True], 10**15)


@pytest.mark.parametrize("wide", [False, True])
def test_column_layouts_agree(wide):
    """The private layouts (plain u32, runs, 16-bit offsets with fallback) give the same
    values and policy; `wide` adds a row spanning more than 65535 states, which forces
    the offsets layout back to plain."""
    from ctabs import _core

    grid = ctabs.Grid([0.0, 0.0], [3.0, 2.0], counts=[12, 9])
    inputs = np.array([[0.0, 0.0], [0.3, 0.1], [-0.2, 0.0]])
    mdp = ctabs.build_mdp(
        grid, inputs, noise_std=[0.3, 0.2], D_tilde=np.eye(2), w_points=[[0, 0], [0.1, -0.1]]
    )
    c = grid.centers()
    safe = np.append(np.all(np.abs(c - [1.5, 1.0]) < [1.2, 0.8], axis=1), False)
    target = np.append(np.linalg.norm(c - [1.5, 1.0], axis=1) < 0.4, False)
    if wide:
        n = 70_000
        rg = np.arange(n + 1)
        ip = np.arange(n + 1) * 2
        idx = np.stack([np.zeros(n, np.int64), np.full(n, n - 1)], axis=1).ravel()
        mdp = ctabs.FiniteMDP.from_csr(ip, idx, np.full(2 * n, 0.5), rg)
        safe = np.ones(n, bool)
        safe[n // 2] = False
        target = np.zeros(n, bool)
        target[n - 1] = True
    args = (mdp.n_states, mdp.row_groups, mdp.indptr, mdp.indices, mdp.data, mdp.n_internal)
    for tgt in (None, target):
        out = {
            lay: _core.value_iteration(*args, safe, tgt, 9, lay)
            for lay in ("plain", "runs", "offsets", "auto")
        }
        for lay, (v, p) in out.items():
            np.testing.assert_allclose(v, out["plain"][0], rtol=0, atol=1e-14, err_msg=lay)
            assert np.array_equal(p, out["plain"][1]), lay
    V, _ = numpy_value_iteration(mdp, safe, target, 9)
    np.testing.assert_allclose(out["auto"][0], V, rtol=0, atol=1e-13)


@pytest.mark.parametrize("keep_all", [True, False])
def test_pipelined_and_stencil_layouts_are_bit_identical(keep_all):
    """On a Gaussian kernel with randomly perturbed probabilities (no shift structure, as
    loaded by from_csr), the stencil layout and the pipelined steps give the same bits as
    the per-step sweeps over 16-bit offsets, and the values of textbook SciPy DP."""
    from ctabs import _core

    grid = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[90, 80])
    eta = grid.widths
    inputs = np.array([[0, 0], [eta[0], 0], [-eta[0], 0], [0, eta[1]], [0.5 * eta[0], -eta[1]]])
    g = ctabs.build_mdp(grid, inputs, noise_std=0.6 * eta, cutoff=1e-9)
    rng = np.random.default_rng(3)
    d = g.data * rng.uniform(0.5, 1.5, g.nnz)
    d /= np.repeat(np.add.reduceat(d, g.indptr[:-1]), np.diff(g.indptr))
    mdp = ctabs.FiniteMDP.from_csr(g.indptr, g.indices, d, g.row_groups, sink=g.sink)
    c = grid.centers()
    safe = np.append(np.all(np.abs(c - 0.5) < 0.42, axis=1), False)
    target = np.append(np.linalg.norm(c - [0.3, 0.6], axis=1) < 0.05, False)
    args = (mdp.n_states, mdp.row_groups, mdp.indptr, mdp.indices, mdp.data, 1)
    h = 12
    for tgt in (None, target):
        out = {
            lay: _core.value_iteration(*args, safe, tgt, h, lay, keep_all=keep_all)
            for lay in ("offsets", "pipelined", "stencils", "stencils_pipelined", "auto")
        }
        ref_v, ref_p = out["offsets"]
        assert np.any((ref_v[0] > 0.01) & (ref_v[0] < 0.99))
        assert len(np.unique(ref_p)) == len(inputs)
        for lay, (v, p) in out.items():
            np.testing.assert_array_equal(v, ref_v, err_msg=lay)
            np.testing.assert_array_equal(p, ref_p, err_msg=lay)
        V, _ = numpy_value_iteration(mdp, safe, tgt, h)
        np.testing.assert_allclose(ref_v, V if keep_all else V[:1], rtol=0, atol=1e-12)


def test_auto_picks_the_structured_engine_when_it_applies():
    grid = ctabs.Grid([0.0, 0.0], [2.0, 1.0], counts=[8, 5])
    mdp = ctabs.build_mdp(grid, [[0.0, 0.0], [0.25, -0.1]], noise_std=[0.2, 0.1])
    safe = np.append(np.ones(grid.n_cells, bool), False)
    safe[3] = False
    auto = ctabs.safety(mdp, safe, 4)
    assert auto.engine == "structured" and "structured" in repr(auto)
    sparse = ctabs.safety(mdp, safe, 4, engine="sparse")
    np.testing.assert_allclose(auto.values, sparse.values, rtol=0, atol=1e-12)
    assert np.array_equal(auto.policy, sparse.policy)
    # No structure (a user's CSR): the stored kernel.
    user = ctabs.FiniteMDP.from_csr(mdp.indptr, mdp.indices, mdp.data, mdp.row_groups)
    assert user.structure is None
    assert ctabs.reach_avoid(user, ~safe, safe, 4).engine == "sparse"
    with pytest.raises(ctabs.InvalidArgumentError, match="structure"):
        ctabs.safety(user, safe, 4, engine="structured")


def test_auto_falls_back_to_the_kernel_when_structured_buffers_do_not_fit(monkeypatch):
    import ctabs.abstraction.mdp
    from ctabs.abstraction import _structured

    # 30 internal inputs at irregular offsets: one buffer per stencil class.
    grid = ctabs.Grid([0.0, 0.0], [3.0, 3.0], counts=[12, 12])
    w = np.linspace(-0.31, 0.29, 30)[:, None] ** 3
    mdp = ctabs.build_mdp(
        grid, [[0.0, 0.0], [0.2, 0.0]], noise_std=[0.3, 0.3], D_tilde=[[1.0], [0.5]], w_points=w
    )
    safe = np.append(np.ones(grid.n_cells, bool), False)
    need = _structured.plan_info(mdp.structure)["working_bytes"]
    # The structured engine reads its limit from ctabs.abstraction.mdp; the synthesis check does
    # not.
    monkeypatch.setattr(ctabs.abstraction.mdp, "default_memory_limit", lambda: need // 2)
    r = ctabs.safety(mdp, safe, 3)
    assert r.engine == "sparse"
    with pytest.raises(ctabs.MemoryLimitError):
        ctabs.safety(mdp, safe, 3, engine="structured")


@pytest.mark.parametrize("engine", ["sparse", "structured"])
def test_keep_initial_gives_step_zero_and_the_whole_policy(engine):
    grid = ctabs.Grid([0.0, 0.0], [3.0, 2.0], counts=[9, 7])
    inputs = np.array([[0.0, 0.0], [0.3, 0.1], [-0.2, 0.0]])
    mdp = ctabs.build_mdp(
        grid, inputs, noise_std=[0.3, 0.2], D_tilde=np.eye(2), w_points=[[0, 0], [0.1, -0.1]]
    )
    c = grid.centers()
    safe = np.append(np.all(np.abs(c - [1.5, 1.0]) < [1.2, 0.8], axis=1), False)
    target = np.append(np.linalg.norm(c - [1.5, 1.0], axis=1) < 0.4, False)
    for h in (0, 1, 6, 7):  # both parities: the two value buffers alternate
        for tgt in (None, target):
            if tgt is None:
                full = ctabs.safety(mdp, safe, h, engine=engine)
                init = ctabs.safety(mdp, safe, h, engine=engine, keep="initial")
            else:
                full = ctabs.reach_avoid(mdp, tgt, safe, h, engine=engine)
                init = ctabs.reach_avoid(mdp, tgt, safe, h, engine=engine, keep="initial")
            assert (full.keep, init.keep) == ("all", "initial")
            assert init.engine == engine and init.values.shape == (1, mdp.n_states)
            np.testing.assert_array_equal(init.values[0], full.values[0])
            assert init.policy.shape == (h, mdp.n_states)
            np.testing.assert_array_equal(init.policy, full.policy)
    assert 0.01 < init.values[0].max() <= 1
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctabs.safety(mdp, safe, 3, engine=engine, keep="last")
    assert e.value.argument == "keep"


def test_memory_estimate_uses_the_policy_dtype(monkeypatch):
    import ctabs.control.synthesis

    # One state, horizon 1000, keep="initial": three value rows (24 B, the most either
    # engine holds) + 1000 policy entries.
    monkeypatch.setattr(ctabs.control.synthesis, "default_memory_limit", lambda: 2000)
    one = ctabs.FiniteMDP.from_csr([0, 1], [0], [1.0], [0, 1])
    r = ctabs.safety(one, [True], 1000, keep="initial")  # uint8: 1024 B
    assert r.policy.dtype == np.uint8 and r.policy.nbytes + 24 <= 2000
    n_in = 300
    wide = ctabs.FiniteMDP.from_csr(
        np.arange(n_in + 1), np.zeros(n_in, np.int64), np.ones(n_in), [0, n_in]
    )
    assert ctabs.safety(wide, [True], 2, keep="initial").policy.dtype == np.uint16
    with pytest.raises(ctabs.MemoryLimitError) as e:
        ctabs.safety(wide, [True], 1000, keep="initial")  # uint16: 2024 B
    assert e.value.estimate_bytes == 2024
