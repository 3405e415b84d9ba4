"""Correlated Gaussian noise (a non-diagonal R̃R̃ᵀ, docs/method.md "Correlated noise").

Independent truths:
- scipy.stats.multivariate_normal rectangle probabilities (``lower_limit``);
- a 20–30 digit mpmath quadrature of the conditional 1-D / 2-D integrals (a different
  algorithm from the core's: tanh-sinh on Φ, not Genz's bivariate rule), for the claim
  that every cell probability is a LOWER bound of the true one;
- Storm on the same MDP; the stored kernel vs the structured engine.
"""

from __future__ import annotations

import ctabs
import mpmath as mp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

# The core's stated per-cell error bounds (rust/src/mvn.rs): EPS2 = 4 * 2.5e-15 + 1e-15;
# a 3-D cell adds its quadrature estimate, at most ~1e-15 per slab, to EPS3 = 1.2e-14.
EPS2 = 1.1e-14
EPS3 = 1.2e-14


def _cells(mdp: ctabs.FiniteMDP, cell: int, choice: int) -> dict[int, float]:
    A, rg = mdp.to_scipy()
    r = int(rg[cell]) + choice
    sl = slice(A.indptr[r], A.indptr[r + 1])
    return {int(k): float(v) for k, v in zip(A.indices[sl], A.data[sl], strict=True)}


def _box(grid: ctabs.Grid, flat: int) -> tuple[np.ndarray, np.ndarray]:
    c = grid.center_of(flat)
    w = (np.asarray(grid.upper) - np.asarray(grid.lower)) / np.asarray(grid.counts)
    return c - w / 2, c + w / 2


def _mp_rect(lo, hi, mean, cov, dps: int) -> mp.mpf:
    """P(lo <= X < hi), X ~ N(mean, cov), d = 2 or 3: nested mpmath quadrature over the
    Cholesky coordinates of the correlation matrix."""
    s = np.sqrt(np.diag(cov))
    L = np.linalg.cholesky(cov / np.outer(s, s))
    with mp.workdps(dps):
        Lm = [[mp.mpf(float(x)) for x in row] for row in L]
        a = [mp.mpf(float(x)) for x in (np.asarray(lo) - mean) / s]
        b = [mp.mpf(float(x)) for x in (np.asarray(hi) - mean) / s]
        if len(s) == 2:

            def f2(z):
                m, sd = Lm[1][0] * z, Lm[1][1]
                return mp.npdf(z) * (mp.ncdf((b[1] - m) / sd) - mp.ncdf((a[1] - m) / sd))

            return mp.quad(f2, [a[0], b[0]])

        def inner(z):
            lo2 = (a[1] - Lm[1][0] * z) / Lm[1][1]
            hi2 = (b[1] - Lm[1][0] * z) / Lm[1][1]

            def g(y):
                m = Lm[2][0] * z + Lm[2][1] * y
                return mp.npdf(y) * (
                    mp.ncdf((b[2] - m) / Lm[2][2]) - mp.ncdf((a[2] - m) / Lm[2][2])
                )

            return mp.quad(g, [lo2, hi2])

        return mp.quad(lambda z: mp.npdf(z) * inner(z), [a[0], b[0]])


G2 = ctabs.Grid([0.0, 0.0], [2.0, 1.6], counts=[10, 8])
R2 = np.array([[0.2, 0.0], [0.12, 0.16]])  # ρ = 0.6
U2 = [[0.0, 0.0], [0.2, -0.2], [-0.13, 0.31], [0.05, 0.0]]
G3 = ctabs.Grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], counts=[8, 8, 8])
R3 = np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.3, -0.4, 0.866]]) * 0.1
U3 = [[0.0, 0.0, 0.0], [0.03, 0.01, -0.02], [-0.125, 0.125, 0.0]]


def _row_truth_scipy(grid, mdp, cov, inputs, cell, choice, abseps):
    mean = grid.center_of(cell) + np.asarray(inputs[choice])
    out = {}
    for k, p in _cells(mdp, cell, choice).items():
        if k == grid.n_cells:
            continue
        lo, hi = _box(grid, k)
        ref = multivariate_normal.cdf(
            hi, mean=mean, cov=cov, lower_limit=lo, abseps=abseps, releps=0, maxpts=10**7
        )
        out[k] = (p, float(ref))
    return out


