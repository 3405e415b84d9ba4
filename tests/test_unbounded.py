"""Unbounded-horizon safety and reach-avoid (``horizon=None``): interval-iteration bounds
against Storm (sound interval iteration, ``Pmax=? [G "safe"]`` and
``Pmax=? ["safe" U "target"]``) and against exact references of our own: a linear program
(HiGHS dual simplex) whose optimum is the least fixed point, polished by policy iteration
with exact solves into a policy whose value is a Bellman fixed point, and the exact value
of the returned stationary policy (a sparse linear solve on the induced
Markov chain). MDPs with end components (self-loops, cycles among undecided states) are
included, where an upper iteration from 1 without collapsing does not converge."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
import stormpy
import stormpy.environments
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.sparse.linalg import spsolve
from test_storm import CASES, masks, to_storm

PREC = 1e-6
# The exact references are values of a policy and fixed points of the Bellman operator,
# computed by sparse LU solves of (I − P_σ) on chains of at most a few hundred states: their
# rounding is far below 1e-10.
EXACT_TOL = 1e-10
# Storm's sound interval iteration is run to 1e-10 (absolute); 1e-9 covers it and rounding.
STORM_TOL = 1e-9
# Exact solves of a policy's chain (spsolve) are accurate to rounding on these sizes.
SOLVE_TOL = 1e-12


# ---- MDPs ------------------------------------------------------------------------------


def grid_mdp(case, noise_scale: float = 1.0) -> tuple[ctabs.FiniteMDP, ctabs.Grid]:
    _, lower, upper, counts, inputs, noise = case
    grid = ctabs.Grid(lower, upper, counts=counts)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=np.asarray(noise) * noise_scale, cutoff=1e-10)
    return mdp, grid


def hand_mdp(states: list[list[dict[int, float]]]) -> ctabs.FiniteMDP:
    """An MDP from rows given per state as ``{successor: probability}``."""
    indptr, indices, data, rg = [0], [], [], [0]
    for rows in states:
        for row in rows:
            for j, p in sorted(row.items()):
                indices.append(j)
                data.append(p)
            indptr.append(len(indices))
        rg.append(len(indptr) - 1)
    return ctabs.FiniteMDP.from_csr(indptr, indices, data, rg)


def gridworld(n: int, seed: int) -> tuple[ctabs.FiniteMDP, np.ndarray, np.ndarray]:
    """An n × n grid world: four moves (the intended neighbour with probability 0.7, each
    other neighbour 0.1; off-grid moves stay put), the boundary ring and random obstacles
    unsafe, a 2 × 2 home box near the centre with an extra input that rests there forever.
    Returns the MDP, the safe mask and the home mask."""
    rng = np.random.default_rng(seed)
    ij = np.array([(i, j) for i in range(n) for j in range(n)])
    unsafe = (ij.min(axis=1) == 0) | (ij.max(axis=1) == n - 1) | (rng.random(n * n) < 0.12)
    c = n // 2
    home = (np.abs(ij[:, 0] - c + 0.5) < 1) & (np.abs(ij[:, 1] - c + 0.5) < 1)
    unsafe &= ~home
    steps = [(-1, 0), (1, 0), (0, -1), (0, 1)]

    def cell(i, j):
        i, j = min(max(i, 0), n - 1), min(max(j, 0), n - 1)
        return i * n + j

    states = []
    for s, (i, j) in enumerate(ij):
        rows = []
        for a in steps:
            row: dict[int, float] = {}
            for b in steps:
                t = cell(i + b[0], j + b[1])
                row[t] = row.get(t, 0.0) + (0.7 if b == a else 0.1)
            rows.append(row)
        if home[s]:
            rows.append({s: 1.0})
        states.append(rows)
    return hand_mdp(states), ~unsafe, home


def with_holds(mdp: ctabs.FiniteMDP) -> ctabs.FiniteMDP:
    """Adds to every state but the sink two deterministic inputs: stay, and move to the
    next state (cyclically over the non-sink states). Every undecided state is then in an
    end component (its self-loop at least), and runs of consecutive undecided states form
    larger ones."""
    A, rg = mdp.to_scipy()
    n, sink = mdp.n_states, mdp.sink
    cells = [s for s in range(n) if s != sink]
    nxt = {s: cells[(k + 1) % len(cells)] for k, s in enumerate(cells)}
    rows, new_rg = [], [0]
    for s in range(n):
        block = A[rg[s] : rg[s + 1]]
        rows.append(block)
        if s != sink:
            extra = sp.csr_array(([1.0, 1.0], ([0, 1], [s, nxt[s]])), shape=(2, n))
            rows.append(extra)
        new_rg.append(new_rg[-1] + block.shape[0] + (2 if s != sink else 0))
    return ctabs.FiniteMDP.from_scipy(sp.csr_array(sp.vstack(rows)), np.array(new_rg), sink=sink)


# ---- exact references ------------------------------------------------------------------


def _rows(mdp: ctabs.FiniteMDP) -> tuple[sp.csr_array, np.ndarray, np.ndarray]:
    A, rg = mdp.to_scipy()
    owner = np.repeat(np.arange(mdp.n_states), np.diff(rg))
    return sp.csr_array(A), rg, owner


def chain_reach(P: sp.csr_array, goal: np.ndarray) -> np.ndarray:
    """Probability of reaching ``goal`` in the Markov chain ``P``: 0 where unreachable,
    else the unique solution of x = P x (x = 1 on the goal), by spsolve."""
    can = goal.copy()
    B = (P > 0).astype(float)
    while True:
        nc = can | (B @ can.astype(float) > 0)
        if np.array_equal(nc, can):
            break
        can = nc
    free = np.flatnonzero(can & ~goal)
    x = goal.astype(float)
    if free.size:
        Pff = P[free][:, free]
        b = P[free] @ goal.astype(float)
        x[free] = spsolve(sp.csc_matrix(sp.eye(free.size) - Pff), b)
    return x


def policy_value(mdp, policy, safe, target) -> np.ndarray:
    """Exact value of a stationary policy: reach-avoid (``target``) or safety."""
    A, rg, _ = _rows(mdp)
    P = sp.csr_array(A[rg[:-1] + policy.astype(np.int64)])
    stop = ~safe if target is None else (target | ~safe)
    n = mdp.n_states
    ident = sp.csr_array((np.ones(n), (np.arange(n), np.arange(n))), shape=(n, n))
    P = sp.csr_array(sp.diags(~stop * 1.0) @ P + sp.diags(stop * 1.0) @ ident)
    if target is None:
        return 1.0 - chain_reach(P, ~safe)
    return chain_reach(P, target)


def _lp(c, A_ub, lo, hi) -> np.ndarray:
    res = linprog(
        c,
        A_ub=A_ub,
        b_ub=np.zeros(A_ub.shape[0]),
        bounds=np.column_stack([lo, hi]),
        method="highs-ds",
        options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    )
    assert res.status == 0, res.message
    return np.asarray(res.x)


def lp_reach_max(mdp, safe, target) -> np.ndarray:
    """Pmax(safe U target): the least x >= 0 with x_s >= Σ_j P(s,a,j) x_j for every input
    a of every safe non-target state (the least pre-fixed point is the least fixed point),
    x = 1 on targets, 0 on the other unsafe states; min Σ x."""
    A, _, owner = _rows(mdp)
    free = safe & ~target
    lo = target.astype(float)
    hi = (target | free).astype(float)
    keep = free[owner]
    A_ub = A[keep] - sp.csr_array(
        (np.ones(keep.sum()), (np.arange(keep.sum()), owner[keep])),
        shape=(keep.sum(), mdp.n_states),
    )
    return _lp(np.ones(mdp.n_states), A_ub, lo, hi)


def surely_safe(mdp, safe) -> np.ndarray:
    """States that can stay in ``safe`` forever surely: the greatest Z ⊆ safe with an input
    whose successors all lie in Z (a plain fixed-point loop, independent of ctabs)."""
    A, rg, owner = _rows(mdp)
    pos = (A > 0).astype(float)
    Z = safe.copy()
    while True:
        leaves = pos @ (~Z).astype(float) > 0
        ok = np.zeros(mdp.n_states, bool)
        np.logical_or.at(ok, owner, ~leaves)
        nz = Z & ok
        if np.array_equal(nz, Z):
            return Z
        Z = nz


def lp_safety_max(mdp, safe) -> np.ndarray:
    """Pmax(G safe) = 1 − Pmin(F ¬safe). With the surely safe states fixed to 0, the
    min-reachability operator has one fixed point, the largest post-fixed point: max Σ x
    with x_s <= Σ_j P(s,a,j) x_j for every input a."""
    A, _, owner = _rows(mdp)
    Z = surely_safe(mdp, safe)
    free = safe & ~Z
    lo = (~safe).astype(float)
    hi = np.where(Z, 0.0, 1.0)
    keep = free[owner]
    E = sp.csr_array(
        (np.ones(keep.sum()), (np.arange(keep.sum()), owner[keep])),
        shape=(keep.sum(), mdp.n_states),
    )
    x = _lp(-np.ones(mdp.n_states), E - A[keep], lo, hi)
    return 1.0 - x


def _greedy(A, rg, owner, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per state the first input maximizing Σ_j P(s,a,j) x_j, the max, and every row's sum."""
    q = A @ x
    best = np.full(rg.size - 1, -np.inf)
    np.maximum.at(best, owner, q)
    rows = np.arange(q.size)
    first = np.full(rg.size - 1, q.size)
    top = q >= best[owner]
    np.minimum.at(first, owner[top], rows[top])
    return first - rg[:-1], best, q


