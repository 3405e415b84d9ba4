"""Internal inputs of the abstraction (D̃ ≠ 0): the MDP's adversarial ŵ must range over
EVERY value ŵ_i = M̂_i [Ĉ2_j ξ̂_j]_j can take, else the abstract probability is not a
lower bound. Checked against brute force over all joint neighbour states, and against a
Monte Carlo run of the abstract network (Clopper–Pearson), with a negative control
showing that too few ŵ points give a bound the simulation contradicts.
"""

from __future__ import annotations

import itertools
import tomllib

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
from _models import parse_text, random_network_block, toml_matrix
from ctabs.app.modelfile import parse_model
from ctabs.app.pipeline import internal_input_values
from ctabs.exceptions import ConditionError, ModelFileError
from ctabs.simulation.stats import clopper_pearson

LINE = """
[options]
tau = 0.1
[subsystems.s]
A = [[-1.0]]
B = [[1.0]]
C1 = [[1.0]]
C2 = [[1.0]]
D = [[0.2]]
G = [[0.1]]
X = { lower = [-3.0], upper = [3.0] }
X_hat = { lower = [-1.0], upper = [1.0] }
x0 = [0.5]
[network]
members = [{ template = "s", count = 3 }]
coupling = { kind = "line" }
[abstraction]
counts = [11]
inputs = { max = [0.2] }
noise_std = [0.15]
D_tilde = [[0.02]]
W_hat = { lower = [-2.0], upper = [2.0] }
[certificate]
kappa_tilde = 20.0
F = 0
[spec]
safe = { lower = [-1.0], upper = [1.0] }
horizon = 8
eps = 0.05
[simulation]
paths = 20000
seed = 1
substeps = 1
"""


def _model(text: str = LINE, **replace: str):
    return parse_text(text, "line.toml", **replace)


def _rows_set(a: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(np.round(r, 9).tolist()) for r in a}


def test_enumeration_matches_brute_force() -> None:
    """Heterogeneous 3-subsystem network (2-D, 1-D, 2-D grids; q2 = 1, 1, 2; p = 2, 1, 1;
    non-integer, negative and self couplings): the enumerated set equals the set of
    M ẑ2 rows over every joint abstract state."""
    grids = [
        ctabs.Grid([0.0, -1.0], [1.0, 1.0], counts=[3, 4]),
        ctabs.Grid([-0.5], [0.5], counts=[5]),
        ctabs.Grid([0.0, 0.0], [2.0, 1.0], counts=[2, 3]),
    ]
    C2P = [np.array([[1.0, 0.5]]), np.array([[2.0]]), np.array([[1.0, 0.0], [0.3, 1.0]])]
    p = np.array([2, 1, 1])
    q2 = np.array([1, 1, 2])
    # rows: w_0 (2), w_1 (1), w_2 (1); cols: z_0 (1), z_1 (1), z_2 (2)
    M = sp.csr_matrix(
        np.array(
            [
                [0.0, 1.0, 0.5, -1.0],  # w_0[0] = z_1 + 0.5 z_2[0] - z_2[1]
                [0.0, -0.25, 0.0, 2.0],  # w_0[1]
                [1.0, 0.0, 0.0, 1.0],  # w_1 = z_0 + z_2[1]
                [0.7, 0.0, 1.0, 0.0],  # w_2 = 0.7 z_0 + z_2[0] (self-coupling)
            ]
        )
    )
    centres = [np.asarray(g.centers()) for g in grids]
    seen: list[set] = [set(), set(), set()]
    for cells in itertools.product(*(range(g.n_cells) for g in grids)):
        z = np.concatenate([C2P[j] @ centres[j][c] for j, c in enumerate(cells)])
        w = M @ z
        seen[0].add(tuple(np.round(w[0:2], 9).tolist()))
        seen[1].add(tuple(np.round(w[2:3], 9).tolist()))
        seen[2].add(tuple(np.round(w[3:4], 9).tolist()))
    for i in range(3):
        got = internal_input_values(M, p, q2, grids, C2P, i)
        assert got.shape == (len(seen[i]), p[i])  # no duplicates, nothing missing
        assert _rows_set(got) == seen[i]


