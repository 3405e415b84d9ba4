"""The exact-law closeness bounds (docs/exact-law.md) against independent truths.

The truth is built here without ``ctabs.certificates.exact``: Φ, Γ from ``scipy.linalg.expm`` and a
quadrature of ``e^{A_K s}``, Σ from Van Loan's block exponential (accurate for the
moderate gains used here), the network operator assembled densely, and 10^5 Monte Carlo
samples of the recursion ``e(k+1) = Φe(k) + Γb + u(k) + h(k)`` with a bounded ``u`` at
the edge of what the bound allows. Every bound must be at least the lower end of the
99.9 % Clopper–Pearson interval of the sampled probability.

Power: ε is chosen where the sampled probability is about 0.1 (interval ends far from 0
and 1), so with 10^5 samples the interval's half-width is about 0.003: any bound 2×
too small (0.05 against 0.1) is caught, and the sized negative controls (Σ halved, the
bounded part dropped) are asserted to fail the same check.
"""

from __future__ import annotations

import dataclasses
import functools

import ctabs
import numpy as np
import pytest
import scipy.linalg as sla
from ctabs.certificates import exact
from ctabs.certificates.closeness import Closeness
from ctabs.exceptions import CtabsError, InvalidArgumentError
from scipy.integrate import quad_vec
from scipy.stats import binomtest

SAMPLES = 100_000
CONF = 0.999


def cp_interval(k: int, n: int, conf: float = CONF) -> tuple[float, float]:
    ci = binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
    return float(ci.low), float(ci.high)


# ----------------------------------------------------------------------------- truth


def truth_blocks(cert):
    """Φ_i, Γ_i, Σ_i of one certificate, independently of ctabs.certificates.exact."""
    s = cert.subsystem
    n = s.n
    A_K = s.A + s.B @ cert.K
    tau = cert.tau
    E = sla.expm(A_K * tau)
    Gamma = quad_vec(lambda t: sla.expm(A_K * t), 0.0, tau, epsabs=1e-14, epsrel=1e-12)[0]
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -A_K
    vl[:n, n:] = s.G @ s.G.T
    vl[n:, n:] = A_K.T
    F = sla.expm(vl * tau)
    Sigma = F[n:, n:].T @ F[:n, n:]
    Sigma = 0.5 * (Sigma + Sigma.T)
    return E + Gamma @ s.B @ cert.F, Gamma, Sigma


def truth_network(nc):
    """Dense Φ, Γb, blockdiag Σ_h, C1 of the network."""
    certs = nc.certificates
    net = nc.network
    blocks = [truth_blocks(c) for c in certs]
    n = [c.subsystem.n for c in certs]
    off = np.concatenate([[0], np.cumsum(n)])
    N = len(certs)
    Phi = sla.block_diag(*[b[0] for b in blocks])
    GD = np.zeros((off[-1], int(net.p_offsets[-1])))
    C2 = np.zeros((int(net.q2_offsets[-1]), off[-1]))
    for i, c in enumerate(certs):
        GD[off[i] : off[i + 1], net.p_offsets[i] : net.p_offsets[i + 1]] = (
            blocks[i][1] @ c.subsystem.D
        )
        C2[net.q2_offsets[i] : net.q2_offsets[i + 1], off[i] : off[i + 1]] = c.subsystem.C2
    Phi = Phi + GD @ net.coupling.toarray() @ C2
    gb = np.concatenate([blocks[i][1] @ certs[i].subsystem.b for i in range(N)])
    Sh = sla.block_diag(
        *[
            blocks[i][2] + certs[i].P @ certs[i].R_tilde @ certs[i].R_tilde.T @ certs[i].P.T
            for i in range(N)
        ]
    )
    C1 = sla.block_diag(*[c.subsystem.C1 for c in certs])
    return Phi, gb, Sh, C1, off