@pytest.mark.parametrize("rho", [-0.95, -0.3, 0.6, 0.99])
def test_2d_cells_match_scipy(rho):
    R = np.array([[0.2, 0.0], [0.15 * rho, 0.15 * np.sqrt(1 - rho**2)]])
    mdp = ctabs.build_mdp(G2, U2, R_tilde=R)
    cov = R @ R.T
    checked = 0
    for cell, choice in [(44, 0), (44, 1), (0, 2), (79, 3), (13, 2)]:
        for p, ref in _row_truth_scipy(G2, mdp, cov, U2, cell, choice, 1e-12).values():
            # scipy integrates by randomized quasi-Monte Carlo (Genz's transformation; in
            # 2-D the integrand is one-dimensional and reaches abseps = 1e-12 here); 2e-12
            # is above that error plus the core's stated EPS2.
            assert p == pytest.approx(ref, abs=2e-12)
            checked += 1
    assert checked > 50


def test_3d_cells_match_scipy():
    mdp = ctabs.build_mdp(G3, U3, R_tilde=R3)
    cov = R3 @ R3.T
    rows = _row_truth_scipy(G3, mdp, cov, U3, 4 * 64 + 3 * 8 + 4, 1, 1e-6)
    big = sorted(rows.values(), key=lambda t: -t[1])[:20]
    assert len(big) == 20 and big[0][1] > 0.05
    for p, ref in big:
        # scipy's trivariate path is randomized quasi-Monte Carlo; its abseps 1e-6 is an
        # error estimate (about 3.5 standard errors): 5e-6 is above it.
        assert p == pytest.approx(ref, abs=5e-6)


def _violations(grid, mdp, cov, inputs, rows, dps, eps):
    """Cells whose probability is above the mpmath truth, or below it by more than
    ``eps`` (the stated bound); returns (above, too_low, n_checked)."""
    above, low, n = [], [], 0
    for cell, choice in rows:
        mean = grid.center_of(cell) + np.asarray(inputs[choice])
        cells = sorted(
            ((k, p) for k, p in _cells(mdp, cell, choice).items() if k != grid.n_cells),
            key=lambda kp: -kp[1],
        )
        for k, p in cells[:4] + cells[-2:]:
            lo, hi = _box(grid, k)
            ref = _mp_rect(lo, hi, mean, cov, dps)
            n += 1
            if mp.mpf(p) > ref:
                above.append((cell, choice, k, p, float(ref)))
            if ref - mp.mpf(p) > eps:
                low.append((cell, choice, k, p, float(ref)))
    return above, low, n


def test_2d_cells_are_lower_bounds_within_the_stated_error():
    mdp = ctabs.build_mdp(G2, U2, R_tilde=R2)
    # the raw value's own error is at most EPS2 either way, so after subtracting EPS2 it
    # lies in [truth - 2 EPS2, truth]
    rows = [(44, 0), (44, 2), (9, 1)]
    above, low, n = _violations(G2, mdp, R2 @ R2.T, U2, rows, 30, 2 * EPS2)
    assert n == 18
    assert above == [] and low == []


def test_3d_cells_are_lower_bounds_within_the_stated_error():
    mdp = ctabs.build_mdp(G3, U3, R_tilde=R3)
    # in [truth - 2 EPS3, truth]: the quadrature estimates on this smooth integrand are
    # below 1e-16, so the raw value's error is within EPS3 either way
    row = [(4 * 64 + 3 * 8 + 4, 1)]
    above, low, n = _violations(G3, mdp, R3 @ R3.T, U3, row, 20, 2 * EPS3)
    assert n == 6
    assert above == [] and low == []


