"""Term-isolating exact checks of the one-step storage inequality (eq:V_dec, Thm_3a), each
with a sized negative control.

Truth: over one sampling period the closed loop under the interface Eq_405a is a linear
SDE with constant input, so E[S(ξ((k+1)τ), ξ̂(k+1))] is computed exactly from the
closed-form OU moments (``exact_expected_storage`` in test_soundness.py, built from the raw
model and the certificate's K, Q, H, F, P only). Each family of starts makes one constant
of ψ or κ carry the bound:

* the κ term: a large initial error, ν̂ = 0, w = ŵ, with κ̃τ of order 1 so that the
  decay factor e^{−κ̂τ} is far from both 0 and 1;
* the noise/ψ term: zero error, ν̂ = 0 (the certificate is tight there);
* the D̃ term: ŵ at the corners of Ŵ, the abstraction moved only by D̃ŵ;
* the δ term: the abstraction moved only by a quantization step q, ‖q‖ = δ;
* the ρ_ext = L term: large ν̂ at the corners of X × X̂.

Power: the comparison is exact (floating-point closed forms), so any violation larger
than the stated relative tolerance is caught; every negative control below is the same
check on a certificate with one constant made unsound by a realistic amount (ψ/2,
e^{−κ̃τ} in place of e^{−κ̂τ}, L/2, ψ without L‖D̃‖max‖ŵ‖ or without Lδ) and must fail.
Tightness floors catch constants that are too large as well.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import ctabs
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from test_soundness import certificate_rhs, exact_expected_storage

RTOL = 1e-9  # closed forms in double precision (expm of ≤ 4×4 matrices): errors ~1e-14
W = 1.0  # X = X̂ = [−W, W]^n

NO_W = np.zeros(0)


def scalar_subsystem(a, b, g, D=None):
    """dξ = (aξ + ν + Dw + b) dt + g dW, C1 = C2 = 1 (p = 0 when D is None)."""
    Dm = np.zeros((1, 0)) if D is None else D
    return ctabs.AffineSubsystem(a, 1.0, 1.0, 1.0, Dm, g, b)


def tight_certificate(sub, kt, tau, **kw):
    """M̄ = I and K = −A − (κ̃/2) I (B = I), so Con_1 holds with equality: A + BK = −(κ̃/2)I.
    κ̃ is the verified value (a rounding below kt), so the certificate is as tight as the
    construction allows."""
    n = sub.n
    K = -sub.A - 0.5 * kt * np.eye(n)
    kw.setdefault("F", np.zeros((n, n)))
    box = (-W * np.ones(n), W * np.ones(n))
    return ctabs.synthesize_storage(sub, tau, X=box, X_hat=box, M_bar=np.eye(n), K=K, **kw)


def one_step(sub, cert, xi, xh, xh_next, nu, w=None, wh=None):
    """(lhs, rhs, mean): exact E[S'] and the certificate's right-hand side."""
    w = NO_W if w is None else w
    wh = NO_W if wh is None else wh
    lhs, mean = exact_expected_storage(sub, cert, xi, xh, xh_next, w, wh)
    rhs = certificate_rhs(cert, xi, xh, nu, w, wh)
    return lhs, rhs, mean


def inside(mean):
    # the certificate's Lipschitz step needs the concrete successor's mean inside X
    return bool(np.all(np.abs(mean) <= W))


def worst_ratio(sub, cert, starts, *variants):
    """max lhs/rhs over starts (xi, xh, xh_next, nu, w, wh) whose mean stays in X, for the
    certificate and each variant (same subsystem and controller, other constants)."""
    certs = (cert, *variants)
    best = [0.0] * len(certs)
    for xi, xh, xn, nu, w, wh in starts:
        w = NO_W if w is None else w
        wh = NO_W if wh is None else wh
        lhs, mean = exact_expected_storage(sub, cert, xi, xh, xn, w, wh)
        if not inside(mean):
            continue
        for k, c in enumerate(certs):
            best[k] = max(best[k], lhs / certificate_rhs(c, xi, xh, nu, w, wh))
    return best[0] if not variants else best


def error_line(n_points=61):
    """Starts with error e0 ∈ [−W, W], ξ̂ = ξ̂' = 0, ν̂ = 0 (the κ family, scalar)."""
    z = np.zeros(1)
    return [(np.array([e]), z, z, z, None, None) for e in np.linspace(-W, W, n_points)]


def corners_of_X_times_X_hat(k=11):
    """(ξ, ξ̂, ξ̂') on a k³ grid of [−W, W]³, ν̂ = ξ̂' − ξ̂ (the L family, scalar)."""
    g = np.linspace(-W, W, k)
    return [
        (np.array([a]), np.array([b]), np.array([c]), np.array([c - b]), None, None)
        for a, b, c in itertools.product(g, g, g)
    ]


def assert_holds(lhs, rhs):
    assert lhs <= rhs * (1 + RTOL), (lhs, rhs, lhs / rhs)


# ---------------------------------------------------------------------------------------
# κ term


@st.composite
def kappa_cases(draw):
    tau = draw(st.floats(0.05, 0.5))
    kt = draw(st.floats(0.3, 3.0)) / tau  # κ̃τ ∈ [0.3, 3]: e^{−κ̂τ} ∈ [0.05, 0.9]
    a = draw(st.floats(-1.0, 1.0))
    b = draw(st.one_of(st.just(0.0), st.floats(-1.0, 1.0)))
    g = draw(st.floats(0.01, 0.5))
    pi = draw(st.floats(3.0, 20.0)) / kt  # π κ̃ >= 3, so κ̂ = κ̃ − j/π >= κ̃/3 (j <= 2)
    e0 = draw(st.floats(-W, W))
    F = draw(st.sampled_from([0.0, 1.0]))  # F = 1: the sampled error feeds back (Young term)
    return a, b, g, kt, tau, pi, e0, F


@settings(max_examples=40, deadline=None)
@given(kappa_cases())
# κ̄ ≪ ‖Le‖: the SDP's X̄22 overshot Eq_8a by the solver's tolerance (a SolverError before)
@example((0.0, 0.0, 0.5, 0.625, 0.5, 22.4, 0.0, 1.0))
def test_kappa_term_large_error_is_sound_and_tight(case):
    a, b, g, kt, tau, pi, e0, F = case
    sub = scalar_subsystem(a, b, g)
    cert = tight_certificate(sub, kt, tau, pi=pi, F=np.array([[F]]))
    z = np.zeros(1)
    for e in (e0, 0.0, W, -W):
        xi = np.array([e])
        lhs, rhs, mean = one_step(sub, cert, xi, z, z, z)
        if not inside(mean):
            continue
        assert_holds(lhs, rhs)
        if b == 0.0 and F == 0.0:
            # j = 0: E[S'] = e^{−κ̃τ}e0² + φ tr(GᵀM̄G) exactly, and the SDP's X̄22 cancels κ̄
            # up to its solve margin (1e-7 relative): the inequality is an equality up to
            # that, so a κ or ψ that is too large fails this floor.
            assert lhs / rhs >= 1 - 1e-5, (lhs, rhs)


KAPPA_HAT_CASES = [
    # (a, b, g, κ̃, τ, π): one Young term (b), κ̃τ of order 1, κ̂ well below κ̃
    (-0.5, 0.5, 0.05, 10.0, 0.1, 0.5),
    (-0.5, 1.0, 0.05, 10.0, 0.1, 0.4),
    (-0.5, 1.0, 0.02, 5.0, 0.2, 0.3),
    (0.0, 1.0, 0.01, 20.0, 0.1, 0.2),
]


@pytest.mark.parametrize("case", KAPPA_HAT_CASES)
def test_decay_factor_uses_kappa_hat(case):
    """Negative control for κ = κ̄ + e^{−κ̂τ}: with e^{−κ̃τ} (the rate before Young's
    inequality took j/π of it) the same exact check fails on the large-error line."""
    a, b, g, kt, tau, pi = case
    sub = scalar_subsystem(a, b, g)
    cert = tight_certificate(sub, kt, tau, pi=pi)
    assert cert.j == 1 and (cert.kappa_tilde - cert.kappa_hat) * tau >= 0.2
    wrong = replace(cert, kappa=cert.kappa_bar + math.exp(-cert.kappa_tilde * tau))
    sound, unsound = worst_ratio(sub, cert, error_line(), wrong)
    assert 0.99 <= sound <= 1 + RTOL  # sound and tight on this family
    assert unsound > 1.15


def test_kappa_bar_cannot_be_dropped():
    """Negative control: κ = e^{−κ̂τ} without κ̄ (the X̄22 of Eq_8a was sized against κ̄)."""
    sub = scalar_subsystem(-0.3, 0.0, 0.1)
    cert = tight_certificate(sub, 10.0, 0.1, pi=1.0)
    wrong = replace(cert, kappa=cert.kappa - cert.kappa_bar)
    sound, unsound = worst_ratio(sub, cert, error_line(), wrong)
    assert 1 - 1e-5 <= sound <= 1 + RTOL
    assert unsound > 2.0


def test_feedback_term_of_eq8a_uses_pi():
    """F = 1: the interface feeds the sampled error back, Young's inequality splits
    2eᵀM̄BFe0 with weight π, and Eq_8a's e-block carries πφ FᵀBᵀM̄BF. Large errors isolate
    it (sound and tight to 0.95); the same X̄ sized without π (Eq_8a's e-block φFᵀBᵀM̄BF,
    π = 3) fails."""
    sub = scalar_subsystem(0.0, 0.0, 0.05)
    cert = tight_certificate(sub, 5.0, 0.2, pi=3.0, F=np.eye(1))
    assert cert.j == 1
    Le = cert.pi * cert.phi * float(sub.B[0, 0] * cert.F[0, 0]) ** 2  # the e-block's LHS
    wrong = replace(cert, X_bar=cert.X_bar - Le * (1 - 1 / cert.pi))
    sound, unsound = worst_ratio(sub, cert, error_line(), wrong)
    assert 0.95 <= sound <= 1 + RTOL
    assert unsound > 1.05


# ---------------------------------------------------------------------------------------
# noise term: zero error, the case study


ROOM = dict(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)


def test_half_psi_fails_on_the_case_study():
    """Zero error, ν̂ = 0, w = ŵ: the sound ψ is within 5 % of the exact E[S'] (the noise
    term φ tr(GᵀM̄G) dominates); ψ/2 fails the same check by almost 2×."""
    room = ctabs.AffineSubsystem(**ROOM)
    cert = ctabs.synthesize_storage(
        room, 0.1, X=(20, 21), X_hat=(20, 21), kappa_tilde=191.8, M_bar=1, kappa_bar=0.499
    )
    x = np.array([20.5])
    lhs, rhs, _ = one_step(room, cert, x, x, x, np.zeros(1), x, x)
    assert 0.95 <= lhs / rhs <= 1
    _, rhs_half, _ = one_step(room, replace(cert, psi=cert.psi / 2), x, x, x, np.zeros(1), x, x)
    assert lhs / rhs_half > 1.9


# ---------------------------------------------------------------------------------------
# D̃ term: ŵ at the corners of Ŵ


@st.composite
def d_tilde_cases(draw):
    n = draw(st.integers(1, 2))
    p = draw(st.integers(1, 2))
    entry = st.floats(-1.0, 1.0)
    A = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    H = 0.5 * np.array(draw(st.lists(entry, min_size=n * p, max_size=n * p))).reshape(n, p)
    Dt = 0.3 * np.array(draw(st.lists(entry, min_size=n * p, max_size=n * p))).reshape(n, p)
    g = np.array(draw(st.lists(st.floats(0.01, 0.3), min_size=n, max_size=n)))
    b = 0.3 * np.array(draw(st.lists(entry, min_size=n, max_size=n)))
    w_lo = -np.array(draw(st.lists(st.floats(0.1, 1.0), min_size=p, max_size=p)))
    w_hi = np.array(draw(st.lists(st.floats(0.1, 1.0), min_size=p, max_size=p)))
    corner = np.array(draw(st.lists(st.booleans(), min_size=p, max_size=p)))
    x0 = 0.3 * np.array(draw(st.lists(entry, min_size=n, max_size=n)))
    tau = draw(st.floats(0.05, 0.5))
    kt = draw(st.floats(0.5, 3.0)) / tau
    return A, H, Dt, g, b, (w_lo, w_hi), np.where(corner, w_hi, w_lo), x0, tau, kt


@settings(max_examples=30, deadline=None)
@given(d_tilde_cases())
def test_d_tilde_term_at_corners_of_w_hat(case):
    A, H, Dt, g, b, W_hat, w_hat, x0, tau, kt = case
    n = A.shape[0]
    sub = ctabs.AffineSubsystem(A, np.eye(n), np.eye(n), np.eye(n), H, np.diag(g), b)
    cert = tight_certificate(sub, kt, tau, pi=4.0 / kt, D_tilde=Dt, W_hat=W_hat)
    # zero error, ν̂ = 0, w = ŵ: the abstraction moves by D̃ŵ alone (δ = 0, R̃ = 0)
    xn = x0 + Dt @ w_hat
    lhs, rhs, mean = one_step(sub, cert, x0, x0, xn, np.zeros(n), w_hat, w_hat)
    if inside(mean) and np.all(np.abs(xn) <= W):
        assert_holds(lhs, rhs)


def _d_term(cert):
    return (
        cert.rho_gain
        * np.linalg.norm(cert.D_tilde, 2)
        * np.linalg.norm(np.max(np.abs(cert.W_hat), axis=0))
    )


def test_psi_without_d_tilde_term_fails():
    """Negative control: ψ without L‖D̃‖max_{Ŵ}‖ŵ‖, at the corner ŵ = max Ŵ."""
    sub = scalar_subsystem(-0.5, 0.0, 0.05, D=np.zeros((1, 1)))
    Dt, W_hat = np.array([[0.1]]), (np.array([-1.0]), np.array([1.0]))
    cert = tight_certificate(sub, 10.0, 0.1, pi=1.0, D_tilde=Dt, W_hat=W_hat)
    x0, w_hat = np.array([0.0]), np.array([1.0])
    xn = x0 + Dt @ w_hat
    lhs, rhs, mean = one_step(sub, cert, x0, x0, xn, np.zeros(1), w_hat, w_hat)
    assert inside(mean)
    assert_holds(lhs, rhs)
    wrong = replace(cert, psi=cert.psi - _d_term(cert))
    _, rhs_wrong, _ = one_step(sub, wrong, x0, x0, xn, np.zeros(1), w_hat, w_hat)
    assert lhs / rhs_wrong > 2.0


def test_d_tilde_term_takes_the_farthest_corner_of_w_hat():
    """An asymmetric Ŵ = [−1, 0.01]: max_{Ŵ}‖ŵ‖ is attained at the lower corner. ψ sized
    with the upper corner (0.01) fails there; the sound ψ holds."""
    sub = scalar_subsystem(-0.5, 0.0, 0.05, D=np.zeros((1, 1)))
    Dt, W_hat = np.array([[0.5]]), (np.array([-1.0]), np.array([0.01]))
    cert = tight_certificate(sub, 10.0, 0.1, pi=1.0, D_tilde=Dt, W_hat=W_hat)
    x0, w_hat = np.array([0.25]), np.array([-1.0])
    xn = x0 + Dt @ w_hat
    lhs, rhs, mean = one_step(sub, cert, x0, x0, xn, np.zeros(1), w_hat, w_hat)
    assert inside(mean) and abs(xn[0]) <= W
    assert_holds(lhs, rhs)
    upper_only = cert.rho_gain * 0.5 * 0.01
    wrong = replace(cert, psi=cert.psi - _d_term(cert) + upper_only)
    _, rhs_wrong, _ = one_step(sub, wrong, x0, x0, xn, np.zeros(1), w_hat, w_hat)
    assert lhs / rhs_wrong > 2.0


# ---------------------------------------------------------------------------------------
# δ term: one quantization step


@st.composite
def delta_cases(draw):
    n = draw(st.integers(1, 2))
    entry = st.floats(-1.0, 1.0)
    A = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    g = np.array(draw(st.lists(st.floats(0.01, 0.3), min_size=n, max_size=n)))
    b = 0.3 * np.array(draw(st.lists(entry, min_size=n, max_size=n)))
    eta = np.array(draw(st.lists(st.floats(0.01, 0.4), min_size=n, max_size=n)))
    signs = np.array(draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n)))
    x0 = 0.3 * np.array(draw(st.lists(entry, min_size=n, max_size=n)))
    tau = draw(st.floats(0.05, 0.5))
    kt = draw(st.floats(0.5, 3.0)) / tau
    return A, g, b, eta, signs, x0, tau, kt


