"""Storage-function synthesis: the case study's numbers (docs/soundness.md) in both modes, the LMI
solutions checked independently, and the errors that name their condition."""

from __future__ import annotations

import itertools
import math
import re

import ctabs
import numpy as np
import pytest
from ctabs.exceptions import ConditionError, InvalidArgumentError

# case study (the paper's section `case study`)
ETA, BETA, THETA, T_H, T_E = 0.05, 0.005, 0.01, 50.0, -1.0
TAU, KT, PI, KBAR = 0.1, 191.8, 1.0, 0.499


def names(ei, arg):
    """The error names the argument, as an attribute and in its message."""
    assert ei.value.argument == arg, (ei.value.argument, arg)
    assert re.search(rf"(?<!\w){re.escape(arg)}(?!\w)", str(ei.value)), (arg, str(ei.value))


def room():
    return ctabs.AffineSubsystem(-2 * ETA - BETA, THETA * T_H, 1.0, 1.0, ETA, 0.5, BETA * T_E)


def room_cert(mode, **kw):
    args = dict(
        mode=mode, kappa_tilde=KT, M_bar=1.0, kappa_bar=KBAR, pi=PI, X=(20, 21), X_hat=(20, 21)
    )
    args.update(kw)
    return ctabs.synthesize_storage(room(), TAU, **args)


def test_room_model_matches_spec():
    r = room()
    assert r.A[0, 0] == pytest.approx(-0.105, rel=1e-12, abs=0)
    assert r.B[0, 0] == pytest.approx(0.5, rel=1e-12, abs=0)
    assert r.b[0] == pytest.approx(-0.005, rel=1e-12, abs=0)
    assert (r.n, r.m, r.p, r.q1, r.q2, r.r) == (1, 1, 1, 1, 1, 1)


def test_paper_mode_case_study_numbers():
    c = room_cert("paper")
    assert c.Q[0, 0] == pytest.approx(-0.21, abs=1e-12)
    assert c.H[0, 0] == pytest.approx(0.1, abs=1e-12)
    decay = math.exp(-KT * TAU)
    assert c.kappa == pytest.approx(KBAR + decay, rel=1e-12)
    assert round(c.kappa, 2) == 0.5  # printed κ_i = 0.5
    assert c.rho_gain == pytest.approx(2.0, rel=1e-12)  # ρ_ext,i(s) = 2s
    assert f"{c.psi:.2e}" == "1.17e-10"
    assert c.alpha_gain == pytest.approx(1.0, rel=1e-12, abs=0)
    # Eq_22
    # X̄11 ≈ 1.2e-12: abs=0, or the default absolute tolerance (1e-12) would pass 0
    assert c.X_bar11[0, 0] == pytest.approx(decay * TAU * ETA**2, rel=1e-12, abs=0)
    assert c.X_bar22[0, 0] == pytest.approx(-PI * decay * TAU * THETA**2 * T_H**2, rel=1e-12, abs=0)
    assert c.X_bar12[0, 0] == 0.0 and c.X_bar21[0, 0] == 0.0
    assert c.kappa_hat == KT  # the paper keeps the full κ̃
    assert c.mode == "paper" and "NOT a guarantee" in c.assumptions()


def test_sound_mode_case_study_numbers():
    c = room_cert("sound")
    assert c.j == 3  # B F, D and b are all nonzero
    assert c.kappa_hat == pytest.approx(KT - 3.0, rel=1e-12, abs=0)  # 188.8
    kh = KT - 3.0
    phi = (1 - math.exp(-kh * TAU)) / kh
    assert c.phi == pytest.approx(phi, rel=1e-12, abs=0)
    expected_psi = phi * (0.5**2 + PI * 0.005**2)
    assert c.psi == pytest.approx(expected_psi, rel=1e-12, abs=0)
    assert f"{c.psi:.3e}" == "1.324e-03"
    assert c.kappa == pytest.approx(KBAR + math.exp(-kh * TAU), rel=1e-12, abs=0)
    assert c.rho_gain == pytest.approx(2.0, rel=1e-12, abs=0)
    assert c.Q[0, 0] == pytest.approx(-0.21, rel=1e-12, abs=0)
    assert c.H[0, 0] == pytest.approx(0.1, rel=1e-12, abs=0)
    assert c.mode == "sound" and c.assumptions().startswith("sound")


def test_sound_psi_exceeds_paper_psi_by_orders():
    assert room_cert("sound").psi / room_cert("paper").psi > 1e6


