"""Composition (Thm: Comp1): the case study's ring, rejection of Con_1a violations,
identical subsystems, the sparse checks against dense eigenvalues, Con111 and Con_2a."""

from __future__ import annotations

import math
import re

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
from ctabs.exceptions import CompositionError, InvalidArgumentError

KT, TAU = 191.8, 0.1


def names(ei, arg):
    """The error names the argument, as an attribute and in its message."""
    assert ei.value.argument == arg, (ei.value.argument, arg)
    assert re.search(rf"(?<!\w){re.escape(arg)}(?!\w)", str(ei.value)), (arg, str(ei.value))


def room():
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)


def cert(mode="sound", **kw):
    args = dict(mode=mode, kappa_tilde=KT, M_bar=1.0, kappa_bar=0.499, X=(20, 21), X_hat=(20, 21))
    args.update(kw)
    return ctabs.synthesize_storage(room(), TAU, **args)


def ring_eigs(n, w=1.0):
    # the ring's adjacency is circulant: eigenvalues 2w cos(2πk/n)
    return 2 * w * np.cos(2 * np.pi * np.arange(n) / n)


def test_paper_ring_100():
    c = cert("paper")
    net = ctabs.Network.ring(room(), 100)
    nc = ctabs.compose(net, c)
    assert nc.holds and nc.mode == "paper"
    assert np.all(nc.mu == 1.0)
    assert nc.kappa == c.kappa
    assert nc.rho_gain == pytest.approx(20.0, rel=1e-12, abs=0)  # ρ_ext(s) = 20 s
    assert f"{nc.psi:.2e}" == "1.17e-08"
    assert nc.alpha_gain == pytest.approx(1.0, rel=1e-12, abs=0)
    # Con_1a eigenvalues are X̄11 λ(M)² + X̄22 over the ring's spectrum
    lam = c.X_bar11[0, 0] * ring_eigs(100) ** 2 + c.X_bar22[0, 0]
    assert nc.margin == pytest.approx(lam.max(), rel=1e-9)
    # 4η² <= πθ²T_h²: the paper's Gershgorin argument, for every N
    assert 4 * c.X_bar11[0, 0] + c.X_bar22[0, 0] <= 0


def test_sound_ring_100_joint():
    c = cert("sound")
    net = ctabs.Network.ring(room(), 100)
    nc = ctabs.compose(net, c)
    assert nc.holds and nc.joint
    # μ = 1/c = 1 is optimal; compose rescales the solver's μ to min μ_i c_i = 1 exactly
    assert nc.psi == pytest.approx(100 * c.psi, rel=1e-12, abs=0)
    assert f"{nc.psi:.4f}" == "0.1324"
    assert nc.kappa == c.kappa  # κ̄ + e^{−κ̂τ} = 0.499 + 6e-9
    assert nc.rho_gain == pytest.approx(20.0, rel=1e-12, abs=0)
    # the X̄ returned satisfies Con_1a: check with the closed-form spectrum
    Xb = nc.certificates[0].X_bar
    mu = nc.mu[0]
    lam = mu * (Xb[0, 0] * ring_eigs(100) ** 2 + 2 * Xb[0, 1] * ring_eigs(100) + Xb[1, 1])
    assert lam.max() <= 0


def test_violating_network_is_rejected_with_its_eigenvalue():
    c = cert("sound")
    w = 200.0  # 4 w² X̄11 + X̄22 > 0 for the per-subsystem X̄
    net = ctabs.Network.ring(room(), 30, weight=w)
    expected = c.X_bar11[0, 0] * (2 * w) ** 2 + c.X_bar22[0, 0]
    assert expected > 0
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, c, mu=1.0)
    assert ei.value.condition == "Con_1a"
    assert ei.value.max_eigenvalue == pytest.approx(expected, rel=1e-9)
    # the joint SDP cannot rescue it: X̄11 >= πφD² and −X̄22 <= κ̄ − πφB² bound it
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, c)
    assert ei.value.condition == "Con_1a"
    # and the sparse path rejects it too
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, c, mu=1.0, method="sparse")
    # eigsh's estimate of the (positive) eigenvalue is computed with tol = 1e-8
    assert ei.value.max_eigenvalue == pytest.approx(expected, rel=1e-6)
    nc = ctabs.compose(net, c, mu=1.0, raise_on_failure=False)
    assert not nc.holds
    with pytest.raises(ctabs.exceptions.ConditionError):
        ctabs.closeness_bound(nc, 0.5, 12, 0.0, method="kushner")


