"""Composition of subsystem certificates into a network certificate (Theorem ``Thm: Comp1``).

``V(x, x̂) = Σ μ_i S_i(x_i, x̂_i)`` is a stochastic simulation function of the network
(``Def_1b``) if ``Con_1a`` (``[M; I]ᵀ X̄_cmp [M; I] ⪯ 0``, ``Def_3a``), ``Con_2a``
(``M̂ = M``) and ``Con111`` (``M̂ Π Ŷ2_i ⊆ Π Ŵ_i``) hold. Network constants (docs/method.md §5,
sound in both modes, and equal to what the paper prints for its case study):
``κ = max κ_i``, ``ρ_ext(s) = ‖(μ_i L_i)‖₂ s``, ``ψ = Σ μ_i ψ_i``,
``α(s) = min_i(μ_i c_i) s²``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from ctabs import _validation as _v
from ctabs.certificates import _lmi
from ctabs.certificates.modes import Mode, mode_of
from ctabs.certificates.storage import StorageCertificate, _eq8a_lhs, _verify_eq8a
from ctabs.exceptions import (
    CompositionError,
    InfeasibleError,
    InvalidArgumentError,
    SolverError,
)
from ctabs.systems import Classes, Network

__all__ = ["NetworkCertificate", "compose", "con_1a_matrix", "check_con_1a"]

JOINT_LIMIT = 600
"""Largest Σq2_i for which compose(mu=None) solves the joint SDP (dense PSD cone)."""
DENSE_LIMIT = 500
"""Largest Σq2_i for which Con_1a is verified with a dense eigenvalue computation."""
CHOLESKY_MARGIN = 1e-8
"""Relative margin m: the sparse check certifies −(Con_1a matrix) − m·‖·‖_∞·I ≻ 0."""


@dataclass(frozen=True, eq=False)
class NetworkCertificate:
    """A stochastic simulation function ``V = Σ μ_i S_i`` for the network (``Def_1b``).

    ``E[V'] ≤ κ V + rho_gain·‖ν̂‖ + ψ`` and ``alpha_gain·‖ζ − ζ̂‖² ≤ V`` at sampling
    instants, while the states stay in the subsystems' compact sets.

    Attributes
    ----------
    network : Network
    certificates : list of StorageCertificate
        One per subsystem (shared objects for shared certificates); with the X̄ used.
    mu : ndarray, (N,)
    kappa, psi, rho_gain, alpha_gain : float
    holds : bool
        Whether Con_1a, Con_2a and Con111 were verified.
    margin : float
        An upper bound on the largest eigenvalue of the Con_1a matrix (≤ 0 when it holds).
    method : str
        How Con_1a was verified: ``"eigh"`` (dense), ``"gershgorin"`` or ``"cholesky"``.
    con111 : bool or None
        Con111 verified (None: no Ŵ given, Ŵ = R^p).
    mode : str
    tau : float
    joint : bool
        μ and X̄ chosen by the joint SDP.
    """

    network: Network
    certificates: list[StorageCertificate]
    mu: np.ndarray
    kappa: float
    psi: float
    rho_gain: float
    alpha_gain: float
    holds: bool
    margin: float
    method: str
    con111: bool | None
    mode: str
    tau: float
    joint: bool = False
    classes: list[StorageCertificate] = field(default_factory=list)

    @property
    def n_subsystems(self) -> int:
        """N."""
        return self.network.n_subsystems

    def simulation_function(self, x: Any, x_hat: Any) -> float:
        """``V(x, x̂) = Σ μ_i S_i(x_i, x̂_i)`` for stacked concrete and abstract states
        (``Comp: Simulation Function1``); e.g. ``V0`` for :func:`closeness_bound`."""
        x = np.asarray(x, dtype=float).reshape(-1)
        xh = np.asarray(x_hat, dtype=float).reshape(-1)
        n = np.array([c.subsystem.n for c in self.certificates])
        off = np.concatenate([[0], np.cumsum(n)])
        # x̂_i ∈ R^n̂_i (P_i is n_i × n̂_i; n̂_i = n_i unless the abstraction is reduced)
        offh = np.concatenate([[0], np.cumsum([c.P.shape[1] for c in self.certificates])])
        if x.shape[0] != off[-1] or xh.shape[0] != offh[-1]:
            raise InvalidArgumentError(
                f"x and x_hat must have Σn_i = {int(off[-1])} and Σn̂_i = {int(offh[-1])} "
                f"entries, got {x.shape[0]} and {xh.shape[0]}",
                argument="x",
            )
        total = 0.0
        for i, c in enumerate(self.certificates):
            e = x[off[i] : off[i + 1]] - c.P @ xh[offh[i] : offh[i + 1]]
            total += float(self.mu[i]) * float(e @ c.M_bar @ e)
        return total

    def simulation_function_of_error(self, e: Any) -> float:
        """``V = Σ μ_i e_iᵀ M̄_i e_i`` for the stacked error ``e = ξ − P ξ̂``."""
        e = np.asarray(e, dtype=float).reshape(-1)
        n = np.array([c.subsystem.n for c in self.certificates])
        off = np.concatenate([[0], np.cumsum(n)])
        if e.shape[0] != off[-1]:
            raise InvalidArgumentError(
                f"e must have Σn_i = {int(off[-1])} entries, got {e.shape[0]}", argument="e0"
            )
        mu = np.broadcast_to(np.asarray(self.mu, dtype=float), (len(self.certificates),))
        total = 0.0
        for i, c in enumerate(self.certificates):
            ei = e[off[i] : off[i + 1]]
            total += float(mu[i]) * float(ei @ c.M_bar @ ei)
        return total

    @property
    def error_law(self) -> Any:
        """The exact law of the sampled error (:class:`ctabs.certificates.exact.ErrorLaw`; sound
        mode)."""
        from ctabs.certificates.closeness import error_law_of

        return error_law_of(self)

    @property
    def kappa_d(self) -> float:
        """κ_d of the compositional discrete-time certificate: ``‖Φe‖²_M ≤ κ_d ‖e‖²_M``
        for the sampled-error operator Φ (docs/exact-law.md; sound mode)."""
        return float(self.error_law.discrete.kappa_d)

    def rho_ext(self, s: Any) -> Any:
        """``ρ_ext(s) = rho_gain · s``."""
        return self.rho_gain * np.asarray(s, dtype=float)

    def alpha(self, s: Any) -> Any:
        """``α(s) = alpha_gain · s²``."""
        return self.alpha_gain * np.asarray(s, dtype=float) ** 2

    def assumptions(self) -> str:
        """In words."""
        base = (
            f"V = Σμ_i S_i, at sampling instants k·τ (τ = {self.tau:g}) only, while every "
            f"ξ_i ∈ X_i and ξ̂_i ∈ X̂_i"
            + (", ŵ_i ∈ Ŵ_i" if self.con111 else "")
            + f"; Con_1a verified by {self.method} (largest eigenvalue <= {self.margin:.3g})"
        )
        return mode_of(self.mode).network_words + base

    def to_dict(self, include_subsystems: bool = True) -> dict[str, Any]:
        """Plain floats and lists; per distinct certificate once, with its members."""
        mu = np.asarray(self.mu, dtype=float)
        uniq = np.unique(mu)
        out: dict[str, Any] = {
            "mode": self.mode,
            "tau": float(self.tau),
            "n_subsystems": int(self.n_subsystems),
            "kappa": float(self.kappa),
            "psi": float(self.psi),
            "rho_gain": float(self.rho_gain),
            "alpha_gain": float(self.alpha_gain),
            "holds": bool(self.holds),
            "margin": float(self.margin),
            "method": self.method,
            "con111": self.con111,
            "joint": bool(self.joint),
            "mu": float(uniq[0]) if uniq.size == 1 else mu.tolist(),
            "assumptions": self.assumptions(),
        }
        if include_subsystems:
            cl = Classes.of_items(self.certificates)
            out["certificates"] = [
                {
                    "members": "all" if len(cl) == 1 else cl.members[k].tolist(),
                    **c.to_dict(),
                }
                for k, c in enumerate(cl.representatives)
            ]
        return out

    def __repr__(self) -> str:
        return (
            f"NetworkCertificate(mode={self.mode!r}, N={self.n_subsystems}, "
            f"kappa={self.kappa:.6g}, psi={self.psi:.6g}, rho_gain={self.rho_gain:.6g}, "
            f"alpha_gain={self.alpha_gain:.6g}, holds={self.holds}, margin={self.margin:.3g}, "
            f"method={self.method!r})"
        )


# ----------------------------------------------------------------------------------------
# helpers


def _classes(certs: list[StorageCertificate]) -> tuple[list[StorageCertificate], np.ndarray]:
    """Distinct certificate objects (in order of first appearance) and each subsystem's
    class index. Prefer :class:`~ctabs.systems.Classes` (``Classes.of_items(certs)``),
    which also holds each class's members."""
    cl = Classes.of_items(certs)
    return cl.representatives, cl.of


def _members_of(cls: np.ndarray, k: int) -> np.ndarray:
    """Indices with class k, O(N) per call; ``Classes.members[k]`` has them precomputed."""
    return np.flatnonzero(np.asarray(cls) == k)


def _block_diag(
    blocks: list[np.ndarray],
    classes: Classes,
    scale: np.ndarray,
    row_off: np.ndarray,
    col_off: np.ndarray,
    shape: tuple[int, int],
) -> sp.csr_matrix:
    """Sparse block-diagonal-like matrix with block ``scale[i]·blocks[classes.of[i]]`` at
    ``(row_off[i], col_off[i])``; vectorized per class (fast for 10^6 equal blocks)."""
    rows, cols, data = [], [], []
    for k, B in enumerate(blocks):
        members = classes.members[k]
        if B.size == 0 or members.size == 0:
            continue
        r, c = np.nonzero(B)
        if r.size == 0:
            continue
        rows.append((row_off[members][:, None] + r[None, :]).ravel())
        cols.append((col_off[members][:, None] + c[None, :]).ravel())
        data.append((scale[members][:, None] * B[r, c][None, :]).ravel())
    if not rows:
        return sp.csr_matrix(shape)
    return sp.csr_matrix(
        (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=shape
    )


def con_1a_matrix(
    network: Network, certificates: Sequence[StorageCertificate], mu: Any
) -> sp.csr_matrix:
    """The Con_1a matrix ``Mᵀ X11 M + Mᵀ X12 + X21 M + X22`` (sparse, Σq2 × Σq2), with
    ``X_ab = blockdiag(μ_i X̄_i^ab)`` (``Def_3a``)."""
    certs = list(certificates)
    classes = Classes.of_items(certs)
    reps = classes.representatives
    mu = np.broadcast_to(np.asarray(mu, dtype=float), (len(certs),))
    M = network.coupling
    po, qo = network.p_offsets[:-1], network.q2_offsets[:-1]
    P, Q = int(network.p_offsets[-1]), int(network.q2_offsets[-1])
    X11 = _block_diag([c.X_bar11 for c in reps], classes, mu, po, po, (P, P))
    X12 = _block_diag([c.X_bar12 for c in reps], classes, mu, po, qo, (P, Q))
    X22 = _block_diag([c.X_bar22 for c in reps], classes, mu, qo, qo, (Q, Q))
    T = M.T @ X12
    out = (M.T @ X11 @ M) + T + T.T + X22
    out = sp.csr_matrix(out)
    out.sum_duplicates()
    return out


def check_con_1a(
    matrix: sp.spmatrix, method: str = "auto", estimate: bool = True
) -> tuple[bool, float, str]:
    """Verify ``matrix ⪯ 0`` (the Con_1a matrix).

    Returns ``(holds, bound, method)``: ``bound`` is the largest eigenvalue (``eigh``), a
    Gershgorin upper bound, ``−m`` for a successful Cholesky of ``−matrix − m I``, or,
    when the check fails, the best estimate of the (positive) largest eigenvalue.

    Methods: ``"eigh"`` dense symmetric eigenvalues (small); ``"gershgorin"`` (sound,
    O(nnz)); ``"cholesky"`` (faer sparse Cholesky via ``ctabs._core.sparse_llt_check``);
    ``"auto"``: eigh up to DENSE_LIMIT rows, else Gershgorin, then Cholesky.
    """
    A = sp.csr_matrix(matrix, dtype=float)
    n = A.shape[0]
    if n == 0:
        return True, 0.0, "empty"
    absA = abs(A)
    norm_inf = float(absA.sum(axis=1).max())
    tol = _lmi.rounding_tol(max(int(np.diff(A.indptr).max()), 1), norm_inf)
    if method == "auto":
        method = "eigh" if n <= DENSE_LIMIT else "sparse"
    if method == "eigh":
        lam = _lmi.max_eig(A.toarray())
        tol = _lmi.rounding_tol(n, norm_inf)
        return lam <= tol, lam, "eigh"
    diag = A.diagonal()
    off = np.asarray(absA.sum(axis=1)).ravel() - np.abs(diag)
    g = float(np.max(diag + off))
    if method in ("gershgorin", "sparse") and g <= tol:
        return True, g, "gershgorin"
    if method == "gershgorin":
        return False, g, "gershgorin"
    # sparse Cholesky of −A − m I
    m = CHOLESKY_MARGIN * norm_inf
    B = sp.csr_matrix(-A - m * sp.identity(n, format="csr"))
    B.sort_indices()
    ok = _llt(B)
    if ok:
        return True, -m, "cholesky"
    if not estimate:
        return False, g, "cholesky"
    try:
        from scipy.sparse.linalg import eigsh

        lam = float(eigsh(A, k=1, which="LA", return_eigenvectors=False, tol=1e-8)[0])
    except Exception:  # noqa: BLE001 - an estimate for the message only
        lam = g
    return False, lam, "cholesky"


def _llt(B: sp.csr_matrix) -> bool:
    try:
        from ctabs import _core
    except ImportError:  # pragma: no cover - the extension is part of the package
        _core = None  # type: ignore[assignment]
    check = getattr(_core, "sparse_llt_check", None)
    if check is not None:
        return bool(
            check(
                int(B.shape[0]),
                B.indptr.astype(np.int64),
                B.indices.astype(np.int64),
                B.data.astype(np.float64),
            )
        )
    # fallback: SuperLU without pivoting on a symmetric matrix is LDLᵀ; PD iff pivots > 0
    from scipy.sparse.linalg import splu

    try:
        lu = splu(
            B.tocsc(),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
    except RuntimeError:
        return False
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return False
    return bool(np.all(lu.U.diagonal() > 0))


def _con111(network: Network, reps: list[StorageCertificate], classes: Classes) -> bool | None:
    """``Con111``: ``M Π(C2_i P_i X̂_i) ⊆ Π Ŵ_i``, by exact interval arithmetic (the image
    of a box under a linear map).

    Returns
    -------
    bool or None
        True when it holds; None when no certificate has a Ŵ (Ŵ = R^p, nothing to check).

    Raises
    ------
    CompositionError
        ``condition="Con111"``, naming the coordinate of ŵ that leaves Ŵ.

    References
    ----------
    The paper's ``Con111``.
    """
    if all(c.W_hat is None for c in reps):
        return None
    N = network.n_subsystems
    # over the abstract states: n̂_i = P_i's columns
    n_off = np.concatenate([[0], np.cumsum(np.array([c.P.shape[1] for c in reps])[classes.of])])
    nt = int(n_off[-1])
    T = _block_diag(
        [c.subsystem.C2 @ c.P for c in reps],
        classes,
        np.ones(N),
        network.q2_offsets[:-1],
        n_off[:-1],
        (int(network.q2_offsets[-1]), nt),
    )
    # stacked per subsystem (vectorized through class lookups)
    centers = np.empty(nt)
    radii = np.empty(nt)
    for k, c in enumerate(reps):
        members = classes.members[k]
        nk = c.P.shape[1]
        idx = (n_off[members][:, None] + np.arange(nk)[None, :]).ravel()
        centers[idx] = np.tile(c.X_hat.mean(axis=0), members.size)
        radii[idx] = np.tile(0.5 * (c.X_hat[1] - c.X_hat[0]), members.size)
    MT = network.coupling @ T
    mid = MT @ centers
    half = abs(MT) @ radii
    lo_w = np.full(int(network.p_offsets[-1]), -np.inf)
    hi_w = np.full(int(network.p_offsets[-1]), np.inf)
    for k, c in enumerate(reps):
        if c.W_hat is None:
            continue
        members = classes.members[k]
        pk = c.subsystem.p
        idx = (network.p_offsets[:-1][members][:, None] + np.arange(pk)[None, :]).ravel()
        lo_w[idx] = np.tile(c.W_hat[0], members.size)
        hi_w[idx] = np.tile(c.W_hat[1], members.size)
    scale = np.maximum(np.abs(mid) + half, 1.0)
    viol = np.maximum((mid - half) * -1 + lo_w, (mid + half) - hi_w)
    viol = np.where(np.isfinite(viol), viol, -np.inf)
    k = int(np.argmax(viol / scale)) if viol.size else 0
    if viol.size and viol[k] > 1e-12 * scale[k]:
        raise CompositionError(
            f"Con111 fails: the abstract internal input ŵ[{k}] = (M ŷ2)[{k}] ranges over "
            f"[{mid[k] - half[k]:.6g}, {mid[k] + half[k]:.6g}] on Π Ĉ2_i X̂_i, outside "
            f"Ŵ = [{lo_w[k]:.6g}, {hi_w[k]:.6g}]",
            condition="Con111",
        )
    return True


def _con1a_operators(
    network: Network, reps: list[StorageCertificate], classes: Classes
) -> list[list[sp.csr_matrix]]:
    """For each class k and each entry (a, b) of Z_k (column-major), the sparse Σq2 × Σq2
    matrix E with Con_1a(Z) = Σ_k Σ_ab Z_k[a, b] E_kab (linear in Z, Def_3a)."""
    M = network.coupling
    Qn = int(network.q2_offsets[-1])
    Pn = int(network.p_offsets[-1])
    po, qo = network.p_offsets[:-1], network.q2_offsets[:-1]
    out = []
    for k, c in enumerate(reps):
        p, q2 = c.subsystem.p, c.subsystem.q2
        d = p + q2
        members = classes.members[k]
        Es = []
        for b in range(d):
            for a in range(d):
                U_rows = (po if a < p else qo)[members] + (a if a < p else a - p)
                U_cols = (po if b < p else qo)[members] + (b if b < p else b - p)
                shp = ((Pn if a < p else Qn), (Pn if b < p else Qn))
                U = sp.csr_matrix((np.ones(members.size), (U_rows, U_cols)), shape=shp)
                if a < p and b < p:
                    E = M.T @ U @ M
                elif a < p:
                    E = M.T @ U
                elif b < p:
                    E = U @ M
                else:
                    E = U
                Es.append(sp.csr_matrix(E))
        out.append(Es)
    return out


GERSHGORIN_MAX_VARS = 400
"""Largest number of scalar X̄ unknowns (Σ over distinct certificates of d_k²) for the
Gershgorin-constrained joint synthesis of large networks."""


def _gershgorin_constraints(
    ops: list[list[sp.csr_matrix]], zvec: Any, Qn: int, margin: float
) -> list[Any]:
    """Sound LP constraints for Con_1a at any size: every Gershgorin row bound
    ``A_rr(z) + Σ_{s≠r} |A_rs(z)| <= −margin`` (A linear in z). Rows with the same
    coefficients (a ring's rows all agree) give one constraint each."""
    rows, cols, vids, vals = [], [], [], []
    v = 0
    for Es in ops:
        for E in Es:
            C = E.tocoo()
            rows.append(C.row.astype(np.int64))
            cols.append(C.col.astype(np.int64))
            vids.append(np.full(C.nnz, v, dtype=np.int64))
            vals.append(C.data)
            v += 1
    nv = v
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    pos = r * Qn + c
    upos, inv = np.unique(pos, return_inverse=True)
    coef = np.zeros((upos.size, nv))
    np.add.at(coef, (inv, np.concatenate(vids)), np.concatenate(vals))
    pr, pc = upos // Qn, upos % Qn
    diag = pr == pc
    rng = np.random.default_rng(12345)
    proj = rng.standard_normal(nv)
    dcoef = np.zeros((Qn, nv))
    dcoef[pr[diag]] = coef[diag]
    off_r = pr[~diag]
    off_c = coef[~diag]
    off_key = off_c @ proj
    order = np.lexsort((off_key, off_r))
    off_r, off_c, off_key = off_r[order], off_c[order], off_key[order]
    cnt = np.bincount(off_r, minlength=Qn)
    width = int(cnt.max()) if cnt.size else 0
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    slot = np.arange(off_r.size) - starts[off_r]
    sig = np.full((Qn, 1 + width), np.inf)
    sig[:, 0] = dcoef @ proj
    sig[off_r, 1 + slot] = off_key
    _, first = np.unique(np.round(sig, 12), axis=0, return_index=True)
    cons = []
    for row in first:
        lo, hi = starts[row], starts[row] + cnt[row]
        t = cp.Variable(int(hi - lo), nonneg=True) if hi > lo else None
        lhs = dcoef[row] @ zvec
        if t is not None:
            A = off_c[lo:hi]
            cons += [A @ zvec <= t, -(A @ zvec) <= t]
            lhs = lhs + cp.sum(t)
        cons.append(lhs <= -margin)
    return cons


def _joint_sdp(
    network: Network,
    reps: list[StorageCertificate],
    classes: Classes,
    nu_hat_sup: float,
    con1a: str = "psd",
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Choose μ and X̄ per distinct certificate in one SDP (docs/method.md §5): Eq_8a·μ is linear
    in (μ, Z = μX̄), Con_1a is linear in Z; normalize min μ_i c_i ≥ 1, minimize
    Σ μ_i ψ_i + ν̂·‖(μ_i L_i)‖₂. ``con1a="psd"``: Con_1a as one Σq2 × Σq2 LMI;
    ``"gershgorin"``: as the (sufficient) Gershgorin row LP, for networks of any size."""
    Qn = int(network.q2_offsets[-1])
    counts = np.array([m.size for m in classes.members])
    mus = [cp.Variable(nonneg=True) for _ in reps]
    Zs = []
    cons = []
    vecs = []
    s_M = 0.0
    for k, c in enumerate(reps):
        s = c.subsystem
        p, q2, n = s.p, s.q2, s.n
        d = p + q2
        Z = cp.Variable((d, d), symmetric=True)
        Zs.append(Z)
        mu = mus[k]
        Le, Lw = _eq8a_lhs(s, c.M_bar, c.F, c.pi, c.phi)
        C2 = s.C2
        top = mu * (Le - c.kappa_bar * c.M_bar) - C2.T @ Z[p:, p:] @ C2
        s_e = c.kappa_bar * float(np.max(np.linalg.eigvalsh(c.M_bar)))
        s_w = max(float(np.linalg.norm(Lw, 2)), 1e-6 * s_e)
        if p:
            off = -(C2.T @ Z[:p, p:].T)
            mat = cp.bmat([[top, off], [off.T, mu * Lw - Z[:p, :p]]])
        else:
            mat = top
        scale = np.concatenate([np.full(n, s_e), np.full(p, s_w)])
        cons.append(0.5 * (mat + mat.T) << -_lmi.SOLVE_MARGIN * mu * np.diag(scale))
        cons.append(mu * c.alpha_gain >= 1.0)
        cc = float(np.max(np.linalg.eigvalsh(C2.T @ C2))) if q2 else 1.0
        s_M = max(s_M, s_e / max(c.alpha_gain, 1e-300) / max(cc, 1e-300))
        vecs.append(cp.vec(Z, order="F"))
    ops = _con1a_operators(network, reps, classes)
    if con1a == "psd":
        stacked = [
            sp.hstack([E.reshape((Qn * Qn, 1), order="F") for E in Es]).tocsr() for Es in ops
        ]
        expr = sum(op @ v for op, v in zip(stacked, vecs, strict=True))
        Mexpr = cp.reshape(expr, (Qn, Qn), order="F")
        cons.append(0.5 * (Mexpr + Mexpr.T) << -_lmi.SOLVE_MARGIN * s_M * np.eye(Qn))
        what = "the joint SDP for μ and X̄ (Eq_8a·μ_i and Con_1a)"
    else:
        zvec = cp.hstack(vecs)
        cons += _gershgorin_constraints(ops, zvec, Qn, 10 * _lmi.SOLVE_MARGIN * s_M)
        what = "the joint synthesis for μ and X̄ (Eq_8a·μ_i and Gershgorin rows of Con_1a)"
    obj = sum(counts[k] * c.psi * mus[k] for k, c in enumerate(reps))
    if nu_hat_sup > 0:
        obj = obj + nu_hat_sup * cp.norm(
            cp.hstack([math.sqrt(counts[k]) * c.rho_gain * mus[k] for k, c in enumerate(reps)]),
            2,
        )
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        _lmi.solve(prob, "Con_1a", what)
    except InfeasibleError as exc:
        raise CompositionError(
            f"Con_1a cannot be met: {what} is infeasible ({exc})",
            condition="Con_1a",
        ) from exc
    mu_v = np.array([float(_lmi.value(m)) for m in mus])
    Xbs = [_lmi.sym(_lmi.value(Z)) / mu_v[k] for k, Z in enumerate(Zs)]
    # Every constraint but the normalization is homogeneous in (μ, Z): rescale so that
    # min μ_i c_i = 1 exactly instead of up to the solver's tolerance (X̄ = Z/μ unchanged).
    mu_v = mu_v / float(np.min(mu_v * np.array([c.alpha_gain for c in reps])))
    return mu_v, Xbs


def _run_joint(
    network: Network,
    reps: list[StorageCertificate],
    classes: Classes,
    nu_hat_sup: float,
    con1a: str,
) -> tuple[list[StorageCertificate], np.ndarray]:
    mu_cls, Xbs = _joint_sdp(network, reps, classes, nu_hat_sup, con1a)
    new_reps = []
    for c, Xb in zip(reps, Xbs, strict=True):
        lam = _verify_eq8a(
            c.subsystem, c.M_bar, c.F, c.pi, c.phi, c.kappa_bar, Xb, from_solver=True
        )
        margins = dict(c.margins)
        margins["Eq_8a"] = lam
        new_reps.append(replace(c, X_bar=Xb, margins=margins))
    return new_reps, mu_cls[classes.of]


def compose(
    network: Network,
    certificates: StorageCertificate | Sequence[StorageCertificate],
    mu: Any = None,
    *,
    M_hat: Any = None,
    nu_hat_sup: float = 0.0,
    method: str = "auto",
    raise_on_failure: bool = True,
    joint_synthesis: bool | None = None,
) -> NetworkCertificate:
    """Compose subsystem certificates into a network certificate (Theorem ``Thm: Comp1``).

    Parameters
    ----------
    network : Network
    certificates : StorageCertificate or sequence of them
        One per subsystem; the same object may repeat (and then shares μ and X̄). A
        single certificate is used for every subsystem.
    mu : float or array_like (N,), optional
        The weights μ_i > 0. If omitted: in sound mode μ and the X̄ of every distinct
        certificate are chosen jointly (see ``joint_synthesis``); in paper mode μ_i = 1
        with the certificates' X̄, as the case study does.
    M_hat : array_like or sparse, optional
        The abstract coupling; ``Con_2a`` requires it to equal M (default M).
    nu_hat_sup : float
        Expected ‖ν̂‖∞, only to weigh ρ_ext in the joint SDP's objective.
    method : {"auto", "eigh", "gershgorin", "cholesky", "sparse"}
        How to verify Con_1a (see :func:`check_con_1a`).
    raise_on_failure : bool
        Raise :class:`CompositionError` when Con_1a fails (default); else return a
        certificate with ``holds=False``.
    joint_synthesis : bool, optional
        Sound mode with ``mu=None`` only. ``None`` (default): the joint SDP up to
        ``JOINT_LIMIT`` internal outputs; beyond, μ_i = 1/c_i with the certificates' X̄
        and, if Con_1a fails there, a joint synthesis with Con_1a replaced by its
        (sufficient) Gershgorin rows, an LP that stays small for structured networks
        (rows with equal coefficients collapse). ``True``: force that joint synthesis for
        large networks; ``False``: never re-optimize X̄.

    Raises
    ------
    CompositionError
        Con_1a (with the largest eigenvalue), Con_2a or Con111 fails.
    InvalidArgumentError
        Certificates that do not belong to the network's subsystems, mixed modes or τ.
    """
    method, nu_hat_sup = _check_compose_options(
        network, method, nu_hat_sup, raise_on_failure, joint_synthesis
    )
    certs = _certificate_list(network, certificates)
    classes = Classes.of_items(certs)
    mode, tau = _check_certificates(network, classes)
    _check_con_2a(network, M_hat)
    _lmi.check_scale("Con_1a", coupling=network.coupling.data)
    if mu is None:
        reps, mu_arr, joint = _default_weights(
            network, certs, classes, mode_of(mode), nu_hat_sup, joint_synthesis
        )
    else:
        reps, mu_arr, joint = classes.representatives, _given_weights(mu, len(certs)), False
    _lmi.check_scale("Con_1a", coupling=network.coupling.data, mu=mu_arr)
    certs_out = [reps[k] for k in classes.of] if joint else certs

    con111 = _con111(network, reps, classes)
    holds, bound, used = _verify_con_1a(network, certs_out, mu_arr, method, raise_on_failure)
    kappa, psi, rho, alpha = _network_constants(reps, classes.of, mu_arr)
    return NetworkCertificate(
        network=network,
        certificates=certs_out,
        mu=mu_arr,
        kappa=kappa,
        psi=psi,
        rho_gain=rho,
        alpha_gain=alpha,
        holds=bool(holds),
        margin=float(bound),
        method=used,
        con111=con111,
        mode=mode,
        tau=tau,
        joint=joint,
        classes=reps,
    )


# ----------------------------------------------------------------------------------------
# the steps of compose


def _check_compose_options(
    network: Any,
    method: Any,
    nu_hat_sup: Any,
    raise_on_failure: Any,
    joint_synthesis: Any,
) -> tuple[str, float]:
    """Check :func:`compose`'s network and options; return ``(method, nu_hat_sup)``.

    Raises
    ------
    InvalidArgumentError
        Naming the argument.
    """
    if not isinstance(network, Network):
        raise InvalidArgumentError("network must be a ctabs.Network", "network")
    method = _v.choice(method, "method", ("auto", "eigh", "gershgorin", "cholesky", "sparse"))
    nu_hat_sup = _v.real(nu_hat_sup, "nu_hat_sup", lo=0.0)
    if not isinstance(raise_on_failure, bool | np.bool_):
        raise InvalidArgumentError(
            f"raise_on_failure: need True or False, got {raise_on_failure!r}", "raise_on_failure"
        )
    if joint_synthesis is not None and not isinstance(joint_synthesis, bool | np.bool_):
        raise InvalidArgumentError(
            f"joint_synthesis: need None, True or False, got {joint_synthesis!r}",
            "joint_synthesis",
        )
    return method, nu_hat_sup


def _certificate_list(
    network: Network, certificates: StorageCertificate | Sequence[StorageCertificate]
) -> list[StorageCertificate]:
    """One certificate per subsystem (a single certificate stands for every subsystem)."""
    N = network.n_subsystems
    if isinstance(certificates, StorageCertificate):
        certs = [certificates] * N
    else:
        certs = list(certificates)
    if len(certs) != N:
        raise InvalidArgumentError(
            f"{len(certs)} certificates for {N} subsystems", argument="certificates"
        )
    return certs


def _check_certificates(network: Network, classes: Classes) -> tuple[str, float]:
    """Check that each distinct certificate belongs to its members' subsystems, that all
    share one mode and one τ, and that every c_i > 0; return ``(mode, tau)``.

    Raises
    ------
    InvalidArgumentError
        A certificate for another subsystem, mixed modes or sampling times.
    SolverError
        A certificate's ``alpha_gain`` is not a positive finite number.
    """
    reps = classes.representatives
    for k, c in enumerate(reps):
        if not isinstance(c, StorageCertificate):
            raise InvalidArgumentError(
                f"certificates contain a {type(c).__name__}", argument="certificates"
            )
        members = classes.members[k]
        groups = np.unique(network.group_of[members])
        for g in groups:
            if network.representatives[g] != c.subsystem:
                i = int(members[network.group_of[members] == g][0])
                raise InvalidArgumentError(
                    f"certificates[{i}] was synthesized for another subsystem "
                    f"({c.subsystem!r} vs {network.subsystems[i]!r})",
                    argument="certificates",
                )
    modes = {c.mode for c in reps}
    if len(modes) != 1:
        raise InvalidArgumentError(f"certificates mix modes {sorted(modes)}", "certificates")
    mode = modes.pop()
    taus = np.array([c.tau for c in reps])
    if np.ptp(taus) > 1e-12 * taus.max():
        raise InvalidArgumentError(
            f"certificates have different sampling times {sorted(set(taus.tolist()))}",
            "certificates",
        )
    for c in reps:
        # μ_i = 1/c_i and the network's α are undefined for a zero (or underflowed) c_i.
        if not (math.isfinite(c.alpha_gain) and c.alpha_gain > 0):
            raise SolverError(
                f"certificates: the storage function's lower gain alpha_gain = {c.alpha_gain!r} "
                "is not a positive finite number (the LMI data are badly scaled); composition "
                "needs c_i > 0"
            )
    return mode, float(taus[0])


def _check_con_2a(network: Network, M_hat: Any) -> None:
    """``Con_2a``: the abstract coupling M̂ equals M (nothing to check when not given).

    Raises
    ------
    CompositionError
        ``condition="Con_2a"``, with the largest entry difference.

    References
    ----------
    The paper's ``Con_2a``.
    """
    if M_hat is None:
        return
    Mh = sp.csr_matrix(M_hat, dtype=float)
    if Mh.shape != network.coupling.shape or abs(Mh - network.coupling).max() > 0:
        diff = (
            float(abs(Mh - network.coupling).max())
            if Mh.shape == network.coupling.shape
            else float("inf")
        )
        raise CompositionError(
            f"Con_2a fails: M_hat differs from M (largest entry difference {diff:.6g}, "
            f"shapes {Mh.shape} vs {network.coupling.shape})",
            condition="Con_2a",
        )


def _default_weights(
    network: Network,
    certs: list[StorageCertificate],
    classes: Classes,
    mode: Mode,
    nu_hat_sup: float,
    joint_synthesis: bool | None,
) -> tuple[list[StorageCertificate], np.ndarray, bool]:
    """μ when none is given: the mode's (paper: μ_i = 1, the case study's), or in sound
    mode μ and X̄ chosen jointly (docs/method.md §5), or μ_i = 1/c_i with the certificates'
    X̄ when that already satisfies ``Con_1a`` or a joint problem would be too large.

    Returns
    -------
    reps : list of StorageCertificate
        The distinct certificates, with the jointly chosen X̄ when ``joint``.
    mu : ndarray, (N,)
    joint : bool
        Whether μ and X̄ come from a joint synthesis.

    References
    ----------
    The paper's ``Thm: Comp1`` (μ), ``Con_1a`` and ``Eq_8a`` (X̄), ``Eq_22`` (μ_i = 1 in
    the case study).
    """
    reps, cls = classes.representatives, classes.of
    Qn = int(network.q2_offsets[-1])
    mu_fixed = np.array([1.0 / c.alpha_gain for c in reps])[cls]
    if mode.unit_mu:
        return reps, np.ones(network.n_subsystems), False
    if Qn == 0 or joint_synthesis is False:
        return reps, mu_fixed, False
    if Qn <= JOINT_LIMIT:
        new_reps, mu_arr = _run_joint(network, reps, classes, nu_hat_sup, "psd")
        return new_reps, mu_arr, True
    # μ_i = 1/c_i is the joint problem's optimum whenever Con_1a holds with the
    # certificates' X̄ (the objective only grows with μ); try that cheap check first
    A0 = con_1a_matrix(network, certs, mu_fixed)
    ok, _, _ = check_con_1a(A0, "sparse", estimate=False)
    nv = sum((c.subsystem.p + c.subsystem.q2) ** 2 for c in reps)
    if ok or joint_synthesis is None and nv > GERSHGORIN_MAX_VARS:
        return reps, mu_fixed, False
    new_reps, mu_arr = _run_joint(network, reps, classes, nu_hat_sup, "gershgorin")
    return new_reps, mu_arr, True


def _given_weights(mu: Any, N: int) -> np.ndarray:
    """The given μ as an (N,) array of positive numbers (a scalar for every subsystem)."""
    if np.ndim(mu) == 0:
        mu_arr = np.full(N, _v.positive(mu, "mu"))
    else:
        mu_arr = _v.as_vector(mu, "mu", N)
    if np.any(mu_arr <= 0):
        k = int(np.flatnonzero(mu_arr <= 0)[0])
        raise InvalidArgumentError(
            f"mu: every mu_i must be > 0, entry {k} is {float(mu_arr[k])!r}", "mu"
        )
    return mu_arr


def _verify_con_1a(
    network: Network,
    certs: list[StorageCertificate],
    mu: np.ndarray,
    method: str,
    raise_on_failure: bool,
) -> tuple[bool, float, str]:
    """``Con_1a`` (``[M; I]ᵀ X̄_cmp [M; I] ⪯ 0``, ``Def_3a``) by :func:`check_con_1a`.

    Raises
    ------
    CompositionError
        ``condition="Con_1a"`` when it fails and ``raise_on_failure``.

    References
    ----------
    The paper's ``Con_1a`` and ``Def_3a``.
    """
    A = con_1a_matrix(network, certs, mu)
    holds, bound, used = check_con_1a(A, method)
    if not holds and raise_on_failure:
        raise CompositionError(
            f"Con_1a fails: the largest eigenvalue of [M; I]ᵀ X̄_cmp [M; I] is "
            f"{bound:.6g} > 0 ({used}; Σq2 = {int(network.q2_offsets[-1])}); it must be <= 0",
            condition="Con_1a",
            max_eigenvalue=bound,
        )
    return holds, bound, used


def _network_constants(
    reps: list[StorageCertificate], cls: np.ndarray, mu: np.ndarray
) -> tuple[float, float, float, float]:
    """The network constants of ``Thm: Comp1`` (sound in both modes): ``(κ, ψ, rho_gain,
    alpha_gain)`` with ``κ = max κ_i``, ``ψ = Σ μ_i ψ_i``, ``ρ_ext(s) = ‖(μ_i L_i)‖₂ s``,
    ``α(s) = min_i(μ_i c_i) s²``.

    Raises
    ------
    CompositionError
        ``κ >= 1``.
    SolverError
        A constant is not finite.

    References
    ----------
    The paper's ``Thm: Comp1`` and ``Comp: Simulation Function1``; docs/method.md §5.
    """
    kap = np.array([c.kappa for c in reps])
    psi = np.array([c.psi for c in reps])
    L = np.array([c.rho_gain for c in reps])
    cc = np.array([c.alpha_gain for c in reps])
    kappa = float(kap.max())
    if not kappa < 1:
        raise CompositionError(f"κ = max κ_i = {kappa} must be < 1", condition="kappa<1")
    psi_net = float(np.sum(mu * psi[cls]))
    rho = float(np.linalg.norm(mu * L[cls]))
    alpha = float(np.min(mu * cc[cls]))
    for name, v in (("psi", psi_net), ("rho_gain", rho), ("alpha_gain", alpha)):
        if not math.isfinite(v):
            raise SolverError(f"network {name} is not finite ({v})")
    return kappa, psi_net, rho, alpha