def sample_sup(nc, T, e0, u_const, seed, samples=SAMPLES, q_half=None):
    """Sup over k = 1..T of the ∞-norm and 2-norm of C1 e_k for samples of the recursion,
    with u(k) = u_const + a uniform quantization error in [−q_half, q_half]."""
    Phi, gb, Sh, C1, off = truth_network(nc)
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(Sh + 1e-300 * np.eye(Sh.shape[0]))
    n = Phi.shape[0]
    sup_inf = np.zeros(samples)
    sup_2 = np.zeros(samples)
    chunk = 20_000
    for s0 in range(0, samples, chunk):
        m = min(chunk, samples - s0)
        e = np.tile(e0, (m, 1))
        si, s2 = np.zeros(m), np.zeros(m)
        for _ in range(T):
            u = np.tile(u_const, (m, 1))
            if q_half is not None:
                u = u + rng.uniform(-1, 1, size=(m, n)) * q_half
            e = e @ Phi.T + gb + u + rng.standard_normal((m, n)) @ L.T
            y = e @ C1.T
            si = np.maximum(si, np.abs(y).max(axis=1))
            s2 = np.maximum(s2, np.linalg.norm(y, axis=1))
        sup_inf[s0 : s0 + m] = si
        sup_2[s0 : s0 + m] = s2
    return sup_inf, sup_2


# ----------------------------------------------------------------------------- models


def room():
    return ctabs.AffineSubsystem(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)


def case_study(N, mode="sound"):
    box = ([20.0], [21.0])
    cert = ctabs.synthesize_storage(
        room(),
        0.1,
        X=box,
        X_hat=box,
        kappa_tilde=191.8,
        pi=1.0,
        kappa_bar=0.499,
        M_bar=1.0,
        P=1.0,
        F=1.0,
        mode=mode,
    )
    return ctabs.compose(ctabs.Network.ring(room(), N), [cert] * N)


RANDOM_CASES = {
    # name: (dimensions of the subsystems, coupling weight, κ̃, F)
    "1d-2d-3d-ring": ((1, 2, 3, 2, 1), 0.4, 8.0, "I"),
    "2d-line-stiff": ((2, 2, 2, 2), 0.3, 40.0, "I"),
    "3d-F0": ((3, 1, 3), 0.5, 6.0, "0"),
}


def random_network(name, rng_seed=0, R_tilde=0.0):
    dims, weight, kt, Fk = RANDOM_CASES[name]
    rng = np.random.default_rng(rng_seed + len(name))
    subs, certs = [], []
    for n in dims:
        A = rng.normal(0, 0.6, (n, n))
        s = ctabs.AffineSubsystem(
            A=A,
            B=np.eye(n),
            C1=np.eye(n),
            C2=rng.normal(0, 1, (1, n)),
            D=rng.normal(0, 0.5, (n, 1)),
            G=rng.normal(0, 0.25, (n, n)),
            b=rng.normal(0, 0.02, n),
        )
        subs.append(s)
        box = ([-5.0] * n, [5.0] * n)
        F = np.eye(n) if Fk == "I" else np.zeros((n, n))
        certs.append(
            ctabs.synthesize_storage(
                s,
                0.1,
                X=box,
                X_hat=box,
                kappa_tilde=kt,
                F=F,
                R_tilde=R_tilde * np.eye(n) if R_tilde else None,
            )
        )
    N = len(dims)
    M = np.zeros((N, N))
    for i in range(N):
        M[i, (i + 1) % N] = weight
        M[i, (i - 1) % N] = -0.5 * weight
    net = ctabs.Network(subs, M)
    return ctabs.compose(net, certs)


# ----------------------------------------------------------------------------- tests


def test_subsystem_law_matches_independent_integrals():
    nc = random_network("1d-2d-3d-ring")
    for c in nc.classes:
        law = exact.subsystem_error_law(c)
        Phi, Gamma, Sigma = truth_blocks(c)
        assert np.allclose(law.Phi, Phi, rtol=1e-10, atol=1e-13)
        assert np.allclose(law.Gamma, Gamma, rtol=1e-10, atol=1e-13)
        # Σ must not be below the truth (rounding margin only above)
        assert np.allclose(law.Sigma, Sigma, rtol=1e-9, atol=1e-14)
        assert np.linalg.eigvalsh(law.Sigma - Sigma).min() >= -1e-14 * np.abs(Sigma).max()


