"""Reduced-order abstractions: a rectangular P (n × n̂) and P = "auto".

Independent truths: closed forms (a double integrator's P = [1; 0], the identity for a
fully actuated drift), systems built with a known null space of (I − BB⁺)A, numpy's
``matrix_rank``/``pinv`` for the rank, and Monte Carlo simulations of the concrete closed
loop with Clopper–Pearson intervals for the closeness and end-to-end bounds.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import ctabs
import numpy as np
import pytest
from ctabs.app.modelfile import parse_model
from ctabs.certificates.storage import abstracted_directions, con2_basis
from ctabs.exceptions import ConditionError, InvalidArgumentError, ModelFileError
from ctabs.simulation.stats import clopper_pearson

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "double_integrators4.toml"

DI_A = np.array([[0.0, 1.0], [-0.4, -0.2]])
DI_B = np.array([[0.0], [1.0]])


def cart(D=((0.0,), (0.2,))):
    return ctabs.AffineSubsystem(
        A=DI_A, B=DI_B, C1=[[1.0, 0.0]], C2=[[1.0, 0.0]], D=np.array(D), G=[[0.0], [0.05]]
    )


def cert_of(sub, P="auto", X_hat=([-1.0], [1.0]), **kw):
    kw.setdefault("k_max", 30.0)
    return ctabs.synthesize_storage(
        sub, 0.2, X=([-1.0, -2.0], [1.0, 2.0]), X_hat=X_hat, P=P, F=np.zeros((1, 2)), **kw
    )


# --------------------------------------------------------------------------- P = "auto"


def test_auto_P_of_double_integrators_is_the_position():
    # (I − BB⁺)A = [[0, 1], [0, 0]] whatever the spring and damping: its null space is
    # the position axis, and the abstracted-away direction is the velocity
    for a, c in ((0.0, 0.0), (-0.4, -0.2), (3.0, 1.5)):
        P, comp = con2_basis([[0.0, 1.0], [a, c]], [[0.0], [2.0]])
        assert np.array_equal(P, [[1.0], [0.0]])
        assert np.array_equal(comp, [[0.0], [1.0]])
    cert = cert_of(cart())
    assert cert.P_source == "auto" and cert.n_hat == 1
    # Con_2 in closed form: A P = [0; −0.4] = B Q with Q = −0.4; Con_3: H = 0.2
    assert cert.Q == pytest.approx(np.array([[-0.4]]), abs=1e-15)
    assert cert.H == pytest.approx(np.array([[0.2]]), abs=1e-15)
    assert abstracted_directions(cert.abstracted_away(), ["position", "velocity"]) == ["velocity"]
    assert "R^1" in cert.assumptions() and "[0, 1]" in cert.assumptions()


def test_auto_P_of_a_chain_of_double_integrators_is_the_positions():
    # a 3-cart chain as one subsystem (states x1, v1, x2, v2, x3, v3; forces on the v's)
    k = 0.3
    A = np.zeros((6, 6))
    for i in range(3):
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -2 * k
        for j in (i - 1, i + 1):
            if 0 <= j < 3:
                A[2 * i + 1, 2 * j] = k
    B = np.zeros((6, 3))
    B[[1, 3, 5], [0, 1, 2]] = 1.0
    P, comp = con2_basis(A, B)
    assert np.array_equal(P, np.eye(6)[:, [0, 2, 4]])
    assert np.array_equal(comp, np.eye(6)[:, [1, 3, 5]])


@pytest.mark.parametrize("seed", range(3))
def test_auto_P_of_fully_actuated_systems_is_the_identity(seed):
    rng = np.random.default_rng(seed)
    n = 3
    A = rng.standard_normal((n, n))
    for B in (np.eye(n), rng.standard_normal((n, n)), rng.standard_normal((n, n + 2))):
        P, comp = con2_basis(A, B)
        assert np.array_equal(P, np.eye(n)) and comp.shape == (n, 0)
    sub = ctabs.AffineSubsystem(A=A - 3 * np.eye(n), B=np.eye(n), G=0.1 * np.eye(n))
    cert = ctabs.synthesize_storage(
        sub,
        0.1,
        X=(-np.ones(n), np.ones(n)),
        X_hat=(-np.ones(n), np.ones(n)),
        P="auto",
        kappa_tilde=3.0,
    )
    assert np.array_equal(cert.P, np.eye(n)) and cert.P_source == "auto"
    assert cert.abstracted_away().shape == (n, 0) and "reduced-order" not in cert.assumptions()


def _known_null_space(rng, n, m, r):
    """(A, B) with (I − BB⁺)A of rank r by construction, so the largest P has n − r
    columns: B = U_m R, A = U_m Y + U_⊥ W Vᵀ with W of rank r."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    V, _ = np.linalg.qr(rng.standard_normal((n, n)))
    B = U[:, :m] @ rng.standard_normal((m, m))
    W = np.zeros((n - m, n))
    W[:r, :r] = np.diag(rng.uniform(0.5, 2.0, r))
    A = U[:, :m] @ rng.standard_normal((m, n)) + U[:, m:] @ W @ V.T
    return A, B