def exact_optimum(mdp, safe, target) -> np.ndarray:
    """The optimal value, exact up to the rounding of linear solves: the LP's greedy
    policy, improved (policy iteration, switching only on a strict gain) until no input
    gains more than 1e-13, evaluated by :func:`policy_value` at every round. The result
    is a policy's value (at most the optimum) and a fixed point of the Bellman operator
    with the surely safe / target states fixed, which is at least the optimum (the least
    fixed point for reachability; the only one, with the surely safe states fixed, for
    safety)."""
    A, rg, owner = _rows(mdp)
    if target is None:
        Z = surely_safe(mdp, safe)
        free = safe & ~Z
        x = lp_safety_max(mdp, safe)
        # Surely safe states keep an input whose successors all stay surely safe.
        stay, _, _ = _greedy((A > 0).astype(float), rg, owner, (~Z).astype(float) * -1.0)
    else:
        free = safe & ~target
        x = lp_reach_max(mdp, safe, target)
    pol, _, _ = _greedy(A, rg, owner, x)
    for _ in range(100):
        if target is None:
            pol = np.where(Z, stay, pol)
        v = policy_value(mdp, pol, safe, target)
        new, best, q = _greedy(A, rg, owner, v)
        gain = free & (best > q[rg[:-1] + pol] + 1e-13)
        if not gain.any():
            break
        pol = np.where(gain, new, pol)
    else:
        raise AssertionError("policy iteration did not terminate")
    assert np.all(best[free] - v[free] <= 1e-12), np.max(best[free] - v[free])
    return v