def test_case_study_sigma_and_kappa_d():
    """The case study (docs/exact-law.md): Σ_i = 1.3034e-3, κ_d ≈ 4.0e-5 (N = 100)."""
    nc = case_study(100)
    law = nc.error_law
    assert law.laws[0].Sigma[0, 0] == pytest.approx(1.3034e-3, rel=1e-4)
    Phi, _, _, _, _ = truth_network(nc)
    dc = law.discrete
    Mh = np.sqrt(dc.mu * nc.certificates[0].M_bar[0, 0])
    true = np.linalg.norm(Mh[:, None] * Phi / Mh[None, :], 2) ** 2
    assert true <= nc.kappa_d
    assert nc.kappa_d == pytest.approx(4.06e-5, rel=0.02)


def test_stiff_gain_sigma_is_accurate():
    """A_K τ ≈ −1457: the Lyapunov form stays exact where Van Loan's block exponential
    (which holds e^{−A_K τ}) loses all accuracy. Scalar closed form:
    Σ = G²(e^{2aτ} − 1)/(2a)."""
    s = ctabs.AffineSubsystem(A=-1.0, B=1.0, C1=1.0, C2=1.0, D=0.0, G=0.7, b=0.0)
    cert = ctabs.synthesize_storage(
        s, 0.1, X=([-1], [1]), X_hat=([-1], [1]), K=-14569.0, kappa_tilde=100.0
    )
    a = -1.0 - 14569.0
    law = exact.subsystem_error_law(cert)
    closed = 0.49 * np.expm1(2 * a * 0.1) / (2 * a)
    assert law.Sigma[0, 0] == pytest.approx(closed, rel=1e-12)
    assert law.Sigma[0, 0] >= closed


@pytest.mark.parametrize("norm", ["inf", "2"])
def test_case_study_bounds_hold_and_are_tight(norm):
    """N = 100, ε where the sampled probability is ~1e-2: the bound holds and is within
    2.5× (∞-norm; the 2-norm χ² bound within 2.5× too, it is exact for identical
    decoupled blocks)."""
    nc = case_study(100)
    T = 12
    sup_inf, sup_2 = sample_sup(nc, T, np.zeros(100), np.zeros(100), seed=1)
    sup = sup_inf if norm == "inf" else sup_2
    eps = float(np.quantile(sup, 0.99))
    k = int(np.sum(sup >= eps))
    lo, hi = cp_interval(k, SAMPLES)
    assert 0 < lo and hi < 1  # non-degenerate
    b = ctabs.closeness_bound(nc, eps, T, 0.0, method="gaussian", norm=norm)
    assert b >= lo
    assert b <= 2.5 * hi
    # the corrected Kushner bound is vacuous here, the paper's violates the truth
    assert ctabs.closeness_bound(nc, eps, T, 0.0, method="kushner") == 1.0


def test_spec_reference_numbers():
    nc = case_study(100)
    b2 = ctabs.closeness_bound(nc, 0.5, 12, 0.0, method="gaussian", norm="2")
    assert 1e-7 < b2 <= 1.3e-6 * 1.05
    assert ctabs.closeness_bound(nc, 0.5, 12, 0.0, method="gaussian", norm="inf") < 1e-30
    assert ctabs.closeness_bound(nc, 0.5, 12, 0.0) == pytest.approx(b2, rel=0, abs=0)


def test_paper_mode_negative_control_fails_the_check():
    """The paper's constants (Kushner with its printed ψ) claim P(far) ≤ 8.8e-7-scale at
    ε = 0.4 where the exact law leaves ε in about half the runs: the same check rejects
    them. Paper-mode certificates refuse the exact-law method."""
    nc_s = case_study(10)
    nc_p = case_study(10, mode="paper")
    sup_inf, sup_2 = sample_sup(nc_s, 12, np.zeros(10), np.zeros(10), seed=2, samples=20_000)
    eps = float(np.quantile(sup_2, 0.9))
    lo, _ = cp_interval(int(np.sum(sup_2 >= eps)), sup_2.size)
    assert ctabs.closeness_bound(nc_p, eps, 12, 0.0) < lo
    assert ctabs.closeness_bound(nc_s, eps, 12, 0.0, method="gaussian", norm="2") >= lo
    with pytest.raises(InvalidArgumentError, match="method"):
        ctabs.closeness_bound(nc_p, eps, 12, 0.0, method="gaussian")