def test_to_dict_is_plain():
    import json

    d = room_cert("sound").to_dict()
    s = json.dumps(d)
    assert '"psi"' in s and d["mode"] == "sound"
    assert isinstance(d["M_bar"], list) and isinstance(d["kappa"], float)


def random_system(seed, n, m):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    return rng, A, B


@pytest.mark.parametrize("seed,n,m", [(0, 1, 1), (1, 2, 2), (2, 3, 1), (3, 4, 2), (4, 4, 4)])
def test_con1_solution_verified_independently(seed, n, m):
    rng, A, B = random_system(seed, n, m)
    P = np.eye(n)
    # make Con_2 / Con_3 solvable by choosing A P ∈ im B: P = 0 is always allowed, but
    # use a P that projects onto the preimage when m < n
    if m < n:
        P = np.zeros((n, n))
    sub = ctabs.AffineSubsystem(
        A, B, np.eye(n), np.eye(n), B @ rng.normal(size=(m, 1)), 0.3 * np.eye(n), np.zeros(n)
    )
    kt = 2.5
    c = ctabs.synthesize_storage(sub, 0.2, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=kt, P=P)
    Acl = A + B @ c.K
    lhs = Acl.T @ c.M_bar + c.M_bar @ Acl + kt * c.M_bar
    assert np.linalg.eigvalsh(c.M_bar).min() > 0
    assert np.linalg.eigvalsh(0.5 * (lhs + lhs.T)).max() <= 1e-10 * np.abs(lhs).max()
    np.testing.assert_allclose(B @ c.Q, A @ c.P, atol=1e-9)
    np.testing.assert_allclose(B @ c.H, sub.D, atol=1e-9)
    # Eq_8a assembled from scratch
    F = c.F
    n_, p = sub.n, sub.p
    left = np.zeros((n_ + p, n_ + p))
    left[:n_, :n_] = c.pi * c.phi * (B @ F).T @ c.M_bar @ (B @ F)
    left[n_:, n_:] = c.pi * c.phi * sub.D.T @ c.M_bar @ sub.D
    C2 = sub.C2
    right = np.block(
        [
            [c.kappa_bar * c.M_bar + C2.T @ c.X_bar22 @ C2, C2.T @ c.X_bar21],
            [c.X_bar12 @ C2, c.X_bar11],
        ]
    )
    assert np.linalg.eigvalsh(left - right).max() <= 1e-12 * max(1, np.abs(right).max())
    assert 0 < c.kappa < 1


def test_k_max_gives_the_largest_kappa_tilde_scalar():
    # scalar: Con_1 is 2(a + bK) <= −κ̃, so with |K| <= k the largest κ̃ is −2a + 2|b|k
    a, b, k = -0.105, 0.5, 10.0
    sub = ctabs.AffineSubsystem(a, b, 1, 1, 0.05, 0.5, -0.005)
    c = ctabs.synthesize_storage(sub, 0.1, X=(20, 21), X_hat=(20, 21), k_max=k)
    assert abs(c.K[0, 0]) <= k
    # the bisection stops at a relative width of 1e-6 and every candidate LMI is solved
    # tightened by SOLVE_MARGIN (1e-7, times 10 on ‖Y‖): 1e-4 covers both
    assert c.kappa_tilde == pytest.approx(-2 * a + 2 * abs(b) * k, rel=1e-4)


def test_k_max_with_fixed_M_bar_matrix_case():
    rng, A, B = random_system(7, 2, 2)
    sub = ctabs.AffineSubsystem(A, B, np.eye(2), np.eye(2), np.zeros((2, 0)), np.eye(2), [0, 0])
    c = ctabs.synthesize_storage(
        sub, 0.1, X=(-1, 1), X_hat=(-1, 1), k_max=3.0, M_bar=np.eye(2), F=np.zeros((2, 2))
    )
    assert np.linalg.norm(c.K, 2) <= 3.0 * (1 + 1e-9)
    Acl = A + B @ c.K
    lhs = Acl.T + Acl + c.kappa_tilde * np.eye(2)
    assert np.linalg.eigvalsh(lhs).max() <= 1e-9