def storm_sound(model, formula: str) -> np.ndarray:
    env = stormpy.environments.sound()
    mm = env.solver().min_max()
    mm.method = stormpy.environments.MinMaxMethod.INTERVAL_ITERATION
    mm.precision = stormpy.Rational(1e-10)
    mm.relative_termination_criterion = False
    prop = stormpy.parse_properties(formula)[0]
    res = stormpy.model_checking(model, prop, only_initial_states=False, environment=env)
    return np.array(res.get_value_vector())


# ---- checks ----------------------------------------------------------------------------


def check(mdp, safe, target, exact, *, precision=PREC) -> ctabs.SynthesisResult:
    """Runs ctabs and asserts: lower <= exact <= upper, upper − lower <= precision, and the
    policy's exact value lies in [lower − precision, upper]."""
    if target is None:
        r = ctabs.safety(mdp, safe, None, precision=precision)
    else:
        r = ctabs.reach_avoid(mdp, target, safe, None, precision=precision)
    lo, up = r.values[0], r.upper[0]
    assert r.values.shape == r.upper.shape == r.policy.shape == (1, mdp.n_states)
    assert r.horizon is None and r.engine == "sparse"
    assert np.all(up - lo <= precision)
    assert np.all(lo <= exact + EXACT_TOL), np.max(lo - exact)
    assert np.all(exact <= up + EXACT_TOL), np.max(exact - up)
    v = policy_value(mdp, r.policy[0], safe, target)
    assert np.all(v >= lo - precision), np.max(lo - v)
    # Any policy's value is at most the optimum, hence at most the upper bound.
    assert np.all(v <= up + SOLVE_TOL), np.max(v - up)
    return r


