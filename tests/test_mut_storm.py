"""Storm against an independent kernel: the Storm models here are built from SciPy's normal
CDF (``scipy.stats.norm.cdf`` per axis, product over axes, the rest of the mass to the
sink), never from ctabs' output, so Storm checks ctabs' kernel and value iteration
together.

Internal inputs (max over ν̂, min over ŵ) are a game, which Storm's MDP engine does not
solve. Two checks cover them:

* an independent NumPy dynamic program (max over u of min over w, on the SciPy kernel)
  equals ctabs' values, and Storm on the time-unrolled MDP in which the adversary is
  fixed to that program's minimizing response ŵ*(k, x, u) gives the same values (against
  a fixed adversary the game is an MDP, and this adversary is optimal);
* for every constant ŵ Storm's value is at least ctabs' (a constant adversary is one
  strategy of the min player), and strictly larger somewhere (the min matters).

Policies are compared where the optimum is unique (the best input beats the second by
more than 1e-6), and the value of ctabs' own policy is evaluated by Storm.

Tolerance: 1e-9 absolute on probabilities, as in test_storm.py; the kernels agree to
~1e-16 per entry (erfc tails versus CDF differences), value iteration adds ~1e-15 per step.
"""

from __future__ import annotations

import itertools

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
import stormpy
import stormpy.datastructures
import stormpy.models
from scipy.stats import norm

TOL = 1e-9


def axis_probabilities(lo, width, count, mean, sigma):
    """P(cell i) on one axis for N(mean, σ²); σ = 0: the cell holding the mean."""
    edges = lo + width * np.arange(count + 1)
    if sigma == 0:
        p = np.zeros(count)
        i = int(np.floor((mean - lo) / width))
        if 0 <= i < count:
            p[i] = 1.0
        return p
    return np.diff(norm.cdf(edges, loc=mean, scale=sigma))


def independent_kernel(lower, upper, counts, shifts, sigma):
    """CSR (n_cells + 1 states) × (n_shifts choices per state): row (x, c) is the law of
    Π(x + shift_c + N(0, diag σ²)), cells in C order, the sink last (absorbing, one row
    per choice). Built from the box, the counts and SciPy only."""
    lower, upper, counts = np.asarray(lower, float), np.asarray(upper, float), np.asarray(counts)
    width = (upper - lower) / counts
    n_cells = int(np.prod(counts))
    sink = n_cells
    rows = []
    for multi in itertools.product(*(range(int(c)) for c in counts)):
        centre = lower + width * (np.array(multi) + 0.5)
        for s in shifts:
            m = centre + s
            per_axis = [
                axis_probabilities(lower[j], width[j], int(counts[j]), m[j], sigma[j])
                for j in range(len(counts))
            ]
            p = per_axis[0]
            for q in per_axis[1:]:
                p = np.outer(p, q).ravel()
            row = np.zeros(n_cells + 1)
            row[:n_cells] = p
            row[sink] = max(0.0, 1.0 - p.sum())
            rows.append(row)
    for _ in shifts:
        row = np.zeros(n_cells + 1)
        row[sink] = 1.0
        rows.append(row)
    return sp.csr_matrix(np.array(rows)), n_cells + 1, len(shifts)


def storm_mdp(A, n_states, n_choices, labels):
    """Storm MDP with n_choices consecutive rows of A per state."""
    b = stormpy.datastructures.SparseMatrixBuilder(
        rows=0,
        columns=0,
        entries=0,
        force_dimensions=False,
        has_custom_row_grouping=True,
        row_groups=0,
    )
    A = sp.csr_matrix(A)
    for s in range(n_states):
        b.new_row_group(s * n_choices)
        for r in range(s * n_choices, (s + 1) * n_choices):
            for k in range(A.indptr[r], A.indptr[r + 1]):
                if A.data[k] > 0:
                    b.add_next_value(r, int(A.indices[k]), float(A.data[k]))
    lab = stormpy.models.StateLabeling(n_states)
    for name, mask in {"init": np.ones(n_states, bool), **labels}.items():
        lab.add_label(name)
        for s in np.flatnonzero(mask):
            lab.add_label_to_state(name, int(s))
    comp = stormpy.models.SparseModelComponents(transition_matrix=b.build(), state_labeling=lab)
    return stormpy.models.SparseMdp(comp)


def storm_values(model, formula):
    prop = stormpy.parse_properties(formula)[0]
    res = stormpy.model_checking(model, prop, only_initial_states=False)
    return np.array(res.get_value_vector())


def storm_safety(model, horizon):
    return 1.0 - storm_values(model, f'Pmin=? [F<={horizon} !"safe"]')