@pytest.mark.parametrize("seed", range(8))
def test_auto_P_of_random_underactuated_systems_is_maximal(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 7))
    m = int(rng.integers(1, n))
    r = int(rng.integers(0, n - m + 1))
    A, B = _known_null_space(rng, n, m, r)
    P, comp = con2_basis(A, B)
    nh = P.shape[1]
    # the rank by construction, and by an independent computation (numpy's pinv and
    # matrix_rank of the stacked condition; its tolerance is absolute in ‖A‖ because for
    # r = 0 the matrix is pure rounding, which numpy's relative default counts as full rank)
    proj = np.eye(n) - B @ np.linalg.pinv(B)
    tol = 1e-8 * np.linalg.norm(A, 2)
    assert nh == n - r == n - np.linalg.matrix_rank(proj @ A, tol=tol)
    if r == 0:
        assert np.array_equal(P, np.eye(n))
        return
    # orthonormal columns, complement orthogonal to them (tolerance: rounding of an SVD
    # and a QR of unit vectors, a few ulps per entry)
    assert P.T @ P == pytest.approx(np.eye(nh), abs=1e-12)
    assert np.hstack([P, comp]).T @ np.hstack([P, comp]) == pytest.approx(np.eye(n), abs=1e-12)
    # Con_2 holds: B Q = A P has an exact solution (residual at rounding level of ‖A‖)
    Q = np.linalg.lstsq(B, A @ P, rcond=None)[0]
    assert np.linalg.norm(B @ Q - A @ P) <= 1e-12 * np.linalg.norm(A, 2)
    # and no direction outside span(P) does: A v ∉ im(B) for every v ⟂ span(P)
    for _ in range(5):
        v = comp @ rng.standard_normal(comp.shape[1])
        v /= np.linalg.norm(v)
        assert (
            np.linalg.norm(proj @ A @ v) >= 0.1 * np.linalg.svd(proj @ A, compute_uv=False)[r - 1]
        )
    # the convention: distinct pivot states s_j with P[s_j, j] > 0 and P[s_j, k] = 0 for
    # k > j (pivoted QR: P's pivot rows form a lower-triangular matrix)
    used: set[int] = set()
    for j in reversed(range(nh)):
        cand = [i for i in range(n) if i not in used and P[i, j] > 0 and np.all(P[i, j + 1 :] == 0)]
        assert cand, (P, j)
        used.add(cand[0])


def test_given_rectangular_P_equals_auto():
    auto = cert_of(cart())
    given = cert_of(cart(), P=[[1.0], [0.0]])
    flat = cert_of(cart(), P=[1.0, 0.0])  # n numbers: one column
    for c in (given, flat):
        assert c.P_source == "given" and c.P.shape == (2, 1)
        for k in ("kappa", "psi", "rho_gain", "alpha_gain"):
            assert getattr(c, k) == getattr(auto, k)


def test_square_P_keeps_working():
    # the square singular P = diag(1, 0) of the existing tests is still a square P (its
    # null direction, the velocity, is left out all the same)
    c = cert_of(cart(), P=np.diag([1.0, 0.0]), X_hat=([-1.0, -1.0], [1.0, 1.0]))
    assert c.P.shape == (2, 2) and c.n_hat == 2 and c.to_dict()["n_hat"] == 2
    assert np.array_equal(c.abstracted_away(), [[0.0], [1.0]])