def info(mdp, safe, target) -> dict:
    """The solver's report (iterations, end components collapsed) through the core."""
    return ctabs._core.interval_iteration(
        mdp.n_states,
        mdp.row_groups,
        mdp.indptr,
        mdp.indices,
        mdp.data,
        1,
        safe,
        target,
        PREC,
        10**6,
    )[3]


def interior(v: np.ndarray) -> int:
    return int(np.sum((v > 0.01) & (v < 0.99)))


GAUSS = [c for c in CASES if "det" not in c[0]]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_reach_avoid_against_storm_and_the_exact_optimum(case):
    mdp, grid = grid_mdp(case)
    safe, target = masks(grid, 0.8, 0.3)
    exact = exact_optimum(mdp, safe, target)
    r = check(mdp, safe, target, exact)
    model = to_storm(mdp, {"safe": safe, "target": target})
    storm = storm_sound(model, 'Pmax=? ["safe" U "target"]')
    assert np.all(r.values[0] <= storm + STORM_TOL) and np.all(storm <= r.upper[0] + STORM_TOL)
    if "det" not in case[0]:
        assert interior(exact) > 5


@pytest.mark.parametrize("n, seed", [(6, 0), (9, 1), (14, 2)])
def test_safety_against_storm_and_the_exact_optimum(n, seed):
    mdp, safe, home = gridworld(n, seed)
    exact = exact_optimum(mdp, safe, None)
    assert interior(exact) > 5
    r = check(mdp, safe, None, exact)
    model = to_storm(mdp, {"safe": safe})
    for formula, flip in (('Pmax=? [G "safe"]', False), ('Pmin=? [F !"safe"]', True)):
        storm = storm_sound(model, formula)
        storm = 1.0 - storm if flip else storm
        assert np.all(r.values[0] <= storm + STORM_TOL), formula
        assert np.all(storm <= r.upper[0] + STORM_TOL), formula
    # Safe forever = reach home (then rest) avoiding the unsafe cells.
    ra = ctabs.reach_avoid(mdp, home, safe, None)
    assert np.all(ra.values[0] <= r.upper[0] + PREC) and np.all(r.values[0] <= ra.upper[0] + PREC)


@pytest.mark.parametrize("case", GAUSS, ids=[c[0] for c in GAUSS])
def test_safety_forever_on_a_truncated_abstraction_is_zero(case):
    """``build_mdp`` sends the truncated Gaussian tails (about 1e-10 per row) to the sink:
    no state can stay safe surely, and every policy leaves the safe set eventually with
    probability 1. The graph analysis decides every state; Storm agrees."""
    mdp, grid = grid_mdp(case)
    safe, _ = masks(grid, 0.8, 0.3)
    r = ctabs.safety(mdp, safe, None)
    assert np.all(r.upper == 0.0) and np.all(r.values == 0.0)
    assert info(mdp, safe, None)["n_undecided"] == 0
    storm = storm_sound(to_storm(mdp, {"safe": safe}), 'Pmax=? [G "safe"]')
    assert np.all(storm <= STORM_TOL)


