"""Con_1a with X̄12 ≠ 0 and asymmetric couplings against the dense eigenvalue of Def_3a,
with a network that must be rejected and the negative control that drops X̄12.

Truth: ``[M; I]ᵀ X̄_cmp [M; I]`` assembled densely from ``X̄_cmp = [[X11, X12], [X21, X22]]``,
``X_ab = blockdiag(μ_i X̄_i^ab)``, ``X21 = X12ᵀ`` (Def_3a), and for circulant rings also its
closed-form spectrum. The certificates' X̄ are chosen by hand (with a nonzero X̄12) and
verified against Eq_8a by ``with_X_bar``.
"""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
import scipy.linalg as sla
from ctabs.exceptions import CompositionError

TAU, KT = 0.1, 191.8


def room(D=0.05):
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, D, 0.5, -0.005)


def cert_with_cross_term(sub, x11, x12, x22):
    """The room's sound certificate with X̄ = [[X̄11, X̄12], [X̄12ᵀ, X̄22]], X̄11 = πφDᵀM̄D + x11·I
    (Eq_8a's w-block needs at least πφDᵀM̄D)."""
    c = ctabs.synthesize_storage(
        sub, TAU, X=(20, 21), X_hat=(20, 21), kappa_tilde=KT, M_bar=1.0, kappa_bar=0.499
    )
    p = sub.p
    Lw = c.pi * c.phi * sub.D.T @ c.M_bar @ sub.D
    Xb = np.zeros((p + 1, p + 1))
    Xb[:p, :p] = Lw + x11 * np.eye(p)
    Xb[:p, p:] = np.reshape(x12, (p, 1))
    Xb[p:, :p] = Xb[:p, p:].T
    Xb[p:, p:] = x22
    return c.with_X_bar(Xb)


def dense_con_1a(M, certs, mu, drop_cross=False):
    """[M; I]ᵀ X̄_cmp [M; I] from Def_3a, densely."""
    X11 = sla.block_diag(*[m * c.X_bar11 for m, c in zip(mu, certs, strict=True)])
    X12 = sla.block_diag(*[m * c.X_bar12 for m, c in zip(mu, certs, strict=True)])
    X22 = sla.block_diag(*[m * c.X_bar22 for m, c in zip(mu, certs, strict=True)])
    if drop_cross:
        X12 = np.zeros_like(X12)
    Xcmp = np.block([[X11, X12], [X12.T, X22]])
    stacked = np.vstack([M, np.eye(M.shape[1])])
    return stacked.T @ Xcmp @ stacked


def circulant(N, w, v):
    """w on the superdiagonal, v on the subdiagonal, cyclic: an asymmetric ring."""
    S = np.roll(np.eye(N), 1, axis=1)
    return w * S + v * S.T


def circulant_spectrum(N, w, v, x11, x12, x22):
    # Fourier modes: M ↦ w e^{iθ} + v e^{−iθ}, MᵀM ↦ w² + v² + 2wv cos 2θ, M + Mᵀ ↦ 2(w+v) cos θ
    th = 2 * np.pi * np.arange(N) / N
    return x11 * (w * w + v * v + 2 * w * v * np.cos(2 * th)) + 2 * x12 * (w + v) * np.cos(th) + x22


@pytest.mark.parametrize(
    "x12,holds",
    [(0.01, True), (0.05, False)],  # +0.075 largest eigenvalue for 0.05, −0.045 for 0.01
)
def test_asymmetric_ring_with_cross_terms(x12, holds):
    N, w, v = 10, 1.0, 0.5
    c = cert_with_cross_term(room(), 0.1, x12, -0.3)
    X11, X12, X22 = c.X_bar11[0, 0], c.X_bar12[0, 0], c.X_bar22[0, 0]
    M = circulant(N, w, v)
    net = ctabs.Network([room()] * N, M)
    truth = np.linalg.eigvalsh(dense_con_1a(M, [c] * N, np.ones(N))).max()
    closed = circulant_spectrum(N, w, v, X11, X12, X22).max()
    assert truth == pytest.approx(closed, rel=1e-12, abs=0)
    assert (truth <= 0) == holds and abs(truth) > 0.04  # far from the boundary
    A = ctabs.con_1a_matrix(net, [c] * N, 1.0).toarray()
    np.testing.assert_allclose(A, dense_con_1a(M, [c] * N, np.ones(N)), rtol=0, atol=1e-15)
    for method in ("eigh", "sparse"):
        if holds:
            nc = ctabs.compose(net, c, mu=1.0, method=method)
            assert nc.holds and nc.margin >= truth - 1e-12
            if method == "eigh":
                assert nc.margin == pytest.approx(truth, rel=1e-9, abs=0)
        else:
            with pytest.raises(CompositionError) as ei:
                ctabs.compose(net, c, mu=1.0, method=method)
            assert ei.value.condition == "Con_1a"
    # negative control: without X̄12 both rings pass, so only the cross terms reject one
    dropped = np.linalg.eigvalsh(dense_con_1a(M, [c] * N, np.ones(N), drop_cross=True)).max()
    assert dropped < -0.07


def _p2_subsystem():
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, [[0.05, 0.02]], 0.5, -0.005)  # p = 2


