"""Bad input to the core gets a ctabs error naming the argument, never a crash."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
from ctabs import _core

G = ctabs.Grid([0.0, 0.0], [1.0, 1.0], counts=[4, 4])
U = np.zeros((2, 2))


def raises_named(argument: str):
    class _Ctx:
        def __enter__(self):
            self.cm = pytest.raises(ctabs.InvalidArgumentError)
            self.info = self.cm.__enter__()
            return self.info

        def __exit__(self, *exc):
            out = self.cm.__exit__(*exc)
            assert self.info.value.argument == argument, (self.info.value.argument, argument)
            assert argument in str(self.info.value)
            return out

    return _Ctx()


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"lower": [0.0, np.nan], "upper": [1, 1], "counts": 2}, "lower"),
        ({"lower": [0.0, 0.0], "upper": [1, np.inf], "counts": 2}, "upper"),
        ({"lower": [0.0, 0.0], "upper": [1, 0.0], "counts": 2}, "upper"),
        ({"lower": [0.0, 0.0], "upper": [1, 1], "widths": [0.5, 0.0]}, "widths"),
        ({"lower": [0.0, 0.0], "upper": [1, 1], "widths": [0.5, -0.5]}, "widths"),
        ({"lower": [0.0, 0.0], "upper": [1, 1], "widths": [0.5, np.nan]}, "widths"),
        ({"lower": [0.0, 0.0], "upper": [1, 1], "counts": [2, 0]}, "counts"),
        ({"lower": [0.0, 0.0], "upper": [1, 1], "counts": [2, 2, 2]}, "counts"),
        ({"lower": [0.0, 0.0], "upper": [1, 1, 1], "counts": 2}, "upper"),
        ({"lower": [[0.0]], "upper": [1], "counts": 2}, "lower"),
        ({"lower": [0.0], "upper": [1.0]}, "widths"),
    ],
)
def test_grid_arguments(kwargs, argument):
    with raises_named(argument):
        ctabs.Grid(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"inputs": np.zeros((2, 3))}, "inputs"),
        ({"inputs": [[0.0, np.nan]]}, "inputs"),
        ({"inputs": np.zeros((0, 2))}, "inputs"),
        ({"noise_std": [0.1, -0.1]}, "noise_std"),
        ({"noise_std": [0.1, np.inf]}, "noise_std"),
        ({"noise_std": [0.1, 0.1, 0.1]}, "noise_std"),
        ({"R_tilde": [[1.0, np.nan], [0.5, 1.0]]}, "R_tilde"),
        ({"R_tilde": [[1.0, 0.0, 0.0]]}, "R_tilde"),
        ({"R_tilde": np.eye(2), "noise_std": 0.1}, "R_tilde"),
        ({"D_tilde": np.eye(2)}, "w_points"),
        ({"w_points": [[0.0, 0.0]]}, "D_tilde"),
        ({"D_tilde": np.eye(2), "w_points": [[0.0, 0.0, 0.0]]}, "w_points"),
        ({"D_tilde": np.ones((3, 2)), "w_points": [[0.0, 0.0]]}, "D_tilde"),
        ({"cutoff": 1.0}, "cutoff"),
        ({"cutoff": -1e-3}, "cutoff"),
        ({"cutoff": np.nan}, "cutoff"),
        ({"memory_limit": -5}, "memory_limit"),
        ({"memory_limit": 1.5}, "memory_limit"),
    ],
)
def test_build_mdp_arguments(kwargs, argument):
    kw = {"inputs": U, **kwargs}
    with raises_named(argument):
        ctabs.build_mdp(G, **kw)


def test_build_mdp_needs_a_grid():
    with raises_named("grid"):
        ctabs.build_mdp("grid", U)


def test_correlated_noise_beyond_three_axes_names_R_tilde():
    g4 = ctabs.Grid([0.0] * 4, [1.0] * 4, counts=[2] * 4)
    with pytest.raises(ctabs.InvalidArgumentError, match="correlates 4 axes") as e:
        ctabs.build_mdp(g4, [[0.0] * 4], R_tilde=np.tril(np.full((4, 4), 0.1)))
    assert e.value.argument == "R_tilde"


GOOD = {"indptr": [0, 1, 2], "indices": [1, 0], "data": [1.0, 1.0], "row_groups": [0, 1, 2]}


@pytest.mark.parametrize(
    ("change", "argument"),
    [
        ({"data": [1.0, np.nan]}, "data"),
        ({"data": [1.0, -0.5]}, "data"),
        ({"data": [0.9, 1.0]}, "data"),
        ({"data": [1.0]}, "indices"),
        ({"indices": [2, 0]}, "indices"),
        ({"indices": [-1, 0]}, "indices"),
        ({"indices": [0.5, 0]}, "indices"),
        ({"indptr": [0, 2, 1]}, "indptr"),
        ({"indptr": [0, 1, 3]}, "indptr"),
        ({"row_groups": [0, 1, 3]}, "row_groups"),
        ({"row_groups": [0, 2, 2]}, "row_groups"),
        ({"row_groups": [0, 0, 2]}, "row_groups"),
        ({"row_groups": [[0, 1, 2]]}, "row_groups"),
        ({"n_internal": 2}, "n_internal"),
        ({"n_internal": 0}, "n_internal"),
    ],
)
def test_from_csr_arguments(change, argument):
    with raises_named(argument):
        ctabs.FiniteMDP.from_csr(**{**GOOD, **change})


def test_row_sum_tolerance_is_1e_9():
    ctabs.FiniteMDP.from_csr(**{**GOOD, "data": [1.0 - 5e-10, 1.0]})
    with raises_named("data"):
        ctabs.FiniteMDP.from_csr(**{**GOOD, "data": [1.0 - 2e-9, 1.0]})


MDP = ctabs.build_mdp(G, U, noise_std=0.1)
SAFE = np.ones(MDP.n_states, bool)


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda: ctabs.safety(MDP, SAFE[:-1], 3), "safe"),
        (lambda: ctabs.safety(MDP, np.ones((MDP.n_states, 1), bool), 3), "safe"),
        (lambda: ctabs.safety(MDP, np.full(MDP.n_states, 0.5), 3), "safe"),
        (lambda: ctabs.safety(MDP, SAFE, -1), "horizon"),
        (lambda: ctabs.safety(MDP, SAFE, 2.5), "horizon"),
        (lambda: ctabs.safety(MDP, SAFE, True), "horizon"),
        (lambda: ctabs.safety(MDP, SAFE, 3, engine="fast"), "engine"),
        (lambda: ctabs.safety("mdp", SAFE, 3), "mdp"),
        (lambda: ctabs.reach_avoid(MDP, SAFE[:3], SAFE, 3), "target"),
        (lambda: ctabs.reach_avoid(MDP, SAFE, SAFE[:3], 3), "safe"),
        (lambda: MDP.to_drn("/tmp/never.drn", safe=SAFE[:2]), "safe"),
        (lambda: G.index_of([[0.5, np.nan]]), "points"),
        (lambda: G.index_of([[0.5, 0.5, 0.5]]), "points"),
        (lambda: G.multi_index([16]), "flat"),
        (lambda: G.flat_index([[4, 0]]), "multi"),
    ],
)
def test_synthesis_and_grid_method_arguments(call, argument):
    with raises_named(argument):
        call()


@pytest.mark.parametrize(
    ("args", "argument"),
    [
        ((3, [0, 1, 2], [0, 1], [1.0, 1.0]), "indptr"),
        ((2, [0, 1, 2], [0, 7], [1.0, 1.0]), "indices"),
        ((2, [0, 1, 2], [0, 1], [1.0, np.inf]), "data"),
        ((0, [0], [], []), "n"),
    ],
)
def test_sparse_llt_check_arguments(args, argument):
    n, ip, idx, d = args
    with raises_named(argument):
        _core.sparse_llt_check(
            n, np.array(ip, np.int64), np.array(idx, np.int64), np.array(d, np.float64)
        )


def test_core_rejects_inconsistent_arrays_without_crashing():
    # Direct calls to the private module with inconsistent arrays: errors, not UB.
    rg = np.array([0, 1], np.int64)
    ip = np.array([0, 1], np.int64)
    with raises_named("indices"):
        _core.value_iteration(
            1, rg, ip, np.array([5], np.uint32), np.ones(1), 1, np.ones(1, bool), None, 2
        )
    with raises_named("indptr"):
        _core.value_iteration(
            1,
            rg,
            np.array([0, 9], np.int64),
            np.zeros(1, np.uint32),
            np.ones(1),
            1,
            np.ones(1, bool),
            None,
            2,
        )


@pytest.mark.parametrize(
    ("lower", "upper", "counts", "argument"),
    [
        ([0.0], [0.0], [1], "upper"),
        ([0.0], [np.nan], [1], "lower"),
        ([0.0], [1.0], [0], "counts"),
        ([0.0, 1.0], [1.0], [1], "upper"),
        ([], [], [], "lower"),
        ([0.0, 0.0], [1.0, 1.0], [2**40, 2**40], "counts"),
    ],
)
def test_the_compiled_grid_names_the_argument(lower, upper, counts, argument):
    # ctabs.Grid checks first; the compiled grid must still refuse, not panic, on its own.
    with raises_named(argument):
        _core.Grid(np.array(lower, float), np.array(upper, float), np.array(counts, np.uint64))


def test_the_compiled_grid_and_plan_refuse_inconsistent_arrays():
    g = _core.Grid(np.zeros(2), np.ones(2), np.array([3, 4], np.uint64))
    assert (g.dim, g.n_cells) == (2, 12)
    with raises_named("points"):
        g.index_of(np.zeros((5, 3)))
    with raises_named("flat"):
        g.center_of(np.array([12]))
    with raises_named("flat"):
        g.center_of(np.array([-1]))
    shifts = np.zeros((3, 2))
    with raises_named("noise_std"):
        _core.StructuredPlan(g, shifts, 0.0, 1)
    with raises_named("noise_std"):
        _core.StructuredPlan(g, shifts, 0.0, 1, sigma=np.zeros(2), cov=np.eye(2))
    with raises_named("noise_std"):
        _core.StructuredPlan(g, shifts, 0.0, 1, sigma=np.zeros(3))
    with raises_named("inputs"):
        _core.StructuredPlan(g, shifts, 0.0, 2, sigma=np.zeros(2))
    with raises_named("inputs"):
        _core.StructuredPlan(g, np.zeros((3, 1)), 0.0, 1, sigma=np.zeros(2))
    with raises_named("R_tilde"):
        _core.StructuredPlan(g, shifts, 0.0, 1, cov=np.eye(3))
    plan = _core.StructuredPlan(g, shifts, 0.0, 1, sigma=np.zeros(2))
    with raises_named("safe"):
        plan.value_iteration(np.ones(12, bool), None, 2)
    with pytest.raises(ctabs.MemoryLimitError) as e:
        _core.check_structured_outputs(g, 3, 10**6, True, 10**6)
    assert e.value.estimate_bytes > 10**6


@pytest.mark.parametrize("engine", ["finite", "unbounded"])
@pytest.mark.parametrize("which", ["safe", "target"])
def test_both_recursions_name_a_mask_of_the_wrong_length(engine, which):
    # two states, one self-loop each: every engine checks its masks the same way
    args = (
        2,
        np.array([0, 1, 2], np.int64),
        np.array([0, 1, 2], np.int64),
        np.array([0, 1], np.uint32),
        np.ones(2),
        1,
    )
    safe, target = np.ones(2, bool), np.zeros(2, bool)
    if which == "safe":
        safe = np.ones(3, bool)
    else:
        target = np.zeros(1, bool)
    with raises_named(which) as ei:
        if engine == "finite":
            _core.value_iteration(*args, safe, target, 2)
        else:
            _core.interval_iteration(*args, safe, target, 1e-9, 100)
    assert "expected 2 (one per state)" in str(ei.value)