def test_joint_sdp_rescues_a_bad_per_subsystem_choice():
    # a given X̄ with a positive X̄22 fails Con_1a at μ = 1; the joint SDP finds another
    c = cert("sound", X_bar=np.diag([1e-3, 0.1]))
    net = ctabs.Network.ring(room(), 20)
    with pytest.raises(CompositionError):
        ctabs.compose(net, c, mu=1.0)
    nc = ctabs.compose(net, c)
    assert nc.holds and nc.joint


def test_identical_subsystems_equal_per_subsystem_results():
    N = 12
    shared = cert("sound")
    separate = [cert("sound") for _ in range(N)]
    # equal subsystems as different objects are one group
    net = ctabs.Network([room() for _ in range(N)], ctabs.Network.ring(room(), N).coupling)
    assert len(net.groups) == 1
    for mu in (1.0, 2.5):
        a = ctabs.compose(net, shared, mu=mu)
        b = ctabs.compose(net, separate, mu=mu)
        for nc in (a, b):
            assert nc.kappa == shared.kappa
            assert nc.psi == pytest.approx(N * mu * shared.psi, rel=1e-12, abs=0)
            rho = math.sqrt(N) * mu * shared.rho_gain
            assert nc.rho_gain == pytest.approx(rho, rel=1e-12, abs=0)
            assert nc.alpha_gain == pytest.approx(mu * shared.alpha_gain, rel=1e-12, abs=0)
        assert a.margin == pytest.approx(b.margin, rel=1e-12)
    ja = ctabs.compose(net, shared)
    jb = ctabs.compose(net, separate)
    # separate objects are separate classes of the joint SDP: their μ agree to the
    # solver's accuracy (Clarabel, 1e-8 relative), not to rounding
    assert ja.psi == pytest.approx(jb.psi, rel=1e-6, abs=0)


def test_certificate_for_another_subsystem_is_refused():
    other = ctabs.AffineSubsystem(-0.2, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)
    c = ctabs.synthesize_storage(other, TAU, X=(20, 21), X_hat=(20, 21), kappa_tilde=KT)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.compose(ctabs.Network.ring(room(), 5), c)
    names(ei, "certificates")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.compose(ctabs.Network.ring(room(), 5), [cert()] * 4)
    names(ei, "certificates")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.compose(ctabs.Network.ring(room(), 3), [cert(), cert("paper"), cert()])
    names(ei, "certificates")


@pytest.mark.parametrize("N", [1000, 5000, 200_000])
def test_sparse_check_large_ring(N):
    c = cert("sound")
    net = ctabs.Network.ring(room(), N)
    nc = ctabs.compose(net, c)  # beyond the joint-SDP size: μ = 1/c and a sparse check
    assert nc.holds and not nc.joint
    assert nc.psi == pytest.approx(N * c.psi, rel=1e-12, abs=0)
    assert nc.rho_gain == pytest.approx(math.sqrt(N) * 2.0, rel=1e-12, abs=0)
    lam_max = c.X_bar11[0, 0] * 4 + c.X_bar22[0, 0]
    assert nc.margin >= lam_max * (1 + 1e-9)  # a sound upper bound of λ_max
    ch = ctabs.compose(net, c, method="cholesky")
    assert ch.holds and ch.method in ("cholesky", "gershgorin")