def test_heterogeneous_blocks_random_asymmetric_coupling():
    """p = 2 and p = 1 subsystems, a random asymmetric M (rows w, columns ζ2), random μ:
    con_1a_matrix and compose's eigenvalue equal the dense Def_3a assembly; a scaling of
    the same M that must be rejected is rejected, while dropping X̄12 would accept it."""
    rng = np.random.default_rng(3)
    a = cert_with_cross_term(_p2_subsystem(), 0.1, [0.04, -0.03], -0.3)
    b = cert_with_cross_term(room(), 0.1, 0.05, -0.3)
    N = 6
    subs = [_p2_subsystem() if i % 2 == 0 else room() for i in range(N)]
    certs = [a if i % 2 == 0 else b for i in range(N)]
    P = sum(s.p for s in subs)
    M0 = rng.normal(size=(P, N)) * (rng.random((P, N)) < 0.5)
    mu = rng.uniform(0.5, 2.0, N)
    found_reject = False
    for scale in np.linspace(0.05, 1.5, 30):
        M = scale * M0
        net = ctabs.Network(subs, M)
        dense = dense_con_1a(M, certs, mu)
        truth = np.linalg.eigvalsh(dense).max()
        A = ctabs.con_1a_matrix(net, certs, mu).toarray()
        np.testing.assert_allclose(A, dense, rtol=0, atol=1e-14)
        nc = ctabs.compose(net, certs, mu=mu, method="eigh", raise_on_failure=False)
        assert nc.margin == pytest.approx(truth, rel=1e-9, abs=1e-15)
        assert nc.holds == (truth <= 0)
        dropped = np.linalg.eigvalsh(dense_con_1a(M, certs, mu, drop_cross=True)).max()
        if truth > 1e-3 and dropped < -1e-3:
            found_reject = True
            with pytest.raises(CompositionError):
                ctabs.compose(net, certs, mu=mu)
            with pytest.raises(CompositionError):
                ctabs.compose(net, certs, mu=mu, method="sparse")
    assert found_reject  # the negative control was exercised


def test_joint_synthesis_on_an_asymmetric_ring_is_verified_densely():
    """compose(mu=None) re-chooses μ and X̄ (X̄12 free): its answer meets Def_3a densely."""
    N = 8
    M = circulant(N, 1.0, 0.5)
    net = ctabs.Network([room()] * N, M)
    nc = ctabs.compose(net, cert_with_cross_term(room(), 0.1, 0.05, -0.3))
    assert nc.holds and nc.joint
    lam = np.linalg.eigvalsh(dense_con_1a(M, nc.certificates, nc.mu)).max()
    assert lam <= 0
    for c in nc.classes:
        c.with_X_bar(c.X_bar)  # Eq_8a re-verified for the returned X̄


@pytest.mark.parametrize("seed", range(3))
def test_con_1a_verdict_at_the_boundary(seed):
    """The checks' only slack is rounding: a matrix whose largest eigenvalue is +1e-9·‖A‖∞
    is rejected by every method, one at −1e-9·‖A‖∞ is accepted by the dense check (the
    sparse Cholesky keeps its stated 1e-8 margin and may refuse it). A tolerance that
    accepts a positive eigenvalue 1e6× above rounding fails here."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    n = 40
    S = sp.random(n, n, density=0.1, random_state=rng, data_rvs=rng.standard_normal)
    S = (S + S.T).toarray()
    norm_inf = np.abs(S).sum(axis=1).max()
    top = np.linalg.eigvalsh(S)[-1]
    for sign, holds in ((1.0, False), (-1.0, True)):
        A = sp.csr_matrix(S - (top - sign * 1e-9 * norm_inf) * np.eye(n))
        lam = np.linalg.eigvalsh(A.toarray())[-1]
        assert np.sign(lam) == sign
        ok, bound, _ = ctabs.check_con_1a(A, "eigh")
        # λ = ±1e-9‖A‖∞ and LAPACK's error is ~n·u·‖A‖ ≈ 1e-14‖A‖: 1e-4 relative covers it
        assert ok == holds and bound == pytest.approx(lam, rel=1e-4, abs=0)
        if not holds:
            for method in ("cholesky", "gershgorin", "auto"):
                assert not ctabs.check_con_1a(A, method)[0], method


def test_con111_with_negative_couplings():
    """ŵ_i = −x̂_j: the image of X̂ = [20, 21] is [−21, −20]. Ŵ = [−21, −20] holds; a box
    0.1 short must be refused (an interval radius taken with signed M would accept it)."""
    M = np.array([[0.0, -1.0], [-1.0, 0.0]])
    net = ctabs.Network([room(), room()], M)

    def cert(W):
        return ctabs.synthesize_storage(
            room(), TAU, X=(20, 21), X_hat=(20, 21), kappa_tilde=KT, M_bar=1.0, W_hat=W
        )

    assert ctabs.compose(net, cert((-21.0, -20.0)), mu=1.0).con111 is True
    with pytest.raises(CompositionError) as ei:
        ctabs.compose(net, cert((-20.9, -20.0)), mu=1.0)
    assert ei.value.condition == "Con111"