def test_negative_control_dropping_the_correlation_is_caught():
    """The same check on the kernel built as if R̃R̃ᵀ were diagonal finds cells above the
    truth: the lower-bound test would catch an engine that ignored the correlation."""
    cov = R2 @ R2.T
    diag = ctabs.build_mdp(G2, U2, noise_std=np.sqrt(np.diag(cov)))
    above, _, n = _violations(G2, diag, cov, U2, [(44, 0)], 30, 2 * EPS2)
    assert n == 6 and len(above) >= 2


def _row_sums(mdp):
    A, _ = mdp.to_scipy()
    sink = mdp.n_states - 1
    cells = np.zeros(A.shape[0])
    total = np.asarray(A.sum(axis=1)).ravel()
    for r in range(A.shape[0]):
        s, e = A.indptr[r], A.indptr[r + 1]
        cells[r] = A.data[s:e][A.indices[s:e] != sink].sum()
    return cells, total


@pytest.mark.parametrize(
    "grid,inputs,R,extra",
    [
        (G2, U2, R2, {}),
        (G3, U3, R3, {}),
        (G2, U2, R2, {"D_tilde": np.eye(2), "w_points": [[0.0, 0.0], [0.07, -0.05]]}),
        # axis 1 deterministic, axes 0 and 2 correlated
        (G3, U3, np.array([[0.1, 0, 0], [0, 0, 0], [0.05, 0, 0.08]]), {}),
    ],
)
def test_rows_sum_to_at_most_one(grid, inputs, R, extra):
    mdp = ctabs.build_mdp(grid, inputs, R_tilde=R, **extra)
    assert mdp.structure.noise_cov is not None
    cells, total = _row_sums(mdp)
    assert np.all(cells <= 1.0)
    assert np.all(np.abs(total - 1.0) <= 1e-12)
    A, _ = mdp.to_scipy()
    assert np.all(A.data >= 0)


def test_dropped_mass_bounds_every_rows_lost_mass():
    mdp = ctabs.build_mdp(G2, U2, R_tilde=R2, cutoff=1e-6)
    cov = R2 @ R2.T
    cells, _ = _row_sums(mdp)
    assert 0 < mdp.dropped_mass < 1e-4
    for cell in [0, 44, 79]:
        for c in range(len(U2)):
            mean = G2.center_of(cell) + np.asarray(U2[c])
            inside = multivariate_normal.cdf(
                G2.upper, mean=mean, cov=cov, lower_limit=G2.lower, abseps=1e-12, releps=0
            )
            assert inside - cells[cell * len(U2) + c] <= mdp.dropped_mass + 1e-12


CASES = [
    ("2d", G2, U2, R2, {}),
    ("2d-w", G2, U2, R2, {"D_tilde": np.eye(2), "w_points": [[0.0, 0.0], [0.07, -0.05]]}),
    ("3d", G3, U3, R3, {}),
    ("2d-lattice", G2, [[0.0, 0.0], [0.2, 0.0], [0.0, -0.2], [-0.2, 0.2]], R2, {}),
    # axis 1 deterministic, axes 0 and 2 correlated
    ("3d-mixed", G3, U3, np.array([[0.1, 0, 0], [0, 0, 0], [0.05, 0, 0.08]]), {}),
]


def _masks(grid):
    c = (grid.centers() - grid.lower) / (grid.upper - grid.lower)
    safe = np.all(np.abs(c - 0.5) <= 0.4, axis=1)
    target = np.all(np.abs(c - 0.6) <= 0.15, axis=1)
    return np.append(safe, False), np.append(target, False)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_structured_engine_matches_the_stored_kernel(case):
    _, grid, inputs, R, extra = case
    mdp = ctabs.build_mdp(grid, inputs, R_tilde=R, **extra)
    safe, target = _masks(grid)
    h = 8
    a = ctabs.safety(mdp, safe, h, engine="sparse")
    b = ctabs.safety(mdp, safe, h, engine="structured")
    assert np.max(np.abs(a.values - b.values)) <= 1e-12
    assert np.array_equal(a.policy, b.policy)
    assert a.values[0].max() > 0.3
    a = ctabs.reach_avoid(mdp, target, safe, h, engine="sparse")
    b = ctabs.reach_avoid(mdp, target, safe, h, engine="structured")
    assert np.max(np.abs(a.values - b.values)) <= 1e-12
    assert np.array_equal(a.policy, b.policy)
    # the unmaterialized MDP runs the structured engine with the same values
    lazy = ctabs.build_mdp(grid, inputs, R_tilde=R, materialize=False, **extra)
    assert lazy.nnz == mdp.nnz and lazy.dropped_mass == mdp.dropped_mass
    c = ctabs.reach_avoid(lazy, target, safe, h)
    assert np.array_equal(c.values, b.values)
    # the engine ran on the stencils that the build computed (handed over, not rebuilt),
    # and they are those a fresh plan computes
    from ctabs.abstraction import _structured

    held = _structured._PLANS.get(lazy.structure)
    assert held is not None and _structured._plan(lazy.structure) is held
    fresh = _structured._build(lazy.structure, 2**64 - 1)
    assert fresh is not held and fresh.info() == held.info()