def _halved(cl: Closeness) -> tuple[exact.Moments, exact.ErrorLaw]:
    """The moments with Σ_h halved: a deliberately unsound variant."""
    law = cl.law
    laws = [dataclasses.replace(lw, Sigma_h=0.5 * lw.Sigma_h) for lw in law.laws]
    bad = dataclasses.replace(law, laws=laws, sigma_h_diag=0.5 * law.sigma_h_diag, _discrete=None)
    cl.moments  # noqa: B018 - computes the default η
    return exact.moments(bad, cl.horizon, cl.nu_sub, cl.e0, cl._eta), bad


T_RANDOM = 8
QUANTILE = {"inf": 0.9, "2": 0.99}
"""Where the checks compare: P(far) ≈ 0.1 (∞) and ≈ 0.01 (2-norm, whose per-instant
χ² tails are looser at moderate levels); with 10^5 samples the 99.9 % interval's lower
end is ≥ 0.097 resp. 0.0089, so a bound at half the truth is caught."""


@functools.cache
def _mc(name: str, nu: float, quant: bool) -> tuple:
    """Samples of the recursion of a random network: ν̂_i at its norm bound ν along each
    subsystem's first axis, q uniform in ±η/2 when ``quant``, e0 fixed."""
    nc = random_network(name)
    law = nc.error_law
    n = law.n
    e0 = np.random.default_rng(7).normal(0, 0.05, n)
    eta = np.full(n, 0.01) if quant else np.zeros(n)
    u = np.zeros(n)
    u[law.n_off[:-1]] = -nu
    sup_inf, sup_2 = sample_sup(nc, T_RANDOM, e0, u, seed=3, q_half=eta / 2 if quant else None)
    return nc, e0, eta, {"inf": sup_inf, "2": sup_2}


def _compare(nc, e0, eta, nu, sup, norm):
    eps = float(np.quantile(sup, QUANTILE[norm]))
    lo, hi = cp_interval(int(np.sum(sup >= eps)), sup.size)
    assert 0 < lo and hi < 1  # the compared point is not degenerate
    cl = Closeness(nc, T_RANDOM, np.full(nc.n_subsystems, nu), e0=e0, eta=eta)
    return cl, eps, lo


@pytest.mark.parametrize("name", list(RANDOM_CASES))
@pytest.mark.parametrize("norm", ["inf", "2"])
def test_random_networks_against_the_exact_law(name, norm):
    """Heterogeneous coupled networks (dimensions 1–3), a nonzero initial error: the
    bound holds with ν̂ at its bound and quantization; on the purely Gaussian error the
    same check rejects Σ halved; where the bounded part matters, it rejects dropping it."""
    nc, e0, eta, sups = _mc(name, 0.02, True)
    cl, eps, lo = _compare(nc, e0, eta, 0.02, sups[norm], norm)
    b = cl.bound(eps, "gaussian", norm)
    assert lo <= b < 1
    # purely Gaussian (ν̂ = 0, no quantization): sound, and Σ/2 is caught
    nc, e0, eta, sups = _mc(name, 0.0, False)
    cl, eps, lo = _compare(nc, e0, eta, 0.0, sups[norm], norm)
    assert lo <= cl.bound(eps, "gaussian", norm) < 1
    mo_bad, law_bad = _halved(cl)
    assert exact.gaussian_bound(law_bad, mo_bad, eps, norm) < lo
    # a large ν̂: the bound holds, and without the bounded part it would not
    nc, e0, eta, sups = _mc(name, 0.1, True)
    cl, eps, lo = _compare(nc, e0, eta, 0.1, sups[norm], norm)
    assert cl.bound(eps, "gaussian", norm) >= lo
    cl0 = Closeness(nc, T_RANDOM, 0.0, e0=e0, eta=np.zeros_like(eta))
    assert cl0.bound(eps, "gaussian", norm) < lo


