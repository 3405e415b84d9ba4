"""Exact soundness check of the storage certificate's dissipation inequality (eq:V_dec).

Over one sampling period the closed loop under the interface Eq_405a (docs/method.md §8) is a linear
SDE with constant input, so ξ((k+1)τ) is Gaussian with a closed-form mean (augmented
matrix exponential) and covariance (Van Loan). The test builds that SDE from the raw model
matrices and the certificate's controller (K, Q, H, F, P) only, computes
E[S(ξ((k+1)τ), ξ̂(k+1))] exactly, and compares it with the certificate's right-hand side
κS + ρ_ext(‖ν̂‖) + ψ + [w − ŵ; C2 e]ᵀ X̄ [w − ŵ; C2 e].
"""

from __future__ import annotations

import math

import ctabs
import numpy as np
import pytest
import scipy.linalg as sla
from ctabs.exceptions import ConditionError, InfeasibleError, SolverError
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

BOX = 3.0  # X = X̂ = [−BOX, BOX]^n


def one_period_moments(A_cl, u, G, x0, tau):
    """Mean and covariance of dx = (A_cl x + u) dt + G dW after time tau from x0."""
    n = A_cl.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = A_cl
    aug[:n, n] = u
    E = sla.expm(aug * tau)
    mean = E[:n, :n] @ x0 + E[:n, n]
    # Van Loan: expm([[-A, GGᵀ], [0, Aᵀ]] τ) = [[·, F12], [0, F22]], Σ = F22ᵀ F12
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -A_cl
    vl[:n, n:] = G @ G.T
    vl[n:, n:] = A_cl.T
    V = sla.expm(vl * tau)
    cov = V[n:, n:].T @ V[:n, n:]
    return mean, 0.5 * (cov + cov.T)


def exact_expected_storage(sub, cert, xi, xi_hat, xi_hat_next, w, w_hat):
    """E[S(ξ((k+1)τ), ξ̂(k+1))] with ξ̂(k+1) = xi_hat_next (deterministic, R̃ = 0) and the
    internal input held at w over the period."""
    A, B, D, G, b = sub.A, sub.B, sub.D, sub.G, sub.b
    K, Q, H, F, P, M = cert.K, cert.Q, cert.H, cert.F, cert.P, cert.M_bar
    e0 = xi - P @ xi_hat
    # ν(t) = K(ξ(t) − Pξ̂) − Qξ̂ + F e0 + H(w − ŵ) − H w   (Eq_405a, w(t) = w)
    const_nu = -K @ P @ xi_hat - Q @ xi_hat + F @ e0 + H @ (w - w_hat) - H @ w
    A_cl = A + B @ K
    u = B @ const_nu + D @ w + b
    mean, cov = one_period_moments(A_cl, u, G, xi, cert.tau)
    d = mean - P @ xi_hat_next
    return float(d @ M @ d + np.trace(M @ cov)), mean


def certificate_rhs(cert, xi, xi_hat, nu_hat, w, w_hat):
    P, M = cert.P, cert.M_bar
    e0 = xi - P @ xi_hat
    z = np.concatenate([w - w_hat, cert.subsystem.C2 @ e0])
    return (
        cert.kappa * float(e0 @ M @ e0)
        + cert.rho_gain * float(np.linalg.norm(nu_hat))
        + cert.psi
        + float(z @ cert.X_bar @ z)
    )


def check_many_starts(sub, cert, rng, n_starts=12, w_hat_box=None):
    n, p = sub.n, sub.p
    checked = 0
    worst = -np.inf
    ratio = 0.0
    for k in range(n_starts):
        xi_hat = rng.uniform(-1, 1, n)
        if w_hat_box is not None:
            w_hat = rng.uniform(w_hat_box[0], w_hat_box[1])
        else:
            w_hat = rng.normal(0, 1, p)
        if k == 0:
            # zero error, abstraction at rest, w = ŵ: where ψ alone has to carry the bound
            xi, xi_hat_next, w = cert.P @ xi_hat, xi_hat, w_hat
        else:
            xi = rng.uniform(-1, 1, n)
            xi_hat_next = rng.uniform(-1, 1, n)
            w = rng.normal(0, 1, p)
        direction = rng.normal(size=n)
        nrm = float(np.linalg.norm(direction))
        direction = direction / nrm if nrm > 0 else np.eye(n)[0]
        # ν̂ such that ξ̂ + ν̂ + D̃ŵ lies δ away from the quantized successor ξ̂(k+1)
        nu_hat = xi_hat_next + cert.delta * direction - xi_hat - cert.D_tilde @ w_hat
        lhs, mean = exact_expected_storage(sub, cert, xi, xi_hat, xi_hat_next, w, w_hat)
        if np.any(np.abs(mean) > BOX):
            continue  # the certificate's Lipschitz step needs the mean inside X
        rhs = certificate_rhs(cert, xi, xi_hat, nu_hat, w, w_hat)
        checked += 1
        worst = max(worst, lhs - rhs)
        assert lhs <= rhs * (1 + 1e-9) + 1e-12, (lhs, rhs)
        if rhs > 0:  # rhs = 0 (no noise, no offset, zero error) forces lhs = 0 above
            ratio = max(ratio, lhs / rhs)
    return checked, ratio