def test_values_equal_storm():
    stormpy = pytest.importorskip("stormpy")
    from test_storm import storm_reach_avoid, storm_safety, to_storm

    del stormpy
    for _, grid, inputs, R, extra in CASES[:3]:
        mdp = ctabs.build_mdp(grid, inputs, R_tilde=R, **extra)
        if mdp.n_internal > 1:
            continue  # Storm's MDPs have no adversarial internal input
        safe, target = _masks(grid)
        model = to_storm(mdp, {"safe": safe, "target": target})
        h = 6
        ours = ctabs.safety(mdp, safe, h, engine="sparse").values[0]
        assert np.max(np.abs(ours - storm_safety(model, h))) <= 1e-9
        ours = ctabs.reach_avoid(mdp, target, safe, h, engine="sparse").values[0]
        theirs = storm_reach_avoid(model, h)
        assert np.max(np.abs(ours - theirs)) <= 1e-9
        assert theirs.max() > 0.1


def test_four_correlated_axes_are_refused():
    g = ctabs.Grid([0.0] * 4, [1.0] * 4, counts=[3] * 4)
    R = np.tril(np.full((4, 4), 0.05))
    with pytest.raises(ctabs.InvalidArgumentError, match="R_tilde") as e:
        ctabs.build_mdp(g, [[0.0] * 4], R_tilde=R)
    assert "at most 3" in str(e.value)
    # four noisy axes in two correlated blocks of two are fine
    R = np.array([[0.1, 0, 0, 0], [0.05, 0.08, 0, 0], [0, 0, 0.1, 0], [0, 0, -0.06, 0.07]])
    mdp = ctabs.build_mdp(g, [[0.0] * 4], R_tilde=R)
    cells, _ = _row_sums(mdp)
    assert np.all(cells <= 1.0) and cells.max() > 0.3


def test_degenerate_three_axis_noise_is_refused():
    # one noise direction driving three axes: singular covariance
    R = np.array([[0.1], [0.05], [0.08]])
    with pytest.raises(ctabs.InvalidArgumentError, match="R_tilde.*degenerate"):
        ctabs.build_mdp(G3, U3, R_tilde=R)


def test_perfectly_correlated_pair_is_integrated():
    # ρ = 1 on two axes: the mass lies on a line; Genz's rule has that limit exactly
    R = np.array([[0.2], [0.1]])
    mdp = ctabs.build_mdp(G2, U2, R_tilde=R)
    cov = R @ R.T
    mean = G2.center_of(44)
    for k, p in _cells(mdp, 44, 0).items():
        if k == G2.n_cells:
            continue
        lo, hi = _box(G2, k)
        # P(lo ≤ (2Z, Z)·0.1 + mean < hi) = P(Z in the intersection of two intervals)
        za = max((lo[0] - mean[0]) / 0.2, (lo[1] - mean[1]) / 0.1)
        zb = min((hi[0] - mean[0]) / 0.2, (hi[1] - mean[1]) / 0.1)
        from scipy.special import ndtr

        ref = max(0.0, ndtr(zb) - ndtr(za))
        assert p <= ref and p == pytest.approx(ref, abs=2 * EPS2)
    del cov


