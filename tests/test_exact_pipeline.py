"""The exact-law bounds against the closed-loop simulation of the whole pipeline: the
concrete SDE with the refined controller (interface Eq_405a), a stochastic abstraction
(R̃ ≠ 0), quantization (δ > 0) and abstract inputs the policy applies (ν̂ ≠ 0).

Every sound curve of the bound-vs-ε figure must stay above the lower end of the Monte
Carlo interval, simultaneous over the ε grid (Bonferroni, 95 %), in its own norm. Power:
the same comparison is asserted to FAIL for sized unsound variants: Σ_h halved (on a
noise-dominated model, where the bound is within 2.5× of the simulation) and the bounded
part dropped (on the reach-avoid oscillators, where ν̂ and quantization dominate).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import ctabs
import numpy as np
import pytest
from _models import ROOM, parse_text
from ctabs._progress import Progress
from ctabs.app.pipeline import _certify, _classes, _stacked_error_data, _x_hat0_batch
from ctabs.certificates import exact
from ctabs.certificates.closeness import Closeness
from ctabs.simulation.stats import clopper_pearson

ROOT = Path(__file__).resolve().parents[1]

NOISY_ROOMS = (
    "[options]\ntau = 0.1\n"
    + ROOM
    + """
[network]
members = [{ template = "room", count = 4 }]
coupling = { kind = "ring", weight = 1.0 }
[abstraction]
counts = [100]
inputs = { max = [0.02] }
noise_std = [0.02]
[certificate]
kappa_tilde = 60.0
[spec]
kind = "safety"
safe = { lower = [20.0], upper = [21.0] }
horizon = 8
eps = 0.2
[simulation]
paths = 6000
seed = 5
substeps = 4
"""
)


def _simultaneous_lower(counts: np.ndarray, n: int) -> np.ndarray:
    conf = 1 - 0.05 / counts.size
    return np.array([clopper_pearson(int(k), n, conf)[0] for k in counts])


def _run(model):
    res = ctabs.run_model(model)
    classes = _classes(model)
    _, nets, _, _ = _certify(model, classes, ["sound"], Progress(True))
    x_hat0: list = [None] * model.N
    for c in classes:
        xs = _x_hat0_batch([model.subsystems[i] for i in c.members], c.grid)
        for i, x in zip(c.members, xs, strict=True):
            x_hat0[i] = x
    e0, eta = _stacked_error_data(model, classes, "sound", x_hat0)
    nu = np.zeros(model.N)
    for c in res.to_dict()["classes"]:
        nu[c["member_indices"]] = max(c["nu_hat_sup"])
    return res, nets["sound"], e0, eta, nu


def _check_curves(res) -> dict:
    """No sound curve below the simultaneous interval; returns the lower ends."""
    cv = res.bound_curve
    n = cv["paths"]
    lows = {k: _simultaneous_lower(np.asarray(cv[f"{k}_count"]), n) for k in ("mc", "mc_inf")}
    for name, curve in cv["methods"].items():
        lo = lows["mc_inf" if name == "gaussian_inf" else "mc"]
        bad = np.nonzero(np.asarray(curve) < lo)[0]
        assert bad.size == 0, (name, np.asarray(cv["eps"])[bad])
    chk = res.to_dict()["monte_carlo"]["curve_checks"]
    assert not any(chk[k]["contradicted"] for k in ("sound", "sound_inf", *cv["methods"]))
    return lows


def _informative(cv, lo, curve) -> np.ndarray:
    """ε grid points where the comparison has power: bound < 1, interval inside (0, 1)."""
    hi = np.asarray(cv["mc_inf_hi"])
    return np.nonzero((np.asarray(curve) < 1) & (lo > 0) & (hi < 1))[0]


def test_noisy_rooms_closed_loop_and_sigma_halved():
    model = parse_text(NOISY_ROOMS, "noisy_rooms")
    res, nc, e0, eta, nu = _run(model)
    d = res.to_dict()
    assert d["classes"][0]["delta"] > 0 and d["classes"][0]["noise_std"] == [0.02]
    assert d["bounds"]["sound"]["closeness_method"] == "gaussian_inf"
    lows = _check_curves(res)
    cv = res.bound_curve
    eps = np.asarray(cv["eps"])
    gi = np.asarray(cv["methods"]["gaussian_inf"])
    idx = _informative(cv, lows["mc_inf"], gi)
    assert idx.size >= 5
    mid = idx[(np.asarray(cv["mc_inf"])[idx] > 1e-2) & (np.asarray(cv["mc_inf"])[idx] < 0.3)]
    assert mid.size >= 3
    # the pipeline's numbers are the public API's
    cl = Closeness(nc, model.spec.horizon, nu, e0=e0, eta=eta)
    k = int(mid[0])
    assert cl.bound(float(eps[k]), "gaussian", "inf") == pytest.approx(gi[k], rel=1e-12)
    # sized negative control: Σ_h halved is caught by the same comparison
    law = cl.law
    bad_law = dataclasses.replace(
        law,
        laws=[dataclasses.replace(x, Sigma_h=0.5 * x.Sigma_h) for x in law.laws],
        sigma_h_diag=0.5 * law.sigma_h_diag,
        _discrete=None,
    )
    mo = exact.moments(bad_law, model.spec.horizon, nu, e0, eta)
    bad = np.array([exact.gaussian_bound(bad_law, mo, float(e), "inf") for e in eps[idx]])
    assert np.any(bad < lows["mc_inf"][idx])


def test_oscillators_closed_loop_and_bounded_part_dropped():
    model = ctabs.load_model(ROOT / "examples" / "oscillators3.toml")
    model = dataclasses.replace(model, simulation=dataclasses.replace(model.simulation, paths=4000))
    res, nc, e0, eta, nu = _run(model)
    assert np.all(nu > 0) and np.all(eta > 0)  # the controller acts, Π quantizes
    lows = _check_curves(res)
    cv = res.bound_curve
    eps = np.asarray(cv["eps"])
    # without ν̂ and quantization the ∞-norm bound would be contradicted
    cl0 = Closeness(nc, model.spec.horizon, 0.0, e0=e0, eta=np.zeros_like(eta))
    b0 = np.array([cl0.bound(float(e), "gaussian", "inf") for e in eps])
    idx = _informative(cv, lows["mc_inf"], b0)
    assert idx.size >= 3
    assert np.any(b0[idx] < lows["mc_inf"][idx])


ROOMS3 = (
    "[options]\ntau = 0.1\n"
    + ROOM
    + """