class DrawnRng:
    """The few numpy Generator methods these tests use, with every number drawn by
    Hypothesis (bounded: normal draws are truncated at ±3 sd), so that a failing example
    shrinks entry by entry instead of through an opaque seed."""

    def __init__(self, draw):
        self._draw = draw

    def _unit(self, size, lo, hi):
        if size is None:
            return self._draw(st.floats(lo, hi))
        shape = (size,) if isinstance(size, int | np.integer) else tuple(size)
        k = int(np.prod(shape))
        return np.array(self._draw(st.lists(st.floats(lo, hi), min_size=k, max_size=k))).reshape(
            shape
        )

    def uniform(self, low=0.0, high=1.0, size=None):
        low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        if size is None and low.ndim:
            size = low.shape
        return low + (high - low) * self._unit(size, 0.0, 1.0)

    def normal(self, loc=0.0, scale=1.0, size=None):
        return loc + scale * self._unit(size, -3.0, 3.0)

    def integers(self, low, high):
        return self._draw(st.integers(low, high - 1))

    def random(self, size=None):
        return self._unit(size, 0.0, 1.0)


def random_subsystem(draw, n, m_equals_n=True):
    rng = DrawnRng(draw)
    p = draw(st.integers(0, 2))
    r = draw(st.integers(1, 3))
    A = rng.normal(0, 1.0, (n, n))
    B = np.eye(n) + 0.3 * rng.normal(size=(n, n))
    D = rng.normal(0, 0.5, (n, p)) if p else np.zeros((n, 0))
    b = rng.normal(0, 0.3, n) * draw(st.sampled_from([0.0, 1.0]))
    G = rng.normal(0, 0.5, (n, r))
    C1 = rng.normal(size=(n, n)) + 2 * np.eye(n)
    C2 = rng.normal(size=(n, n)) + 2 * np.eye(n) if p else rng.normal(size=(1, n))
    sub = ctabs.AffineSubsystem(A, B, C1, C2, D, G, b)
    return sub


@st.composite
def cases(draw):
    n = draw(st.integers(1, 4))
    sub = random_subsystem(draw, n)
    F = draw(st.sampled_from(["I", "0"]))
    pi = draw(st.one_of(st.floats(0.5, 2.0), st.just("auto")))
    tau = draw(st.floats(0.05, 0.5))
    kt = draw(st.floats(0.3, 8.0)) + 3.0 / (1.0 if pi == "auto" else pi)
    delta = draw(st.sampled_from([0.0, 0.05, 0.2]))
    use_Dt = sub.p > 0 and draw(st.booleans())
    return sub, F, pi, tau, kt, delta, use_Dt


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
@given(cases(), st.data())
def test_sound_certificate_holds_exactly_random_subsystems(case, data):
    sub, F, pi, tau, kt, delta, use_Dt = case
    rng = DrawnRng(data.draw)  # D̃ and the starts, drawn (and shrunk) by Hypothesis
    n, m, p = sub.n, sub.m, sub.p
    Fm = np.eye(n) if F == "I" else np.zeros((m, n))
    kw = {}
    W_hat = None
    if use_Dt:
        kw["D_tilde"] = 0.3 * rng.normal(size=(n, p))
        W_hat = (-np.ones(p), np.ones(p))
        kw["W_hat"] = W_hat
    try:
        cert = ctabs.synthesize_storage(
            sub,
            tau,
            X=(-BOX * np.ones(n), BOX * np.ones(n)),
            X_hat=(-BOX * np.ones(n), BOX * np.ones(n)),
            kappa_tilde=kt,
            F=Fm,
            pi=pi,
            delta=delta,
            **kw,
        )
    except (InfeasibleError, SolverError, ConditionError):
        assume(False)
    checked, _ = check_many_starts(sub, cert, rng, w_hat_box=W_hat)
    assume(checked > 0)


