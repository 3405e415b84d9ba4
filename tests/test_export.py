"""Exports for model checkers: Storm loads the CLI's Storm-explicit and DRN files as they
are and its values agree with ctabs' to 1e-9; PRISM's files follow PRISM's documented
explicit format (checked by an independent parser of that format); internal inputs are
refused or exported as the worst case of a fixed policy; the sink survives round trips."""

from __future__ import annotations

import re
from pathlib import Path

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
import stormpy
from _models import ROOM
from ctabs.app.modelfile import load_model
from test_cli import _ctabs

TOL = 1e-9

MODEL = (
    """
[model]
name = "exp"
[options]
tau = 0.1
"""
    + ROOM
    + """[network]
members = [{ template = "room", count = 3 }]
coupling = { kind = "ring" }
[abstraction]
counts = [21]
inputs = { max = [0.1] }
noise_std = [0.1]
[certificate]
kappa_tilde = 191.8
kappa_bar = 0.499
[spec]
safe = { lower = [20.0], upper = [21.0] }
horizon = 6
eps = 0.25
"""
)
REACH = MODEL.replace(
    "horizon = 6", 'kind = "reach_avoid"\ntarget = { lower = [20.1], upper = [20.7] }\nhorizon = 6'
)
# D̃ ≠ 0: ŵ ranges over sums of the two ring neighbours' cell centres
COUPLED = MODEL.replace(
    "noise_std = [0.1]",
    "noise_std = [0.1]\nD_tilde = [[0.004]]\nW_hat = { lower = [40.0], upper = [42.0] }",
)


def storm_values(model, formula: str) -> np.ndarray:
    prop = stormpy.parse_properties(formula)[0]
    return np.array(
        stormpy.model_checking(model, prop, only_initial_states=False).get_value_vector()
    )


def storm_safety(model, T: int) -> np.ndarray:
    # no step-bounded G in Storm: Pmax[G<=T safe] = 1 − Pmin[F<=T !safe]
    return 1.0 - storm_values(model, f'Pmin=? [F<={T} !"safe"]')


