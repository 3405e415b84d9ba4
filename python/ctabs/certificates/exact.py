"""The exact law of the sampled error, and tight sound closeness bounds from it.

For the paper's class (affine subsystems, Gaussian noise, the interface ``Eq_405a`` with
``Con_2`` (BQ = AP), ``Con_3`` (D = BH) and ``M̂ = M``) the error
``e_i(t) = ξ_i(t) − P_i ξ̂_i(k)`` obeys, on each sampling period,
``de_i = (A_K e_i + B F e_i(kτ) + D (M C2 e(kτ))_i + b) dt + G dW_i`` with
``A_K = A + BK``: the interface cancels the coupling inside the period. Integrating
exactly gives the linear recursion (docs/exact-law.md)::

    e(k+1) = Φ e(k) + Γb + u(k) + h(k)

* ``Φ = blockdiag(e^{A_K τ} + Γ_i B_i F_i) + blockdiag(Γ_i D_i) · M · blockdiag(C2_i)``,
  ``Γ_i = ∫_0^τ e^{A_K s} ds`` (sparse, one block per subsystem);
* ``u_i(k) = −P_i (ν̂_i(k) + D̃_i ŵ_i(k) + q_i(k))``, bounded (q the quantization error,
  ``|q_j| ≤ η_j/2``; ν̂ over the inputs the policy applies; ŵ over Ŵ);
* ``h_i(k) ~ N(0, Σ_h,i)``, ``Σ_h,i = Σ_i + P_i R̃_i R̃_iᵀ P_iᵀ``, independent over i and k,
  with ``Σ_i = ∫_0^τ e^{A_K s} G Gᵀ e^{A_Kᵀ s} ds`` from the Lyapunov equation
  ``A_K Σ + Σ A_Kᵀ = e^{A_K τ} G Gᵀ e^{A_Kᵀ τ} − G Gᵀ`` (accurate for stiff gains, unlike
  Van Loan's block exponential, which holds ``e^{−A_K τ}``).

So ``e(k) = a_k + B_k + G_k``: a deterministic part (exact), a bounded part and a
Gaussian part ``N(0, S_k)``, ``S_{k+1} = Φ S_k Φᵀ + Σ_h``. The bounds below are unions over
the sampling instants ``k = 1..T`` (k = 0 is given: the error starts at ``e0``) of
per-instant tail bounds; every one of them is sound for the sampled error of the
interconnected network while the trajectories stay in the compact sets.

References
----------
Nejati & Zamani, *Compositional Construction of Finite MDPs for Continuous-Time
Stochastic Systems: A Dissipativity Approach*: ``Eq_5a`` (the subsystems),
``Eq_405a`` (the interface), ``Con_1``–``Con_3``, ``Def_3a``/``Con_1a`` (composition).
The error law and the bounds are ctabs' own: docs/exact-law.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy import special

from ctabs import _validation as _v
from ctabs.certificates import _lmi
from ctabs.certificates.modes import mode_of
from ctabs.exceptions import ConditionError, InvalidArgumentError, SolverError
from ctabs.systems import Classes

__all__ = [
    "SubsystemErrorLaw",
    "ErrorLaw",
    "DiscreteCertificate",
    "subsystem_error_law",
    "error_law",
    "discrete_certificate",
]

DENSE_LIMIT = 1500
"""Largest Σn_i for which the exact covariance S_k and the exact worst case of the
bounded part are computed densely (small networks)."""

_U = float(np.finfo(float).eps) / 2.0


# ----------------------------------------------------------------------------------------
# one subsystem


@dataclass(frozen=True, eq=False)
class SubsystemErrorLaw:
    """The exact one-period error map of one subsystem (one certificate).

    Attributes
    ----------
    A_K : ndarray (n, n)
        ``A + B K``.
    expm : ndarray (n, n)
        ``e^{A_K τ}``.
    Gamma : ndarray (n, n)
        ``Γ = ∫_0^τ e^{A_K s} ds``.
    Phi : ndarray (n, n)
        The local block ``e^{A_K τ} + Γ B F``.
    GammaD : ndarray (n, p)
        ``Γ D``: the coupling through the sampled internal input.
    Gamma_b : ndarray (n,)
        ``Γ b``.
    Sigma : ndarray (n, n)
        Covariance of the concrete noise over one period.
    Sigma_h : ndarray (n, n)
        ``Σ + P R̃ R̃ᵀ Pᵀ``: with the abstraction's own noise.
    Sigma_abs : ndarray (n, n)
        ``P R̃ R̃ᵀ Pᵀ`` alone.
    """

    A_K: np.ndarray
    expm: np.ndarray
    Gamma: np.ndarray
    Phi: np.ndarray
    GammaD: np.ndarray
    Gamma_b: np.ndarray
    Sigma: np.ndarray
    Sigma_h: np.ndarray
    Sigma_abs: np.ndarray


def _inflate_psd(S: np.ndarray) -> np.ndarray:
    """Symmetrize and add a rounding margin on the diagonal: a computed covariance must
    not come out below the true one (that would make a bound unsound)."""
    S = _lmi.sym(S)
    if S.size == 0:
        return S
    nrm = float(np.linalg.norm(S, 2))
    lam_min = float(np.linalg.eigvalsh(S)[0])
    pad = _lmi.rounding_tol(S.shape[0], nrm) + max(0.0, -lam_min)
    return S + pad * np.eye(S.shape[0])


def subsystem_error_law(cert: Any) -> SubsystemErrorLaw:
    """Φ_i, Γ_i, Σ_i of one storage certificate (a sound-mode ``StorageCertificate``).

    Raises
    ------
    ConditionError
        ``A + BK`` is not Hurwitz (then the certificate's ``Con_1`` does not hold).
    """
    s = cert.subsystem
    n = s.n
    tau = float(cert.tau)
    A_K = s.A + s.B @ cert.K
    eig = np.linalg.eigvals(A_K)
    if not np.all(eig.real < 0):
        raise ConditionError(
            f"A + BK has an eigenvalue with real part {float(eig.real.max()):.6g} >= 0: the "
            "certificate's feedback K does not stabilize the subsystem (Con_1)",
            condition="Con_1",
        )
    # e^{[[A_K, I], [0, 0]] τ} = [[e^{A_K τ}, Γ], [0, I]]: no e^{+|A_K|τ} anywhere, so it
    # stays accurate for stiff gains
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n] = A_K * tau
    aug[:n, n:] = np.eye(n) * tau
    E = sla.expm(aug)
    Ek, Gamma = E[:n, :n], E[:n, n:]
    GG = s.G @ s.G.T
    rhs = Ek @ GG @ Ek.T - GG
    Sigma = _lmi.sym(sla.solve_continuous_lyapunov(A_K, rhs))
    # a posteriori error bound: the error E of Σ solves A_K E + E A_Kᵀ = −R for the
    # residual R, so −‖R‖Y ⪯ E ⪯ ‖R‖Y with A_K Y + Y A_Kᵀ = −I
    R = A_K @ Sigma + Sigma @ A_K.T - rhs
    Y = sla.solve_continuous_lyapunov(A_K, -np.eye(n))
    err = float(np.linalg.norm(R, 2)) * float(np.linalg.norm(Y, 2)) * (1.0 + 1e-6)
    Sigma = _inflate_psd(Sigma + err * np.eye(n))
    Rt = np.asarray(cert.R_tilde, dtype=float)
    PR = cert.P @ Rt if Rt.size else np.zeros((n, 0))
    Sigma_h = _inflate_psd(Sigma + PR @ PR.T)
    Phi = Ek + Gamma @ s.B @ cert.F
    return SubsystemErrorLaw(
        A_K=A_K,
        expm=Ek,
        Gamma=Gamma,
        Phi=Phi,
        GammaD=Gamma @ s.D,
        Gamma_b=Gamma @ s.b,
        Sigma=Sigma,
        Sigma_h=Sigma_h,
        Sigma_abs=PR @ PR.T,
    )


# ----------------------------------------------------------------------------------------
# the network


def _block_diag(
    blocks: Sequence[np.ndarray],
    groups: Classes,
    row_off: np.ndarray,
    col_off: np.ndarray,
    shape: tuple[int, int],
) -> sp.csr_matrix:
    from ctabs.certificates.composition import _block_diag as bd

    return bd(list(blocks), groups, np.ones(groups.of.size), row_off, col_off, shape)


def _stack(vectors: Sequence[np.ndarray], groups: Classes, off: np.ndarray) -> np.ndarray:
    """Stack per-class vectors by member (vectorized per class)."""
    out = np.zeros(int(off[-1]))
    for k, v in enumerate(vectors):
        members = groups.members[k]
        if members.size == 0 or v.size == 0:
            continue
        idx = (off[:-1][members][:, None] + np.arange(v.size)[None, :]).ravel()
        out[idx] = np.tile(v, members.size)
    return out


@dataclass(eq=False)
class ErrorLaw:
    """The network's sampled-error recursion ``e(k+1) = Φ e(k) + Γb + u(k) + h(k)``.

    Built by :func:`error_law` from a sound ``NetworkCertificate``; identical subsystems
    share their blocks (``groups``).

    Attributes
    ----------
    Phi : scipy.sparse.csr_matrix (Σn, Σn)
    C1 : scipy.sparse.csr_matrix (Σq1, Σn)
        ``blockdiag(C1_i)``: ``ζ − ζ̂ = C1 e``.
    gamma_b : ndarray (Σn,)
    sigma_h_diag : ndarray (Σn,)
        ``diag Σ_h``.
    laws : list of SubsystemErrorLaw
        Per distinct certificate.
    groups : Classes
        The distinct certificates (``groups.representatives``) and their members.
    n_off, q1_off : ndarray (N + 1,)
        State and external-output offsets.
    """

    netcert: Any
    laws: list[SubsystemErrorLaw]
    groups: Classes
    n_off: np.ndarray
    q1_off: np.ndarray
    Phi: sp.csr_matrix
    C1: sp.csr_matrix
    gamma_b: np.ndarray
    sigma_h_diag: np.ndarray
    _discrete: Any = field(default=None, repr=False)
    nh_off: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Σn_i."""
        return int(self.n_off[-1])

    @property
    def abstract_off(self) -> np.ndarray:
        """Offsets of the stacked abstract states (n̂_i each: P_i is n_i × n̂_i)."""
        return self.n_off if self.nh_off is None else self.nh_off

    @property
    def n_hat(self) -> int:
        """Σn̂_i (= Σn_i unless some abstraction is of reduced order)."""
        return int(self.abstract_off[-1])

    @property
    def cls(self) -> np.ndarray:
        """Each subsystem's certificate class."""
        return self.groups.of

    @property
    def classes(self) -> list[Any]:
        """The distinct storage certificates."""
        return self.groups.representatives

    def sigma_h_full(self) -> sp.csr_matrix:
        """``blockdiag(Σ_h,i)`` (sparse)."""
        n = self.n
        return _block_diag(
            [lw.Sigma_h for lw in self.laws], self.groups, self.n_off, self.n_off, (n, n)
        )

    def m_norm_weights(self) -> list[np.ndarray]:
        """Per class ``M̄_i`` (the discrete certificate's μ_i multiplies them)."""
        return [c.M_bar for c in self.classes]

    @property
    def discrete(self) -> DiscreteCertificate:
        """The compositional discrete-time dissipativity certificate (κ_d), computed once."""
        if self._discrete is None:
            self._discrete = discrete_certificate(self)
        return self._discrete


def error_law(netcert: Any) -> ErrorLaw:
    """The sampled-error recursion of a sound network certificate.

    Raises
    ------
    InvalidArgumentError
        A paper-mode certificate: its constants are not a guarantee, so the exact law is
        not combined with them (use ``method="kushner"``).
    """
    from ctabs.certificates.composition import NetworkCertificate

    if not isinstance(netcert, NetworkCertificate):
        raise InvalidArgumentError(
            f"network_certificate must be a NetworkCertificate, got {type(netcert).__name__}",
            argument="network_certificate",
        )
    if not mode_of(netcert.mode).exact_law:
        raise InvalidArgumentError(
            "the exact-law (gaussian) bound needs a sound-mode certificate; paper-mode "
            "certificates allow only method='kushner'",
            argument="method",
        )
    groups = Classes.of_items(netcert.certificates)
    reps, cls = groups.representatives, groups.of
    laws = [subsystem_error_law(c) for c in reps]
    net = netcert.network
    n_i = np.array([c.subsystem.n for c in reps], dtype=np.int64)[cls]
    q1_i = np.array([c.subsystem.q1 for c in reps], dtype=np.int64)[cls]
    n_off = np.concatenate([[0], np.cumsum(n_i)]).astype(np.int64)
    q1_off = np.concatenate([[0], np.cumsum(q1_i)]).astype(np.int64)
    nh_i = np.array([np.shape(c.P)[1] for c in reps], dtype=np.int64)[cls]
    nh_off = np.concatenate([[0], np.cumsum(nh_i)]).astype(np.int64)
    n = int(n_off[-1])
    P_tot, Q_tot = int(net.p_offsets[-1]), int(net.q2_offsets[-1])
    Phi = _block_diag([lw.Phi for lw in laws], groups, n_off[:-1], n_off[:-1], (n, n))
    if P_tot and Q_tot and net.coupling.nnz:
        GD = _block_diag(
            [lw.GammaD for lw in laws], groups, n_off[:-1], net.p_offsets[:-1], (n, P_tot)
        )
        C2 = _block_diag(
            [c.subsystem.C2 for c in reps], groups, net.q2_offsets[:-1], n_off[:-1], (Q_tot, n)
        )
        Phi = sp.csr_matrix(Phi + GD @ net.coupling @ C2)
    Phi.sum_duplicates()
    C1 = _block_diag(
        [c.subsystem.C1 for c in reps], groups, q1_off[:-1], n_off[:-1], (int(q1_off[-1]), n)
    )
    gamma_b = _stack([lw.Gamma_b for lw in laws], groups, n_off)
    sig = _stack([np.diag(lw.Sigma_h).copy() for lw in laws], groups, n_off)
    return ErrorLaw(
        netcert=netcert,
        laws=laws,
        groups=groups,
        n_off=n_off,
        q1_off=q1_off,
        Phi=Phi,
        C1=C1,
        gamma_b=gamma_b,
        sigma_h_diag=sig,
        nh_off=nh_off,
    )


# ----------------------------------------------------------------------------------------
# the compositional discrete-time certificate (κ_d)


@dataclass(frozen=True, eq=False)
class DiscreteCertificate:
    """``‖Φ e‖²_M ≤ κ_d ‖e‖²_M`` for ``M = blockdiag(μ_i M̄_i)`` (docs/exact-law.md).

    Per subsystem ``‖Φ_i e + Γ_i D_i w‖²_{M̄_i} ≤ κ_d ‖e‖²_{M̄_i} +
    [w; C2_i e]ᵀ X̄_i [w; C2_i e]`` for all (e, w), and ``Con_1a`` on the ``μ_i X̄_i``
    with ``w = M C2 e``: the same compositionality condition as the continuous-time
    certificate (``Def_3a``), here for the sampled error.

    Attributes
    ----------
    kappa_d : float
    mu : ndarray (N,)
    X_bar : list of ndarray
        Per distinct certificate, ``[[X̄11, X̄12], [X̄21, X̄22]]`` (w block first).
    con1a_margin : float
        Upper bound on the largest eigenvalue of the Con_1a matrix (≤ 0).
    con1a_method : str
    c : float
        ``min_i μ_i λ_min(M̄_i) / λ_max(C1_iᵀ C1_i)``: ``‖C1 e‖² ≤ ‖e‖²_M / c``.
    """

    kappa_d: float
    mu: np.ndarray
    X_bar: list[np.ndarray]
    con1a_margin: float
    con1a_method: str
    c: float


def _class_mu(netcert: Any, groups: Classes) -> np.ndarray:
    """One μ per class: the network certificate's when it is constant on the class,
    else 1/c_i (the normalization of the continuous-time joint synthesis)."""
    mu = np.broadcast_to(np.asarray(netcert.mu, dtype=float), groups.of.shape)
    out = np.empty(len(groups))
    for k, c in enumerate(groups.representatives):
        m = mu[groups.members[k]]
        out[k] = float(m[0]) if m.size and np.ptp(m) == 0 else 1.0 / c.alpha_gain
    return out


def _local_lmi(law: SubsystemErrorLaw, cert: Any, kappa: float, X: np.ndarray) -> np.ndarray:
    """LHS − RHS of the per-subsystem inequality (must be ⪯ 0), variables (e, w)."""
    s = cert.subsystem
    p = s.p
    V = np.hstack([law.Phi, law.GammaD])
    lhs = V.T @ cert.M_bar @ V
    C2 = s.C2
    X11, X12, X22 = X[:p, :p], X[:p, p:], X[p:, p:]
    rhs_e = kappa * cert.M_bar + C2.T @ X22 @ C2
    rhs = np.block([[rhs_e, C2.T @ X12.T], [X12 @ C2, X11]]) if p else rhs_e
    return _lmi.sym(lhs - rhs)


def discrete_certificate(law: ErrorLaw) -> DiscreteCertificate:
    """Find κ_d and the X̄_i in one SDP (small networks: Con_1a as one LMI; large ones:
    its Gershgorin rows, an LP), then verify every inequality by eigenvalues.

    μ is fixed per class (see :func:`_class_mu`), so κ_d enters linearly: minimize it.

    Raises
    ------
    SolverError
        The solver's answer fails its a posteriori check.
    """
    from ctabs.certificates.composition import (
        JOINT_LIMIT,
        _con1a_operators,
        _gershgorin_constraints,
        check_con_1a,
    )

    netcert = law.netcert
    net = netcert.network
    reps = law.classes
    cls = law.cls
    mu_cls = _class_mu(netcert, law.groups)
    Qn = int(net.q2_offsets[-1])
    kap = cp.Variable(nonneg=True)
    Zs: list[Any] = []
    cons = []
    vecs = []
    scale_ref = 0.0
    for k, (c, lw) in enumerate(zip(reps, law.laws, strict=True)):
        s = c.subsystem
        p, q2, n = s.p, s.q2, s.n
        d = p + q2
        Z = cp.Variable((d, d), symmetric=True) if d else None
        Zs.append(Z)
        V = np.hstack([lw.Phi, lw.GammaD])
        lhs = mu_cls[k] * _lmi.sym(V.T @ c.M_bar @ V)
        sM = mu_cls[k] * float(np.max(np.linalg.eigvalsh(c.M_bar)))
        scale_ref = max(scale_ref, sM)
        if Z is None:
            rhs = kap * (mu_cls[k] * c.M_bar)
        else:
            C2 = s.C2
            rhs_e = kap * (mu_cls[k] * c.M_bar) + C2.T @ Z[p:, p:] @ C2
            rhs = (
                cp.bmat([[rhs_e, C2.T @ Z[:p, p:].T], [Z[:p, p:] @ C2, Z[:p, :p]]]) if p else rhs_e
            )
            vecs.append(cp.vec(Z, order="F"))
        mat = lhs - rhs
        cons.append(0.5 * (mat + mat.T) << -_lmi.SOLVE_MARGIN * sM * np.eye(n + p))
    if Qn and vecs:
        # classes without internal signals (p + q2 = 0) have no X̄ and no Con_1a term
        ops = [Es for Es in _con1a_operators(net, reps, law.groups) if Es]
        if Qn <= JOINT_LIMIT:
            stacked = [
                sp.hstack([E.reshape((Qn * Qn, 1), order="F") for E in Es]).tocsr() for Es in ops
            ]
            expr = sum(op @ v for op, v in zip(stacked, vecs, strict=True))
            Mexpr = cp.reshape(expr, (Qn, Qn), order="F")
            cons.append(0.5 * (Mexpr + Mexpr.T) << -_lmi.SOLVE_MARGIN * scale_ref * np.eye(Qn))
        else:
            cons += _gershgorin_constraints(
                ops, cp.hstack(vecs), Qn, 10 * _lmi.SOLVE_MARGIN * scale_ref
            )
    prob = cp.Problem(cp.Minimize(kap), cons)
    _lmi.solve(prob, "kappa_d", "the discrete-time dissipativity SDP for κ_d")
    kappa = float(_lmi.value(kap))
    Xbs = []
    for k, (c, _lw) in enumerate(zip(reps, law.laws, strict=True)):
        d = c.subsystem.p + c.subsystem.q2
        Xb = _lmi.sym(_lmi.value(Zs[k])) / mu_cls[k] if d else np.zeros((0, 0))
        Xbs.append(Xb)
    # verification: the smallest κ each class's inequality admits for its X̄ (the solver's
    # κ inflated by its margin), checked by eigenvalues
    kappa_v = kappa * (1.0 + 1e-6) + 1e-12
    for k, (c, lw) in enumerate(zip(reps, law.laws, strict=True)):
        mat = _local_lmi(lw, c, kappa_v, Xbs[k])
        ref = float(np.linalg.norm(mat)) + kappa_v * float(np.linalg.norm(c.M_bar)) + 1.0
        _lmi.verify_nsd(mat, "kappa_d", "the discrete-time dissipativity inequality", ref_norm=ref)
    mu = mu_cls[cls]
    margin, used = 0.0, "none"
    if Qn:
        from ctabs.certificates.composition import _block_diag as bd

        po, qo = net.p_offsets[:-1], net.q2_offsets[:-1]
        P_tot = int(net.p_offsets[-1])
        p_of = [c.subsystem.p for c in reps]
        X11 = bd(
            [X[:p, :p] for X, p in zip(Xbs, p_of, strict=True)],
            law.groups,
            mu,
            po,
            po,
            (P_tot, P_tot),
        )
        X12 = bd(
            [X[:p, p:] for X, p in zip(Xbs, p_of, strict=True)], law.groups, mu, po, qo, (P_tot, Qn)
        )
        X22 = bd(
            [X[p:, p:] for X, p in zip(Xbs, p_of, strict=True)], law.groups, mu, qo, qo, (Qn, Qn)
        )
        M = net.coupling
        T = M.T @ X12
        A = sp.csr_matrix(M.T @ X11 @ M + T + T.T + X22)
        holds, margin, used = check_con_1a(A, "auto")
        if not holds:
            raise SolverError(
                f"kappa_d: Con_1a fails a posteriori for the discrete certificate's X̄ "
                f"(largest eigenvalue {margin:.6g} > 0, {used}); the solver's answer is "
                "inaccurate"
            )
    c_vals = []
    for k, c in enumerate(reps):
        s = c.subsystem
        cc = float(np.max(np.linalg.eigvalsh(s.C1.T @ s.C1))) if s.q1 else 0.0
        lm = float(np.min(np.linalg.eigvalsh(c.M_bar)))
        c_vals.append(mu_cls[k] * lm / cc if cc > 0 else np.inf)
    return DiscreteCertificate(
        kappa_d=kappa_v,
        mu=mu,
        X_bar=Xbs,
        con1a_margin=float(margin),
        con1a_method=used,
        c=float(min(c_vals)),
    )


# ----------------------------------------------------------------------------------------
# the bounded part u and the moments


def _per_subsystem(name: str, value: Any, N: int) -> np.ndarray:
    arr = _v._numeric_array(value, name).reshape(-1)
    if arr.size == 1:
        arr = np.full(N, float(arr[0]))
    if arr.size != N:
        raise InvalidArgumentError(
            f"{name} must be one number or one per subsystem ({N}), got {arr.size} values", name
        )
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InvalidArgumentError(f"{name} must be finite and >= 0", name)
    return arr


def _stacked(name: str, value: Any, law: ErrorLaw, default: np.ndarray) -> np.ndarray:
    """A per-abstract-coordinate vector (Σn̂,), or one per-axis vector shared by all
    subsystems of equal abstract dimension, or None → default."""
    n = law.n_hat
    if value is None:
        return default
    arr = _v._numeric_array(value, name).reshape(-1)
    dims = np.diff(law.abstract_off)
    if arr.size != n:
        if dims.size and np.all(dims == arr.size):
            arr = np.tile(arr, dims.size)
        else:
            what = "Σn_i" if law.n_hat == law.n else "Σn̂_i (the abstract dimensions)"
            raise InvalidArgumentError(
                f"{name} must have {what} = {n} entries (stacked over the subsystems), got "
                f"{arr.size}",
                name,
            )
    if not np.all(np.isfinite(arr)):
        raise InvalidArgumentError(f"{name} must be finite", name)
    return arr


@dataclass(frozen=True)
class UBound:
    """Bounds on ``u_i = −P_i(ν̂_i + D̃_i ŵ_i + q_i)``: elementwise (Σn,) and in ``‖·‖_{M̄_i}``
    (N,), split by source."""

    elem: np.ndarray
    elem_nu: np.ndarray
    elem_w: np.ndarray
    elem_q: np.ndarray
    mnorm: np.ndarray


def u_bound(law: ErrorLaw, nu: np.ndarray, eta: np.ndarray) -> UBound:
    """Elementwise and M̄-norm bounds on the bounded part, per source.

    ``nu`` (N,): bound on ``‖ν̂_i‖₂``; ``eta`` (Σn̂,): cell widths (``|q_j| ≤ η_j/2``), stacked
    over the abstract states (``law.abstract_off``; n̂_i = n_i unless P_i is rectangular).
    """
    n = law.n
    e_nu, e_w, e_q = np.zeros(n), np.zeros(n), np.zeros(n)
    mn = np.zeros(law.cls.size)
    for k, c in enumerate(law.classes):
        members = law.groups.members[k]
        if members.size == 0:
            continue
        ni = c.subsystem.n
        idx = (law.n_off[:-1][members][:, None] + np.arange(ni)[None, :]).ravel()
        P = np.asarray(c.P, dtype=float)
        nhi = P.shape[1]
        idh = (law.abstract_off[:-1][members][:, None] + np.arange(nhi)[None, :]).ravel()
        absP = np.abs(P)
        rown = np.linalg.norm(P, axis=1)
        sq = sla.sqrtm(c.M_bar).real
        gP = float(np.linalg.norm(sq @ P, 2))
        e_nu[idx] = (nu[members][:, None] * rown[None, :]).ravel()
        qh = 0.5 * np.abs(eta[idh]).reshape(members.size, nhi)
        e_q[idx] = (qh @ absP.T).ravel()
        Dt = np.asarray(c.D_tilde, dtype=float)
        w_m = 0.0
        if Dt.size and np.any(Dt != 0):
            if c.W_hat is None:
                raise ConditionError(
                    "D_tilde != 0 needs W_hat (the box of abstract internal inputs) to bound "
                    "the P D̃ ŵ term of the sampled error",
                    condition="W_hat",
                )
            wmax = np.maximum(np.abs(c.W_hat[0]), np.abs(c.W_hat[1]))
            e_w[idx] = np.tile(np.abs(P @ Dt) @ wmax, members.size)
            w_m = float(np.linalg.norm(sq @ P @ Dt, 2) * np.linalg.norm(wmax))
        mn[members] = gP * nu[members] + w_m + gP * np.linalg.norm(qh, axis=1)
    return UBound(elem=e_nu + e_w + e_q, elem_nu=e_nu, elem_w=e_w, elem_q=e_q, mnorm=mn)


def _compress(m: np.ndarray, b: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """Distinct (|m|, b, s) triples with their counts: identical subsystems give
    identical rows, so a ring of 10^6 rooms evaluates a handful of tails per ε."""
    am = np.abs(m)
    if am.size <= 64:
        return am, b, s, np.ones(am.size)
    order = np.lexsort((s, b, am))
    a_, b_, s_ = am[order], b[order], s[order]
    new = np.ones(am.size, dtype=bool)
    new[1:] = (a_[1:] != a_[:-1]) | (b_[1:] != b_[:-1]) | (s_[1:] != s_[:-1])
    starts = np.nonzero(new)[0]
    cnt = np.diff(np.append(starts, am.size)).astype(float)
    return a_[starts], b_[starts], s_[starts], cnt


def _two_sided_tail(t: np.ndarray, am: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Upper bound on ``P(|m + X + c| ≥ ε)`` for ``X ~ N(0, s²)`` and any ``|c| ≤ b``,
    with ``t = ε − b``: ``P(|m + X| ≥ t) = Q((t − |m|)/s) + Q((t + |m|)/s)`` (1 if t ≤ 0)."""
    out = np.ones_like(t)
    pos = t > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        sp_ = np.where(s > 0, s, 1.0)
        tail = special.ndtr(-(t - am) / sp_) + special.ndtr(-(t + am) / sp_)
    det = np.where(am >= t, 1.0, 0.0)
    val = np.where(s > 0, tail, det)
    out[pos] = val[pos]
    return np.minimum(out, 1.0)


RUBEN_TERMS = 1 << 14
"""Terms of the mixture series of a weighted χ² sum (see :func:`_weighted_chi2_tail`)."""
RUBEN_SPREAD = 500.0
"""Eigenvalues below λ_max / RUBEN_SPREAD are raised to it (a sound dominance) so the
series converges within RUBEN_TERMS terms."""


def ruben_weights(lam: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Mixture weights c_k ≥ 0 and scale β of ``Σ_j λ'_j Z_j² =_d β χ²_{d+2K}``, K ~ c
    (Ruben's representation), for eigenvalues λ'_j ≥ λ_j rounded up onto a geometric
    grid (ratio 1.01, so equal blocks share one factor): pathwise the weighted sum only
    grows, so its tail bounds the original one. Returns (c[:RUBEN_TERMS], β, d)."""
    from scipy.signal import fftconvolve

    lam = np.asarray(lam, dtype=float)
    lam = lam[lam > 0]
    d = int(lam.size)
    if d == 0:
        return np.zeros(0), 0.0, 0
    lmax = float(lam.max())
    lam = np.maximum(lam, lmax / RUBEN_SPREAD)
    beta = float(lam.min())
    # round each λ up onto the grid β·1.01^j
    j = np.ceil(np.log(lam / beta) / math.log(1.01) - 1e-12)
    j = np.maximum(j, 0)
    levels, counts = np.unique(j, return_counts=True)
    K = RUBEN_TERMS
    k = np.arange(K, dtype=float)
    logc0 = 0.0
    c = np.zeros(K)
    c[0] = 1.0
    for lv, cnt in zip(levels, counts, strict=True):
        lam_g = beta * 1.01**lv
        g = 1.0 - beta / lam_g
        s_ = 0.5 * cnt
        logc0 += s_ * math.log(beta / lam_g)
        if g <= 0:
            continue
        # coefficients of (1 − g z)^{−s}: Γ(s + k)/(Γ(s) k!) g^k, in logs
        la = (
            special.gammaln(s_ + k) - special.gammaln(s_) - special.gammaln(k + 1) + k * math.log(g)
        )
        a = np.exp(la)
        c = np.clip(fftconvolve(c, a)[:K], 0.0, None)
    c = c * math.exp(logc0)
    # drop the tail of the mixture once the weight left is below 1e-15: the dropped
    # weight is counted as probability 1 in the tail, so this only costs 1e-15
    cum = np.cumsum(c)
    cut = int(np.searchsorted(cum, min(1.0, float(cum[-1])) - 1e-15)) + 1
    return c[: min(cut, K)], beta, d


def _weighted_chi2_tail(w: tuple[np.ndarray, float, int], x: float) -> float:
    """Upper bound on ``P(Σ λ_j Z_j² ≥ x)`` from :func:`ruben_weights`: the series of χ²
    tails truncated, with the missing weight counted as probability 1."""
    c, beta, d = w
    if d == 0:
        return 0.0 if x > 0 else 1.0
    if x <= 0:
        return 1.0
    k = np.arange(c.size, dtype=float)
    tails = special.gammaincc(0.5 * d + k, 0.5 * x / beta)
    rest = max(0.0, 1.0 - float(np.sum(c)))
    return float(min(1.0, float(np.dot(c, tails)) + rest + 1e-13))


def _chernoff(lam: np.ndarray, mt: np.ndarray, t: float) -> float:
    """``P(‖m + Y‖ ≥ t)``, Y ~ N(0, diag λ) in its eigenbasis (m → mt): the Chernoff bound
    ``inf_θ exp(−θt² − ½Σ log(1 − 2θλ) + Σ θ mt²/(1 − 2θλ))``; any θ is sound."""
    from scipy.optimize import minimize_scalar

    lam = np.clip(lam, 0.0, None)
    lmax = float(lam.max()) if lam.size else 0.0
    if t <= 0:
        return 1.0
    if lmax <= 0:
        return 1.0 if float(np.linalg.norm(mt)) >= t else 0.0
    m2 = mt * mt

    def f(x: float) -> float:
        th = x / (2.0 * lmax)
        d = 1.0 - 2.0 * th * lam
        return float(-th * t * t - 0.5 * np.sum(np.log(d)) + np.sum(th * m2 / d))

    r = minimize_scalar(f, bounds=(0.0, 1.0 - 1e-12), method="bounded", options={"xatol": 1e-10})
    val = min(f(float(r.x)), 0.0)
    return float(min(1.0, math.exp(val)))


@dataclass
class Moments:
    """What the tails need, over k = 0..T (docs/exact-law.md).

    ``m[k]`` = C1 a_k (exact mean of the output error without the bounded part),
    ``b[k]`` ≥ |C1 B_k| elementwise, ``s[k]`` ≥ sd((C1 G_k)_j); ``dense`` says whether b
    and s are exact (small networks) or from the elementwise recursions.
    """

    T: int
    m: list[np.ndarray]
    b: list[np.ndarray]
    s: list[np.ndarray]
    dense: bool
    cov: list[np.ndarray] | None
    a_mnorm: np.ndarray
    u_mnorm: float
    lam_h: float
    compressed: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    _eig: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    _ruben: dict[int, tuple[np.ndarray, float, int]] = field(default_factory=dict)

    def ruben(self, k: int) -> tuple[np.ndarray, float, int]:
        """The weighted-χ² mixture weights of C1 S_k C1ᵀ (computed once per instant)."""
        hit = self._ruben.get(k)
        if hit is None:
            hit = self._ruben[k] = ruben_weights(self.eig(k)[0])
        return hit

    def eig(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Eigenvalues (padded by their rounding error) and eigenvectors of C1 S_k C1ᵀ."""
        hit = self._eig.get(k)
        if hit is None:
            assert self.cov is not None
            lam, V = np.linalg.eigh(self.cov[k])
            pad = _lmi.rounding_tol(lam.size, float(np.abs(lam).max()) if lam.size else 0.0)
            hit = self._eig[k] = (np.clip(lam, 0.0, None) + pad, V)
        return hit


class _BlockRecursion:
    """Block-level recursions for large networks, exact within each subsystem.

    The elementwise recursions apply the triangle inequality to every entry of Φ, which
    compounds within a subsystem whose own dynamics rotate (|Φ_ii| can exceed 1 while Φ_ii
    contracts). Here each subsystem keeps a full covariance bound S̄_i ⪰ Cov(G_{k,i}), and
    the sum over the blocks of row i, Φ_ii G_i + Σ_j Φ_ij G_j (correlated), is bounded by
    ``Cov(Σ_j X_j) ⪯ Σ_j Cov(X_j)/p_j`` for any p_j > 0 with Σ p_j = 1 (Cauchy–Schwarz on
    every direction; p_j ∝ the square root of each term's trace). The bounded part is
    tracked as a norm per subsystem, ``‖B_{k,i}‖_{M̄_i}``, through the induced norms of the
    blocks of Φ. Cost O(T · (N + number of coupled pairs) · n_max³).
    """

    def __init__(self, law: ErrorLaw, ub: UBound) -> None:
        N = law.cls.size
        dims = np.diff(law.n_off)
        self.nmax = nm = int(dims.max()) if N else 0
        blk = np.repeat(np.arange(N), dims)
        loc = np.arange(law.n) - law.n_off[blk]
        C = law.Phi.tocoo()
        r, c, v = C.row, C.col, C.data
        same = blk[r] == blk[c]
        self.Dg = np.zeros((N, nm, nm))
        np.add.at(self.Dg, (blk[r[same]], loc[r[same]], loc[c[same]]), v[same])
        pr, pc = blk[r[~same]], blk[c[~same]]
        key = pr * max(N, 1) + pc
        ukey, pidx = np.unique(key, return_inverse=True)
        self.pi, self.pj = ukey // max(N, 1), ukey % max(N, 1)
        self.Op = np.zeros((ukey.size, nm, nm))
        np.add.at(self.Op, (pidx.reshape(-1), loc[r[~same]], loc[c[~same]]), v[~same])
        self.Sh = np.zeros((N, nm, nm))
        Mh = np.zeros((N, nm, nm))
        Mhi = np.zeros((N, nm, nm))
        for k, (cert, lw) in enumerate(zip(law.classes, law.laws, strict=True)):
            m = law.groups.members[k]
            ni = cert.subsystem.n
            sq = sla.sqrtm(cert.M_bar).real
            self.Sh[m, :ni, :ni] = lw.Sigma_h
            Mh[m, :ni, :ni] = sq
            Mhi[m, :ni, :ni] = np.linalg.inv(sq)
        self.S = np.zeros((N, nm, nm))
        self.b = np.zeros(N)
        self.u = ub.mnorm
        # induced norms ‖M̄_i^{1/2} Φ_ij M̄_j^{-1/2}‖₂ of the blocks
        self.nd = _norm2(np.einsum("iab,ibc,icd->iad", Mh, self.Dg, Mhi))
        self.npair = _norm2(np.einsum("pab,pbc,pcd->pad", Mh[self.pi], self.Op, Mhi[self.pj]))
        Co = law.C1.tocoo()
        ob = blk[Co.col]
        self.q = law.C1.shape[0]
        self.C1p = np.zeros((self.q, nm))
        np.add.at(self.C1p, (Co.row, loc[Co.col]), Co.data)
        self.out_blk = np.zeros(self.q, dtype=np.int64)
        self.out_blk[Co.row] = ob
        self.g = np.linalg.norm(np.einsum("la,lab->lb", self.C1p, Mhi[self.out_blk]), axis=1)

    def step(self) -> None:
        N = self.S.shape[0]
        D = np.einsum("iab,ibc,idc->iad", self.Dg, self.S, self.Dg)
        A = np.einsum("pab,pbc,pdc->pad", self.Op, self.S[self.pj], self.Op)
        s0 = np.sqrt(np.clip(np.trace(D, axis1=1, axis2=2), 0.0, None))
        sp_ = np.sqrt(np.clip(np.trace(A, axis1=1, axis2=2), 0.0, None))
        tot = s0 + np.bincount(self.pi, weights=sp_, minlength=N)
        new = self.Sh.copy()
        ok = s0 > 0
        new[ok] += (tot[ok] / s0[ok])[:, None, None] * D[ok]
        okp = sp_ > 0
        np.add.at(new, self.pi[okp], (tot[self.pi[okp]] / sp_[okp])[:, None, None] * A[okp])
        self.S = 0.5 * (new + np.transpose(new, (0, 2, 1))) * (1.0 + 16 * _U)
        self.b = (
            self.nd * self.b
            + np.bincount(self.pi, weights=self.npair * self.b[self.pj], minlength=N)
            + self.u
        ) * (1.0 + 8 * _U)

    def sd_out(self) -> np.ndarray:
        S = self.S[self.out_blk]
        v = np.einsum("la,lab,lb->l", self.C1p, S, self.C1p)
        return np.sqrt(np.clip(v, 0.0, None))

    def bounded_out(self) -> np.ndarray:
        return self.g * self.b[self.out_blk]


def _norm2(A: np.ndarray) -> np.ndarray:
    """Spectral norms of a stack of small matrices (with a rounding margin)."""
    if A.shape[0] == 0:
        return np.zeros(0)
    if A.shape[1] == 1 and A.shape[2] == 1:
        return np.abs(A[:, 0, 0]) * (1.0 + 4 * _U)
    return np.linalg.norm(A, ord=2, axis=(1, 2)) * (1.0 + 64 * A.shape[1] * _U)


def moments(law: ErrorLaw, T: int, nu: np.ndarray, e0: np.ndarray, eta: np.ndarray) -> Moments:
    """The deterministic, bounded and Gaussian parts of the output error, k = 0..T."""
    n = law.n
    ub = u_bound(law, nu, eta)
    Phi, C1 = law.Phi, law.C1
    a = e0.copy()
    ms, bs, ss = [C1 @ a], [np.zeros(C1.shape[0])], [np.zeros(C1.shape[0])]
    a_list = [a]
    dense = n <= DENSE_LIMIT
    cov: list[np.ndarray] | None = None
    if dense:
        Pd = Phi.toarray()
        C1d = C1.toarray()
        Sh = law.sigma_h_full().toarray()
        S = np.zeros((n, n))
        W = C1d.copy()  # C1 Φ^m
        bacc = np.zeros(C1.shape[0])
        cov = [np.zeros((C1.shape[0], C1.shape[0]))]
        # the worst case over the box ū is exact for that box; the block norms bound the
        # same u through ‖u_i‖_{M̄_i} (a different outer set): both hold, take the smaller
        blocks_d = _BlockRecursion(law, ub)
        for _ in range(T):
            blocks_d.step()
            a = Pd @ a + law.gamma_b
            S = Pd @ S @ Pd.T + Sh
            S = 0.5 * (S + S.T)
            bacc = bacc + np.abs(W) @ ub.elem
            W = W @ Pd
            Cy = C1d @ S @ C1d.T
            Cy = 0.5 * (Cy + Cy.T)
            cov.append(Cy)
            ms.append(C1d @ a)
            bs.append(np.minimum(bacc, blocks_d.bounded_out()))
            # rounding margin: the computed variance must not fall below the true one
            dg = np.clip(np.diag(Cy), 0.0, None)
            ss.append(np.sqrt(dg * (1.0 + 64 * n * _U)))
            a_list.append(a)
    else:
        absPhi = abs(Phi)
        absC1 = abs(C1)
        beta = np.zeros(n)
        sig = np.zeros(n)
        blocks = _BlockRecursion(law, ub)
        for _ in range(T):
            a = Phi @ a + law.gamma_b
            beta = absPhi @ beta + ub.elem
            sig = np.sqrt((absPhi @ sig) ** 2 + law.sigma_h_diag) * (1.0 + 8 * _U)
            blocks.step()
            ms.append(C1 @ a)
            # both recursions are sound: take the smaller per output coordinate
            bs.append(np.minimum(absC1 @ beta, blocks.bounded_out()))
            ss.append(np.minimum(absC1 @ sig, blocks.sd_out()) * (1.0 + 8 * _U))
            a_list.append(a)
    # M-norm data for the κ_d route
    a_mn = np.zeros(T + 1)
    lam_h = 0.0
    reps = law.classes
    mu_cls = _class_mu(law.netcert, law.groups)
    u_m2 = 0.0
    for k, c in enumerate(reps):
        members = law.groups.members[k]
        ni = c.subsystem.n
        idx = (law.n_off[:-1][members][:, None] + np.arange(ni)[None, :]).ravel()
        sq = sla.sqrtm(c.M_bar).real
        lw = law.laws[k]
        lam_h = max(
            lam_h, mu_cls[k] * float(np.linalg.eigvalsh(_lmi.sym(sq @ lw.Sigma_h @ sq))[-1])
        )
        u_m2 += mu_cls[k] * float(np.sum(ub.mnorm[members] ** 2))
        for j, av in enumerate(a_list):
            blk = av[idx].reshape(members.size, ni)
            a_mn[j] += mu_cls[k] * float(np.einsum("ij,jk,ik->", blk, c.M_bar, blk))
    return Moments(
        T=T,
        m=ms,
        b=bs,
        s=ss,
        dense=dense,
        cov=cov,
        a_mnorm=np.sqrt(a_mn),
        u_mnorm=math.sqrt(u_m2),
        lam_h=lam_h * (1.0 + 64 * _U),
    )


# ----------------------------------------------------------------------------------------
# the bounds


def _inf_terms(mo: Moments, eps: float) -> np.ndarray:
    """Per instant k = 0..T: Σ_j P(|(C1 e_k)_j| ≥ ε) bounds (k = 0 is deterministic)."""
    out = np.zeros(mo.T + 1)
    if not mo.compressed:
        mo.compressed = [_compress(mo.m[k], mo.b[k], mo.s[k]) for k in range(mo.T + 1)]
    for k, (am, b, s, cnt) in enumerate(mo.compressed):
        tail = _two_sided_tail(eps - b, am, s)
        out[k] = float(np.sum(cnt * tail))
    return out


def _two_terms_kappa_d(mo: Moments, dc: DiscreteCertificate, n: int, eps: float) -> np.ndarray:
    """χ² dominance: ``P(χ²_n ≥ (√c ε − ‖a_k‖_M − ‖B_k‖_M)² / s_k)``."""
    out = np.ones(mo.T + 1)
    kd = dc.kappa_d
    rc = math.sqrt(dc.c) if math.isfinite(dc.c) else math.inf
    for k in range(mo.T + 1):
        geo = sum(kd**j for j in range(k))
        geo_half = sum(kd ** (0.5 * j) for j in range(k))
        sk = mo.lam_h * geo
        r = rc * eps - mo.a_mnorm[k] - mo.u_mnorm * geo_half
        if r <= 0:
            out[k] = 1.0
        elif sk <= 0:
            out[k] = 0.0
        else:
            out[k] = float(special.gammaincc(0.5 * n, 0.5 * r * r / sk))
    return out


def _two_terms_dense(mo: Moments, eps: float) -> np.ndarray:
    """Exact covariance: min of ``P(λ_max χ²_q ≥ (ε − ‖b_k‖ − ‖m_k‖)²)`` and the noncentral
    Chernoff bound at ``t = ε − ‖b_k‖``."""
    assert mo.cov is not None
    out = np.ones(mo.T + 1)
    for k in range(mo.T + 1):
        bk = float(np.linalg.norm(mo.b[k]))
        mk = mo.m[k]
        t = eps - bk
        if k == 0:
            out[k] = 1.0 if float(np.linalg.norm(mk)) >= eps else 0.0
            continue
        if t <= 0:
            continue
        lam, V = mo.eig(k)
        q = lam.size
        r = t - float(np.linalg.norm(mk))
        chi = 1.0 if r <= 0 else float(special.gammaincc(0.5 * q, 0.5 * r * r / lam[-1]))
        if r > 0 and chi > 1e-12:
            chi = min(chi, _weighted_chi2_tail(mo.ruben(k), r * r))
        if chi > 1e-12 and float(np.linalg.norm(mk)) > 0.01 * t:
            # the noncentral Chernoff bound only pays where the mean is not negligible
            # (Ruben's series handles the central part nearly exactly)
            chi = min(chi, _chernoff(lam, V.T @ mk, t))
        out[k] = chi
    return out


def gaussian_terms(
    law: ErrorLaw, mo: Moments, eps: float, norm: str, *, use_kappa_d: bool = True
) -> np.ndarray:
    """Per-instant bounds (k = 0..T) of the exact-law method for one norm."""
    if norm == "inf":
        return _inf_terms(mo, eps)
    terms = np.ones(mo.T + 1)
    if mo.dense and mo.cov is not None:
        terms = np.minimum(terms, _two_terms_dense(mo, eps))
    if use_kappa_d:
        try:
            dc = law.discrete
        except (SolverError, ConditionError):
            dc = None
        if dc is not None:
            terms = np.minimum(terms, _two_terms_kappa_d(mo, dc, law.n, eps))
    return terms


def gaussian_bound(law: ErrorLaw, mo: Moments, eps: float, norm: str) -> float:
    """``P(∃ k ≤ T: ‖ζ(kτ) − ζ̂(k)‖ ≥ ε)`` ≤ the union over k of the per-instant bounds."""
    return float(min(1.0, np.sum(gaussian_terms(law, mo, eps, norm))))


def error_budget(law: ErrorLaw, mo: Moments, nu: np.ndarray, eta: np.ndarray) -> dict[str, Any]:
    """What the output error is made of, at the worst coordinate and the last instant:
    noise standard deviations (concrete Σ, abstraction R̃) and the bounded parts (ν̂, ŵ,
    quantization q, the deterministic a_k from e(0) and b).

    On the dense path (``mo.dense``) each line is propagated as the bound propagates it:
    the bounded parts through ``|C1 Φ^m|`` and the variances exactly, so the four
    bounded lines sum, per coordinate, to the dense recursion's bounded part. On larger
    networks they come from the elementwise recursions (``|C1| |Φ|^m``), upper bounds of
    each source's share. ``bounded_total`` and ``noise_sd_total`` are what the bound itself
    uses at the last instant (the smaller of its recursions): the largest ``|m_j| + b_j``
    and the largest ``s_j`` (docs/exact-law.md).
    """
    T = mo.T
    ub = u_bound(law, nu, eta)
    sources = (("nu_hat", ub.elem_nu), ("w_hat", ub.elem_w), ("quantization", ub.elem_q))
    n, q = law.n, law.C1.shape[0]
    parts = {name: np.zeros(q) for name, _ in sources}
    var_c, var_a = np.zeros(q), np.zeros(q)
    if mo.dense:
        Pd = law.Phi.toarray()
        Sc = _block_diag([lw.Sigma for lw in law.laws], law.groups, law.n_off, law.n_off, (n, n))
        Sa = _block_diag(
            [lw.Sigma_abs for lw in law.laws], law.groups, law.n_off, law.n_off, (n, n)
        )
        W = law.C1.toarray()  # C1 Φ^m
        for _ in range(T):
            absW = np.abs(W)
            for name, vec in sources:
                parts[name] += absW @ vec
            # diag(C1 Φ^m Σ Φ^mᵀ C1ᵀ), summed over m: a sum of nonnegative terms
            var_c += np.einsum("ij,ij->i", W, np.asarray((Sc @ W.T).T))
            var_a += np.einsum("ij,ij->i", W, np.asarray((Sa @ W.T).T))
            W = W @ Pd
        sd_c = np.sqrt(np.clip(var_c, 0.0, None))
        sd_a = np.sqrt(np.clip(var_a, 0.0, None))
    else:
        absPhi, absC1 = abs(law.Phi), abs(law.C1)
        for name, vec in sources:
            beta = np.zeros(n)
            for _ in range(T):
                beta = absPhi @ beta + vec
            parts[name] = absC1 @ beta
        conc = _stack([np.diag(lw.Sigma).copy() for lw in law.laws], law.groups, law.n_off)
        abst = _stack([np.diag(lw.Sigma_abs).copy() for lw in law.laws], law.groups, law.n_off)
        sc, sa = np.zeros(n), np.zeros(n)
        for _ in range(T):
            sc = np.sqrt((absPhi @ sc) ** 2 + conc)
            sa = np.sqrt((absPhi @ sa) ** 2 + abst)
        sd_c, sd_a = absC1 @ sc, absC1 @ sa

    def worst(v: np.ndarray) -> float:
        return float(v.max()) if v.size else 0.0

    return {
        "horizon": T,
        "noise_sd_concrete": worst(sd_c) if T else 0.0,
        "noise_sd_abstraction": worst(sd_a) if T else 0.0,
        "noise_sd_total": worst(mo.s[T]),
        "bounded_nu_hat": worst(parts["nu_hat"]),
        "bounded_w_hat": worst(parts["w_hat"]),
        "bounded_quantization": worst(parts["quantization"]),
        "deterministic_b_and_e0": float(max(np.abs(m).max() if m.size else 0.0 for m in mo.m)),
        "bounded_total": worst(np.abs(mo.m[T]) + mo.b[T]),
    }