def numpy_game(A, n_states, n_u, n_w, safe, horizon):
    """max_u min_w safety by dynamic programming on the independent kernel: values
    (horizon + 1, n), the optimal u, its margin over the second best, and the minimizing
    w for every (k, x, u)."""
    V = np.zeros((horizon + 1, n_states))
    V[horizon] = safe
    best_u = np.zeros((horizon, n_states), dtype=np.int64)
    gap = np.full((horizon, n_states), np.inf)
    w_star = np.zeros((horizon, n_states, n_u), dtype=np.int64)
    for k in range(horizon - 1, -1, -1):
        q = (A @ V[k + 1]).reshape(n_states, n_u, n_w)
        w_star[k] = q.argmin(axis=2)
        g = q.min(axis=2)
        best_u[k] = g.argmax(axis=1)
        srt = np.sort(g, axis=1)
        if n_u > 1:
            gap[k] = srt[:, -1] - srt[:, -2]
        V[k] = np.where(safe, g.max(axis=1), 0.0)
    return V, best_u, gap, w_star


def unrolled(A, n_states, n_u, n_w, horizon, choose):
    """Time-unrolled MDP, state (k, x) = k·n + x, layer ``horizon`` absorbing; in (k, x) the
    controller picks u, the successor law is row (x, u, choose(k, x, u)) into layer k + 1."""
    A = sp.csr_matrix(A)
    n = n_states
    rows, cols, vals = [], [], []
    for k in range(horizon + 1):
        for x in range(n):
            for u in range(n_u):
                r = (k * n + x) * n_u + u
                if k == horizon:
                    rows.append(r)
                    cols.append(k * n + x)
                    vals.append(1.0)
                    continue
                src = (x * n_u + u) * n_w + choose(k, x, u)
                lo, hi = A.indptr[src], A.indptr[src + 1]
                rows += [r] * (hi - lo)
                cols += (A.indices[lo:hi] + (k + 1) * n).tolist()
                vals += A.data[lo:hi].tolist()
    size = (horizon + 1) * n
    return sp.csr_matrix((vals, (rows, cols)), shape=(size * n_u, size)), size


CASES = [
    # (lower, upper, counts, inputs, σ): Gaussian, mixed and deterministic axes, off-lattice
    ([0.0], [6.0], [24], [[0.0], [0.3], [-0.45], [0.8]], [0.7]),
    ([0.0, -1.0], [3.0, 1.0], [9, 6], [[0.0, 0.0], [0.25, -0.1], [-0.2, 0.15]], [0.3, 0.2]),
    ([0.0, 0.0], [3.0, 3.0], [8, 8], [[0.0, 0.0], [0.31, -0.29], [-0.4, 0.1]], [0.25, 0.0]),
]


def centred_box(lower, upper, counts, frac):
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    width = (upper - lower) / np.asarray(counts)
    cells = [
        lower + width * (np.array(m) + 0.5)
        for m in itertools.product(*(range(int(c)) for c in counts))
    ]
    c = (np.array(cells) - lower) / (upper - lower)
    return np.append(np.all(np.abs(c - 0.5) <= frac / 2, axis=1), False)


@pytest.mark.parametrize("case", CASES, ids=["1d", "2d-gauss", "2d-mixed"])
def test_ctabs_equals_storm_on_an_independent_kernel(case):
    lower, upper, counts, inputs, sigma = case
    grid = ctabs.Grid(lower, upper, counts=counts)
    # the state numbering is a convention both sides share: C order, sink last
    width = (np.array(upper) - np.array(lower)) / np.array(counts)
    mine = [
        np.array(lower) + width * (np.array(m) + 0.5)
        for m in itertools.product(*(range(c) for c in counts))
    ]
    np.testing.assert_allclose(grid.centers(), np.array(mine), rtol=0, atol=1e-12)
    A, n, n_u = independent_kernel(lower, upper, counts, np.array(inputs), sigma)
    safe = centred_box(lower, upper, counts, 0.8)
    model = storm_mdp(A, n, n_u, {"safe": safe})
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=0.0)
    for h in (1, 6, 15):
        truth = storm_safety(model, h)
        inner = truth[(truth > 0.01) & (truth < 0.99)]
        assert inner.size >= (2 if h == 1 else 5)  # values strictly inside (0, 1) compared
        for engine in ("sparse", "structured"):
            got = ctabs.safety(mdp, safe, h, engine=engine).values[0]
            np.testing.assert_allclose(got, truth, rtol=0, atol=TOL, err_msg=engine)
        # the same noise given as R̃ = diag σ (R̃ς with ς ~ N(0, I))
        via_R = ctabs.build_mdp(grid, inputs, R_tilde=np.diag(sigma), cutoff=0.0)
        got = ctabs.safety(via_R, safe, h, engine="sparse").values[0]
        np.testing.assert_allclose(got, truth, rtol=0, atol=TOL, err_msg="R_tilde")