def test_uncoupled_subsystem_has_zero_internal_input() -> None:
    grids = [ctabs.Grid([0.0], [1.0], counts=[4])] * 2
    M = sp.csr_matrix(np.array([[0.0, 0.0], [1.0, 0.0]]))
    one = np.array([1, 1])
    C2P = [np.eye(1)] * 2
    assert internal_input_values(M, one, one, grids, C2P, 0).tolist() == [[0.0]]
    assert _rows_set(internal_input_values(M, one, one, grids, C2P, 1)) == _rows_set(
        np.asarray(grids[0].centers())
    )


def test_too_many_values_are_refused() -> None:
    # two neighbours with incommensurate couplings: 60 x 60 = 3600 distinct sums
    grids = [ctabs.Grid([0.0], [1.0], counts=[60])] * 3
    M = sp.csr_matrix(np.array([[0.0, 1.0, np.sqrt(2.0)], [0, 0, 0], [0, 0, 0]]))
    one = np.ones(3, dtype=int)
    with pytest.raises(ConditionError) as ei:
        internal_input_values(M, one, one, grids, [np.eye(1)] * 3, 0)
    assert ei.value.condition == "w_hat_enumeration"
    assert "1000" in str(ei.value)
    assert internal_input_values(M, one, one, grids, [np.eye(1)] * 3, 0, limit=4000).shape == (
        3600,
        1,
    )


def test_pipeline_uses_every_reachable_value() -> None:
    d = ctabs.run_model(_model(), simulate=False).to_dict()
    w = d["classes"][0]["w_hat"]
    # end subsystems see one neighbour (11 centres), the middle one the sum of two:
    # centres are multiples of 2/11, so the sums are the 21 multiples from -20/11 to 20/11
    assert w["n_points"] == w["n_reachable"] == 21
    assert w["min"][0] == pytest.approx(-20 / 11) and w["max"][0] == pytest.approx(20 / 11)
    # every cell offers each of the 3 inputs against each of the 21 ŵ
    assert d["classes"][0]["mdp"]["n_choices"] >= 11 * 3 * 21


def test_user_w_points_must_cover_the_reachable_set() -> None:
    with pytest.raises(ModelFileError) as ei:
        ctabs.run_model(_model(**{"[certificate]": "w_points = [0.0]\n[certificate]"}))
    assert ei.value.key == "abstraction.w_points"
    assert "misses 20 of the 21" in str(ei.value)
    # a superset (a finer lattice) is accepted and used as given
    pts = [k / 22 for k in range(-40, 41)]
    d = ctabs.run_model(
        _model(**{"[certificate]": f"w_points = {pts}\n[certificate]"}), simulate=False
    ).to_dict()
    assert d["classes"][0]["w_hat"]["n_points"] == 81
    assert d["classes"][0]["w_hat"]["n_reachable"] == 21


def test_reach_avoid_with_internal_inputs_is_refused() -> None:
    text = LINE.replace(
        "[spec]", "[spec]\nkind = 'reach_avoid'\ntarget = { lower = [-0.3], upper = [0.3] }"
    )
    with pytest.raises(ConditionError) as ei:
        ctabs.run_model(_model(text), simulate=False)
    assert "reach-avoid" in str(ei.value)


def test_abstract_network_monte_carlo_meets_the_bound() -> None:
    """The simulated abstract network (neighbours' cell centres feeding ŵ, the sink
    absorbing) meets the ε-deflated spec at least as often as the formal P_abs says."""
    d = ctabs.run_model(_model()).to_dict()
    p_abs = d["guarantee"]["p_abs"]
    mc = d["monte_carlo"]["abstract_spec"]
    assert p_abs >= 0.99  # a meaningful bound, so the comparison can fail
    assert p_abs <= clopper_pearson(mc["successes"], mc["paths"])[1]
    assert d["monte_carlo"]["abstract_left_X_hat"]["successes"] > 0  # the sink is exercised


