"""Cross-check against Storm (stormpy): every state's value within 1e-9 on 1-D, 2-D and
3-D abstractions, Gaussian, mixed and deterministic, safety and reach-avoid, for both
engines (the stored kernel and the structured one, forced explicitly); also through
ctabs' DRN and PRISM exports."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
import stormpy
import stormpy.datastructures
import stormpy.models

TOL = 1e-9


def to_storm(mdp: ctabs.FiniteMDP, labels: dict[str, np.ndarray]):
    """A stormpy sparse MDP with the same rows, built entry by entry."""
    A, rg = mdp.to_scipy()
    b = stormpy.datastructures.SparseMatrixBuilder(
        rows=0,
        columns=0,
        entries=0,
        force_dimensions=False,
        has_custom_row_grouping=True,
        row_groups=0,
    )
    for s in range(mdp.n_states):
        b.new_row_group(int(rg[s]))
        for r in range(rg[s], rg[s + 1]):
            for k in range(A.indptr[r], A.indptr[r + 1]):
                b.add_next_value(int(r), int(A.indices[k]), float(A.data[k]))
    lab = stormpy.models.StateLabeling(mdp.n_states)
    for name, mask in {"init": np.ones(mdp.n_states, bool), **labels}.items():
        lab.add_label(name)
        for s in np.flatnonzero(mask):
            lab.add_label_to_state(name, int(s))
    comp = stormpy.models.SparseModelComponents(transition_matrix=b.build(), state_labeling=lab)
    return stormpy.models.SparseMdp(comp)


def storm_values(model, formula: str) -> np.ndarray:
    prop = stormpy.parse_properties(formula)[0]
    res = stormpy.model_checking(model, prop, only_initial_states=False)
    return np.array(res.get_value_vector())


def storm_safety(model, horizon: int) -> np.ndarray:
    # Storm has no step-bounded G: Pmax[G<=k safe] = 1 − Pmin[F<=k !safe].
    return 1.0 - storm_values(model, f'Pmin=? [F<={horizon} !"safe"]')


def storm_reach_avoid(model, horizon: int) -> np.ndarray:
    return storm_values(model, f'Pmax=? ["safe" U<={horizon} "target"]')


def masks(grid: ctabs.Grid, safe_frac: float, target_frac: float):
    """A centred safe box and a smaller target box, as state masks (sink: False)."""
    c = (grid.centers() - grid.lower) / (grid.upper - grid.lower)
    safe = np.all(np.abs(c - 0.5) <= safe_frac / 2, axis=1)
    target = np.all(np.abs(c - 0.5) <= target_frac / 2, axis=1)
    return np.append(safe, False), np.append(target, False)


CASES = [
    # (name, lower, upper, counts, inputs, noise_std)
    ("1d-gauss", [0.0], [10.0], [40], [[0.0], [0.5], [-0.5], [1.25]], [0.6]),
    ("1d-det", [0.0], [10.0], [40], [[0.0], [0.25], [-0.75]], [0.0]),
    (
        "2d-gauss",
        [0.0, -1.0],
        [4.0, 1.0],
        [12, 8],
        [[0.0, 0.0], [0.3, 0.0], [0.0, -0.2], [-0.3, 0.1]],
        [0.3, 0.15],
    ),
    ("2d-mixed", [0.0, 0.0], [3.0, 3.0], [9, 9], [[0.0, 0.0], [0.33, -0.33]], [0.25, 0.0]),
    ("2d-det", [0.0, 0.0], [3.0, 3.0], [10, 10], [[0.3, 0.0], [0.0, 0.3], [-0.3, -0.3]], [0, 0]),
    (
        "3d-gauss",
        [0.0, 0.0, 0.0],
        [2.0, 2.0, 1.0],
        [6, 5, 4],
        [[0.0, 0.0, 0.0], [0.2, -0.2, 0.1], [-0.3, 0.0, 0.0]],
        [0.25, 0.3, 0.2],
    ),
]


ENGINES = ("sparse", "structured")


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_values_equal_storm(case):
    _, lower, upper, counts, inputs, noise = case
    grid = ctabs.Grid(lower, upper, counts=counts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=noise, cutoff=1e-10)
    safe, target = masks(grid, 0.8, 0.3)
    model = to_storm(mdp, {"safe": safe, "target": target})
    for h in (1, 7, 25):
        storm_s, storm_ra = storm_safety(model, h), storm_reach_avoid(model, h)
        for eng in ENGINES:
            r = ctabs.safety(mdp, safe, h, engine=eng)
            assert r.engine == eng
            np.testing.assert_allclose(r.values[0], storm_s, rtol=0, atol=TOL, err_msg=eng)
            ours = ctabs.reach_avoid(mdp, target, safe, h, engine=eng).values
            np.testing.assert_allclose(ours[0], storm_ra, rtol=0, atol=TOL, err_msg=eng)
    # values[k] is the horizon-(h−k) problem, so Storm at h−k checks every row.
    for eng in ENGINES:
        ours = ctabs.safety(mdp, safe, 7, engine=eng).values
        for k in range(8):
            np.testing.assert_allclose(ours[k], storm_safety(model, 7 - k), rtol=0, atol=TOL)


def test_nontrivial_values_are_compared():
    """Guard against a vacuous comparison: the chosen cases have values strictly inside
    (0, 1) and the inputs matter."""
    _, lower, upper, counts, inputs, noise = CASES[2]
    grid = ctabs.Grid(lower, upper, counts=counts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=noise)
    safe, _ = masks(grid, 0.8, 0.3)
    r = ctabs.safety(mdp, safe, 7)
    inner = r.values[0][(r.values[0] > 0.01) & (r.values[0] < 0.99)]
    assert inner.size > 10
    assert len(np.unique(r.policy)) > 1


@pytest.mark.parametrize("case", CASES[::2], ids=[c[0] for c in CASES[::2]])
def test_drn_export_loads_in_storm(tmp_path, case):
    _, lower, upper, counts, inputs, noise = case
    grid = ctabs.Grid(lower, upper, counts=counts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=noise, cutoff=1e-10)
    safe, target = masks(grid, 0.7, 0.2)
    path = mdp.to_drn(tmp_path / "m.drn", safe=safe, target=target)
    model = stormpy.build_model_from_drn(str(path))
    assert model.nr_states == mdp.n_states and model.nr_choices == mdp.n_choices
    assert model.nr_transitions == mdp.nnz
    h = 10
    for eng in ENGINES:
        np.testing.assert_allclose(
            ctabs.safety(mdp, safe, h, engine=eng).values[0],
            storm_safety(model, h),
            rtol=0,
            atol=TOL,
        )
        np.testing.assert_allclose(
            ctabs.reach_avoid(mdp, target, safe, h, engine=eng).values[0],
            storm_reach_avoid(model, h),
            rtol=0,
            atol=TOL,
        )


def test_prism_and_storm_exports(tmp_path):
    """PRISM's files carry its count header; Storm reads its own explicit files as they
    are (no rewriting), with the same values."""
    _, lower, upper, counts, inputs, noise = CASES[2]
    grid = ctabs.Grid(lower, upper, counts=counts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=noise, cutoff=1e-8)
    safe, target = masks(grid, 0.7, 0.2)
    tra, sta, lab = mdp.to_prism(tmp_path / "m", safe=safe, target=target)
    lines = tra.read_text().splitlines()
    assert lines[0].split() == [str(mdp.n_states), str(mdp.n_choices), str(mdp.nnz)]
    s_tra, s_lab = mdp.to_storm(tmp_path / "s", safe=safe, target=target)
    # the same transition lines; only the first line differs
    assert s_tra.read_text().splitlines() == ["mdp", *lines[1:]]
    model = stormpy.build_model_from_explicit(str(s_tra), str(s_lab))
    assert model.nr_states == mdp.n_states and model.nr_transitions == mdp.nnz
    assert sorted(model.labeling.get_states("safe")) == np.flatnonzero(safe).tolist()
    assert sorted(model.labeling.get_states("target")) == np.flatnonzero(target).tolist()
    np.testing.assert_allclose(
        ctabs.safety(mdp, safe, 10, engine="sparse").values[0],
        storm_safety(model, 10),
        rtol=0,
        atol=TOL,
    )
    sta_lines = sta.read_text().splitlines()
    assert sta_lines[0] == "(i0,i1)" and len(sta_lines) == mdp.n_states + 1
    for line in sta_lines[1:]:
        s, rest = line.split(":")
        cell = rest[: rest.index(")") + 1]  # PRISM reads the tuple; a comment follows
        if int(s) == mdp.sink:
            assert cell == "(-1,-1)"
        else:
            m = tuple(int(v) for v in cell.strip("()").split(","))
            assert grid.flat_index(m) == int(s)