def test_kappa_d_against_eigenvalues():
    """κ_d ≥ ‖M^{1/2} Φ M^{-1/2}‖² (the exact discrete contraction in the certificate's
    norm) on small heterogeneous networks."""
    for name in RANDOM_CASES:
        nc = random_network(name)
        law = nc.error_law
        dc = law.discrete
        Phi, _, _, _, off = truth_network(nc)
        Mb = sla.block_diag(*[dc.mu[i] * c.M_bar for i, c in enumerate(nc.certificates)])
        R = sla.sqrtm(Mb).real
        true = np.linalg.norm(R @ Phi @ np.linalg.inv(R), 2) ** 2
        assert true <= dc.kappa_d * (1 + 1e-9)


def test_elementwise_recursion_dominates_exact_moments(monkeypatch):
    """The O(T·nnz) recursions (large networks) bound the exact standard deviations and
    the exact worst case of the bounded part, coordinate by coordinate."""
    nc = random_network("1d-2d-3d-ring")
    law = nc.error_law
    T = 8
    nu = np.full(nc.n_subsystems, 0.02)
    eta = np.full(law.n, 0.01)
    e0 = np.zeros(law.n)
    dense = exact.moments(law, T, nu, e0, eta)
    monkeypatch.setattr(exact, "DENSE_LIMIT", 0)
    elem = exact.moments(law, T, nu, e0, eta)
    assert dense.dense and not elem.dense
    Phi, gb, Sh, C1, _ = truth_network(nc)
    S = np.zeros_like(Phi)
    for k in range(1, T + 1):
        S = Phi @ S @ Phi.T + Sh
        sd = np.sqrt(np.diag(C1 @ S @ C1.T))
        assert np.all(elem.s[k] >= sd * (1 - 1e-12))
        assert dense.s[k] == pytest.approx(sd, rel=1e-9)
        assert np.all(elem.b[k] >= dense.b[k] * (1 - 1e-12))
    for norm in ("inf", "2"):
        for eps in (0.2, 0.5):
            assert exact.gaussian_bound(law, elem, eps, norm) >= exact.gaussian_bound(
                law, dense, eps, norm
            ) * (1 - 1e-12)


def test_numeric_norm_spellings():
    nc = case_study(10)
    for a, b in ((2, "2"), (np.inf, "inf")):
        assert ctabs.closeness_bound(nc, 0.3, 12, 0.0, norm=a) == ctabs.closeness_bound(
            nc, 0.3, 12, 0.0, norm=b
        )


def test_best_is_the_smallest_and_inf_below_two():
    nc = random_network("2d-line-stiff")
    for eps in (0.1, 0.3, 1.0):
        g2 = ctabs.closeness_bound(nc, eps, 10, 0.01, method="gaussian", norm="2")
        gi = ctabs.closeness_bound(nc, eps, 10, 0.01, method="gaussian", norm="inf")
        ku = ctabs.closeness_bound(nc, eps, 10, 0.01, method="kushner")
        assert ctabs.closeness_bound(nc, eps, 10, 0.01) == min(g2, ku)
        assert ctabs.closeness_bound(nc, eps, 10, 0.01, norm="inf") == min(g2, gi, ku)


def test_epsilon_for_confidence_per_method():
    nc = case_study(100)
    for method, norm in (("gaussian", "inf"), ("gaussian", "2"), ("kushner", "2")):
        e = ctabs.epsilon_for_confidence(nc, 0.9, 12, 0.0, method=method, norm=norm)
        assert ctabs.closeness_bound(nc, e, 12, 0.0, method=method, norm=norm) <= 0.1
        assert ctabs.closeness_bound(nc, e * (1 - 1e-6), 12, 0.0, method=method, norm=norm) > 0.1


def test_v0_without_e0_falls_back_to_kushner():
    nc = case_study(10)
    assert ctabs.closeness_bound(nc, 3.0, 12, 0.0, V0=0.5) == ctabs.closeness_bound(
        nc, 3.0, 12, 0.0, V0=0.5, method="kushner"
    )
    with pytest.raises(InvalidArgumentError, match="e0"):
        ctabs.closeness_bound(nc, 3.0, 12, 0.0, V0=0.5, method="gaussian")