def _hand_built(F):
    # n = 2, m = 1: B = [0; 1]; P = diag(1, 0) makes AP's first row zero, so Con_2 holds.
    A = np.array([[0.0, 1.0], [-2.0, -3.0]])
    B = np.array([[0.0], [1.0]])
    D = np.array([[0.0], [0.5]])
    sub = ctabs.AffineSubsystem(A, B, [[1.0, 0.0]], [[1.0, 0.0]], D, [[0.1], [0.3]], [0.0, 0.2])
    return sub, np.diag([1.0, 0.0]), F


def _hand_built_3():
    # n = 3, m = 2: B = [0 0; 1 0; 0 1]; AP's first row is P's second row, so P's second
    # row must vanish.
    A = np.array([[0.0, 1.0, 0.0], [0.5, -1.0, 0.3], [0.2, 0.1, -2.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    D = np.zeros((3, 0))
    G = np.array([[0.2, 0.0], [0.1, 0.4], [0.0, 0.3]])
    sub = ctabs.AffineSubsystem(A, B, np.eye(3), np.eye(3)[:1], D, G, [0.0, 0.1, -0.1])
    return sub, np.diag([1.0, 0.0, 1.0])


@pytest.mark.parametrize("F", [None, np.array([[0.3, -0.2]])])
@pytest.mark.parametrize("delta", [0.0, 0.1])
def test_sound_certificate_holds_m_less_than_n(F, delta):
    sub, P, _ = _hand_built(F)
    n = sub.n
    cert = ctabs.synthesize_storage(
        sub,
        0.2,
        X=(-BOX * np.ones(n), BOX * np.ones(n)),
        X_hat=(-BOX * np.ones(n), BOX * np.ones(n)),
        kappa_tilde=6.0,
        P=P,
        F=F,
        delta=delta,
    )
    if F is None:
        assert np.all(cert.F == 0)  # m < n: default F = 0
    checked, _ = check_many_starts(sub, cert, np.random.default_rng(1), n_starts=60)
    assert checked >= 30


def test_sound_certificate_holds_n3_m2():
    sub, P = _hand_built_3()
    cert = ctabs.synthesize_storage(
        sub, 0.1, X=(-BOX, BOX), X_hat=(-BOX, BOX), kappa_tilde=4.0, P=P, delta=0.05
    )
    checked, _ = check_many_starts(sub, cert, np.random.default_rng(2), n_starts=60)
    assert checked >= 30


ROOM = dict(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)


def _room_cert(mode):
    room = ctabs.AffineSubsystem(**ROOM)
    return room, ctabs.synthesize_storage(
        room,
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        mode=mode,
        kappa_tilde=191.8,
        M_bar=1,
        kappa_bar=0.499,
    )


def test_paper_constants_violate_the_inequality():
    """docs/soundness.md, item 1: zero initial error, ν̂ = 0, w = ŵ: the exact OU second moment
    after one step is 1.303e-3, the paper claims E[S] <= ψ_i = 1.17e-10."""
    room, cert = _room_cert("paper")
    x = np.array([20.5])
    w = np.array([20.5])
    lhs, mean = exact_expected_storage(room, cert, x, x, x, w, w)
    rhs = certificate_rhs(cert, x, x, np.zeros(1), w, w)
    # against the printed values, given to 4 and 3 significant digits
    assert lhs == pytest.approx(1.303e-3, rel=1e-3, abs=0)
    assert rhs == pytest.approx(1.17e-10, rel=1e-2, abs=0)
    assert lhs > 1e6 * rhs


def test_sound_constants_hold_on_the_case_study():
    room, cert = _room_cert("sound")
    x = np.array([20.5])
    w = np.array([20.5])
    lhs, _ = exact_expected_storage(room, cert, x, x, x, w, w)
    rhs = certificate_rhs(cert, x, x, np.zeros(1), w, w)
    assert lhs <= rhs
    # the sound ψ is nearly tight here: the noise term dominates
    assert lhs / rhs > 0.95
    # and at nonzero errors and inputs inside the room's box
    rng = np.random.default_rng(5)
    for _ in range(50):
        xi, xh, xn = rng.uniform(20, 21, 3)
        w, wh = rng.uniform(20, 21, 2)
        lhs, mean = exact_expected_storage(
            room,
            cert,
            np.array([xi]),
            np.array([xh]),
            np.array([xn]),
            np.array([w]),
            np.array([wh]),
        )
        if not 20 <= mean[0] <= 21:
            continue
        rhs = certificate_rhs(
            cert,
            np.array([xi]),
            np.array([xh]),
            np.array([xn - xh]),
            np.array([w]),
            np.array([wh]),
        )
        assert lhs <= rhs * (1 + 1e-12)


def test_ou_moments_match_scalar_closed_form():
    # guard the test's own truth: scalar OU mean and variance
    a, u, g, x0, tau = -1.7, 0.4, 0.6, 2.0, 0.3
    mean, cov = one_period_moments(
        np.array([[a]]), np.array([u]), np.array([[g]]), np.array([x0]), tau
    )
    assert mean[0] == pytest.approx(
        math.exp(a * tau) * x0 + u * (math.exp(a * tau) - 1) / a, rel=1e-12, abs=0
    )
    assert cov[0, 0] == pytest.approx(
        g * g * (math.exp(2 * a * tau) - 1) / (2 * a), rel=1e-12, abs=0
    )


# network level ---------------------------------------------------------------------------


def block_diag(mats):
    return sla.block_diag(*mats) if mats else np.zeros((0, 0))


def network_exact_expected_V(net, nc, xi, xi_hat, xi_hat_next):
    """E[V(ξ((k+1)τ), ξ̂(k+1))] for the interconnected closed loop over one period.

    w(t) = M C2 ξ(t) moves with the state; the interface cancels it through −H w(t), so the
    closed loop is again linear with constant input. Everything is assembled from the raw
    model and the certificates' K, Q, H, F, P (not from the certificate's constants).
    """
    certs = nc.certificates
    subs = [c.subsystem for c in certs]
    Ab = block_diag([s.A for s in subs])
    Bb = block_diag([s.B for s in subs])
    Db = block_diag([s.D for s in subs])
    Gb = block_diag([s.G for s in subs])
    C2b = block_diag([s.C2 for s in subs])
    Kb = block_diag([c.K for c in certs])
    Qb = block_diag([c.Q for c in certs])
    Hb = block_diag([c.H for c in certs])
    Fb = block_diag([c.F for c in certs])
    Pb = block_diag([c.P for c in certs])
    Mmu = block_diag([mu * c.M_bar for mu, c in zip(nc.mu, certs, strict=True)])
    b = np.concatenate([s.b for s in subs])
    M = net.coupling.toarray()
    e0 = xi - Pb @ xi_hat
    w0 = M @ C2b @ xi
    w_hat = M @ C2b @ Pb @ xi_hat  # Con_2a: M̂ = M, Ĉ2 = C2 P
    # ν(t) = Kξ(t) − KPξ̂ − Qξ̂ + F e0 + H(w0 − ŵ) − H M C2 ξ(t)
    A_net = Ab + Bb @ Kb + Db @ M @ C2b - Bb @ Hb @ M @ C2b
    u = Bb @ (-Kb @ Pb @ xi_hat - Qb @ xi_hat + Fb @ e0 + Hb @ (w0 - w_hat)) + b
    mean, cov = one_period_moments(A_net, u, Gb, xi, nc.tau)
    d = mean - Pb @ xi_hat_next
    V0 = float(e0 @ Mmu @ e0)
    return float(d @ Mmu @ d + np.trace(Mmu @ cov)), mean, V0


@st.composite
def networks(draw):
    rng = DrawnRng(draw)
    N = draw(st.integers(2, 4))
    subs = []
    for _ in range(N):
        n = int(rng.integers(1, 3))
        A = rng.normal(0, 1.0, (n, n))
        B = np.eye(n) + 0.3 * rng.normal(size=(n, n))
        H = rng.normal(0, 0.5, (n, 1))
        C2 = rng.normal(size=(1, n)) + np.eye(n)[:1]
        subs.append(
            ctabs.AffineSubsystem(
                A, B, np.eye(n), C2, B @ H, rng.normal(0, 0.4, (n, n)), rng.normal(0, 0.2, n)
            )
        )
    M = rng.normal(0, 0.4, (N, N)) * (rng.random((N, N)) < 0.6)
    np.fill_diagonal(M, 0.0)
    net = ctabs.Network(subs, M)
    F = draw(st.sampled_from(["I", "0"]))
    kt = draw(st.floats(4.0, 12.0))
    tau = draw(st.floats(0.05, 0.4))
    return net, F, kt, tau


@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
@given(networks(), st.data())
def test_sound_network_certificate_holds_exactly(case, data):
    net, F, kt, tau = case
    rng = DrawnRng(data.draw)  # the starts, drawn by Hypothesis
    certs = []
    try:
        for s in net.subsystems:
            n = s.n
            Fm = np.eye(n) if F == "I" else np.zeros((n, n))
            certs.append(
                ctabs.synthesize_storage(
                    s,
                    tau,
                    X=(-BOX * np.ones(n), BOX * np.ones(n)),
                    X_hat=(-BOX * np.ones(n), BOX * np.ones(n)),
                    kappa_tilde=kt,
                    F=Fm,
                )
            )
        nc = ctabs.compose(net, certs)
    except (InfeasibleError, SolverError, ConditionError):
        assume(False)
    ntot = sum(s.n for s in net.subsystems)
    Pb = block_diag([c.P for c in nc.certificates])
    checked = 0
    for k in range(10):
        xi_hat = rng.uniform(-1, 1, ntot)
        # k = 0: zero error and the abstraction at rest, where ψ alone carries the bound
        xi = rng.uniform(-1, 1, ntot) if k else Pb @ xi_hat
        xi_hat_next = rng.uniform(-1, 1, ntot) if k else xi_hat
        lhs, mean, V0 = network_exact_expected_V(net, nc, xi, xi_hat, xi_hat_next)
        if np.any(np.abs(mean) > BOX):
            continue
        nu_hat = xi_hat_next - xi_hat
        rhs = nc.kappa * V0 + nc.rho_gain * float(np.linalg.norm(nu_hat)) + nc.psi
        assert lhs <= rhs * (1 + 1e-9) + 1e-12, (lhs, rhs)
        checked += 1
    assume(checked > 0)


def _truncated_sq(c, mu, sigma, a, b):
    """E[(c − y)² 1{a ≤ y ≤ b}] and P(a ≤ y ≤ b) for y ~ N(mu, sigma²), in closed form."""
    from scipy.stats import norm

    al, be = (a - mu) / sigma, (b - mu) / sigma
    P = norm.cdf(be) - norm.cdf(al)
    ez = norm.pdf(al) - norm.pdf(be)
    ez2 = P + al * norm.pdf(al) - be * norm.pdf(be)
    d = c - mu
    return d * d * P - 2 * d * sigma * ez + sigma * sigma * ez2, P


@pytest.mark.parametrize("r_tilde", [0.02, 0.2, 1.0])
def test_sound_certificate_with_abstraction_noise_stopped_at_the_sink(r_tilde):
    """R̃ != 0, δ = 0 (Σ̃ on X̂ = [20, 21]; successors outside X̂ go to the sink, where the
    stopped process has S := 0): E[S(ξ', ξ̂') 1{ξ̂' ∈ X̂}] in closed form (Gaussian ξ',
    independent truncated Gaussian ξ̂') against κS + ρ_ext(|ν̂|) + ψ + X̄ term."""
    room = ctabs.AffineSubsystem(**ROOM)
    cert = ctabs.synthesize_storage(
        room,
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_tilde=50.0,
        R_tilde=r_tilde,
    )
    rng = np.random.default_rng(7)
    checked = 0
    for k in range(200):
        xi, xh, target = rng.uniform(20, 21, 3)
        w, wh = rng.uniform(20, 21, 2)
        if k == 0:
            xi, target, w = xh, xh, wh
        nu = target - xh
        _, mean = exact_expected_storage(
            room,
            cert,
            np.array([xi]),
            np.array([xh]),
            np.array([xh]),
            np.array([w]),
            np.array([wh]),
        )
        if not 20 <= mean[0] <= 21:
            continue
        # variance of ξ' from the same closed form: E[S] at ξ̂' = mean is the variance
        var, _ = exact_expected_storage(
            room, cert, np.array([xi]), np.array([xh]), mean, np.array([w]), np.array([wh])
        )
        sq, P_in = _truncated_sq(mean[0], xh + nu, r_tilde, 20.0, 21.0)
        lhs = P_in * var + sq
        rhs = certificate_rhs(
            cert, np.array([xi]), np.array([xh]), np.array([nu]), np.array([w]), np.array([wh])
        )
        assert lhs <= rhs * (1 + 1e-12), (lhs, rhs)
        checked += 1
    assert checked > 50