def naive_upper(mdp, safe, target, iterations: int) -> np.ndarray:
    """Upper iteration from 1 on the states with 0 < Pmax, without collapsing end
    components (what interval iteration must not do)."""
    A, rg, owner = _rows(mdp)
    x = np.where(target, 1.0, np.where(safe, 1.0, 0.0))
    for _ in range(iterations):
        q = A @ x
        best = np.full(mdp.n_states, -np.inf)
        np.maximum.at(best, owner, q)
        x = np.where(target, 1.0, np.where(safe, best, 0.0))
    return x


@pytest.mark.parametrize("case", GAUSS[:3], ids=[c[0] for c in GAUSS[:3]])
def test_end_components_are_collapsed(case):
    mdp, grid = grid_mdp(case)
    mdp = with_holds(mdp)
    safe, target = masks(grid, 0.8, 0.3)
    rep = info(mdp, safe, target)
    assert rep["converged"] and rep["n_mecs"] >= 1 and rep["n_mec_states"] == rep["n_undecided"] > 5
    exact = exact_optimum(mdp, safe, target)
    r = check(mdp, safe, target, exact)
    # Without collapsing, the upper bound stays at 1 on the self-looping states.
    stuck = naive_upper(mdp, safe, target, 2000)
    und = safe & ~target & (exact < 0.99)
    assert np.all(stuck[und] == 1.0)
    assert interior(exact) > 3
    model = to_storm(mdp, {"safe": safe, "target": target})
    storm = storm_sound(model, 'Pmax=? ["safe" U "target"]')
    assert np.all(r.values[0] <= storm + STORM_TOL) and np.all(storm <= r.upper[0] + STORM_TOL)
    # Safety on the same MDP: staying put is surely safe, so the value is 1 on safe states.
    s = ctabs.safety(mdp, safe, None)
    assert np.all(s.values[0][safe] == 1.0) and np.all(s.upper[0][~safe] == 0.0)
    assert np.all(policy_value(mdp, s.policy[0], safe, None)[safe] == 1.0)


def test_a_cycle_among_undecided_states_is_left_by_its_best_exit():
    # 0 <-> 1 <-> 2 form one end component; exits: 0 -> 0.3 to the target 3, 0.7 to the
    # trap 4; 2 -> 0.2 to the target, 0.4 back to 1, 0.4 to the trap.
    mdp = hand_mdp(
        [
            [{1: 1.0}, {3: 0.3, 4: 0.7}],
            [{0: 1.0}, {2: 1.0}],
            [{1: 1.0}, {3: 0.2, 1: 0.4, 4: 0.4}],
            [{3: 1.0}],
            [{4: 1.0}],
        ]
    )
    safe = np.ones(5, bool)
    target = np.array([False, False, False, True, False])
    exact = exact_optimum(mdp, safe, target)
    # v = max(0.3, 0.2 + 0.4 v) = 1/3 (2's exit, taken again after returning through 1).
    np.testing.assert_allclose(exact[:3], 1 / 3, rtol=0, atol=EXACT_TOL)
    r = check(mdp, safe, target, exact, precision=1e-10)
    assert info(mdp, safe, target)["n_mecs"] == 1
    assert r.policy[0][2] == 1  # the exit of state 2
    np.testing.assert_allclose(policy_value(mdp, r.policy[0], safe, target)[:3], 1 / 3, atol=1e-12)