@pytest.mark.parametrize(
    "kwargs, argument",
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": -1.0}, "eps"),
        ({"eps": float("nan")}, "eps"),
        ({"method": "bogus"}, "method"),
        ({"norm": "1"}, "norm"),
        ({"norm": 1}, "norm"),
        ({"norm": True}, "norm"),
        ({"e0": np.zeros(3)}, "e0"),
        ({"e0": "x"}, "e0"),
        ({"nu_hat_sup": np.zeros(4)}, "nu_hat_sup"),
        ({"nu_hat_sup": -1.0}, "nu_hat_sup"),
        ({"eta": np.zeros(7)}, "eta"),
    ],
)
def test_bad_input_names_the_argument(kwargs, argument):
    nc = case_study(10)
    args = {"eps": 0.5, "horizon": 12, "nu_hat_sup": 0.0, "method": "gaussian"}
    args.update(kwargs)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.closeness_bound(nc, **args)
    assert ei.value.argument == argument or argument in str(ei.value)
    assert argument in str(ei.value)


def test_certificate_without_the_needed_data():
    with pytest.raises(CtabsError, match="NetworkCertificate"):
        ctabs.closeness_bound(object(), 0.5, 12, 0.0, method="gaussian")


def test_block_recursion_is_exact_within_rotating_subsystems(monkeypatch):
    """Large networks use block recursions: within a subsystem whose closed loop rotates,
    the elementwise triangle inequality compounds (|Φ_ii| has row sums above 1) while
    the block covariance bound stays exact up to the weak coupling."""
    nc = _rotating_network()
    law = nc.error_law
    T = 10
    nu, eta, e0 = np.zeros(6), np.zeros(12), np.zeros(12)
    dense = exact.moments(law, T, nu, e0, eta)
    monkeypatch.setattr(exact, "DENSE_LIMIT", 0)
    large = exact.moments(law, T, nu, e0, eta)
    absPhi = abs(law.Phi)
    sig = np.zeros(law.n)
    for _ in range(T):
        sig = np.sqrt((absPhi @ sig) ** 2 + law.sigma_h_diag)
    elementwise = abs(law.C1) @ sig
    assert np.all(large.s[T] >= dense.s[T] * (1 - 1e-12))  # sound
    assert np.all(large.s[T] <= 1.05 * dense.s[T])  # and tight
    assert np.all(elementwise >= 1.5 * dense.s[T])  # where the entrywise bound is not


def _rotating_network(R_tilde: float = 0.0):
    """Six weakly coupled 2-D subsystems whose closed loops rotate (|Φ_ii| has row sums
    above 1 while Φ_ii contracts): the entrywise triangle inequality is loose there."""
    w = 12.0
    subs, certs = [], []
    for _ in range(6):
        s = ctabs.AffineSubsystem(
            A=[[0.0, w], [-w, 0.0]],
            B=np.eye(2),
            C1=np.eye(2),
            C2=[[1.0, 0.0]],
            D=[[0.01], [0.0]],
            G=0.2 * np.eye(2),
            b=[0.0, 0.0],
        )
        subs.append(s)
        box = ([-5.0, -5.0], [5.0, 5.0])
        rt = R_tilde * np.eye(2) if R_tilde else None
        certs.append(
            ctabs.synthesize_storage(s, 0.1, X=box, X_hat=box, kappa_tilde=4.0, R_tilde=rt)
        )
    M = np.roll(np.eye(6), 1, axis=1) * 0.1
    return ctabs.compose(ctabs.Network(subs, M), certs)