NOISY2 = """
[options]
tau = 0.1
[subsystems.s]
A = [[-1.0, 0.0], [0.0, -1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
C1 = [[1.0, 0.0], [0.0, 1.0]]
G = [[0.1, 0.0], [0.0, 0.1]]
X = { lower = [-1.5, -1.5], upper = [1.5, 1.5] }
X_hat = { lower = [-1.0, -1.0], upper = [1.0, 1.0] }
x0 = [0.0, 0.0]
[abstraction]
counts = [11, 11]
inputs = { max = [0.2, 0.2] }
R_tilde = [[0.4, 0.0], [0.38, 0.125]]
[certificate]
kappa_tilde = 20.0
F = 0
[spec]
safe = { lower = [-1.0, -0.6], upper = [1.0, 0.6] }
horizon = 6
eps = 0.05
[simulation]
paths = 4000
seed = 5
substeps = 1
"""


def test_model_file_with_correlated_noise_runs_and_matches_monte_carlo():
    """The model file's correlated R_tilde reaches the kernel and the abstract simulator
    (which draws ς through R̃): the simulated abstract runs meet the deflated spec with
    the probability value iteration computes (Clopper–Pearson, 99.9 %)."""
    import tomllib

    from ctabs.app.modelfile import parse_model
    from ctabs.simulation.stats import clopper_pearson

    res = ctabs.run_model(parse_model(tomllib.loads(NOISY2), "corr.toml"))
    d = res.to_dict()
    p_abs = d["guarantee"]["p_abs"]
    assert 0.05 < p_abs < 0.95, p_abs
    mc = d["monte_carlo"]["abstract_spec"]
    lo, hi = clopper_pearson(mc["successes"], mc["paths"], 0.999)
    assert lo <= p_abs <= hi
    # negative control: the same model with the correlation dropped (marginals kept)
    # has a value outside that interval, so the check sees the correlation
    sd = float(np.hypot(0.38, 0.125))
    diag = NOISY2.replace("R_tilde = [[0.4, 0.0], [0.38, 0.125]]", f"noise_std = [0.4, {sd!r}]")
    d0 = ctabs.run_model(parse_model(tomllib.loads(diag), "diag.toml")).to_dict()
    assert not lo <= d0["guarantee"]["p_abs"] <= hi


def test_model_file_refuses_four_correlated_axes():
    import tomllib

    from ctabs.app.modelfile import parse_model

    text = NOISY2
    g = "[[0.1, 0, 0, 0], [0.05, 0.1, 0, 0], [0.05, 0.05, 0.1, 0], [0.05, 0.05, 0.05, 0.1]]"
    eye = "[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]"
    text = (
        text.replace(
            "[[-1.0, 0.0], [0.0, -1.0]]",
            "[[-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 0], [0, 0, 0, -1.0]]",
        )
        .replace("B = [[1.0, 0.0], [0.0, 1.0]]", f"B = {eye}")
        .replace("C1 = [[1.0, 0.0], [0.0, 1.0]]", f"C1 = {eye}")
        .replace("G = [[0.1, 0.0], [0.0, 0.1]]", f"G = {eye}")
        .replace("[-1.5, -1.5]", "[-1.5, -1.5, -1.5, -1.5]")
        .replace("[1.5, 1.5]", "[1.5, 1.5, 1.5, 1.5]")
        .replace("[-1.0, -1.0]", "[-1.0, -1.0, -1.0, -1.0]")
        .replace("[1.0, 1.0] }\nx0", "[1.0, 1.0, 1.0, 1.0] }\nx0")
        .replace("x0 = [0.0, 0.0]", "x0 = [0.0, 0.0, 0.0, 0.0]")
        .replace("counts = [11, 11]", "counts = [3, 3, 3, 3]")
        .replace("max = [0.2, 0.2]", "max = [0.2, 0.2, 0.2, 0.2]")
        .replace("R_tilde = [[0.4, 0.0], [0.38, 0.125]]", f"R_tilde = {g}")
    )
    with pytest.raises(ctabs.ModelFileError, match="abstraction.R_tilde.*at most 3"):
        parse_model(tomllib.loads(text), "four.toml")


