"""Closed-loop simulator: exact discretization against closed forms and quadrature, and
against an independent Euler–Maruyama integration of the literal interface Eq_405a."""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
from ctabs.control.refine import AbstractController, Interface
from ctabs.simulation.simulate import GroupSpec, exact_discretization, simulate_closed_loop
from scipy.integrate import quad_vec


def test_exact_discretization_scalar_closed_form() -> None:
    a, g, h = -3.7, 0.4, 0.05
    Phi, Gam, L = exact_discretization(np.array([[a]]), np.array([[g]]), h)
    assert Phi[0, 0] == pytest.approx(np.exp(a * h), rel=1e-13)
    assert Gam[0, 0] == pytest.approx((np.exp(a * h) - 1) / a, rel=1e-12)
    assert (L @ L.T)[0, 0] == pytest.approx(g * g * (np.exp(2 * a * h) - 1) / (2 * a), rel=1e-10)


@pytest.mark.parametrize("stable", [True, False])
def test_exact_discretization_matches_quadrature(stable: bool) -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    A = A - (np.max(np.linalg.eigvals(A).real) + (1.0 if stable else -0.5)) * np.eye(3)
    G = rng.normal(size=(3, 2))
    h = 0.2
    Phi, Gam, L = exact_discretization(A, G, h)
    gam_q, _ = quad_vec(lambda s: sla.expm(A * s), 0, h, epsabs=1e-13)
    cov_q, _ = quad_vec(lambda s: sla.expm(A * s) @ G @ G.T @ sla.expm(A * s).T, 0, h, epsabs=1e-13)
    np.testing.assert_allclose(Phi, sla.expm(A * h), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Gam, gam_q, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(L @ L.T, cov_q, rtol=1e-8, atol=1e-12)


def test_interface_is_eq_405a() -> None:
    rng = np.random.default_rng(0)
    m, n, p = 2, 3, 1
    K, Q, F = rng.normal(size=(m, n)), rng.normal(size=(m, n)), rng.normal(size=(m, n))
    P, H = rng.normal(size=(n, n)), rng.normal(size=(m, p))
    itf = Interface(K=K, P=P, Q=Q, H=H, F=F)
    xi, xik, xh = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    w, wk, wh = rng.normal(size=p), rng.normal(size=p), rng.normal(size=p)
    want = K @ (xi - P @ xh) - Q @ xh + F @ (xik - P @ xh) + H @ (wk - wh) - H @ w
    np.testing.assert_allclose(itf(xi, xik, xh, w, wk, wh), want, rtol=1e-12, atol=1e-12)


def _fixed_controller(lower, upper, counts, T):
    grid = ctabs.Grid(lower, upper, counts=counts)
    n = grid.dim
    return AbstractController(
        grid=grid, inputs=np.zeros((1, n)), policy=np.zeros((T, grid.n_cells + 1), dtype=np.uint32)
    )


def test_room_one_step_second_moment() -> None:
    """docs/soundness.md, item 1: one step of the case-study room from zero error, ν̂ = 0,
    w = ŵ: the exact Ornstein–Uhlenbeck second moment is E[S] = 1.303e-3."""
    room = ctabs.AffineSubsystem(-0.105, 0.5, 1, 1, 0.05, 0.5, -0.005)
    cert = ctabs.synthesize_storage(
        room,
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_tilde=191.8,
        M_bar=1,
        P=1,
        F=1,
        pi=1,
        kappa_bar=0.499,
    )
    N, T, paths = 100, 1, 3000
    ctrl = _fixed_controller([20.0], [21.0], [101], T)
    itf = Interface(K=cert.K, P=cert.P, Q=cert.Q, H=cert.H, F=cert.F)
    box = (np.array([20.0]), np.array([21.0]))
    grp = GroupSpec(room, itf, ctrl, np.arange(N), box, box, box)
    M = ctabs.Network.ring(room, N).coupling
    res = simulate_closed_loop(
        [grp],
        M,
        [np.array([20.5])] * N,
        [np.array([20.5])] * N,
        tau=0.1,
        horizon=T,
        paths=paths,
        seed=11,
        substeps=1,
    )
    e2 = res.distance[:, 1] ** 2 / N  # mean over rooms of (ξ_i(τ) − ξ̂_i(1))²
    # independent closed form: de = (a e + b) dt + g dW, a = A + BK
    a = -0.105 + 0.5 * cert.K[0, 0]
    tau, g, b = 0.1, 0.5, -0.005
    mean = b * (np.exp(a * tau) - 1) / a
    var = g * g * (np.exp(2 * a * tau) - 1) / (2 * a)
    want = mean**2 + var
    assert want == pytest.approx(1.303e-3, abs=5e-7)
    se = np.std(e2, ddof=1) / np.sqrt(paths)
    assert abs(e2.mean() - want) <= 5 * se


def _network_case(H_zero: bool):
    """Two different 2-D subsystems on a line, moderate gains (Euler converges)."""
    A1 = np.array([[0.0, 1.0], [-1.0, -0.3]])
    A2 = np.array([[-0.5, 0.2], [0.1, -0.4]])
    B = np.eye(2)
    C = np.array([[1.0, 0.0]])
    D = np.array([[0.0], [0.5]])
    G = np.diag([0.2, 0.3])
    s1 = ctabs.AffineSubsystem(A1, B, C, C, D, G, [0.1, 0.0])
    s2 = ctabs.AffineSubsystem(A2, B, C, C, D, G, [0.0, -0.1])
    K = -2.0 * np.eye(2)
    # Q solves BQ = AP (P = I); H = D (B = I) makes the interface cancel w(t); H = 0
    # leaves the coupling in the closed loop (the dense-exponential path)
    H = np.zeros((2, 1)) if H_zero else D.copy()
    itfs = [Interface(K=K, P=np.eye(2), Q=A, H=H, F=0.5 * np.eye(2)) for A in (A1, A2)]
    T = 4
    ctrl = _fixed_controller([-1.0, -1.0], [1.0, 1.0], [4, 4], T)
    box = (np.array([-10.0]), np.array([10.0]))
    Xbox = (np.full(2, -10.0), np.full(2, 10.0))
    groups = [
        GroupSpec(s1, itfs[0], ctrl, np.array([0]), box, Xbox, box),
        GroupSpec(s2, itfs[1], ctrl, np.array([1]), box, Xbox, box),
    ]
    M = sp.csr_matrix(np.array([[0.0, 1.0], [1.0, 0.0]]))
    x0 = [np.array([0.3, -0.2]), np.array([-0.4, 0.1])]
    xh0 = [np.array([0.25, -0.25]), np.array([-0.25, 0.25])]  # cell centres
    return groups, M, x0, xh0, T


@pytest.mark.parametrize("H_zero", [False, True])
def test_exact_matches_euler_maruyama(H_zero: bool) -> None:
    groups, M, x0, xh0, T = _network_case(H_zero)
    kw = dict(tau=0.1, horizon=T, n_record=4000, representative=0)
    ex = simulate_closed_loop(groups, M, x0, xh0, paths=4000, seed=1, substeps=3, **kw)
    eu = simulate_closed_loop(
        groups, M, x0, xh0, paths=4000, seed=2, substeps=400, method="euler", **kw
    )
    # the representative's state at the final time, and the output distance at each kτ
    a = ex.record_xi[:, -1, :]
    b = eu.record_xi[:, -1, :]
    for j in range(2):
        se = np.sqrt(a[:, j].var(ddof=1) / a.shape[0] + b[:, j].var(ddof=1) / b.shape[0])
        assert abs(a[:, j].mean() - b[:, j].mean()) <= 5 * se
        # variances: the sample variance has SE ≈ var·sqrt(2/n)
        va, vb = a[:, j].var(ddof=1), b[:, j].var(ddof=1)
        assert abs(va - vb) <= 5 * np.sqrt(2 / a.shape[0]) * max(va, vb)
    for k in range(1, T + 1):
        da, db = ex.distance[:, k], eu.distance[:, k]
        se = np.sqrt(da.var(ddof=1) / da.size + db.var(ddof=1) / db.size)
        assert abs(da.mean() - db.mean()) <= 5 * se


def test_seeded_and_reproducible() -> None:
    groups, M, x0, xh0, T = _network_case(False)
    kw = dict(tau=0.1, horizon=T, paths=50, substeps=2)
    r1 = simulate_closed_loop(groups, M, x0, xh0, seed=5, **kw)
    r2 = simulate_closed_loop(groups, M, x0, xh0, seed=5, **kw)
    r3 = simulate_closed_loop(groups, M, x0, xh0, seed=6, **kw)
    assert np.array_equal(r1.distance, r2.distance)
    assert not np.array_equal(r1.distance, r3.distance)
    assert r1.distance[:, 0].max() == pytest.approx(
        np.sqrt((0.3 - 0.25) ** 2 + (-0.4 + 0.25) ** 2), rel=1e-12
    )