def random_sym_sparse(rng, n, density):
    A = sp.random(n, n, density=density, random_state=rng, data_rvs=rng.standard_normal)
    return sp.csr_matrix(A + A.T)


@pytest.mark.parametrize("seed", range(12))
def test_cholesky_and_gershgorin_agree_with_dense(seed):
    rng = np.random.default_rng(seed)
    n = 60
    S = random_sym_sparse(rng, n, 0.05)
    lam = np.linalg.eigvalsh(S.toarray())
    shift = lam[-1] + rng.choice([-1, 1]) * rng.uniform(0.05, 1.0)
    A = sp.csr_matrix(S - shift * sp.identity(n))  # λ_max(A) = λ_max(S) − shift
    truth = lam[-1] - shift <= 0
    holds, bound, _ = ctabs.check_con_1a(A, "cholesky")
    assert holds == truth
    if holds:
        assert bound >= lam[-1] - shift
    g_holds, g_bound, _ = ctabs.check_con_1a(A, "gershgorin")
    assert g_bound >= lam[-1] - shift - 1e-12  # Gershgorin bounds λ_max from above
    if g_holds:
        assert truth
    e_holds, e_bound, _ = ctabs.check_con_1a(A, "eigh")
    assert e_holds == truth and e_bound == pytest.approx(lam[-1] - shift, abs=1e-10)


def test_con_1a_matrix_against_dense_formula():
    rng = np.random.default_rng(4)
    N = 6
    c = cert("sound")
    net = ctabs.Network.from_edges(
        [room()] * N,
        [(i, j) for i in range(N) for j in range(N) if i != j and rng.random() < 0.4],
        None,
    )
    net = ctabs.Network(
        net.subsystems, sp.csr_matrix(net.coupling.multiply(rng.normal(size=(N, N))))
    )
    mu = rng.uniform(0.5, 2.0, N)
    A = ctabs.con_1a_matrix(net, [c] * N, mu).toarray()
    M = net.coupling.toarray()
    X11 = np.diag(mu * c.X_bar11[0, 0])
    X12 = np.diag(mu * c.X_bar12[0, 0])
    X22 = np.diag(mu * c.X_bar22[0, 0])
    stacked = np.vstack([M, np.eye(N)])
    Xcmp = np.block([[X11, X12], [X12.T, X22]])  # Def_3a
    np.testing.assert_allclose(A, stacked.T @ Xcmp @ stacked, atol=1e-15)


def test_con111_and_con2a():
    N = 5
    ok = cert("sound", W_hat=(40.0, 42.0))  # ŵ_i = x̂_{i−1} + x̂_{i+1} ∈ [40, 42]
    net = ctabs.Network.ring(room(), N)
    nc = ctabs.compose(net, ok)
    assert nc.con111 is True
    small = cert("sound", W_hat=(40.0, 41.9))
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, small)
    assert ei.value.condition == "Con111"
    assert nc.to_dict()["con111"] is True
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, ok, M_hat=2 * net.coupling)
    assert ei.value.condition == "Con_2a"
    ctabs.compose(net, ok, M_hat=net.coupling.toarray())


def test_network_certificate_to_dict():
    import json

    nc = ctabs.compose(ctabs.Network.ring(room(), 100), cert("sound"))
    d = nc.to_dict()
    json.dumps(d)
    assert d["certificates"][0]["members"] == "all"
    assert d["mu"] == pytest.approx(1.0, rel=1e-12, abs=0)