def test_too_few_w_points_are_contradicted_by_monte_carlo() -> None:
    """Negative control (the gap this guards against): with ŵ restricted to {0} the MDP
    claims P_i ≈ 0.99, but the neighbours' states push every room out of X̂. With no
    input choice (ν̂ = 0) the policy is the same under either w set, so the naive value
    is a claim about the very abstract network that is simulated."""
    m = _model(
        **{
            "inputs = { max = [0.2] }": "inputs = { points = [[0.0]] }",
            "D_tilde = [[0.02]]": "D_tilde = [[0.3]]",
            "noise_std = [0.15]": "noise_std = [0.08]",
            "x0 = [0.5]": "x0 = [0.3]",
        }
    )
    d = ctabs.run_model(m, paths=4000).to_dict()
    mc = d["monte_carlo"]["abstract_spec"]
    hi = clopper_pearson(mc["successes"], mc["paths"])[1]
    assert d["guarantee"]["p_abs"] <= hi
    ab = m.subsystems[0].abstraction
    g = ctabs.Grid(m.subsystems[0].X_hat.lower, m.subsystems[0].X_hat.upper, counts=ab.counts)
    naive = ctabs.build_mdp(
        g, ab.inputs, noise_std=ab.noise_std, D_tilde=ab.D_tilde, w_points=[[0.0]]
    )
    y = np.asarray(g.centers())[:, 0]
    safe = np.zeros(naive.n_states, dtype=bool)
    safe[:-1] = (y >= -1 + 0.05) & (y <= 1 - 0.05)
    p_i = ctabs.safety(naive, safe, 8).values[0][int(g.index_of(np.array([[0.3]]))[0])]
    assert 1 - 3 * (1 - p_i) > hi


def _random_coupled(seed: int) -> str:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3))
    N = int(rng.integers(2, 4))
    A = rng.normal(scale=0.7, size=(n, n))
    D = rng.normal(scale=0.3, size=(n, 1))
    G = np.diag(rng.uniform(0.05, 0.3, size=n))
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    eta = 0.4 / 9
    # D̃ŵ up to a few cells: the adversary matters but does not always win
    Dt = rng.uniform(-1, 1, size=(n, 1)) * 4 * eta
    kind = "line" if (N == 2 or rng.random() < 0.5) else "ring"

    return f"""
[options]
tau = 0.1
{random_network_block(n, N, kind, A, D, G, C)}noise_std = {[0.03] * n}
D_tilde = {toml_matrix(Dt)}
W_hat = {{ lower = [-0.5], upper = [0.5] }}
[certificate]
kappa_tilde = {float(rng.uniform(15, 40)):.4g}
F = 0
[spec]
safe = {{ lower = [-0.13], upper = [0.13] }}
horizon = 8
eps = 0.01
[simulation]
paths = 3000
seed = {seed}
substeps = 1
"""


def test_randomized_coupled_abstractions_sound() -> None:
    """Random small networks with D̃ ≠ 0: the formal abstract probability, closeness and
    end-to-end bounds stay below the upper ends of the Monte Carlo intervals."""
    checked = nontrivial = 0
    for seed in range(8):
        try:
            d = ctabs.run_model(
                parse_model(tomllib.loads(_random_coupled(seed)), f"coupled{seed}")
            ).to_dict()
        except ctabs.CtabsError:
            continue  # not certifiable: nothing is claimed
        mc = d["monte_carlo"]
        n = mc["paths"]
        w = d["classes"][0]["w_hat"]
        assert w["n_points"] == w["n_reachable"] >= 9
        hi = {
            k: clopper_pearson(mc[k]["successes"], n)[1]
            for k in ("abstract_spec", "closeness", "concrete_spec")
        }
        assert d["guarantee"]["p_abs"] <= hi["abstract_spec"]
        assert d["bounds"]["sound"]["closeness_probability_lower"] <= hi["closeness"]
        assert d["guarantee"]["end_to_end_lower"] <= hi["concrete_spec"]
        checked += 1
        nontrivial += d["guarantee"]["p_abs"] >= 0.5
    assert checked >= 4 and nontrivial >= 2


def test_deterministic_successor_on_a_cell_face_is_refused() -> None:
    """R̃ = 0 and D̃ = ½: ŵ is a multiple of the cell width η (centres are multiples of
    η = 2/11), so D̃ŵ is a multiple of η/2 and odd multiples put x + D̃ŵ exactly on a cell
    face, where rounding decides the successor."""
    base = {"noise_std = [0.15]\n": ""}
    with pytest.raises(ConditionError) as ei:
        ctabs.run_model(_model(**base, **{"D_tilde = [[0.02]]": "D_tilde = [[0.5]]"}))
    assert ei.value.condition == "face_tie"
    # a generic D̃ (no exact face hits) is accepted, and so is D̃ = ½ with noise
    ctabs.run_model(_model(**base, **{"D_tilde = [[0.02]]": "D_tilde = [[0.013]]"}), simulate=False)
    ctabs.run_model(_model(**{"D_tilde = [[0.02]]": "D_tilde = [[0.5]]"}), simulate=False)