def test_error_budget_is_what_the_bound_propagates():
    """The error budget on the dense path against an independent dense computation
    (``truth_network``): each noise's output variance Σ_m diag(C1 Φ^m Σ Φ^mᵀ C1ᵀ), and the
    bounded ν̂ line as the worst case over input sequences in the box |u_j| ≤ ‖P_j‖ ν̂,
    realized by the sign-aligned sequence; the total the bound uses is at least the worst
    case over the inputs' own balls ‖ν̂_i‖₂ ≤ ν_i (realized too). The premise: on these
    rotating subsystems the entrywise propagation (|C1| |Φ|^m, what the budget used
    before) is ≥ 1.5× both truths, so a budget propagated that way fails the check."""
    nc = _rotating_network(R_tilde=0.05)
    law = nc.error_law
    T = 10
    N, n = 6, 12
    nu = np.full(N, 0.03)
    mo = exact.moments(law, T, nu, np.zeros(n), np.zeros(n))
    assert mo.dense
    bud = exact.error_budget(law, mo, nu, np.zeros(n))
    Phi, _, _, C1, off = truth_network(nc)
    certs = nc.certificates
    Sc = sla.block_diag(*[truth_blocks(c)[2] for c in certs])
    Sa = sla.block_diag(*[c.P @ c.R_tilde @ c.R_tilde.T @ c.P.T for c in certs])
    box = np.concatenate([nu[i] * np.linalg.norm(c.P, axis=1) for i, c in enumerate(certs)])

    def out_sd(S_step):
        S = np.zeros((n, n))
        for _ in range(T):
            S = Phi @ S @ Phi.T + S_step
        return float(np.sqrt(np.diag(C1 @ S @ C1.T).max()))

    # Σ comes from an independent quadrature (rtol 1e-9 in the test above): 1e-7 here
    assert bud["noise_sd_concrete"] == pytest.approx(out_sd(Sc), rel=1e-7)
    assert bud["noise_sd_abstraction"] == pytest.approx(out_sd(Sa), rel=1e-7)
    assert bud["noise_sd_total"] >= out_sd(Sc + Sa) * (1 - 1e-9)
    # worst cases of (C1 e_T)_j, realized: u_m = P ν̂_m with ν̂_m aligned with row j of
    # C1 Φ^(T-1-m) P, over the box (|u_j| ≤ ‖P_j‖ ν, the line's set) and over the balls
    # ‖ν̂_m,i‖₂ ≤ ν_i (the inputs' own set, inside the box)
    P = sla.block_diag(*[c.P for c in certs])
    worst_box = worst_ball = 0.0
    for j in range(C1.shape[0]):
        e_box, e_ball = np.zeros(n), np.zeros(n)
        for k in range(T):
            row = C1[j] @ np.linalg.matrix_power(Phi, T - 1 - k)
            rp = row @ P
            v = np.zeros(n)
            for i in range(N):
                blk = rp[off[i] : off[i + 1]]
                if np.any(blk):
                    v[off[i] : off[i + 1]] = nu[i] * blk / np.linalg.norm(blk)
            e_box = Phi @ e_box + box * np.sign(row)
            e_ball = Phi @ e_ball + P @ v
        worst_box = max(worst_box, float(C1[j] @ e_box))
        worst_ball = max(worst_ball, float(C1[j] @ e_ball))
    assert bud["bounded_nu_hat"] == pytest.approx(worst_box, rel=1e-7)
    assert bud["bounded_w_hat"] == 0.0 and bud["bounded_quantization"] == 0.0
    # what the bound uses holds the inputs' worst case and is at most the sum of the lines
    assert worst_ball * (1 - 1e-9) <= bud["bounded_total"] <= bud["bounded_nu_hat"] * (1 + 1e-12)
    # the premise: the entrywise propagation is far above both truths
    absPhi, absC1 = np.abs(Phi), np.abs(C1)
    beta, sig = np.zeros(n), np.zeros(n)
    for _ in range(T):
        beta = absPhi @ beta + box
        sig = np.sqrt((absPhi @ sig) ** 2 + np.diag(Sc))
    assert (absC1 @ beta).max() >= 1.5 * worst_box
    assert (absC1 @ sig).max() >= 1.5 * out_sd(Sc)


