"""The mode strategy objects (ctabs.certificates.modes) against closed forms and the paper's
formulas."""

from __future__ import annotations

import math

import ctabs
import pytest
from ctabs.certificates.modes import MODE_NAMES, PaperMode, SoundMode, mode_of
from scipy.integrate import quad


@pytest.mark.parametrize("bad", ["Sound", "", "exact", 1, None, ("sound",)])
def test_mode_of_refuses_other_names_naming_the_argument(bad):
    with pytest.raises(ctabs.InvalidArgumentError) as exc:
        mode_of(bad)
    assert exc.value.argument == "mode"
    assert str(exc.value).startswith("mode:")


def test_mode_of_names_and_other():
    assert MODE_NAMES == ("sound", "paper")
    s, p = mode_of("sound"), mode_of("paper")
    assert isinstance(s, SoundMode) and isinstance(p, PaperMode)
    assert (s.name, p.name) == ("sound", "paper")
    assert s.other is p and p.other is s
    assert mode_of(s) is s
    assert s.guarantee and not p.guarantee
    assert s.exact_law and not p.exact_law


def test_sound_gronwall_factor_is_the_integral_of_the_decay():
    # φ = ∫_0^τ e^{−κ̂ s} ds, the Gronwall factor of the one-period error (docs/soundness.md)
    for kh, tau in ((0.3, 0.1), (2.0, 1.0), (1e-6, 0.5), (40.0, 0.2)):
        truth, err = quad(lambda t, k=kh: math.exp(-k * t), 0.0, tau, epsabs=0, epsrel=1e-13)
        assert err < 1e-13 * truth
        assert mode_of("sound").gronwall_factor(kh, tau) == pytest.approx(truth, rel=1e-12)


def test_paper_gronwall_factor_is_the_printed_one():
    kt, tau = 1.7, 0.3
    assert mode_of("paper").gronwall_factor(kt, tau) == tau * math.exp(-kt * tau)


def test_kappa_hat_keeps_the_young_terms_only_in_sound_mode():
    assert mode_of("sound").kappa_hat(2.0, 3, 4.0) == 2.0 - 3 / 4.0
    assert mode_of("paper").kappa_hat(2.0, 3, 4.0) == 2.0
    with pytest.raises(ctabs.ConditionError) as exc:
        mode_of("sound").kappa_hat(0.5, 2, 4.0)
    assert exc.value.condition == "kappa_hat>0"


def test_kushner_kappa():
    assert mode_of("sound").kushner_kappa(0.25) == 0.75
    assert mode_of("paper").kushner_kappa(0.25) == 0.25


def test_rho_psi_closed_forms():
    L, phi, noise, bterm = 2.0, 0.1, 0.3, 0.05
    # sound: ψ = φ(π bᵀM̄b + tr GᵀM̄G) + L(δ + ‖R̃‖ + ‖D̃‖ max‖ŵ‖), ρ_ext = γ = L s
    rho, psi = mode_of("sound").rho_psi(
        L=L, phi=phi, noise=noise, bterm=bterm, delta=0.2, r_term=0.1, d_term=0.4, eta=(9, 9, 9)
    )
    assert rho == L
    assert psi == pytest.approx(0.1 * 0.35 + 2.0 * 0.7, rel=1e-15)
    # paper, the continuous-time system (Remark: Non-stochastic): ρ_ext = γ, ψ = φ(...)
    rho, psi = mode_of("paper").rho_psi(
        L=L, phi=phi, noise=noise, bterm=bterm, delta=0.0, r_term=0.0, d_term=0.0, eta=(1, 1, 1)
    )
    assert (rho, psi) == (L, pytest.approx(0.035, rel=1e-15))
    # paper, after Thm_3a with η̄ = η̄' = η̄'' = 1: ρ = 8L, ψ = base + 2Lδ + 4L r + 8L d
    rho, psi = mode_of("paper").rho_psi(
        L=L, phi=phi, noise=noise, bterm=bterm, delta=0.2, r_term=0.1, d_term=0.4, eta=(1, 1, 1)
    )
    assert rho == 8 * L
    assert psi == pytest.approx(0.035 + 2 * L * 0.2 + 4 * L * 0.1 + 8 * L * 0.4, rel=1e-15)


def test_default_X_bar():
    assert mode_of("sound").default_X_bar(True) == "sdp"
    assert mode_of("paper").default_X_bar(True) == "paper"
    assert mode_of("paper").default_X_bar(False) == "sdp"
