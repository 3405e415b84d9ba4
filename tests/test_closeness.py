"""Closeness bound (Thm_1a with κ_K = 1 − κ in sound mode) and its inverse queries."""

from __future__ import annotations

import math

import ctabs
import numpy as np
import pytest
from ctabs.certificates.closeness import _bound
from ctabs.exceptions import ConditionError, InvalidArgumentError

KT, TAU, NU = 191.8, 0.1, 9.785e-5


def room():
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)


def network_cert(mode, N=100, **kw):
    args = dict(mode=mode, kappa_tilde=KT, M_bar=1.0, kappa_bar=0.499, X=(20, 21), X_hat=(20, 21))
    args.update(kw)
    c = ctabs.synthesize_storage(room(), TAU, **args)
    return ctabs.compose(ctabs.Network.ring(room(), N), c)


def test_paper_91_percent():
    nc = network_cert("paper")
    psi_hat = nc.rho_gain * NU + nc.psi
    assert psi_hat == pytest.approx(1.957e-3, rel=1e-3)
    b = ctabs.closeness_bound(nc, 0.5, 12, NU, V0=0.0, method="kushner")
    assert round(1 - b, 2) == 0.91
    # α(ε) >= ψ̂/κ: the first branch, in closed form
    assert b == pytest.approx(1 - (1 - psi_hat / 0.25) ** 12, rel=1e-12)


def test_sound_bound_is_vacuous_at_half():
    nc = network_cert("sound")
    assert ctabs.closeness_bound(nc, 0.5, 12, NU, method="kushner") == 1.0


def test_sound_epsilon_for_91_percent():
    nc = network_cert("sound")
    eps = ctabs.epsilon_for_confidence(nc, 0.91, 12, NU, method="kushner")
    psi_hat = nc.rho_gain * NU + nc.psi
    # first branch with V0 = 0: 1 − (1 − ψ̂/λ)^T = 0.09  ⇒  λ = ψ̂ / (1 − 0.91^{1/T})
    lam = psi_hat / (1 - 0.91 ** (1 / 12))
    assert eps == pytest.approx(math.sqrt(lam / nc.alpha_gain), rel=1e-8)
    assert round(eps, 1) == 4.1
    assert 1 - ctabs.closeness_bound(nc, eps, 12, NU, method="kushner") >= 0.91
    assert 1 - ctabs.closeness_bound(nc, eps * (1 - 1e-6), 12, NU, method="kushner") < 0.91


def test_kappa_K_is_one_minus_kappa_in_sound_mode():
    # κ = 0.8: κ_K = 0.2 (sound) versus 0.8 (paper). Each point is chosen so that neither
    # reading clips to 1 and the two differ by more than 10 %, so the check can tell them
    # apart. (Soundness of the formula itself: against the worst admissible process in
    # test_mut_kushner.py.)
    for mode, lam_over_psi, v0_frac in (("sound", 3.0, 0.2), ("paper", 2.0, 0.1)):
        nc = network_cert(mode, N=3, kappa_bar=0.8)
        kK = 1 - nc.kappa if mode == "sound" else nc.kappa
        other = nc.kappa if mode == "sound" else 1 - nc.kappa
        T = 2
        psi_hat = nc.psi
        lam = lam_over_psi * psi_hat
        eps = math.sqrt(lam / nc.alpha_gain)
        V0 = v0_frac * lam
        if mode == "sound":
            assert lam < psi_hat / kK  # Kushner's second branch
            q = (1 - kK) ** T
            expected = (V0 / lam) * q + psi_hat / (kK * lam) * (1 - q)
        else:
            assert lam >= psi_hat / kK  # first branch
            expected = 1 - (1 - V0 / lam) * (1 - psi_hat / lam) ** T
        assert expected < 0.8
        got = ctabs.closeness_bound(nc, eps, T, 0.0, V0=V0, method="kushner")
        assert got == pytest.approx(expected, rel=1e-12, abs=0)
        alt = _bound(other, nc.alpha_gain, psi_hat, eps, T, V0)
        assert abs(alt - got) > 0.1 * got