def test_directions_in_words():
    v = np.array([[1.0], [-1.0]]) / np.sqrt(2.0)
    assert abstracted_directions(v, ["x", "y"]) == ["0.707·x − 0.707·y"]
    assert abstracted_directions(-v, ["x", "y"]) == ["−0.707·x + 0.707·y"]
    assert abstracted_directions(v) == ["[0.707, -0.707]"]
    assert abstracted_directions(np.eye(3)[:, [2]], ["a", "b", "c"]) == ["c"]


def test_paper_mode_runs_the_same_formulas_with_a_rectangular_P():
    c = cert_of(cart(), mode="paper")
    assert c.P.shape == (2, 1)
    assert c.assumptions().startswith("PAPER MODE") and "reduced-order" in c.assumptions()


# --------------------------------------------------------------------------- errors


def test_con2_failure_names_the_condition_and_the_remedy():
    with pytest.raises(ConditionError) as ei:
        cert_of(cart(), P=None, X_hat=([-1.0, -1.0], [1.0, 1.0]))
    msg = str(ei.value)
    assert ei.value.condition == "Con_2"
    assert "Con_2" in msg and "B Q = A P" in msg and "im(AP) is not inside im(B)" in msg
    assert "span{[1, 0]}" in msg and "P='auto'" in msg


def test_con2_with_no_input_says_no_P_exists():
    sub = ctabs.AffineSubsystem(A=[[-1.0, 1.0], [0.0, -1.0]], B=np.zeros((2, 0)), G=np.eye(2))
    with pytest.raises(ConditionError) as ei:
        ctabs.synthesize_storage(
            sub, 0.1, X=([-1, -1], [1, 1]), X_hat=([-1], [1]), P="auto", kappa_tilde=0.5
        )
    assert ei.value.condition == "Con_2"
    assert "no nonzero P" in str(ei.value) and "actuate more states" in str(ei.value)


def test_con3_failure_says_no_P_fixes_it():
    # the coupling enters the position (unactuated): D = [0.2; 0] ∉ im(B)
    with pytest.raises(ConditionError) as ei:
        cert_of(cart(D=((0.2,), (0.0,))))
    msg = str(ei.value)
    assert ei.value.condition == "Con_3"
    assert "Con_3" in msg and "D = B H" in msg and "im(D) is not inside im(B)" in msg
    assert "[0.2, 0]" in msg and "No choice of P" in msg and "actuate the coupled states" in msg


@pytest.mark.parametrize(
    ("P", "argument"),
    [("identity", "P"), (np.ones((3, 1)), "P"), (np.ones((2, 3)), "P"), ([[1.0], [np.nan]], "P")],
)
def test_bad_P_names_the_argument(P, argument):
    with pytest.raises(InvalidArgumentError) as ei:
        cert_of(cart(), P=P)
    assert ei.value.argument == argument and "P" in str(ei.value)


def test_dependent_columns_are_refused():
    sub = ctabs.AffineSubsystem(A=-np.eye(3), B=np.eye(3), G=np.eye(3))
    with pytest.raises(InvalidArgumentError, match="independent columns") as ei:
        ctabs.synthesize_storage(
            sub,
            0.1,
            X=(-np.ones(3), np.ones(3)),
            X_hat=([-1, -1], [1, 1]),
            P=[[1.0, 2.0], [1.0, 2.0], [0.0, 0.0]],
            kappa_tilde=0.5,
        )
    assert ei.value.argument == "P"


def test_abstraction_data_are_n_hat_dimensional():
    with pytest.raises(InvalidArgumentError) as ei:
        cert_of(cart(), X_hat=([-1.0, -1.0], [1.0, 1.0]))
    assert ei.value.argument == "X_hat" and "expected 1" in str(ei.value)
    with pytest.raises(InvalidArgumentError) as ei:
        cert_of(cart(), R_tilde=np.eye(2))
    assert ei.value.argument == "R_tilde" and "n̂ = 1" in str(ei.value)


# --------------------------------------------------------------------------- model files