def test_unique_optimal_policies_and_their_value_in_storm():
    lower, upper, counts, inputs, sigma = CASES[1]
    grid = ctabs.Grid(lower, upper, counts=counts)
    A, n, n_u = independent_kernel(lower, upper, counts, np.array(inputs), sigma)
    safe = centred_box(lower, upper, counts, 0.8)
    h = 6
    V, best_u, gap, _ = numpy_game(A, n, n_u, 1, safe, h)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=0.0)
    r = ctabs.safety(mdp, safe, h, engine="sparse")
    np.testing.assert_allclose(r.values, V, rtol=0, atol=TOL)
    unique = (gap > 1e-6) & safe[None, :]
    assert unique.sum() >= 0.5 * safe.sum() * h  # most decisions have a unique optimum
    np.testing.assert_array_equal(r.policy[unique], best_u[unique])
    # Storm evaluates ctabs' policy: one choice per (k, x), the unrolled chain
    pol = np.asarray(r.policy, dtype=np.int64)
    B, size = unrolled(A, n, n_u, 1, h, lambda k, x, u: 0)
    keep = np.zeros(size * n_u, bool)
    for k in range(h + 1):
        for x in range(n):
            keep[(k * n + x) * n_u + (pol[k, x] if k < h else 0)] = True
    chain = storm_mdp(B[np.flatnonzero(keep)], size, 1, {"safe": np.tile(safe, h + 1)})
    got = storm_safety(chain, h)[:n]
    np.testing.assert_allclose(got, V[0], rtol=0, atol=TOL)


def test_internal_inputs_game_against_numpy_and_storm():
    lower, upper, counts = [0.0], [4.0], [16]
    inputs = np.array([[0.0], [0.25], [-0.25], [0.5]])
    Dt = np.array([[0.1]])
    w_points = np.array([[-1.5], [0.0], [2.0]])  # asymmetric: the sign of D̃ŵ matters
    sigma = [0.3]
    grid = ctabs.Grid(lower, upper, counts=counts)
    shifts = (inputs[:, None, :] + (w_points @ Dt.T)[None, :, :]).reshape(-1, 1)  # u-major
    A, n, n_choices = independent_kernel(lower, upper, counts, shifts, sigma)
    n_u, n_w = len(inputs), len(w_points)
    safe = centred_box(lower, upper, counts, 0.7)
    h = 8
    V, _, _, w_star = numpy_game(A, n, n_u, n_w, safe, h)
    mdp = ctabs.build_mdp(grid, inputs, noise_std=sigma, D_tilde=Dt, w_points=w_points, cutoff=0)
    assert mdp.n_internal == n_w
    for engine in ("sparse", "structured"):
        got = ctabs.safety(mdp, safe, h, engine=engine).values
        np.testing.assert_allclose(got, V, rtol=0, atol=TOL, err_msg=engine)
    # Storm against the optimal fixed adversary ŵ*(k, x, u): the game's value
    B, size = unrolled(A, n, n_u, n_w, h, lambda k, x, u: int(w_star[k, x, u]))
    model = storm_mdp(B, size, n_u, {"safe": np.tile(safe, h + 1)})
    np.testing.assert_allclose(storm_safety(model, h)[:n], V[0], rtol=0, atol=TOL)
    # every constant ŵ is one adversary: its Storm value bounds the game's from above, and
    # the state-dependent adversary does strictly better than all of them somewhere
    best_const = np.full(n, np.inf)
    for iw in range(n_w):
        Ak, nk, _ = independent_kernel(lower, upper, counts, inputs + Dt @ w_points[iw], sigma)
        const = storm_safety(storm_mdp(Ak, nk, n_u, {"safe": safe}), h)
        assert np.all(const >= V[0] - TOL)
        best_const = np.minimum(best_const, const)
    assert np.any(best_const[safe] > V[0][safe] + 1e-6)


def test_a_wrong_kernel_is_caught():
    """Negative control: the same comparison with pdf(centre)·width in place of the exact
    CDF difference (the approximation the method forbids) misses by far more than TOL."""
    lower, upper, counts, inputs, sigma = CASES[0]
    grid = ctabs.Grid(lower, upper, counts=counts)
    A, n, n_u = independent_kernel(lower, upper, counts, np.array(inputs), sigma)
    width = (upper[0] - lower[0]) / counts[0]
    centres = lower[0] + width * (np.arange(counts[0]) + 0.5)
    B = A.toarray()
    for r in range(counts[0] * n_u):
        m = centres[r // n_u] + inputs[r % n_u][0]
        p = norm.pdf(centres, loc=m, scale=sigma[0]) * width
        B[r, :-1] = p
        B[r, -1] = max(0.0, 1.0 - p.sum())
    safe = centred_box(lower, upper, counts, 0.8)
    wrong = storm_safety(storm_mdp(B, n, n_u, {"safe": safe}), 6)
    right = storm_safety(storm_mdp(A, n, n_u, {"safe": safe}), 6)
    got = ctabs.safety(ctabs.build_mdp(grid, inputs, noise_std=sigma, cutoff=0.0), safe, 6)
    np.testing.assert_allclose(got.values[0], right, rtol=0, atol=TOL)
    assert np.max(np.abs(got.values[0] - wrong)) > 1e3 * TOL