@st.composite
def random_mdps(draw):
    n = draw(st.integers(3, 12))
    states = []
    for _ in range(n):
        rows = []
        for _ in range(draw(st.integers(1, 3))):
            if draw(st.booleans()):
                rows.append({draw(st.integers(0, n - 1)): 1.0})
            else:
                js = draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3, unique=True))
                ws = draw(st.lists(st.integers(1, 5), min_size=len(js), max_size=len(js)))
                rows.append({j: w / sum(ws) for j, w in zip(js, ws, strict=True)})
        states.append(rows)
    safe = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    target = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n))) & (
        np.arange(n) % 3 == 0
    )
    return hand_mdp(states), safe | target, target


@given(random_mdps())
def test_random_mdps_with_end_components_against_the_exact_optimum(m):
    mdp, safe, target = m
    check(mdp, safe, target, exact_optimum(mdp, safe, target))
    check(mdp, safe, None, exact_optimum(mdp, safe, None))


def test_precision_is_honoured_and_finite_results_have_no_upper():
    mdp, grid = grid_mdp(CASES[2])
    safe, target = masks(grid, 0.8, 0.3)
    r = check(mdp, safe, target, exact_optimum(mdp, safe, target), precision=1e-11)
    coarse = ctabs.reach_avoid(mdp, target, safe, None, precision=1e-2)
    assert np.max(coarse.upper - coarse.values) <= 1e-2
    assert np.all(coarse.values <= r.upper + 1e-15) and np.all(r.values <= coarse.upper + 1e-15)
    # auto picks the stored kernel although the structured engine applies to this MDP.
    assert ctabs.reach_avoid(mdp, target, safe, 5).engine == "structured"
    assert coarse.engine == "sparse"
    assert ctabs.reach_avoid(mdp, target, safe, 5).upper is None
    assert ctabs.safety(mdp, safe, 5, engine="sparse").upper is None
    # Long finite horizons approach the unbounded value from below.
    long = ctabs.reach_avoid(mdp, target, safe, 400, keep="initial").values[0]
    assert np.all(long <= r.upper[0] + 1e-12) and np.max(r.values[0] - long) < 1e-6


def test_bad_input_names_the_argument():
    mdp, grid = grid_mdp(CASES[0])
    safe, target = masks(grid, 0.8, 0.3)
    for bad in (0.0, -1e-3, float("nan"), 1.0, "1e-6", True, float("inf")):
        with pytest.raises(ctabs.InvalidArgumentError, match="precision") as e:
            ctabs.safety(mdp, safe, None, precision=bad)
        assert e.value.argument == "precision"
    for bad in (-1, 2.5, "3", True):
        with pytest.raises(ctabs.InvalidArgumentError, match="horizon") as e:
            ctabs.reach_avoid(mdp, target, safe, bad)
        assert e.value.argument == "horizon"
    for bad in (0, -3, 1.5):
        with pytest.raises(ctabs.InvalidArgumentError, match="max_iterations") as e:
            ctabs.safety(mdp, safe, None, max_iterations=bad)
        assert e.value.argument == "max_iterations"
    with pytest.raises(ctabs.InvalidArgumentError, match="engine") as e:
        ctabs.safety(mdp, safe, None, engine="structured")
    assert e.value.argument == "engine"
    lazy = ctabs.build_mdp(grid, [[0.0], [0.5]], noise_std=[0.6], materialize=False)
    with pytest.raises(ctabs.InvalidArgumentError, match="materialize") as e:
        ctabs.safety(lazy, safe, None)
    assert e.value.argument == "mdp"
    game = ctabs.FiniteMDP.from_csr([0, 1, 2], [0, 0], [1.0, 1.0], [0, 2], n_internal=2)
    with pytest.raises(ctabs.InvalidArgumentError, match="internal inputs") as e:
        ctabs.safety(game, [True], None)
    assert e.value.argument == "horizon"


def test_an_unreachable_precision_raises_a_solver_error():
    mdp, grid = grid_mdp(CASES[2])
    safe, target = masks(grid, 0.8, 0.3)
    with pytest.raises(ctabs.SolverError, match="max_iterations"):
        ctabs.reach_avoid(mdp, target, safe, None, max_iterations=3)