def reference(path: Path):
    """The class-0 MDP and masks as the spec defines them, from the Python API."""
    m = load_model(path)
    sm = m.subsystems[0]
    ab = sm.abstraction
    grid = ctabs.Grid(sm.X_hat.lower, sm.X_hat.upper, counts=ab.counts)
    mdp = ctabs.build_mdp(grid, ab.inputs, noise_std=ab.noise_std, cutoff=ab.cutoff)
    y = grid.centers() @ sm.C1.T  # P = I (no certificate P given)
    eps = m.spec.eps

    def mask(box):
        inside = np.all((y >= box.lower + eps) & (y <= box.upper - eps), axis=1)
        return np.append(inside, False)

    target = None if sm.target is None else mask(sm.target)
    return m, mdp, mask(sm.safe), target


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "m.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("fmt", ["storm", "drn"])
def test_cli_exports_load_in_storm_unmodified(tmp_path, fmt):
    f = _write(tmp_path, MODEL)
    r = _ctabs("export", str(f), str(tmp_path / "x"), "--format", fmt, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m, mdp, safe, _ = reference(f)
    if fmt == "storm":
        model = stormpy.build_model_from_explicit(
            str(tmp_path / "x" / "class0.tra"), str(tmp_path / "x" / "class0.lab")
        )
    else:
        model = stormpy.build_model_from_drn(str(tmp_path / "x" / "class0.drn"))
    assert (model.nr_states, model.nr_choices, model.nr_transitions) == (
        mdp.n_states,
        mdp.n_choices,
        mdp.nnz,
    )
    assert sorted(model.labeling.get_states("safe")) == np.flatnonzero(safe).tolist()
    ours = ctabs.safety(mdp, safe, m.spec.horizon).values
    for k in (0, 2, 5):
        np.testing.assert_allclose(
            ours[k], storm_safety(model, m.spec.horizon - k), rtol=0, atol=TOL
        )
    inner = ours[0][(ours[0] > 0.01) & (ours[0] < 0.99)]
    assert inner.size >= 3  # the comparison is not between 0/1 vectors only


@pytest.mark.parametrize("fmt", ["storm", "drn"])
def test_cli_reach_avoid_exports_agree_with_storm(tmp_path, fmt):
    f = _write(tmp_path, REACH)
    r = _ctabs("export", str(f), str(tmp_path / "x"), "--format", fmt, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m, mdp, safe, target = reference(f)
    d = tmp_path / "x"
    model = (
        stormpy.build_model_from_explicit(str(d / "class0.tra"), str(d / "class0.lab"))
        if fmt == "storm"
        else stormpy.build_model_from_drn(str(d / "class0.drn"))
    )
    assert sorted(model.labeling.get_states("target")) == np.flatnonzero(target).tolist()
    ours = ctabs.reach_avoid(mdp, target, safe, m.spec.horizon).values[0]
    theirs = storm_values(model, f'Pmax=? ["safe" U<={m.spec.horizon} "target"]')
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=TOL)
    assert np.sum((ours > 0.01) & (ours < 0.99)) >= 3


def test_export_prism_is_the_old_name(tmp_path):
    f = _write(tmp_path, MODEL)
    a = _ctabs("export", str(f), str(tmp_path / "a"), cwd=tmp_path)
    b = _ctabs("export-prism", str(f), str(tmp_path / "b"), cwd=tmp_path)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    for name in ("class0.tra", "class0.sta", "class0.lab"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    h = _ctabs("export-prism", "--help", cwd=tmp_path).stdout
    assert "importtrans" in h and "build_model_from_explicit" in h and "drn" in h
    bad = _ctabs("export", str(f), str(tmp_path / "c"), "--format", "pdf", cwd=tmp_path)
    assert bad.returncode == 2 and "--format" in bad.stderr


# --------------------------------------------------------------------------- PRISM


def parse_prism(prefix: Path):
    """A reader of PRISM's explicit MDP files written from PRISM's documentation
    (manual, "Explicit model import"), independent of ctabs' writer: it asserts the
    format's rules and returns the model."""
    tra = prefix.with_suffix(".tra").read_text().splitlines()
    head = tra[0].split()
    assert len(head) == 3 and all(re.fullmatch(r"\d+", x) for x in head), tra[0]
    n, n_choices, n_trans = (int(x) for x in head)
    rows: dict[tuple[int, int], dict[int, float]] = {}
    last = (-1, -1)
    for line in tra[1:]:
        parts = line.split()
        assert len(parts) == 4, line  # "s c s' p" (no action labels)
        s, c, t = (int(x) for x in parts[:3])
        p = float(parts[3])
        assert 0 <= s < n and 0 <= t < n and 0 < p <= 1, line
        assert (s, c) >= last, f"not sorted by state and choice: {line}"
        if (s, c) != last:
            # choices of a state are numbered 0, 1, ... without gaps
            assert c == (last[1] + 1 if s == last[0] else 0), line
            last = (s, c)
        assert t not in rows.setdefault((s, c), {}), f"repeated transition {line}"
        rows[(s, c)][t] = p
    assert len(rows) == n_choices and sum(len(r) for r in rows.values()) == n_trans
    assert {s for s, _ in rows} == set(range(n)), "a state without a choice (deadlock)"
    for key, r in rows.items():
        assert abs(sum(r.values()) - 1) <= 1e-9, key
    lab = prefix.with_suffix(".lab").read_text().splitlines()
    decl = re.findall(r'(\d+)="([^"]+)"', lab[0])
    assert " ".join(f'{i}="{nm}"' for i, nm in decl) == lab[0].strip()
    assert [int(i) for i, _ in decl] == list(range(len(decl))), "label indices"
    names = [nm for _, nm in decl]
    assert all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", nm) for nm in names)
    labels = {nm: np.zeros(n, dtype=bool) for nm in names}
    for line in lab[1:]:
        m = re.fullmatch(r"(\d+): (\d+(?: \d+)*)", line)
        assert m, line
        for i in m.group(2).split():
            labels[names[int(i)]][int(m.group(1))] = True
    sta = prefix.with_suffix(".sta").read_text().splitlines()
    assert re.fullmatch(r"\([A-Za-z_]\w*(,[A-Za-z_]\w*)*\)", sta[0]), sta[0]
    n_vars = sta[0].count(",") + 1
    values, extra = [], []
    for s, line in enumerate(sta[1:]):
        # PRISM reads the integers between the first "(" and ")" after "s:"
        m = re.fullmatch(r"(\d+):\((-?\d+(?:,-?\d+)*)\)(.*)", line)
        assert m and int(m.group(1)) == s, line
        v = [int(x) for x in m.group(2).split(",")]
        assert len(v) == n_vars and ":" not in m.group(3), line
        values.append(v)
        extra.append(m.group(3))
    assert len(values) == n
    return n, rows, labels, np.array(values), extra


def test_prism_files_follow_prisms_format(tmp_path):
    grid = ctabs.Grid([0.0, -1.0], [4.0, 1.0], counts=[6, 4])
    mdp = ctabs.build_mdp(grid, [[0, 0], [0.4, 0], [0, -0.3]], noise_std=[0.4, 0.2])
    c = grid.centers()
    safe = np.append(np.abs(c[:, 0] - 2) <= 1.5, False)
    target = np.append(np.abs(c[:, 0] - 2) <= 0.4, False)
    init = np.zeros(mdp.n_states, dtype=bool)
    init[[3, 7]] = True
    mdp.to_prism(tmp_path / "m", safe=safe, target=target, init=init)
    n, rows, labels, values, extra = parse_prism(tmp_path / "m")
    A, rg = mdp.to_scipy()
    assert n == mdp.n_states and len(rows) == mdp.n_choices
    for s in range(n):
        for ci, r in enumerate(range(rg[s], rg[s + 1])):
            lo, hi = A.indptr[r], A.indptr[r + 1]
            # every probability written so that it reads back bit for bit
            assert rows[(s, ci)] == dict(
                zip(A.indices[lo:hi].tolist(), A.data[lo:hi].tolist(), strict=True)
            )
    assert set(labels) == {"init", "safe", "target"}
    np.testing.assert_array_equal(labels["safe"], safe)
    np.testing.assert_array_equal(labels["target"], target)
    np.testing.assert_array_equal(labels["init"], init)
    # .sta: cell multi-index (sink all -1), then the cell centre
    for s in range(grid.n_cells):
        assert grid.flat_index(tuple(values[s])) == s
        m = re.fullmatch(r" centre \(([^)]*)\)", extra[s])
        assert m, extra[s]
        np.testing.assert_array_equal([float(x) for x in m.group(1).split(",")], c[s])
    assert values[mdp.sink].tolist() == [-1, -1] and "sink" in extra[mdp.sink]


def test_prism_files_of_a_fixed_policy(tmp_path):
    """With ``policy=`` the PRISM files describe the time-unrolled worst case: a leading
    state variable k, ``init`` on step 0 only, one choice per ŵ."""
    grid, mdp = _internal_mdp()
    safe = np.append(np.abs(grid.centers()[:, 0] - 1.5) <= 1.0, False)
    T = 3
    policy = ctabs.safety(mdp, safe, T).policy
    mdp.to_prism(tmp_path / "u", safe=safe, policy=policy)
    n, rows, labels, values, extra = parse_prism(tmp_path / "u")
    ns = mdp.n_states
    assert n == (T + 1) * ns
    assert (tmp_path / "u.sta").read_text().splitlines()[0] == "(k,i0)"
    np.testing.assert_array_equal(values[:, 0], np.arange(n) // ns)
    np.testing.assert_array_equal(labels["init"], np.arange(n) < ns)
    np.testing.assert_array_equal(labels["safe"], np.tile(safe, T + 1))
    A, rg = mdp.to_scipy()
    for k in range(T):
        for s in range(ns):
            r0 = rg[s] + policy[k, s] * mdp.n_internal
            for w in range(mdp.n_internal):
                lo, hi = A.indptr[r0 + w], A.indptr[r0 + w + 1]
                want = {
                    int(j) + (k + 1) * ns: float(p)
                    for j, p in zip(A.indices[lo:hi], A.data[lo:hi], strict=True)
                }
                assert rows[(k * ns + s, w)] == want
    for s in range(ns):  # the last step: absorbing
        assert rows[(T * ns + s, 0)] == {T * ns + s: 1.0}


# --------------------------------------------------------------------------- internal inputs


def _internal_mdp():
    grid = ctabs.Grid([0.0], [3.0], counts=[12])
    return grid, ctabs.build_mdp(
        grid,
        [[0.0], [0.25], [-0.25]],
        noise_std=[0.3],
        D_tilde=[[0.1]],
        w_points=[[-1.0], [0.0], [1.0]],
    )


def test_internal_inputs_are_refused_without_a_policy(tmp_path):
    _, mdp = _internal_mdp()
    for write in (
        lambda: mdp.to_drn(tmp_path / "m.drn"),
        lambda: mdp.to_prism(tmp_path / "m"),
        lambda: mdp.to_storm(tmp_path / "m"),
    ):
        with pytest.raises(ctabs.InvalidArgumentError, match="max over inputs of min") as e:
            write()
        assert e.value.argument == "policy"
    assert not list(tmp_path.iterdir())


def worst_case_reference(mdp, safe, policy):
    """min over ŵ of P(safe for T steps) under a fixed policy, by backward recursion on
    the dense kernel."""
    A, rg = mdp.to_scipy()
    A = A.toarray()
    n_w = mdp.n_internal
    V = safe.astype(float)
    for k in range(policy.shape[0] - 1, -1, -1):
        new = np.zeros_like(V)
        for s in np.flatnonzero(safe):
            r0 = rg[s] + policy[k, s] * n_w
            new[s] = min(A[r] @ V for r in range(r0, r0 + n_w))
        V = new
    return V


def test_fixed_policy_worst_case_agrees_with_storm(tmp_path):
    grid, mdp = _internal_mdp()
    safe = np.append(np.abs(grid.centers()[:, 0] - 1.5) <= 1.0, False)
    T = 5
    res = ctabs.safety(mdp, safe, T)
    rng = np.random.default_rng(3)
    rand = rng.integers(0, 3, size=(T, mdp.n_states))
    rand[:, mdp.sink] = 0
    for policy, expect in (
        (res.policy, res.values[0]),  # max–min optimal: its worst case is ctabs' value
        (rand, worst_case_reference(mdp, safe, rand)),
    ):
        path = mdp.to_drn(tmp_path / "u.drn", safe=safe, policy=policy)
        model = stormpy.build_model_from_drn(str(path))
        assert model.nr_states == (T + 1) * mdp.n_states
        worst = 1.0 - storm_values(model, f'Pmax=? [F<={T} !"safe"]')
        np.testing.assert_allclose(worst[: mdp.n_states], expect, rtol=0, atol=TOL)
        tra, lab = mdp.to_storm(tmp_path / "u", safe=safe, policy=policy)
        model = stormpy.build_model_from_explicit(str(tra), str(lab))
        assert sorted(model.labeling.get_states("init")) == list(range(mdp.n_states))
        worst = 1.0 - storm_values(model, f'Pmax=? [F<={T} !"safe"]')
        np.testing.assert_allclose(worst[: mdp.n_states], expect, rtol=0, atol=TOL)
    assert np.sum((res.values[0] > 0.01) & (res.values[0] < 0.99)) >= 3
    np.testing.assert_allclose(
        worst_case_reference(mdp, safe, res.policy), res.values[0], rtol=0, atol=TOL
    )
    # what writing every (input, ŵ) pair as a choice would mean: a controller that also
    # picks ŵ (max–max), strictly above ctabs' values; hence the refusal without a policy
    maxmax = ctabs.FiniteMDP.from_csr(mdp.indptr, mdp.indices, mdp.data, mdp.row_groups)
    gap = ctabs.safety(maxmax, safe, T).values[0] - res.values[0]
    assert gap.min() >= -TOL and gap.max() > 0.05


def test_unrolled_policy_validation():
    _, mdp = _internal_mdp()
    bad = np.zeros((3, mdp.n_states), dtype=np.int64)
    bad[1, 4] = 3
    with pytest.raises(ctabs.InvalidArgumentError, match=r"entry \[1, 4\] = 3") as e:
        mdp.unrolled_for_policy(bad)
    assert e.value.argument == "policy"
    with pytest.raises(ctabs.InvalidArgumentError, match="shape") as e:
        mdp.unrolled_for_policy(np.zeros((3, 2), dtype=int))
    assert e.value.argument == "policy"


def test_cli_export_of_internal_inputs_is_the_controllers_worst_case(tmp_path):
    f = _write(tmp_path, COUPLED)
    r = _ctabs("export", str(f), str(tmp_path / "x"), "--format", "drn", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "worst case over ŵ" in r.stderr and "Pmin" in r.stderr
    T = 6
    model = stormpy.build_model_from_drn(str(tmp_path / "x" / "class0.drn"))
    assert model.nr_states == (T + 1) * 22
    # ctabs' own max–min values of the same abstraction
    m = load_model(f)
    from ctabs.app.pipeline import _classes, _internal_inputs, _make_grid

    classes = _classes(m)
    for c in classes:
        c.grid = _make_grid(c.model)
    pts = _internal_inputs(m, classes, m.mode)[0]["points"]
    assert pts.shape[0] == 41  # every sum of two of the 21 neighbour centres
    ab = m.subsystems[0].abstraction
    mdp = ctabs.build_mdp(
        classes[0].grid,
        ab.inputs,
        noise_std=ab.noise_std,
        D_tilde=ab.D_tilde,
        w_points=pts,
        cutoff=ab.cutoff,
    )
    _, _, safe, _ = reference(_write(tmp_path, MODEL))
    ours = ctabs.safety(mdp, safe, T).values[0]
    worst = 1.0 - storm_values(model, f'Pmax=? [F<={T} !"safe"]')
    np.testing.assert_allclose(worst[: mdp.n_states], ours, rtol=0, atol=TOL)


# --------------------------------------------------------------------------- sink


def test_sink_survives_the_scipy_round_trip():
    grid = ctabs.Grid([0.0], [2.0], counts=[10])
    mdp = ctabs.build_mdp(grid, [[0.0], [0.3]], noise_std=[0.35])
    A, rg = mdp.to_scipy()
    assert isinstance(A, sp.csr_array)
    back = ctabs.FiniteMDP.from_scipy(A, rg, mdp.n_internal, sink=mdp.sink)
    assert back.sink == mdp.sink
    also = ctabs.FiniteMDP.from_csr(A.indptr, A.indices, A.data, rg, sink=mdp.sink)
    # an all-True mask: the sink must still count as unsafe
    every = np.ones(mdp.n_states, dtype=bool)
    # the same engine on the same arrays: equal bit for bit (the structured engine, which
    # `mdp` would pick, sums in another order)
    ref = ctabs.safety(mdp, every, 8, engine="sparse").values[0]
    for other in (back, also):
        np.testing.assert_array_equal(ctabs.safety(other, every, 8).values[0], ref)
    # without the sink the sink is "safe" and the values are different
    lost = ctabs.FiniteMDP.from_scipy(A, rg)
    assert np.max(np.abs(ctabs.safety(lost, every, 8).values[0] - ref)) > 0.1
    # independent truth: with the sink unsafe, P(stay 8 steps) ≤ P(stay 1 step) < 1 at
    # the boundary cells
    assert ref[0] < 1 and ref[mdp.sink] == 0


def test_sink_must_be_absorbing():
    # state 1 moves to 0: not absorbing
    with pytest.raises(ctabs.InvalidArgumentError, match="not absorbing") as e:
        ctabs.FiniteMDP.from_csr([0, 1, 2], [1, 0], [1.0, 1.0], [0, 1, 2], sink=1)
    assert e.value.argument == "sink"
    with pytest.raises(ctabs.InvalidArgumentError, match="not a state") as e:
        ctabs.FiniteMDP.from_csr([0, 1, 2], [1, 1], [1.0, 1.0], [0, 1, 2], sink=2)
    assert e.value.argument == "sink"
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctabs.FiniteMDP.from_csr([0, 1, 2], [1, 1], [1.0, 1.0], [0, 1, 2], sink=True)
    assert e.value.argument == "sink"
    ok = ctabs.FiniteMDP.from_csr([0, 1, 2], [1, 1], [1.0, 1.0], [0, 1, 2], sink=1)
    assert ok.sink == 1