def _correlated_network(scale: float):
    """A ring of 2-D/3-D/2-D subsystems whose abstraction noise R̃_i is correlated
    (lower-triangular with off-diagonal entries as large as the diagonal ones)."""
    rng = np.random.default_rng(11)
    subs, certs = [], []
    for n in (2, 3, 2):
        s = ctabs.AffineSubsystem(
            A=rng.normal(0, 0.6, (n, n)),
            B=np.eye(n),
            C1=np.eye(n),
            C2=rng.normal(0, 1, (1, n)),
            D=rng.normal(0, 0.5, (n, 1)),
            G=rng.normal(0, 0.1, (n, n)),
            b=rng.normal(0, 0.02, n),
        )
        subs.append(s)
        R = np.tril(rng.uniform(0.5, 1.0, (n, n))) * scale
        box = ([-5.0] * n, [5.0] * n)
        certs.append(
            ctabs.synthesize_storage(
                s, 0.1, X=box, X_hat=box, kappa_tilde=8.0, F=np.eye(n), R_tilde=R if scale else None
            )
        )
    M = np.zeros((3, 3))
    for i in range(3):
        M[i, (i + 1) % 3] = 0.4
        M[i, (i - 1) % 3] = -0.2
    return ctabs.compose(ctabs.Network(subs, M), certs)


@pytest.mark.parametrize("norm", ["inf", "2"])
def test_exact_law_bound_with_correlated_noise_against_monte_carlo(norm):
    """Σ_h = Σ + P R̃R̃ᵀ Pᵀ with a correlated R̃: the exact-law closeness bound is at least
    the lower end of the 99.9 % Clopper–Pearson interval of 10^5 samples of the error
    recursion (sampled with the full Σ_h, built without ctabs.certificates.exact); dropping R̃ from
    the law gives a bound below that end, so the samples see R̃'s contribution."""
    from ctabs.certificates.closeness import Closeness
    from test_exact import cp_interval, sample_sup

    nc = _correlated_network(0.03)
    assert any(
        np.abs(np.triu(c.R_tilde @ c.R_tilde.T, 1)).max() > 0.3 * np.abs(c.R_tilde).max() ** 2
        for c in nc.certificates
    )
    T = 10
    n = nc.error_law.n
    e0 = np.zeros(n)
    sup_inf, sup_2 = sample_sup(nc, T, e0, np.zeros(n), seed=4)
    sup = sup_inf if norm == "inf" else sup_2
    eps = float(np.quantile(sup, 0.9))
    lo, hi = cp_interval(int(np.sum(sup >= eps)), sup.size)
    assert 0 < lo and hi < 1
    cl = Closeness(nc, T, np.zeros(3), e0=e0, eta=np.zeros(n))
    b = cl.bound(eps, "gaussian", norm)
    assert lo <= b < 1
    cl0 = Closeness(_correlated_network(0.0), T, np.zeros(3), e0=e0, eta=np.zeros(n))
    assert cl0.bound(eps, "gaussian", norm) < lo


@pytest.mark.parametrize("rho", [0.29, 0.31, 0.74, 0.76, 0.924, 0.926, 0.999, -0.93])
def test_lower_bounds_across_the_bivariate_rules_branches(rho):
    """Genz's rule switches at |ρ| = 0.3, 0.75 (Gauss–Legendre order) and 0.925 (the
    near-singular expansion): on both sides of each switch the cells stay within
    [truth − 2 EPS2, truth] of the 30-digit reference."""
    R = np.array([[0.05, 0.0], [0.4 * rho, 0.4 * np.sqrt(1 - rho**2)]])
    mdp = ctabs.build_mdp(G2, U2, R_tilde=R)
    above, low, n = _violations(G2, mdp, R @ R.T, U2, [(44, 1)], 30, 2 * EPS2)
    assert n == 6
    assert above == [] and low == []