MODEL = """
[options]
tau = 0.2
[subsystems.cart]
states = ["position", "velocity"]
A = [[0.0, 1.0], [-0.4, -0.2]]
B = [[0.0], [1.0]]
C1 = [[1.0, 0.0]]
C2 = [[1.0, 0.0]]
D = [[0.0], [0.2]]
G = [[0.0], [0.05]]
X = { lower = [-1.0, -2.0], upper = [1.0, 2.0] }
X_hat = XHAT
x0 = [0.5, 0.0]
[network]
members = [{ template = "cart", count = 2 }]
coupling = { kind = "line", weight = 1.0 }
[abstraction]
counts = COUNTS
inputs = { max = [INPUTS] }
noise_std = [0.02]
[certificate]
P = PVALUE
k_max = 30.0
F = 0
[spec]
safe = { lower = [-1.0], upper = [1.0] }
horizon = HORIZON
eps = EPS
[simulation]
paths = PATHS
seed = 3
substeps = 4
"""


def model_text(
    P='"auto"',
    X_hat="{ lower = [-1.01], upper = [1.01] }",
    counts="[101]",
    eps="0.25",
    paths="3000",
    inputs="0.04",
    horizon="8",
):
    return (
        MODEL.replace("PVALUE", P)
        .replace("XHAT", X_hat)
        .replace("COUNTS", counts)
        .replace("EPS", eps)
        .replace("PATHS", paths)
        .replace("INPUTS", inputs)
        .replace("HORIZON", horizon)
    )


def model(**kw):
    return parse_model(tomllib.loads(model_text(**kw)), "carts.toml")


def test_model_file_resolves_auto_and_states_abstract_dimensions():
    m = model()
    s = m.subsystems[0]
    assert s.certificate.P_auto and np.array_equal(s.certificate.P, [[1.0], [0.0]])
    assert s.n_hat == 1 and s.abstraction.inputs.shape[1] == 1
    # the default ξ̂(0) is P⁺ξ(0): the position
    assert np.array_equal(s.x_hat0, [0.5])


@pytest.mark.parametrize(
    ("kw", "key", "words"),
    [
        ({"P": "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]"}, "certificate.P", "expected (n, n̂) = (2, n̂)"),
        ({"P": "[[1.0], [0.0], [0.0]]"}, "certificate.P", "expected (n, n̂) = (2, n̂)"),
        ({"P": '"identity"'}, "certificate.P", 'must be "auto"'),
        (
            {"X_hat": "{ lower = [-1.0, -1.0], upper = [1.0, 1.0] }"},
            "subsystems.cart.X_hat.lower",
            "R^1",
        ),
        ({"counts": "[101, 11]"}, "abstraction.counts", "R^1"),
    ],
)
def test_model_file_errors_name_the_key_and_the_shape(kw, key, words):
    with pytest.raises(ModelFileError) as ei:
        model(**kw)
    assert ei.value.key == key and key in str(ei.value) and words in str(ei.value)


def test_con2_failure_from_a_model_file_names_the_remedy():
    # P = I (square, the default) on the carts: Con_2 fails when the pipeline synthesizes
    m = model(
        P="[[1.0, 0.0], [0.0, 1.0]]",
        X_hat="{ lower = [-1.0, -2.0], upper = [1.0, 2.0] }",
        counts="[20, 20]",
    )
    with pytest.raises(ConditionError) as ei:
        ctabs.run_model(m, simulate=False)
    assert "Con_2" in str(ei.value) and "try P='auto'" in str(ei.value)


# --------------------------------------------------------------------------- bounds vs Monte Carlo


def _cp_low(successes, n, conf):
    return clopper_pearson(int(successes), int(n), conf)[0]