def test_advice_uses_what_the_bound_uses():
    """The advice compares ε with the bounded part the bound uses, not the sum of the
    lines: with ε between the two, it must not call the bounded part too large."""
    from ctabs.app.pipeline import _advice

    nc = _rotating_network()
    law = nc.error_law
    T, n = 10, 12
    nu = np.full(6, 0.03)
    eta = np.full(n, 0.02)
    mo = exact.moments(law, T, nu, np.zeros(n), eta)
    bud = exact.error_budget(law, mo, nu, eta)
    lines = bud["bounded_nu_hat"] + bud["bounded_quantization"] + bud["deterministic_b_and_e0"]
    assert bud["bounded_total"] < 0.95 * lines
    eps = 0.5 * (bud["bounded_total"] + lines)
    advice, _ = _advice(bud, eps)
    assert not any("bounded part of the error reaches" in a for a in advice)
    advice, _ = _advice(bud, 0.9 * bud["bounded_total"])
    assert any("bounded part of the error reaches" in a for a in advice)


# ------------------------------------------------------------- term-isolating checks
#
# A scalar subsystem with slow, positive Φ (κ̃τ ≈ 0.4) and one bounded source at a time,
# realized at its worst case (constant, sign-aligned): there the bound of every route is
# nearly exact, so each term of the bounded part and the drift is necessary — the same
# check with that term dropped must fail. Power: 10^5 samples, ε at the 0.9 quantile
# (interval ends ≈ 0.098/0.102), the dropped-term bound falls below 0.098.

SOURCES = {
    # name: (b, ν bound, η (cell width), D̃, Ŵ corner)
    "drift b": (0.6, 0.0, 0.0, 0.0),
    "input nu_hat": (0.0, 0.08, 0.0, 0.0),
    "quantization q": (0.0, 0.0, 0.16, 0.0),
    "internal w_hat": (0.0, 0.0, 0.0, 0.08),
}


def _scalar(b: float, dt: float):
    s = ctabs.AffineSubsystem(A=-0.5, B=1.0, C1=1.0, C2=1.0, D=0.0, G=0.3, b=b)
    box = ([-10.0], [10.0])
    kw = {"D_tilde": [[dt]], "W_hat": ([-1.0], [1.0])} if dt else {}
    cert = ctabs.synthesize_storage(s, 0.1, X=box, X_hat=box, K=-1.5, kappa_tilde=3.0, F=0.0, **kw)
    return ctabs.compose(ctabs.Network([s], np.zeros((1, 1))), cert)


@pytest.mark.parametrize("source", list(SOURCES))
@pytest.mark.parametrize("route", ["dense", "large"])
@pytest.mark.parametrize("norm", ["inf", "2"])
def test_each_bounded_term_is_needed(source, route, norm, monkeypatch):
    b, nu, eta, dt = SOURCES[source]
    nc = _scalar(b, dt)
    T = 10
    # worst case: every source pushes the error up by its full size, every step
    u = np.array([nu + eta / 2 + dt * 1.0])
    sup_inf, sup_2 = sample_sup(nc, T, np.zeros(1), u, seed=11)
    sup = sup_inf if norm == "inf" else sup_2
    eps = float(np.quantile(sup, 0.9))
    lo, hi = cp_interval(int(np.sum(sup >= eps)), SAMPLES)
    assert 0.05 < lo and hi < 0.2
    if route == "large":
        monkeypatch.setattr(exact, "DENSE_LIMIT", 0)
    cl = Closeness(nc, T, nu, e0=np.zeros(1), eta=np.full(1, eta))
    law = cl.law
    mo = exact.moments(law, T, cl.nu_sub, cl.e0, np.full(1, eta))
    assert lo <= exact.gaussian_bound(law, mo, eps, norm) < 1
    # the same bound with this source dropped
    if source == "drift b":
        bad = dataclasses.replace(law, gamma_b=np.zeros(1), _discrete=None)
        mo0 = exact.moments(bad, T, cl.nu_sub, cl.e0, np.full(1, eta))
        b0 = exact.gaussian_bound(bad, mo0, eps, norm)
    elif source == "internal w_hat":
        nc0 = _scalar(b, 0.0)
        b0 = Closeness(nc0, T, nu, e0=np.zeros(1), eta=np.full(1, eta)).bound(eps, "gaussian", norm)
    else:
        b0 = Closeness(nc, T, 0.0, e0=np.zeros(1), eta=np.zeros(1)).bound(eps, "gaussian", norm)
    assert b0 < lo