def test_joint_sdp_with_matrix_blocks():
    # p = q2 = 2 per subsystem, a ring with 2×2 identity blocks, two different subsystems
    rng = np.random.default_rng(11)
    subs = []
    for _ in range(2):
        A = -np.eye(2) + 0.3 * rng.normal(size=(2, 2))
        B = np.eye(2) + 0.2 * rng.normal(size=(2, 2))
        subs.append(
            ctabs.AffineSubsystem(A, B, np.eye(2), np.eye(2), 0.1 * B, 0.2 * np.eye(2), [0, 0])
        )
    certs = [
        ctabs.synthesize_storage(s, 0.2, X=(-1, 1), X_hat=(-1, 1), kappa_tilde=6.0) for s in subs
    ]
    N = 6
    members = [subs[i % 2] for i in range(N)]
    net = ctabs.Network.from_edges(
        members, [(i, (i + 1) % N) for i in range(N)] + [((i + 1) % N, i) for i in range(N)]
    )
    nc = ctabs.compose(net, [certs[i % 2] for i in range(N)])
    assert nc.holds and nc.joint
    # Def_3a assembled densely from the returned μ and X̄
    M = net.coupling.toarray()
    X11 = sla_block([nc.mu[i] * nc.certificates[i].X_bar11 for i in range(N)])
    X12 = sla_block([nc.mu[i] * nc.certificates[i].X_bar12 for i in range(N)])
    X22 = sla_block([nc.mu[i] * nc.certificates[i].X_bar22 for i in range(N)])
    stacked = np.vstack([M, np.eye(2 * N)])
    Xcmp = np.block([[X11, X12], [X12.T, X22]])
    assert np.linalg.eigvalsh(stacked.T @ Xcmp @ stacked).max() <= 0
    # the returned X̄ still satisfy Eq_8a (with_X_bar re-verifies)
    for c in nc.classes:
        c.with_X_bar(c.X_bar)
    assert nc.alpha_gain >= 1 - 1e-12  # μ is rescaled to min μ_i c_i = 1


def sla_block(mats):
    import scipy.linalg as sla

    return sla.block_diag(*mats)


@pytest.mark.parametrize("seed", range(6))
def test_superlu_fallback_agrees_with_dense(seed, monkeypatch):
    from ctabs import _core
    from ctabs.certificates.composition import _llt

    rng = np.random.default_rng(100 + seed)
    n = 50
    S = random_sym_sparse(rng, n, 0.08)
    lam = np.linalg.eigvalsh(S.toarray())
    shift = lam[0] + rng.choice([-1, 1]) * rng.uniform(0.05, 1.0)
    B = sp.csr_matrix(S - shift * sp.identity(n))  # λ_min(B) = λ_min(S) − shift
    with_core = _llt(B)
    monkeypatch.delattr(_core, "sparse_llt_check")
    assert _llt(B) == with_core == (lam[0] - shift > 0)


def test_simulation_function_value():
    nc = ctabs.compose(ctabs.Network.ring(room(), 4), cert("sound"), mu=2.0)
    x = np.array([20.1, 20.5, 20.9, 20.0])
    xh = np.array([20.0, 20.5, 21.0, 20.2])
    assert nc.simulation_function(x, xh) == pytest.approx(
        2.0 * np.sum((x - xh) ** 2), rel=1e-12, abs=0
    )
    with pytest.raises(InvalidArgumentError) as ei:
        nc.simulation_function(x[:3], xh)
    names(ei, "x")


@pytest.mark.parametrize("kind", ["ring", "line"])
def test_gershgorin_joint_synthesis_rescues_large_networks(kind):
    c = cert("sound", X_bar=np.diag([1e-3, 0.1]))  # X̄22 > 0: fails Con_1a with μ = 1
    N = 5000
    net = getattr(ctabs.Network, kind)(room(), N)
    with pytest.raises(CompositionError):
        ctabs.compose(net, c, joint_synthesis=False)
    nc = ctabs.compose(net, c)
    assert nc.holds and nc.joint and nc.method == "gershgorin"
    Xb = nc.classes[0].X_bar
    # independent check: Gershgorin rows of z11 MᵀM + z12(M + Mᵀ) + z22 I (interior rows)
    assert 4 * abs(Xb[0, 0]) + 4 * abs(Xb[0, 1]) + Xb[1, 1] <= 0
    assert nc.psi == pytest.approx(N * c.psi, rel=1e-12, abs=0)  # μ = 1/c stays optimal