def test_lipschitz_constant_bounds_storage_differences():
    rng = np.random.default_rng(3)
    n = 2
    A = -np.eye(n) + 0.2 * rng.normal(size=(n, n))
    sub = ctabs.AffineSubsystem(
        A, np.eye(n), np.eye(n), np.eye(n), np.zeros((n, 0)), 0.1 * np.eye(n), np.zeros(n)
    )
    X = (np.array([-1.0, 0.0]), np.array([2.0, 1.0]))
    Xh = (np.array([-0.5, -1.0]), np.array([0.5, 3.0]))
    c = ctabs.synthesize_storage(sub, 0.1, X=X, X_hat=Xh, kappa_tilde=3.0, P=np.eye(n) * 0.7)
    x = rng.uniform(X[0], X[1], (4000, n))
    x1 = rng.uniform(Xh[0], Xh[1], (4000, n))
    x2 = rng.uniform(Xh[0], Xh[1], (4000, n))
    diff = c.storage(x, x1) - c.storage(x, x2)
    ratio = diff / np.linalg.norm(x1 - x2, axis=1)
    assert np.all(ratio <= c.rho_gain)
    # exact at vertices: brute force the sup of the second factor over the corners
    R = np.linalg.cholesky(c.M_bar).T
    corners = [np.array(v) for v in itertools.product(*zip(X[0], X[1], strict=True))]
    hcorners = [np.array(v) for v in itertools.product(*zip(Xh[0], Xh[1], strict=True))]
    sup = max(
        np.linalg.norm(R @ (2 * a - c.P @ b1 - c.P @ b2))
        for a in corners
        for b1 in hcorners
        for b2 in hcorners
    )
    assert c.rho_gain == pytest.approx(np.linalg.norm(R @ c.P, 2) * sup, rel=1e-12)


def test_lipschitz_zonotope_bound_is_sound_for_large_n():
    from ctabs.certificates.storage import VERTEX_LIMIT, _lipschitz

    n = VERTEX_LIMIT // 2 + 1  # forces the generator bound
    rng = np.random.default_rng(0)
    Mh = rng.normal(size=(n, n))
    M = Mh @ Mh.T + n * np.eye(n)
    P = rng.normal(size=(n, n))
    X = np.stack([-np.ones(n), np.ones(n) * 2])
    Xh = np.stack([-np.ones(n) * 0.5, np.ones(n)])
    L = _lipschitz(M, P, X, Xh)
    R = np.linalg.cholesky(M).T
    signs = np.array(list(itertools.product((0, 1), repeat=2 * n)), dtype=bool)
    x = np.where(signs[:, :n], X[1], X[0])
    y = np.where(signs[:, n:], Xh[1], Xh[0])
    exact = 2 * np.max(np.linalg.norm((x - y @ P.T) @ R.T, axis=1)) * np.linalg.norm(R @ P, 2)
    assert L >= exact * (1 - 1e-12)


def test_paper_mode_general_formulas_with_delta():
    c0 = room_cert("paper")
    c1 = room_cert("paper", delta=0.01, eta_bar=(0.5, 1.0, 1.0))
    # after Thm_3a: ρ = γ((1 + 1/η̄)(1 + η̄')(1 + η̄'') s), ψ gains γ((1 + η̄)δ)
    assert c1.rho_gain == pytest.approx(2.0 * 3 * 2 * 2, rel=1e-12, abs=0)
    assert c1.psi == pytest.approx(c0.psi + 2.0 * 1.5 * 0.01, rel=1e-12, abs=0)
    s1 = room_cert("sound", delta=0.01)
    assert s1.psi == pytest.approx(room_cert("sound").psi + 2.0 * 0.01, rel=1e-12, abs=0)
    assert s1.rho_gain == pytest.approx(2.0, rel=1e-12, abs=0)


# errors ------------------------------------------------------------------------------


def test_not_stabilizable():
    sub = ctabs.AffineSubsystem(
        [[1.0, 0], [0, -1]], [[0.0], [1.0]], [[1, 0]], [[1, 0]], np.zeros((2, 0)), np.eye(2), [0, 0]
    )
    with pytest.raises(ConditionError, match="not stabilizable") as ei:
        ctabs.synthesize_storage(
            sub, 0.1, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=1.0, P=np.zeros((2, 2))
        )
    assert ei.value.condition == "Con_1"


def test_uncontrollable_stable_mode_limits_kappa_tilde():
    sub = ctabs.AffineSubsystem(
        [[-0.5, 0], [0, -1]],
        [[0.0], [1.0]],
        [[1, 0]],
        [[1, 0]],
        np.zeros((2, 0)),
        np.eye(2),
        [0, 0],
    )
    with pytest.raises(ConditionError, match="−2·Re λ = 1") as ei:
        ctabs.synthesize_storage(
            sub, 0.1, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=1.5, P=np.zeros((2, 2))
        )
    assert ei.value.condition == "Con_1"


