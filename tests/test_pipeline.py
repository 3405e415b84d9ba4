"""The pipeline's numbers against independent recomputations with the public API."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
from _models import ROOM, parse_text
from ctabs.app.pipeline import reachable_input_sup
from ctabs.app.results import jsonable
from ctabs.simulation.stats import clopper_pearson

ROOT = Path(__file__).resolve().parents[1]

ROOMS = (
    """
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
[certificate]
kappa_tilde = 191.8
pi = 1.0
kappa_bar = 0.499
[spec]
safe = { lower = [20.0], upper = [21.0] }
horizon = 6
eps = 0.3
[simulation]
paths = 400
seed = 3
substeps = 2
"""
)

NOISY = """
[options]
tau = 0.1
[subsystems.s]
A = [[-1.0]]
B = [[1.0]]
C1 = [[1.0]]
G = [[0.1]]
X = { lower = [-1.5], upper = [1.5] }
X_hat = { lower = [-1.0], upper = [1.0] }
x0 = [0.0]
[abstraction]
counts = [21]
inputs = { max = [0.2] }
noise_std = [0.4]
[certificate]
kappa_tilde = 20.0
F = 0
[spec]
safe = { lower = [-1.0], upper = [1.0] }
horizon = 8
eps = 0.05
[simulation]
paths = 4000
seed = 21
substeps = 1
"""


def _model(text: str, **replace: str):
    return parse_text(text, "test.toml", **replace)


def test_numbers_match_the_public_api() -> None:
    model = _model(ROOMS)
    res = ctabs.run_model(model, simulate=False)
    d = res.to_dict()
    g = d["guarantee"]
    # recompute the certificate chain independently
    room = ctabs.AffineSubsystem(-0.105, 0.5, 1, 1, 0.05, 0.5, -0.005)
    grid = ctabs.Grid([20.0], [21.0], counts=[21])
    cert = ctabs.synthesize_storage(
        room,
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_tilde=191.8,
        pi=1.0,
        kappa_bar=0.499,
        delta=0.0,  # inputs on the lattice, R̃ = 0, ξ̂(0) = 20.5 a centre
    )
    net = ctabs.compose(ctabs.Network.ring(room, 3), [cert] * 3)
    assert d["bounds"]["sound"]["network"]["psi"] == pytest.approx(net.psi, rel=1e-9)
    # abstraction: safety on the deflated set [20.3, 20.7]
    inputs = model.subsystems[0].abstraction.inputs
    mdp = ctabs.build_mdp(grid, inputs)
    c = grid.centers()[:, 0]
    safe = np.append((c >= 20.3) & (c <= 20.7), False)
    vi = ctabs.safety(mdp, safe, 6)
    s0 = int(grid.index_of(np.array([[20.5]]))[0])
    p_i = float(vi.values[0][s0])
    assert g["p_abs"] == pytest.approx(p_i**3, rel=1e-12)
    nu = reachable_input_sup(mdp, np.asarray(vi.policy), inputs, s0)
    assert g["nu_hat_sup"] == pytest.approx(np.sqrt(3) * nu, rel=1e-12)
    # the stated closeness: the smallest sound ∞-norm bound, with one ν̂ bound per room
    # and the initial error ξ(0) − Pξ̂(0) = 0 (no quantization: δ = 0 on this lattice)
    per_room = np.full(3, nu)
    methods = {
        (m, n): ctabs.closeness_bound(
            net, 0.3, 6, per_room, method=m, norm=n, e0=np.zeros(3), eta=np.zeros(3)
        )
        for m, n in (("gaussian", "inf"), ("gaussian", "2"), ("kushner", "2"))
    }
    pc = min(methods.values())
    assert g["closeness_bound"] == pytest.approx(pc, rel=1e-12, abs=0)
    assert g["closeness_method"] == "gaussian_inf" and g["closeness_norm"] == "inf"
    ku = d["bounds"]["sound"]["methods"]["kushner"]["closeness_bound"]
    assert ku == pytest.approx(
        ctabs.closeness_bound(net, 0.3, 6, g["nu_hat_sup"], V0=0.0, method="kushner"), rel=1e-12
    )
    assert g["end_to_end_lower"] == pytest.approx(max(0.0, p_i**3 - pc), abs=1e-15)
    assert g["mode"] == "sound" and "sampling instants" in g["assumptions"]
    assert "X̂" in g["assumptions"]


def test_paper_case_study_reproduced() -> None:
    """The case study: paper mode gives 0.91 with ||ν̂||∞ = 9.785e-5; sound ψ_i ≈ 1.324e-3 and
    the corrected Kushner bound at ε = 0.5 is vacuous, while the exact law guarantees
    at least 0.9999 (its ∞-norm bound is below 1e-30)."""
    model = ctabs.load_model(ROOT / "examples" / "rooms100.toml")
    d = ctabs.run_model(model, simulate=False).to_dict()
    pr = d["paper_reference"]
    assert round(pr["closeness_probability_lower"], 2) == 0.91
    assert pr["psi_hat"] == pytest.approx(1.957e-3, rel=1e-3)
    sound = d["classes"][0]["certificates"]["sound"]
    paper = d["classes"][0]["certificates"]["paper"]
    assert sound["psi"] == pytest.approx(1.324e-3, rel=1e-3)
    assert paper["psi"] == pytest.approx(1.17e-10, rel=1e-2)
    assert d["network"]["paper"]["rho_gain"] == pytest.approx(20.0, rel=1e-9)
    assert d["bounds"]["sound"]["methods"]["kushner"]["closeness_bound"] == 1.0
    assert d["bounds"]["sound"]["closeness_method"] == "gaussian_inf"
    assert d["bounds"]["sound"]["closeness_bound"] < 1e-30
    assert d["bounds"]["sound"]["methods"]["gaussian_2"]["closeness_bound"] < 1.3e-6 * 1.05
    assert d["guarantee"]["end_to_end_lower"] >= 0.9999
    assert not d["guarantee"]["vacuous"]
    # the deflated comfort zone [20.5, 20.5] is the single centre 20.5: P_abs = 1
    assert d["guarantee"]["p_abs"] == 1.0
    assert d["classes"][0]["delta"] == 0.0


def test_reachable_input_sup_against_enumeration() -> None:
    rng = np.random.default_rng(4)
    grid = ctabs.Grid([0.0], [3.0], counts=[30])
    inputs = np.array([[0.0], [-0.1], [0.1], [-0.2], [0.2], [0.3]])
    mdp = ctabs.build_mdp(grid, inputs)
    T = 7
    policy = rng.integers(0, inputs.shape[0], size=(T, grid.n_cells + 1)).astype(np.uint32)
    for start in (0, 5, 17, 29):
        # deterministic: walk the single run
        x = grid.center_of(np.array([start]))[0]
        s = start
        want = 0.0
        for k in range(T):
            u = inputs[policy[k, s]]
            want = max(want, float(np.abs(u).max()))
            if s < grid.n_cells:
                x = x + u
                s = int(grid.index_of(x[None, :])[0])
        assert reachable_input_sup(mdp, policy, inputs, start) == pytest.approx(want, abs=1e-15)
    # Gaussian kernel: Monte Carlo runs can only see a subset of the reachable states
    mdp = ctabs.build_mdp(grid, inputs, noise_std=[0.05])
    P, groups = mdp.to_scipy()
    P = sp.csr_matrix(P)  # row slicing as a matrix (csr_array rows are 1-D)
    got = reachable_input_sup(mdp, policy, inputs, 10)
    seen = 0.0
    for _ in range(300):
        s = 10
        for k in range(T):
            u = int(policy[k, s])
            seen = max(seen, float(abs(inputs[u, 0])))
            row = P[groups[s] + (u if groups[s + 1] - groups[s] > 1 else 0)]
            s = int(rng.choice(row.indices, p=row.data / row.data.sum()))
    assert seen <= got <= np.abs(inputs).max()


def test_monte_carlo_abstraction_matches_value_iteration() -> None:
    """A noisy abstraction: the simulated abstract runs meet the deflated spec with the
    probability value iteration computes (policy, kernel and simulator agree)."""
    model = _model(NOISY)
    res = ctabs.run_model(model)
    d = res.to_dict()
    p_abs = d["guarantee"]["p_abs"]
    assert 0.05 < p_abs < 0.95, p_abs
    mc = d["monte_carlo"]["abstract_spec"]
    lo, hi = clopper_pearson(mc["successes"], mc["paths"], 0.999)
    assert lo <= p_abs <= hi
    assert d["classes"][0]["delta"] == pytest.approx(ctabs.Grid([-1], [1], counts=[21]).delta)


def test_reach_avoid_monte_carlo_matches_value_iteration() -> None:
    text = NOISY.replace(
        "safe = { lower = [-1.0], upper = [1.0] }",
        'kind = "reach_avoid"\nsafe = { lower = [-1.0], upper = [1.0] }\n'
        "target = { lower = [0.5], upper = [1.0] }",
    ).replace("noise_std = [0.4]", "noise_std = [0.12]")
    res = ctabs.run_model(_model(text))
    d = res.to_dict()
    p_abs = d["guarantee"]["p_abs"]
    assert 0.05 < p_abs < 0.999, p_abs
    mc = d["monte_carlo"]["abstract_spec"]
    lo, hi = clopper_pearson(mc["successes"], mc["paths"], 0.999)
    assert lo <= p_abs <= hi


def test_closeness_target_chooses_eps() -> None:
    text = ROOMS.replace("eps = 0.3", "closeness_target = 0.2").replace(
        "kappa_tilde = 191.8", "kappa_tilde = 191.8"
    )
    model = _model(text, **{"[options]\ntau = 0.1": '[options]\ntau = 0.1\nmode = "paper"'})
    d = ctabs.run_model(model, simulate=False).to_dict()
    g = d["guarantee"]
    assert g["mode"] == "paper" and "NOT A GUARANTEE" in g["assumptions"]
    assert g["closeness_bound"] <= 0.2 + 1e-12
    # ε is the smallest for the lattice's largest input: a bit smaller fails the target
    room = ctabs.AffineSubsystem(-0.105, 0.5, 1, 1, 0.05, 0.5, -0.005)
    cert = ctabs.synthesize_storage(
        room,
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        mode="paper",
        kappa_tilde=191.8,
        pi=1.0,
        kappa_bar=0.499,
    )
    net = ctabs.compose(ctabs.Network.ring(room, 3), [cert] * 3)
    nu_prior = np.sqrt(3) * np.abs(model.subsystems[0].abstraction.inputs).max()
    assert ctabs.closeness_bound(net, g["eps"], 6, nu_prior) <= 0.2 + 1e-12
    assert ctabs.closeness_bound(net, g["eps"] * 0.999, 6, nu_prior) > 0.2


def _same(attr: object, entry: object) -> bool:
    """A typed attribute equals its results.json entry (a record through its to_dict(),
    a Box through its ends, a certificate through its to_dict())."""
    if hasattr(attr, "to_dict"):
        attr = attr.to_dict()
    return bool(json.dumps(jsonable(attr)) == json.dumps(entry))


def test_run_result_round_trips_through_json_and_its_attributes_are_the_dict() -> None:
    """results.json is strict JSON (no NaN), reads back equal (keys in order), and every
    typed attribute the report and the CLI read is the dictionary entry of the same name;
    the Monte Carlo frequencies are recounted from the simulation's own arrays."""
    from _models import SMALL

    model = parse_text(SMALL, "small.toml")
    res = ctabs.run_model(model, paths=300, seed=9)
    d = res.to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back == d and list(back) == list(d) and json.dumps(back) == text
    assert res["guarantee"] is d["guarantee"] and res.data is d

    g = res.guarantee
    for f in dataclasses.fields(g):
        if getattr(g, f.name) is not None:
            assert _same(getattr(g, f.name), d["guarantee"][f.name]), f.name
    assert g["end_to_end_lower"] == g.end_to_end_lower  # the README's ["key"] access
    assert g.end_to_end_lower == max(0.0, g.p_abs - g.closeness_bound)
    assert list(res.bounds) == list(d["bounds"]) == ["sound", "paper"]
    for m, b in res.bounds.items():
        e = d["bounds"][m]
        assert b.network.kappa == e["network"]["kappa"] and b.mode == e["mode"] == m
        assert b.network.psi == e["network"]["psi"] and b.network.margin == e["network"]["margin"]
        assert b.closeness_bound == e["closeness_bound"] and b.vacuous is e["vacuous"]
        assert b.eps_for_closeness_09 == e["eps_for_closeness_0.9"]
        assert list(b.methods) == list(e["methods"]) and b.psi_hat == e["psi_hat"]
        for name, mb in b.methods.items():
            assert _same(mb, e["methods"][name]), name
            assert mb.closeness_bound == e["methods"][name]["closeness_bound"]
            assert mb.eps_for_closeness_09 == e["methods"][name]["eps_for_closeness_0.9"]
    sb = res.bounds["sound"].budget
    assert sb is not None and sb.terms is not None and sb.budget_error is None
    assert _same(sb.terms, d["bounds"]["sound"]["error_budget"])
    assert sb.terms.horizon == model.spec.horizon == 5
    assert sb.kappa_d == d["bounds"]["sound"]["kappa_d"]
    assert ("kappa_tilde_for_closeness_0.9" in d["bounds"]["sound"]) is sb.kappa_tilde_queried
    assert "error_budget" not in d["bounds"]["paper"] and res.bounds["paper"].budget is None

    assert len(res.classes) == len(d["classes"]) == 1
    c, e = res.classes[0], d["classes"][0]
    assert c.member_indices == e["member_indices"] == [0, 1, 2] and c.members == 3
    for name in ("grid", "mdp", "reduced_order", "safe_abstract", "target_abstract", "w_hat"):
        assert _same(getattr(c, name), e[name]), name
    assert c.grid.counts == [21] and c.mdp.n_states == e["mdp"]["n_states"] == 22
    assert c.p_abs == e["p_abs"] and c.nu_hat_sup == e["nu_hat_sup"] and c.engine == e["engine"]
    for m, cert in c.certificates.items():
        assert _same(cert, e["certificates"][m])
        assert cert.kappa_tilde == e["certificates"][m]["kappa_tilde"] == 191.8

    mc, sim = res.monte_carlo, res.simulation
    assert mc is not None and sim is not None and mc.paths == sim.paths == 300
    assert mc.concrete_spec.successes == int(sim.concrete_ok.sum())
    assert mc.closeness.successes == sim.close_count_inf(g.eps)
    assert mc.stayed_in_X.successes == int(sim.in_X.sum())
    for name in ("closeness", "closeness_2", "concrete_spec", "abstract_spec", "stayed_in_X"):
        est = getattr(mc, name)
        assert _same(est, d["monte_carlo"][name]), name
        assert est.estimate == est.successes / 300
        assert est.ci95 == clopper_pearson(est.successes, 300, 0.95)
    assert _same(mc.distance_sup, d["monte_carlo"]["distance_sup"])
    assert mc.distance_sup.max == float(sim.sup("2").max())
    assert list(mc.curve_checks) == list(d["monte_carlo"]["curve_checks"])
    for name, chk in mc.curve_checks.items():
        e = d["monte_carlo"]["curve_checks"][name]
        assert _same(chk, e) and chk.contradicted is e["contradicted"], name
        assert chk.n_eps == e["n_eps"] == len(res.bound_curve["eps"]), name
    assert mc.bound_checks == d["monte_carlo"]["bound_checks"]
    assert [_same(x, e) for x, e in zip(mc.inputs, d["monte_carlo"]["inputs"], strict=True)] == [
        True
    ]
    assert mc.inputs[0].members == 3
    assert res.model.N == d["model"]["N"] == 3 and res.model.name == "small"
    assert res.mode == d["mode"] == "sound"