[network]
members = [{ template = "room", count = 3 }]
coupling = { kind = "ring", weight = 1.0 }
[abstraction]
counts = [COUNTS]
inputs = { max = [0.1] }
NOISE
[certificate]
kappa_tilde = 191.8
[spec]
kind = "safety"
safe = { lower = [20.0], upper = [21.0] }
horizon = 6
eps = EPS
"""
)


def test_vacuous_noise_dominated_advice_gives_a_kappa_tilde_that_works():
    """ε below the noise: the advice names the concrete noise, and the κ̃ it reports
    really gives a sound 0.9 closeness (re-certified through the public API)."""
    model = parse_text(ROOMS3, "noisy", COUNTS="21", NOISE="", EPS="0.05")
    d = ctabs.run_model(model, simulate=False).to_dict()
    b = d["bounds"]["sound"]
    assert b["vacuous"] and "κ̃" in " ".join(b["advice"])
    kt = b["kappa_tilde_for_closeness_0.9"]
    assert kt is not None and kt > 191.8
    room = ctabs.AffineSubsystem(-0.105, 0.5, 1, 1, 0.05, 0.5, -0.005)
    cert = ctabs.synthesize_storage(room, 0.1, X=(20, 21), X_hat=(20, 21), kappa_tilde=kt)
    nc = ctabs.compose(ctabs.Network.ring(room, 3), [cert] * 3)
    assert ctabs.closeness_bound(nc, 0.05, 6, 0.0, norm="inf", e0=np.zeros(3)) <= 0.1


def test_vacuous_quantization_dominated_advice_has_no_kappa_tilde_hint():
    """Half a cell (0.1) above ε = 0.05: no gain can help, so the advice names the
    quantization and ctabs gives no κ̃ hint."""
    model = parse_text(ROOMS3, "coarse", COUNTS="5", NOISE="noise_std = [0.01]", EPS="0.05")
    res = ctabs.run_model(model, simulate=False)
    d = res.to_dict()
    b = d["bounds"]["sound"]
    assert b["vacuous"]
    assert b["error_budget"]["bounded_quantization"] >= 0.05
    advice = " ".join(b["advice"])
    assert "quantization" in advice and "does not shrink it" in advice
    assert "kappa_tilde_for_closeness_0.9" not in b
    assert "κ̃ ≈" not in __import__("ctabs.app.report").app.report.render_report(res)
