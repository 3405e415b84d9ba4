"""Network constants of Thm: Comp1 (κ = max κ_i, ψ = Σ μ_i ψ_i, ρ_ext = ‖(μ_i L_i)‖₂,
α = min μ_i c_i) against the exact one-step E[V'] of the interconnected closed loop, on
starts where each constant carries the bound, with sized negative controls.

Truth: ``network_exact_expected_V`` (test_soundness.py), the closed-form moments of the
network's linear SDE over one period, from the raw model and the certificates' K, Q, H,
F, P. The subsystems are scalar with Con_1 tight (A + BK = −κ̃/2, M̄ = 1) and κ̄ small, so
that the network inequality E[V'] <= κV + ρ_ext(‖ν̂‖) + ψ is nearly an equality on these
starts: constants that are too small fail, and the tightness floors catch ones that are
too large.
"""

from __future__ import annotations

from dataclasses import replace

import ctabs
import numpy as np
import pytest
from test_soundness import network_exact_expected_V

RTOL = 1e-9  # closed forms in double precision
W = 1.0


def scalar(a, b, g):
    # p = 1 with D = 0: the subsystems are decoupled by construction, M = 0 below
    return ctabs.AffineSubsystem(a, 1.0, 1.0, 1.0, 0.0, g, b)


def tight(sub, kt, tau, kappa_bar_frac=1e-3, **kw):
    room = -np.expm1(-kt * tau)
    return ctabs.synthesize_storage(
        sub,
        tau,
        X=(-W, W),
        X_hat=(-W, W),
        M_bar=1.0,
        K=-0.5 * kt - float(sub.A[0, 0]),
        F=0.0,
        kappa_bar=kappa_bar_frac * room,
        **kw,
    )


def network(subs, certs, mu):
    net = ctabs.Network(subs, np.zeros((len(subs), len(subs))))
    return net, ctabs.compose(net, certs, mu=mu)


def ratio(net, nc, xi, xh, xn, *variants):
    lhs, mean, V0 = network_exact_expected_V(net, nc, xi, xh, xn)
    assert np.all(np.abs(mean) <= W)  # the concrete successor's mean stays in X
    nu = float(np.linalg.norm(xn - xh))
    return [lhs / (c.kappa * V0 + c.rho_gain * nu + c.psi) for c in (nc, *variants)]


def test_kappa_is_the_largest_and_psi_the_weighted_sum():
    tau = 0.1
    subs = [scalar(-0.5, 0.0, 0.1), scalar(0.3, 0.0, 0.2)]
    certs = [tight(subs[0], 3.0, tau), tight(subs[1], 30.0, tau)]  # κ̃τ = 0.3 and 3
    mu = np.array([1.0, 0.7])  # μ_i ψ_i about equal: max misses half of the sum
    net, nc = network(subs, certs, mu)
    kap = [c.kappa for c in certs]
    assert nc.kappa == max(kap) and kap[0] > 10 * kap[1]
    z = np.zeros(2)
    # zero error: E[V'] = Σ μ_i φ_i tr(G_iᵀG_i) = ψ (tight); max μ_i ψ_i is too small
    wrong_psi = replace(nc, psi=float(np.max(mu * [c.psi for c in certs])))
    sound, unsound = ratio(net, nc, z, z, z, wrong_psi)
    assert 1 - 1e-5 <= sound <= 1 + RTOL
    assert unsound > 1.5
    # error in the slow subsystem only: the network's κ must be the slow one's
    xi = np.array([0.9, 0.0])
    wrong_kappa = replace(nc, kappa=min(kap))
    sound, unsound = ratio(net, nc, xi, z, z, wrong_kappa)
    assert 0.99 <= sound <= 1 + RTOL
    assert unsound > 1.5


def test_rho_ext_is_the_two_norm_of_mu_L():
    """ν̂ in every subsystem at a start where the scalar L term carries the bound (slow
    decay, small ψ, ξ at the top of X, ξ̂' at the bottom of X̂): the network needs
    Σ μ_i L_i ‖ν̂_i‖ = ‖(μ_i L_i)‖₂ ‖ν̂‖ (ν̂_i ∝ μ_i L_i); with N = 4 the largest μ_i L_i
    alone is half of that and fails. At this start the Lipschitz step is tight to 0.6."""
    tau, N = 0.5, 4
    sub = scalar(-0.5, 0.2, 0.05)
    cert = tight(sub, 2.0, tau, pi=2.0)
    net, nc = network([sub] * N, [cert] * N, np.ones(N))
    xi, xh, xn = np.full(N, 1.0), np.full(N, 0.2), np.full(N, -1.0)
    wrong = replace(nc, rho_gain=float(np.max(nc.mu * cert.rho_gain)))
    sound, unsound = ratio(net, nc, xi, xh, xn, wrong)
    assert 0.6 <= sound <= 1 + RTOL
    assert unsound > 1.1


def test_alpha_is_the_smallest_mu_c():
    """α‖ζ − ζ̂‖² <= V for every error: for scalar blocks min_e V/‖C1e‖² = min_i μ_i c_i
    exactly (an error in one subsystem only); the largest μ_i c_i overstates it."""
    subs = [scalar(-0.5, 0.0, 0.1), ctabs.AffineSubsystem(-0.5, 1.0, 2.0, 1.0, 0.0, 0.1, 0.0)]
    certs = [tight(s, 10.0, 0.1) for s in subs]
    mu = np.array([1.0, 3.0])
    _, nc = network(subs, certs, mu)
    c = np.array([cert.alpha_gain for cert in certs])
    assert c[1] == pytest.approx(0.25, rel=1e-12, abs=0)  # λ_min(M̄)/‖C1‖² = 1/4
    worst = []
    for i in range(2):
        e = np.zeros(2)
        e[i] = 0.7
        V = float(np.sum(mu * e**2))
        out = np.array([1.0, 2.0]) * e  # ζ − ζ̂ = C1 e
        worst.append(V / float(out @ out))
    assert nc.alpha_gain == pytest.approx(min(worst), rel=1e-12, abs=0)
    assert float(np.max(mu * c)) > 1.3 * min(worst)  # the unsound variant is caught