def test_bound_properties():
    nc = network_cert("sound", N=5)
    eps = np.linspace(0.05, 20, 200)
    vals = np.array([ctabs.closeness_bound(nc, e, 12, 1e-3, V0=0.3, method="kushner") for e in eps])
    assert np.all((0 <= vals) & (vals <= 1))
    assert np.all(np.diff(vals) <= 1e-15)  # decreasing in ε
    hs = [ctabs.closeness_bound(nc, 3.0, T, 1e-3, method="kushner") for T in range(0, 30)]
    assert np.all(np.diff(hs) >= -1e-15)  # increasing in the horizon
    assert ctabs.closeness_bound(nc, 3.0, 0, 0.0, V0=0.0, method="kushner") == 0.0
    # continuity across the branch boundary λ = ψ̂/κ_K
    kK = 1 - nc.kappa
    psi_hat = nc.psi
    e_star = math.sqrt(psi_hat / kK / nc.alpha_gain)
    lo = ctabs.closeness_bound(nc, e_star * (1 - 1e-9), 12, 0.0, V0=0.1, method="kushner")
    hi = ctabs.closeness_bound(nc, e_star * (1 + 1e-9), 12, 0.0, V0=0.1, method="kushner")
    assert lo == pytest.approx(hi, abs=1e-6)


def test_kappa_tilde_for_confidence():
    net = ctabs.Network.ring(room(), 100)
    res = ctabs.kappa_tilde_for_confidence(
        net,
        TAU,
        0.91,
        0.5,
        12,
        0.0,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_bar=0.499,
        kappa_tilde_range=(10.0, 1e6),
        rtol=1e-3,
        method="kushner",
    )
    assert ctabs.closeness_bound(res.network_certificate, 0.5, 12, 0.0, method="kushner") <= 0.09
    # ψ ≈ 100·0.250025/κ̂ must be below λ(1 − 0.91^{1/12}) with λ = 0.25
    need = 100 * 0.250025 / (0.25 * (1 - 0.91 ** (1 / 12))) + 3
    assert res.kappa_tilde == pytest.approx(need, rel=2e-3)
    assert 1e4 < res.kappa_tilde < 2e4  # "κ̃ of order 10^4" (docs/soundness.md)
    # at ‖ν̂‖∞ = 9.785e-5 alone ρ_ext(‖ν̂‖∞) uses up the budget: unreachable
    with pytest.raises(ConditionError):
        ctabs.kappa_tilde_for_confidence(
            net,
            TAU,
            0.91,
            0.5,
            12,
            NU,
            X=(20, 21),
            X_hat=(20, 21),
            kappa_bar=0.499,
            kappa_tilde_range=(10.0, 1e6),
            method="kushner",
        )


def test_argument_errors():
    nc = network_cert("sound", N=3)
    cases = [
        (lambda: ctabs.closeness_bound(nc, -1.0, 12, 0.0, method="kushner"), "eps"),
        (lambda: ctabs.closeness_bound(nc, 1.0, 1.5, 0.0, method="kushner"), "horizon"),
        (lambda: ctabs.closeness_bound(nc, 1.0, 12, -1.0, method="kushner"), "nu_hat_sup"),
        (
            lambda: ctabs.closeness_bound(nc.certificates[0], 1.0, 12, 0.0, method="kushner"),
            "network_certificate",
        ),
        (lambda: ctabs.epsilon_for_confidence(nc, 1.0, 12, 0.0, method="kushner"), "confidence"),
        (lambda: ctabs.closeness_bound(nc, 1.0, 12, 0.0, V0=-1.0, method="kushner"), "V0"),
        (lambda: ctabs.closeness_bound(nc, 1.0, 12, 0.0, method="markov"), "method"),
    ]
    for call, arg in cases:
        with pytest.raises(InvalidArgumentError) as ei:
            call()
        assert ei.value.argument == arg and arg in str(ei.value), (arg, str(ei.value))


