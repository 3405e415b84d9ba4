"""Thm_1a (Kushner's bound) against the exact worst case over every process the
theorem covers, with negative controls.

The theorem bounds P(sup_{0<=k<=T} V_k >= λ) for every nonnegative process with
E[V_{k+1} | past] <= κ V_k + ψ̂ and V_0 = V0. The worst such probability is a dynamic
program: u_T = 1{v >= λ}, u_k(v) = 1 for v >= λ, else the least concave majorant of u_{k+1}
evaluated at κv + ψ̂ (an adversary that may pick any law of V' with that mean chooses a
two-point law). On a grid of [0, λ] the program is attained by a grid-supported process,
so its value is a probability that some admissible process achieves: a sound bound is
never below it. Comparing with it is exact, so a bound that is too small by any amount
above the rounding tolerance is caught (a 2× violation by a wide margin). In Kushner's
second branch (λ < ψ̂/κ_K) the bound turns out to equal the worst case, so there the check
is also a tightness floor: a bound that is too large fails as well.
"""

from __future__ import annotations

import math
from dataclasses import replace

import ctabs
import numpy as np
import pytest
from ctabs.certificates.closeness import _bound
from hypothesis import given, settings
from hypothesis import strategies as st

N_GRID = 2000
ATOL = 1e-12  # probabilities of order 0.1–1; the DP's interpolation rounds at ~1e-15 per step


def _room_network():
    room = ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)
    c = ctabs.synthesize_storage(
        room, 0.1, X=(20, 21), X_hat=(20, 21), kappa_tilde=191.8, M_bar=1.0, kappa_bar=0.499
    )
    return ctabs.compose(ctabs.Network.ring(room, 3), c, mu=1.0)


NC = _room_network()


def certificate_with(kappa, psi, alpha_gain, rho_gain):
    """A verified network certificate with its constants replaced: closeness_bound reads only
    κ, ψ, ρ_ext, α and the mode, so this drives the public function at chosen constants."""
    return replace(NC, kappa=kappa, psi=psi, alpha_gain=alpha_gain, rho_gain=rho_gain)


def _concave_majorant_at(x, y, m):
    """The least concave majorant of the points (x, y) (x increasing), evaluated at m."""
    hx: list[float] = []
    hy: list[float] = []
    for xi, yi in zip(x.tolist(), y.tolist(), strict=True):
        while len(hx) >= 2 and (hy[-1] - hy[-2]) * (xi - hx[-2]) <= (yi - hy[-2]) * (
            hx[-1] - hx[-2]
        ):
            hx.pop()
            hy.pop()
        hx.append(xi)
        hy.append(yi)
    return np.interp(m, hx, hy)


def worst_case(kappa, psi_hat, lam, v0_index, horizon):
    """max P(sup_{k<=T} V_k >= λ) over grid-supported processes with E[V'|V] <= κV + ψ̂,
    started at the grid point v0 = λ·v0_index/N_GRID."""
    x = np.linspace(0.0, lam, N_GRID + 1)
    u = (x >= lam).astype(float)
    for _ in range(horizon):
        m = np.minimum(kappa * x + psi_hat, lam)  # beyond λ the majorant is 1
        u = np.where(x >= lam, 1.0, _concave_majorant_at(x, u, m))
    return float(u[v0_index])


def test_worst_case_program_closed_forms():
    # guard the truth itself: one step is Markov's inequality, attained by a two-point law
    lam, kappa, psi = 2.0, 0.6, 0.3
    for i in (0, 500, 1999):
        v0 = lam * i / N_GRID
        assert worst_case(kappa, psi, lam, i, 1) == pytest.approx(
            min(1.0, (kappa * v0 + psi) / lam), rel=1e-12, abs=0
        )
    # ψ̂ = 0: the mean only shrinks, so the adversary jumps at once: κV0/λ for every T
    for T in (1, 7):
        got = worst_case(kappa, 0.0, lam, 400, T)
        assert got == pytest.approx(kappa * 400 / N_GRID, rel=1e-12, abs=0)