def test_exact_law_with_rectangular_P_against_the_closed_loop():
    """The sound closeness bounds (2-norm and ∞-norm events) along the ε-curve are above the
    lower ends of simultaneous Clopper–Pearson intervals of the simulated closed loop
    (simulate.py: exact discretization of the SDE with the interface Eq_405a) at every ε.

    The design makes the check powerful: no abstract inputs, a fine grid (δ = 0.001) and a
    short horizon, so the error is nearly Gaussian (concrete noise G and the abstraction's
    R̃ mapped by P) and the union bound over 3 steps is close to the truth. A bug in an
    n̂-dimensional piece (Σ_h = Σ + P R̃R̃ᵀPᵀ, e(0) = ξ(0) − Pξ̂(0), Ĉ1 = C1 P) that made the
    bound 2.5× too small would fail here."""
    d = ctabs.run_model(
        model(paths="20000", inputs="0.0", horizon="3", counts="[1010]", eps="0.15"), seed=3
    ).to_dict()
    assert d["classes"][0]["reduced_order"]["n_hat"] == 1
    assert d["classes"][0]["delta"] == pytest.approx(0.001, abs=1e-15)
    cv = d["bound_curve"]
    n = d["monte_carlo"]["paths"]
    eps = np.asarray(cv["eps"])
    conf = 1 - 0.05 / (2 * eps.size)  # Bonferroni over the grid and the two events
    ratios = []
    for bound_key, mc_key in (("sound", "mc"), ("sound_inf", "mc_inf")):
        k = np.rint(np.asarray(cv[mc_key]) * n).astype(int)
        lo = np.array([_cp_low(x, n, conf) for x in k])
        bound = np.asarray(cv[bound_key])
        bad = bound < lo
        assert not bad.any(), (bound_key, eps[bad], bound[bad], lo[bad])
        ok = (bound < 1) & (lo > 0)
        ratios.append(float(np.min(bound[ok] / lo[ok])))
    assert min(ratios) <= 2.5, ratios


def test_example_guarantee_against_monte_carlo():
    """examples/double_integrators4.toml: a sound, non-vacuous end-to-end guarantee
    (≥ 0.9) below the lower end of the Clopper–Pearson interval of the simulated
    concrete safety probability."""
    d = ctabs.run_model(ctabs.load_model(EXAMPLE)).to_dict()
    g = d["guarantee"]
    assert d["mode"] == "sound" and not g["vacuous"]
    assert g["end_to_end_lower"] >= 0.9
    mc = d["monte_carlo"]
    assert mc["paths"] >= 10_000
    lo = _cp_low(mc["concrete_spec"]["successes"], mc["paths"], 0.95)
    assert lo >= g["end_to_end_lower"], (lo, g)
    assert mc["stayed_in_X"]["estimate"] >= 0.99
    ro = d["classes"][0]["reduced_order"]
    assert ro == {
        "n": 2,
        "n_hat": 1,
        "P_source": "auto",
        "abstracted_away": ["velocity"],
        "abstracted_away_vectors": [[0.0, 1.0]],
        "abstract_coordinates": ["position"],
    }
    # the abstraction needs its controller: inputs are applied
    assert max(d["classes"][0]["nu_hat_sup"]) > 0
    assert d["classes"][0]["certificates"]["sound"]["n_hat"] == 1


def test_controller_with_rectangular_P_round_trips(tmp_path):
    res = ctabs.run_model(model(paths="300"), seed=1)
    ctrl = res.controller(0)
    assert ctrl.n == 2 and ctrl.n_hat == 1
    js, _ = ctrl.save(tmp_path, "class0")
    back = ctabs.load_controller(js)
    xi_k, x_hat = np.array([0.3, 0.1]), np.array([0.5])
    nu = back(0, xi_k, x_hat)
    # Eq_405a with F = 0, w = w(kτ) = ŵ = 0 at t = kτ: ν = K(ξ − Pξ̂) − Qξ̂
    itf = ctrl.interface
    assert nu == pytest.approx(itf.K @ (xi_k - itf.P @ x_hat) - itf.Q @ x_hat, abs=1e-12)
    with pytest.raises(InvalidArgumentError, match="abstract state dimension") as ei:
        back(0, xi_k, np.array([0.5, 0.0]))
    assert ei.value.argument == "x_hat"


def _independent_law(cert):
    """Φ_i = e^{A_K τ} + Γ B F, Γ = ∫₀^τ e^{A_K s} ds and Σ_i = ∫₀^τ e^{A_K s}GGᵀe^{A_Kᵀs} ds,
    by quadrature (independent of ctabs.certificates.exact)."""
    from scipy.integrate import quad_vec
    from scipy.linalg import expm

    s = cert.subsystem
    A_K = s.A + s.B @ cert.K
    tau = cert.tau
    Gam = quad_vec(lambda t: expm(A_K * t), 0.0, tau, epsabs=1e-14, epsrel=1e-12)[0]
    GG = s.G @ s.G.T
    Sig = quad_vec(
        lambda t: expm(A_K * t) @ GG @ expm(A_K * t).T, 0.0, tau, epsabs=1e-14, epsrel=1e-12
    )[0]
    return expm(A_K * tau) + Gam @ s.B @ cert.F, Gam, Sig