def test_affine_kernel_with_correlated_noise():
    """build_affine_mdp with Ã = I, B̃ = I, c = 0 is the shift form: its rows equal
    build_mdp's (1e-13: the two compute the fractional offsets in different orders);
    with a rotation Ã its cells match scipy and are lower bounds of the 30-digit truth;
    rows sum to at most 1."""
    a = ctabs.build_affine_mdp(G2, np.eye(2), np.eye(2), U2, R_tilde=R2)
    b = ctabs.build_mdp(G2, U2, R_tilde=R2)
    A, _ = a.to_scipy()
    B, _ = b.to_scipy()
    assert A.shape == B.shape
    assert abs(A - B).max() <= 1e-13
    th = 0.3
    Rot = 0.95 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    c = np.array([0.1, 0.05])
    mdp = ctabs.build_affine_mdp(G2, Rot, np.eye(2), U2, c=c, R_tilde=R2)
    cells, total = _row_sums(mdp)
    assert np.all(cells <= 1.0) and np.all(np.abs(total - 1.0) <= 1e-12)
    cov = R2 @ R2.T
    for cell, choice in [(44, 1), (13, 3)]:
        mean = Rot @ G2.center_of(cell) + np.asarray(U2[choice]) + c
        row = sorted(
            ((k, p) for k, p in _cells(mdp, cell, choice).items() if k != G2.n_cells),
            key=lambda kp: -kp[1],
        )
        assert len(row) > 10
        for k, p in row[:3] + row[-1:]:
            lo, hi = _box(G2, k)
            ref = _mp_rect(lo, hi, mean, cov, 30)
            assert mp.mpf(p) <= ref and ref - mp.mpf(p) <= 2 * EPS2
            sc = multivariate_normal.cdf(
                hi, mean=mean, cov=cov, lower_limit=lo, abseps=1e-12, releps=0
            )
            assert p == pytest.approx(sc, abs=2e-12)  # as in test_2d_cells_match_scipy
    assert 0 <= mdp.dropped_mass < 1e-9


def test_deterministic_axis_on_a_cell_face_is_refused():
    # half a cell on the axis without noise: the successor is exactly on a face
    g = ctabs.Grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], counts=[4, 4, 4])
    R = np.zeros((3, 2))
    R[:2, :2] = [[0.1, 0.0], [0.05, 0.08]]
    with pytest.raises(ctabs.InvalidArgumentError, match="inputs") as e:
        ctabs.build_mdp(g, [[0.0, 0.0, 0.125]], R_tilde=R)
    assert "axis 2" in str(e.value)


def test_deterministic_axis_successor_is_the_quantizer_of_the_mean():
    # off the half-cell lattice, every row's cell on the noiseless axis is Π(centre + shift)
    rng = np.random.default_rng(1)
    rows = 0
    for _ in range(60):
        lo = rng.uniform(-1e3, 1e3, 3)
        g = ctabs.Grid(lo, lo + rng.uniform(1e-3, 1e3, 3), counts=rng.integers(1, 6, 3))
        shifts = 0.5 * rng.integers(-4, 5, size=(6, 3)) + rng.uniform(-0.45, 0.45, (6, 3))
        shifts = shifts * g.widths
        R = np.zeros((3, 2))
        R[:2, :2] = np.array([[1.0, 0.0], [0.5, 0.8]]) * g.widths[:2].mean()
        A = ctabs.build_mdp(g, shifts, R_tilde=R, cutoff=0.0).to_scipy()[0].tocsr()
        means = (g.centers()[:, None, :] + shifts[None]).reshape(-1, 3)
        c = g.centers()[0]
        for r in range(g.n_cells * len(shifts)):
            cols = A.indices[A.indptr[r] : A.indptr[r + 1]]
            cols = cols[cols < g.n_cells]
            i = g.index_of(np.array([[c[0], c[1], means[r, 2]]]))[0]
            want = set() if i == g.n_cells else {int(g.multi_index(i)[2])}
            if cols.size:  # else all of the row's mass left the grid on axes 0, 1
                assert set(g.multi_index(cols)[:, 2].tolist()) == want
                rows += 1
    assert rows > 1000