def test_con2_fails():
    sub = ctabs.AffineSubsystem(
        [[0.0, 1], [-2, -3]],
        [[0.0], [1.0]],
        [[1, 0]],
        [[1, 0]],
        np.zeros((2, 0)),
        np.eye(2),
        [0, 0],
    )
    with pytest.raises(ConditionError, match=r"im\(AP\)") as ei:
        ctabs.synthesize_storage(sub, 0.1, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=1.0)
    assert ei.value.condition == "Con_2"


def test_con3_fails():
    sub = ctabs.AffineSubsystem(
        [[0.0, 1], [-2, -3]], [[0.0], [1.0]], [[1, 0]], [[1, 0]], [[1.0], [0.0]], np.eye(2), [0, 0]
    )
    with pytest.raises(ConditionError, match=r"im\(D\)") as ei:
        ctabs.synthesize_storage(
            sub, 0.1, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=1.0, P=np.diag([1.0, 0.0])
        )
    assert ei.value.condition == "Con_3"


def test_kappa_hat_must_be_positive():
    with pytest.raises(ConditionError, match="κ̂") as ei:
        room_cert("sound", kappa_tilde=2.5)
    assert ei.value.condition == "kappa_hat>0"
    room_cert("paper", kappa_tilde=2.5, kappa_bar=0.1)  # the paper keeps κ̃


def test_kappa_must_be_below_one():
    with pytest.raises(ConditionError, match="< 1") as ei:
        room_cert("sound", kappa_bar=1.0)
    assert ei.value.condition == "kappa<1"


def test_given_M_and_K_failing_con1():
    with pytest.raises(ConditionError, match="Con_1 fails") as ei:
        room_cert("sound", K=-100.0)  # 2(−0.105 − 50) = −100.21 > −191.8
    assert ei.value.condition == "Con_1"
    c = room_cert("sound", K=-200.0)
    assert c.margins["Con_1_kappa_tilde_verified"] >= KT


def test_given_X_bar_failing_eq8a():
    with pytest.raises(ConditionError) as ei:
        room_cert("sound", X_bar=np.diag([0.0, -0.4]))  # X̄11 below πφD²
    assert ei.value.condition == "Eq_8a"
    room_cert("sound", X_bar=np.diag([1e-4, -0.4]))


def test_bad_arguments():
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.AffineSubsystem(
            [[1.0, np.nan], [0, 1]],
            np.eye(2),
            np.eye(2),
            np.eye(2),
            np.zeros((2, 0)),
            np.eye(2),
            [0, 0],
        )
    names(ei, "A")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.AffineSubsystem(
            np.eye(2), np.eye(3), np.eye(2), np.eye(2), np.zeros((2, 0)), np.eye(2), [0, 0]
        )
    names(ei, "B")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.AffineSubsystem(
            np.eye(2), np.eye(2), np.eye(2), np.eye(2), np.zeros((2, 0)), np.eye(2), [0, 0, 0]
        )
    names(ei, "b")
    with pytest.raises(InvalidArgumentError) as ei:
        room_cert("sound", X=(21, 20))
    names(ei, "X")
    with pytest.raises(InvalidArgumentError) as ei:
        room_cert("wrong")
    names(ei, "mode")
    with pytest.raises(InvalidArgumentError) as ei:
        room_cert("sound", D_tilde=0.1)
    names(ei, "W_hat")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.synthesize_storage(room(), 0.1, X=(20, 21), X_hat=(20, 21))
    names(ei, "kappa_tilde")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.synthesize_storage(room(), -1.0, X=(20, 21), X_hat=(20, 21), kappa_tilde=KT)
    names(ei, "tau")
    assert "tau" in str(ei.value)


def test_pi_auto_minimizes_psi():
    auto = room_cert("sound", pi="auto")
    grid = [room_cert("sound", pi=p).psi for p in (0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)]
    # the bounded scalar search stops at xatol = 1e-6 in log π
    assert auto.psi <= min(grid) * (1 + 1e-6)
    # it is close to the exact one-step second moment 1.303e-3 (docs/soundness.md, item 1)
    assert 1.303e-3 < auto.psi < 1.31e-3
    with pytest.raises(InvalidArgumentError) as ei:
        room_cert("paper", pi="auto")
    names(ei, "pi")