def mc_ring_closeness(c, N, eps, horizon, runs, seed, coupled=True):
    """P{sup_{k<=T} ‖ζ(kτ) − ζ̂(k)‖ ≥ ε} for a ring of rooms (``coupled=False``: N
    uncoupled rooms) under the interface Eq_405a with ν̂ = 0, ξ(0) = ξ̂(0): the error
    obeys, per room, de = ((a + BK)e + BF e(kτ) + D(M e(kτ))_i + b) dt + G dW, discretized
    exactly (no time-stepping error)."""
    from scipy.stats import beta

    s = c.subsystem
    a, B, D, G, b = s.A[0, 0], s.B[0, 0], s.D[0, 0], s.G[0, 0], s.b[0]
    acl = a + B * c.K[0, 0]
    ph = math.exp(acl * TAU)
    gam = (ph - 1.0) / acl
    sd = math.sqrt(G * G * (math.exp(2 * acl * TAU) - 1.0) / (2 * acl))
    rng = np.random.default_rng(seed)
    e = np.zeros((runs, N))
    bad = np.zeros(runs, dtype=bool)
    for _ in range(horizon):
        Me = np.roll(e, 1, axis=1) + np.roll(e, -1, axis=1) if coupled else 0.0
        e = ph * e + gam * (B * c.F[0, 0] * e + D * Me + b) + sd * rng.standard_normal(e.shape)
        bad |= np.linalg.norm(e, axis=1) >= eps
    k = int(bad.sum())
    lo = beta.ppf(0.0005, k, runs - k + 1) if k else 0.0  # 99.9 % one-sided lower bound
    return k / runs, lo


def test_monte_carlo_breaks_the_paper_bound_on_the_ring():
    """Negative control on the case study's ring of 100: the paper's constants promise
    ~1e-6 at ε = 0.4, the closed loop exceeds 0.4 about half the time. (The sound bound is
    vacuous wherever this ring's simulation sees a hit, so the sound side is checked on
    one room, where a point with power exists: the next test.)"""
    N = 100
    nc = network_cert("paper", N=N)
    p_hat, p_lo = mc_ring_closeness(nc.certificates[0], N, 0.4, 12, 20_000, seed=1)
    bound = ctabs.closeness_bound(nc, 0.4, 12, 0.0, method="kushner")
    assert bound < 1e-4 and p_lo > 0.4
    sound = network_cert("sound", N=N)
    assert ctabs.closeness_bound(sound, 0.4, 12, 0.0, method="kushner") == 1.0


def test_monte_carlo_check_has_power_for_one_room():
    """A Monte Carlo check of Kushner's bound that can fail: one room (no coupling), ε where
    the sound bound is 0.99. 20 000 paths put the lower end of the 99.9 % Clopper–Pearson
    interval above half the bound, so a bound 2× too small at this point is caught, and
    the interval is not degenerate (neither end is 0 or 1). Markov's inequality is loose
    on a Gaussian error, so only ε near the bound's vacuous edge gives a point with
    power; the constants themselves are checked exactly in test_mut_storage.py and
    test_mut_kushner.py. Negative control: the paper's constants at the same ε fail."""
    from ctabs.simulation.stats import clopper_pearson

    net = ctabs.Network([room()], np.zeros((1, 1)))
    certs = {}
    for mode in ("sound", "paper"):
        args = dict(mode=mode, kappa_tilde=KT, M_bar=1.0, kappa_bar=0.499)
        c = ctabs.synthesize_storage(room(), TAU, X=(20, 21), X_hat=(20, 21), **args)
        certs[mode] = ctabs.compose(net, c, mu=1.0)
    nc = certs["sound"]
    eps = ctabs.epsilon_for_confidence(nc, 0.01, 12, 0.0, method="kushner")
    bound = ctabs.closeness_bound(nc, eps, 12, 0.0, method="kushner")
    runs = 20_000
    p_hat, _ = mc_ring_closeness(nc.certificates[0], 1, eps, 12, runs, seed=3, coupled=False)
    k = round(p_hat * runs)
    lo, hi = clopper_pearson(k, runs, 0.999)
    assert 0 < lo and hi < 1 and bound < 1  # non-degenerate at the compared point
    assert bound / 2 < lo  # smallest detectable violation: a factor bound/lo < 2
    assert lo <= bound  # the sound check
    paper = ctabs.closeness_bound(certs["paper"], eps, 12, 0.0, method="kushner")
    assert paper < lo  # the same check rejects the paper's constants