@settings(max_examples=30, deadline=None)
@given(delta_cases())
def test_quantization_step(case):
    A, g, b, eta, signs, x0, tau, kt = case
    n = A.shape[0]
    sub = ctabs.AffineSubsystem(A, np.eye(n), np.eye(n), np.eye(n), np.zeros((n, 0)), np.diag(g), b)
    delta = 0.5 * float(np.linalg.norm(eta))  # the grid's δ = ½‖η‖₂
    cert = tight_certificate(sub, kt, tau, pi=4.0 / kt, delta=delta)
    q = signs * eta / 2  # the farthest point of a cell from its centre: ‖q‖ = δ
    lhs, rhs, mean = one_step(sub, cert, x0, x0, x0 + q, np.zeros(n))
    if inside(mean):
        assert_holds(lhs, rhs)


def test_psi_without_delta_term_fails():
    """Negative control: ψ without Lδ, the abstraction moved by one quantization step."""
    sub = scalar_subsystem(-0.5, 0.0, 0.05)
    cert = tight_certificate(sub, 10.0, 0.1, pi=1.0, delta=0.1)
    x0, q = np.array([0.0]), np.array([0.1])
    lhs, rhs, mean = one_step(sub, cert, x0, x0, x0 + q, np.zeros(1))
    assert inside(mean)
    assert_holds(lhs, rhs)
    wrong = replace(cert, psi=cert.psi - cert.rho_gain * cert.delta)
    _, rhs_wrong, _ = one_step(sub, wrong, x0, x0, x0 + q, np.zeros(1))
    assert lhs / rhs_wrong > 2.0