def _recursion_sup(cert, net, T, nu, eta, R, n_s, seed):
    """Samples of sup_k ‖C1 e_k‖∞ of the error recursion e(k+1) = Φe(k) − P(ν̂ + q) + h,
    built from quadrature (Φ with the coupling Γ D M C2, Σ_h = Σ + P R̃R̃ᵀPᵀ), with the
    constant ν̂ = nu and uniform quantization errors q ∈ [−η/2, η/2]."""
    Phi_i, Gam, Sig = _independent_law(cert)
    N = net.n_subsystems
    Phi = np.kron(np.eye(N), Phi_i) + np.kron(
        net.coupling.toarray(), Gam @ cert.subsystem.D @ cert.subsystem.C2
    )
    P = cert.P
    L = np.linalg.cholesky(np.kron(np.eye(N), Sig + P @ P.T * R**2))
    rng = np.random.default_rng(seed)
    e = np.zeros((n_s, 2 * N))
    sup = np.zeros(n_s)
    for _ in range(T):
        q = rng.uniform(-eta / 2, eta / 2, size=(n_s, N)) if eta else np.zeros((n_s, N))
        u = -((nu + q)[:, :, None] * P[:, 0][None, None, :]).reshape(n_s, 2 * N)
        e = e @ Phi.T + u + rng.standard_normal((n_s, 2 * N)) @ L.T
        sup = np.maximum(sup, np.abs(e[:, 0::2]).max(axis=1))  # C1 e: the positions
    return sup


def test_closeness_api_with_rectangular_P_against_the_error_recursion():
    """closeness_bound on two coupled carts with P = [1; 0] against samples of the error
    recursion built independently (quadrature), with 99.9 % Clopper–Pearson intervals.

    Without ν̂ and quantization the error is Gaussian and the ∞-norm bound is a union over
    T·N = 4 events, so it lies between the probability and 4 times it: a bound off by a
    factor beyond that either way fails. With ν̂ and q (η stacked over the n̂_i = 1
    abstract coordinates) it must stay above the samples."""
    R = 0.02
    net = ctabs.Network.line(cart(), 2)
    cert = cert_of(cart(), R_tilde=[[R]])
    nc = ctabs.compose(net, [cert, cert])
    T, n_s = 2, 200_000
    sup = _recursion_sup(cert, net, T, 0.0, 0.0, R, n_s, seed=7)
    for eps in np.quantile(sup, [0.9, 0.99, 0.999]):
        b = ctabs.closeness_bound(
            nc, eps, T, 0.0, e0=np.zeros(4), eta=[0.0], method="gaussian", norm="inf"
        )
        lo, hi = clopper_pearson(int(np.sum(sup >= eps)), n_s, 0.999)
        assert lo <= b <= 4 * hi, (eps, b, lo, hi)

    cert = cert_of(cart(), R_tilde=[[R]], delta=0.01)
    nc = ctabs.compose(net, [cert, cert])
    T, nu, eta, n_s = 8, 0.04, 0.02, 40_000
    sup = _recursion_sup(cert, net, T, nu, eta, R, n_s, seed=8)
    informative = 0
    for eps in np.quantile(sup, [0.5, 0.9, 0.99]):
        b = ctabs.closeness_bound(
            nc, eps, T, nu, e0=np.zeros(4), eta=[eta], method="gaussian", norm="inf"
        )
        lo = clopper_pearson(int(np.sum(sup >= eps)), n_s, 0.999)[0]
        assert b >= lo, (eps, b, lo)
        informative += b < 1
    assert informative >= 1
    with pytest.raises(InvalidArgumentError, match="Σn̂_i") as ei:
        ctabs.closeness_bound(nc, 0.3, T, nu, e0=np.zeros(4), eta=[eta] * 4, method="gaussian")
    assert ei.value.argument == "eta"