@st.composite
def kushner_cases(draw):
    kappa = draw(st.floats(0.05, 0.97))
    alpha = draw(st.floats(0.5, 3.0))
    eps = draw(st.floats(0.3, 2.0))
    lam = alpha * eps * eps
    psi_frac = draw(st.floats(0.0, 0.95))  # ψ̂/λ
    rho_share = draw(st.floats(0.0, 1.0))  # the part of ψ̂ that is ρ_ext(‖ν̂‖∞)
    v0_index = draw(st.integers(0, N_GRID - 1))
    horizon = draw(st.integers(1, 15))
    return kappa, alpha, eps, lam, psi_frac * lam, rho_share, v0_index, horizon


@settings(max_examples=60, deadline=None)
@given(kushner_cases())
def test_closeness_bound_dominates_the_worst_process(case):
    kappa, alpha, eps, lam, psi_hat, rho_share, i0, T = case
    nu = 0.1
    rho = rho_share * psi_hat / nu
    nc = certificate_with(kappa, (1 - rho_share) * psi_hat, alpha, rho)
    V0 = lam * i0 / N_GRID
    bound = ctabs.closeness_bound(nc, eps, T, nu, V0=V0, method="kushner")
    truth = worst_case(kappa, psi_hat, lam, i0, T)
    assert bound >= truth - ATOL, (bound, truth)
    if lam < psi_hat / (1 - kappa) and bound < 1:
        # second branch: Kushner's bound is the worst case itself
        assert bound <= truth + 1e-9, (bound, truth)


# Points where κ_K = κ (the paper's reading, docs/soundness.md) gives less than the worst case:
# κ > 1/2, a noticeable ψ̂ and a few steps. The sound bound is < 1 at each (non-degenerate).
MUTANT_POINTS = [
    # (κ, ψ̂/λ, V0/λ, T)
    (0.95, 0.3, 0.1, 3),
    (0.95, 0.1, 0.0, 10),
    (0.8, 0.3, 0.25, 3),
    (0.8, 0.3, 0.5, 3),
]


@pytest.mark.parametrize("point", MUTANT_POINTS)
def test_kappa_K_equal_to_kappa_is_caught(point):
    kappa, psi_frac, v0_frac, T = point
    alpha, eps = 2.0, 0.5
    lam = alpha * eps * eps
    i0 = round(v0_frac * N_GRID)
    nc = certificate_with(kappa, psi_frac * lam, alpha, 0.0)
    bound = ctabs.closeness_bound(nc, eps, T, 0.0, V0=lam * i0 / N_GRID, method="kushner")
    truth = worst_case(kappa, psi_frac * lam, lam, i0, T)
    assert bound < 1 and truth > 0  # non-degenerate comparison
    assert bound >= truth - ATOL
    wrong = _bound(kappa, alpha, psi_frac * lam, eps, T, lam * i0 / N_GRID)
    assert wrong < truth / 1.05, (wrong, truth)  # the unsound variant misses by > 5 %


def test_fewer_steps_or_linear_alpha_are_caught():
    """Two more unsound variants of the same formula at one non-degenerate point: one step
    too few in the first branch, and α(ε) = cε instead of cε²."""
    kappa, alpha, eps, T = 0.7, 2.0, 0.5, 4
    lam = alpha * eps * eps
    psi_hat, i0 = 0.25 * lam, 0  # first branch, where it equals the worst case
    V0 = lam * i0 / N_GRID
    truth = worst_case(kappa, psi_hat, lam, i0, T)
    nc = certificate_with(kappa, psi_hat, alpha, 0.0)
    bound = ctabs.closeness_bound(nc, eps, T, 0.0, V0, method="kushner")
    assert truth - ATOL <= bound <= truth + 1e-9 and bound < 1  # tight here
    kK = 1 - kappa
    assert _bound(kK, alpha, psi_hat, eps, T - 1, V0) < truth / 1.05
    assert _bound(kK, alpha / eps, psi_hat, eps, T, V0) < truth / 1.05  # λ = αε
    assert math.isclose(_bound(kK, alpha, psi_hat, eps, T, V0), bound, rel_tol=1e-15)