# ---------------------------------------------------------------------------------------
# ρ_ext = L term: large abstract inputs


def test_rho_ext_over_x_times_x_hat():
    """Slow decay (κ̃τ = 1) and a small ψ: the ν̂ term carries the bound at the corners of
    X × X̂. The sound L holds with a tightness floor of 0.99; L/2 fails."""
    sub = scalar_subsystem(-0.5, 0.2, 0.05)
    cert = tight_certificate(sub, 2.0, 0.5, pi=2.0)
    wrong = replace(cert, rho_gain=cert.rho_gain / 2)
    sound, unsound = worst_ratio(sub, cert, corners_of_X_times_X_hat(), wrong)
    assert 0.99 <= sound <= 1 + RTOL
    assert unsound > 1.1


# ---------------------------------------------------------------------------------------
# α(s) = c s²: ‖C1 e‖² c <= eᵀM̄e, exact as a generalized eigenvalue


@st.composite
def alpha_cases(draw):
    n = draw(st.integers(1, 3))
    entry = st.floats(-1.0, 1.0)
    L = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    C1 = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    identity_c1 = draw(st.booleans())
    return L @ L.T + 0.2 * np.eye(n), np.eye(n) if identity_c1 else C1 + 2 * np.eye(n)


@settings(max_examples=25, deadline=None)
@given(alpha_cases())
def test_alpha_is_below_the_generalized_eigenvalue(case):
    import scipy.linalg as sla

    M_bar, C1 = case
    n = M_bar.shape[0]
    sub = ctabs.AffineSubsystem(
        -np.eye(n), np.eye(n), C1, np.eye(n), np.zeros((n, 0)), 0.1 * np.eye(n), np.zeros(n)
    )
    cert = ctabs.synthesize_storage(
        sub, 0.1, X=(-W, W), X_hat=(-W, W), M_bar=M_bar, K=-3 * np.eye(n), F=np.zeros((n, n))
    )
    # min_e eᵀM̄e / ‖C1e‖² (C1 invertible): the largest c with c‖C1e‖² <= eᵀM̄e
    exact = float(sla.eigh(M_bar, C1.T @ C1, eigvals_only=True)[0])
    assert cert.alpha_gain <= exact * (1 + RTOL)
    if np.array_equal(C1, np.eye(n)):
        assert cert.alpha_gain == pytest.approx(exact, rel=1e-12, abs=0)
    # negative control: λ_max(M̄) in place of λ_min(M̄) overstates α whenever M̄ ≠ cI
    wrong = float(np.linalg.eigvalsh(M_bar)[-1] / np.linalg.eigvalsh(C1.T @ C1)[-1])
    spread = np.linalg.eigvalsh(M_bar)
    if spread[-1] > 1.01 * spread[0] and np.array_equal(C1, np.eye(n)):
        assert wrong > exact * 1.01
