"""Storage-function synthesis for one subsystem (paper section 5; docs/soundness.md).

The storage function is ``S(x, x̂) = (x − P x̂)ᵀ M̄ (x − P x̂)`` (``Eq_7a``). Synthesis
solves ``Con_1`` (an LMI for M̄ and the feedback K), ``Con_2`` and ``Con_3`` (linear
equations for Q and H) and ``Eq_8a`` (an LMI for the supply-rate matrix X̄), then
computes the constants of Theorem ``Thm_3a``:

* ``mode="sound"`` (default): the constants that hold (docs/soundness.md): the Gronwall factor
  ``φ = (1 − e^{−κ̂τ})/κ̂``, the decay rate ``κ̂ = κ̃ − j/π`` left by Young's inequality,
  and ``ψ`` with the linear ``γ(s) = L s``.
* ``mode="paper"``: the constants exactly as the paper prints them (``τ e^{−κ̃τ}`` in
  place of φ, κ̃ in place of κ̂, its printed ρ_ext and ψ). They are *not* guarantees
  (docs/soundness.md); use them to compare with the paper.

Each mode's formulas live in :mod:`ctabs.certificates.modes`; :func:`synthesize_storage` runs its
steps in order: argument checks, ``Con_1``, ``Con_2``/``Con_3``, κ̄ and X̄ of ``Eq_8a``, and the
constants.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from ctabs import _validation as _v
from ctabs.certificates import _lmi
from ctabs.certificates.modes import MODE_NAMES, Mode, mode_of
from ctabs.exceptions import ConditionError, InfeasibleError, InvalidArgumentError, SolverError
from ctabs.systems import AffineSubsystem

__all__ = ["StorageCertificate", "abstracted_directions", "con2_basis", "synthesize_storage"]

MODES = MODE_NAMES
CON23_RTOL = 1e-9
"""Relative least-squares residual below which Con_2 / Con_3 count as solved."""
RANK_RTOL = 1e-10
"""Rank tolerance of ``P="auto"``: singular values of ``(I − BB⁺)A`` at most
``RANK_RTOL·‖A‖₂`` (and those of B at most ``RANK_RTOL·‖B‖₂``) count as zero. It lies below
CON23_RTOL, so a direction counted as free passes Con_2's residual check."""
VERTEX_LIMIT = 12
"""Enumerate the vertices of X × X̂ (2^{2n} points) for the Lipschitz constant up to this 2n."""


# ----------------------------------------------------------------------------------------
# argument handling


def _box(name: str, value: Any, dim: int, allow_none: bool = False) -> np.ndarray | None:
    """A box ``(lower, upper)`` as a (2, dim) array, the certificate's public form."""
    if value is None and allow_none:
        return None
    b = _v.as_box(value, name, dim)
    return np.stack([b.lower, b.upper])


# ----------------------------------------------------------------------------------------
# the certificate


@dataclass(frozen=True, eq=False)
class StorageCertificate:
    """A stochastic storage function ``S(x, x̂) = (x − P x̂)ᵀ M̄ (x − P x̂)`` from the
    abstraction to one subsystem (Definition ``Def_1a``), with its constants.

    The dissipation inequality it certifies (``eq:V_dec``), for ``ξ ∈ X``, ``ξ̂ ∈ X̂``
    and the interface ``Eq_405a`` with feedback ``F``::

        E[S(ξ((k+1)τ), ξ̂(k+1))] ≤ κ S(ξ, ξ̂) + rho_gain·‖ν̂‖ + ψ
                                  + [w − ŵ; C2 ξ − Ĉ2 ξ̂]ᵀ X̄ [w − ŵ; C2 ξ − Ĉ2 ξ̂]

    and ``alpha_gain·‖C1 ξ − Ĉ1 ξ̂‖² ≤ S`` (``eq:V_dec1``). Only sampling instants are
    covered; the bound assumes the trajectories stay in the compact sets X, X̂ (and Ŵ).
    In ``mode="paper"`` the constants are the paper's printed ones, which are not sound
    (docs/soundness.md).

    Attributes
    ----------
    subsystem : AffineSubsystem
    M_bar, K, P, Q, H, F : ndarray
        Storage matrix, feedback of ``Con_1``, abstraction map (n × n̂; n̂ < n for a
        reduced-order abstraction), ``Con_2``/``Con_3`` solutions (Q is m × n̂), interface
        feedback on the sampled error.
    X_bar : ndarray, (p + q2, p + q2)
        ``[[X̄11, X̄12], [X̄21, X̄22]]`` of ``Eq_8a``; the first ``p`` rows belong to
        ``w − ŵ``.
    kappa, psi : float
        Contraction factor (< 1) and offset of ``eq:V_dec``.
    alpha_gain : float
        ``c`` in ``α(s) = c s²``.
    rho_gain : float
        ``L`` in ``ρ_ext(s) = γ(s) = L s``.
    kappa_tilde, kappa_hat, kappa_bar, pi, phi : float
        ``Con_1``'s decay rate, the rate left after Young's inequality (``= κ̃`` in paper
        mode), ``Eq_8a``'s κ̄ and π, the Gronwall factor (``τ e^{−κ̃τ}`` in paper mode).
    j : int
        Number of nonzero terms among ``B F``, ``D``, ``b`` (Young splits).
    tau : float
    mode : str
    X, X_hat : ndarray, (2, n) and (2, n̂)
        The compact state boxes ``[lower, upper]`` the constants hold on.
    delta : float
    R_tilde, D_tilde : ndarray
    W_hat : ndarray (2, p) or None
    margins : dict
        The a posteriori eigenvalue checks: for each condition the largest eigenvalue of
        its (scaled) matrix, which must be ≤ 0 (``Con_1``: the verified κ̃).
    P_source : {"identity", "given", "auto"}
        Where P came from (``"auto"``: :func:`con2_basis`, the largest P with ``Con_2``).
    """

    subsystem: AffineSubsystem
    M_bar: np.ndarray
    K: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    F: np.ndarray
    X_bar: np.ndarray
    kappa: float
    psi: float
    alpha_gain: float
    rho_gain: float
    kappa_tilde: float
    kappa_hat: float
    kappa_bar: float
    pi: float
    phi: float
    j: int
    tau: float
    mode: str
    X: np.ndarray
    X_hat: np.ndarray
    delta: float
    R_tilde: np.ndarray
    D_tilde: np.ndarray
    W_hat: np.ndarray | None
    margins: dict[str, float] = field(default_factory=dict)
    eta_bar: tuple[float, float, float] = (1.0, 1.0, 1.0)
    P_source: str = "identity"

    @property
    def n_hat(self) -> int:
        """n̂, the abstraction's dimension (P is n × n̂; n̂ < n: a reduced-order abstraction)."""
        return int(self.P.shape[1])

    def abstracted_away(self) -> np.ndarray:
        """Orthonormal basis (n × (n − rank P)) of the directions the abstraction leaves
        out: the orthogonal complement of span(P) (empty for a square invertible P; a
        square singular P such as diag(1, 0) leaves out its null directions too)."""
        U, sv, _ = np.linalg.svd(self.P)
        r = int(np.sum(sv > RANK_RTOL * sv[0])) if sv.size and sv[0] > 0 else 0
        return _readable_basis(U[:, r:])

    # blocks of X̄ -------------------------------------------------------------------
    @property
    def X_bar11(self) -> np.ndarray:
        """``X̄11`` (p × p), the ``w − ŵ`` block."""
        p = self.subsystem.p
        return self.X_bar[:p, :p]

    @property
    def X_bar12(self) -> np.ndarray:
        """``X̄12`` (p × q2)."""
        p = self.subsystem.p
        return self.X_bar[:p, p:]

    @property
    def X_bar21(self) -> np.ndarray:
        """``X̄21 = X̄12ᵀ`` (q2 × p)."""
        p = self.subsystem.p
        return self.X_bar[p:, :p]

    @property
    def X_bar22(self) -> np.ndarray:
        """``X̄22`` (q2 × q2), the internal-output block."""
        p = self.subsystem.p
        return self.X_bar[p:, p:]

    def storage(self, x: Any, x_hat: Any) -> np.ndarray:
        """``S(x, x̂)`` for points (last axis = state)."""
        e = np.asarray(x, dtype=float) - np.asarray(x_hat, dtype=float) @ self.P.T
        return np.einsum("...i,ij,...j->...", e, self.M_bar, e)

    def rho_ext(self, s: Any) -> Any:
        """``ρ_ext(s) = L s``."""
        return self.rho_gain * np.asarray(s, dtype=float)

    def alpha(self, s: Any) -> Any:
        """``α(s) = c s²``."""
        return self.alpha_gain * np.asarray(s, dtype=float) ** 2

    def with_X_bar(self, X_bar: Any) -> StorageCertificate:
        """The same certificate with another X̄, verified against ``Eq_8a``.

        Raises
        ------
        ConditionError
            ``Eq_8a`` does not hold for this X̄ (the message gives the eigenvalue).
        """
        s = self.subsystem
        Xb = _v.matrix(X_bar, "X_bar", s.p + s.q2, s.p + s.q2, scalar_identity=True)
        Xb = _lmi.sym(Xb)
        lam = _verify_eq8a(
            s, self.M_bar, self.F, self.pi, self.phi, self.kappa_bar, Xb, from_solver=False
        )
        margins = dict(self.margins)
        margins["Eq_8a"] = lam
        return replace(self, X_bar=Xb, margins=margins)

    def assumptions(self) -> str:
        """The assumptions under which the constants hold, in words."""
        base = (
            f"holds at sampling instants k·τ (τ = {self.tau:g}) for ξ ∈ X, ξ̂ ∈ X̂"
            + (", ŵ ∈ Ŵ" if self.W_hat is not None else "")
            + f", interface Eq_405a with the certificate's K, Q, H, F; δ = {self.delta:g}"
        )
        if self.n_hat < self.P.shape[0]:
            base += (
                f"; reduced-order abstraction: ξ̂ ∈ R^{self.n_hat}, P is "
                f"{self.P.shape[0]} × {self.n_hat} (the directions "
                f"{', '.join(abstracted_directions(self.abstracted_away()))} are abstracted "
                "away: the error e = ξ − Pξ̂ carries them)"
            )
        if np.any(self.R_tilde != 0):
            base += (
                "; with R̃ != 0 the abstraction's successor can leave X̂ (the sink): the "
                "inequality holds for the process stopped there (S := 0 in the sink), which "
                "is what the end-to-end guarantee uses, the sink being unsafe"
            )
        return mode_of(self.mode).storage_words + base

    def to_dict(self) -> dict[str, Any]:
        """Plain floats and lists (for results.json)."""

        def arr(a: np.ndarray | None) -> Any:
            return None if a is None else np.asarray(a, dtype=float).tolist()

        return {
            "mode": self.mode,
            "tau": float(self.tau),
            "kappa": float(self.kappa),
            "psi": float(self.psi),
            "alpha_gain": float(self.alpha_gain),
            "rho_gain": float(self.rho_gain),
            "kappa_tilde": float(self.kappa_tilde),
            "kappa_hat": float(self.kappa_hat),
            "kappa_bar": float(self.kappa_bar),
            "pi": float(self.pi),
            "phi": float(self.phi),
            "j": int(self.j),
            "M_bar": arr(self.M_bar),
            "K": arr(self.K),
            "P": arr(self.P),
            "Q": arr(self.Q),
            "H": arr(self.H),
            "F": arr(self.F),
            "X_bar": arr(self.X_bar),
            "X": arr(self.X),
            "X_hat": arr(self.X_hat),
            "delta": float(self.delta),
            "R_tilde": arr(self.R_tilde),
            "D_tilde": arr(self.D_tilde),
            "W_hat": arr(self.W_hat),
            "margins": {k: float(v) for k, v in self.margins.items()},
            "eta_bar": [float(v) for v in self.eta_bar],
            "P_source": self.P_source,
            "n": int(self.P.shape[0]),
            "n_hat": self.n_hat,
            "abstracted_away": arr(self.abstracted_away().T),
            "assumptions": self.assumptions(),
        }

    def __repr__(self) -> str:
        return (
            f"StorageCertificate(mode={self.mode!r}, kappa={self.kappa:.6g}, "
            f"psi={self.psi:.6g}, alpha_gain={self.alpha_gain:.6g}, "
            f"rho_gain={self.rho_gain:.6g}, kappa_tilde={self.kappa_tilde:.6g})"
        )


# ----------------------------------------------------------------------------------------
# Con_1


def _uncontrollable_modes(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Eigenvalues λ of A with rank [A − λI, B] < n (PBH test)."""
    n = A.shape[0]
    lams = np.linalg.eigvals(A)
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2) if B.size else 0.0, 1.0)
    bad = []
    for lam in lams:
        Mx = np.hstack([A - lam * np.eye(n), B.astype(complex)])
        sv = np.linalg.svd(Mx, compute_uv=False)
        if sv[n - 1] <= 1e-9 * scale:
            bad.append(lam)
    return np.array(bad, dtype=complex)


def _check_stabilizable(A: np.ndarray, B: np.ndarray, kappa_tilde: float | None) -> None:
    bad = _uncontrollable_modes(A, B)
    if bad.size == 0:
        return
    worst = bad[np.argmax(bad.real)]
    if worst.real >= 0:
        raise ConditionError(
            f"Con_1 cannot hold: (A, B) is not stabilizable; the uncontrollable mode "
            f"λ = {worst:.6g} has Re λ = {worst.real:.6g} >= 0",
            condition="Con_1",
        )
    if kappa_tilde is not None and kappa_tilde >= -2.0 * worst.real:
        raise ConditionError(
            f"Con_1 cannot hold for κ̃ = {kappa_tilde:.6g}: the uncontrollable mode "
            f"λ = {worst:.6g} limits the decay rate to κ̃ < −2·Re λ = {-2 * worst.real:.6g}",
            condition="Con_1",
        )


def _kappa_tilde_of(A: np.ndarray, B: np.ndarray, K: np.ndarray, M_bar: np.ndarray) -> float:
    """The largest κ̃ with (A+BK)ᵀM̄ + M̄(A+BK) ⪯ −κ̃ M̄ (a generalized eigenvalue),
    lowered by the eigenvalue rounding tolerance."""
    Acl = A + B @ K
    Lc = np.linalg.cholesky(_lmi.sym(M_bar))
    Li = np.linalg.inv(Lc)
    T = Li @ (Acl.T @ M_bar + M_bar @ Acl) @ Li.T
    lam = _lmi.max_eig(T)
    ref = 2 * np.linalg.norm(Acl, 2) * np.linalg.cond(M_bar)
    return -lam - _lmi.rounding_tol(A.shape[0], ref)


def _con1_free(
    A: np.ndarray, B: np.ndarray, kappa_tilde: float, k_max: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Solve Con_1 as the LMI in W = M̄⁻¹, Y = K W (docs/method.md §3).

    The LMI is divided by c0 = ‖A‖ + κ̃ + 1 and Y = (c0/‖B‖)·Ỹ, so that all entries are
    O(1) whatever κ̃ (gains of order κ̃/‖B‖ otherwise make the solver inaccurate)."""
    n, m = B.shape
    nb = np.linalg.norm(B, 2) if B.size else 0.0
    c0 = np.linalg.norm(A, 2) + kappa_tilde + 1.0
    sY = c0 / nb if nb > 0 else 1.0
    W = cp.Variable((n, n), symmetric=True)
    Yt = cp.Variable((m, n))
    tW = cp.Variable()
    tY = cp.Variable()
    ks = kappa_tilde * (1.0 + 10 * _lmi.SOLVE_MARGIN) + _lmi.SOLVE_MARGIN
    E = (A @ W + W @ A.T + ks * W) / c0 + (sY / c0) * (B @ Yt + Yt.T @ B.T)
    cons = [0.5 * (E + E.T) << 0, W >> np.eye(n), W << tW * np.eye(n)]
    if m:
        cons.append(cp.norm(Yt, 2) <= tY)
    else:
        cons.append(tY == 0)
    if k_max is not None:
        # ‖Y‖ ≤ k_max with W ⪰ I gives ‖K‖ = ‖Y W⁻¹‖ ≤ k_max (sufficient).
        cons.append(tY <= (k_max / sY) * (1.0 - 10 * _lmi.SOLVE_MARGIN))
    prob = cp.Problem(cp.Minimize(tW + tY), cons)
    _lmi.solve(prob, "Con_1", f"the Con_1 LMI in (W, Y) with κ̃ = {kappa_tilde:.6g}")
    Wv = _lmi.sym(_lmi.value(W))
    Yv = sY * _lmi.value(Yt) if m else np.zeros((0, n))
    M_bar = _lmi.sym(np.linalg.inv(Wv))
    K = Yv @ M_bar
    return M_bar, K


def _con1_fixed_M(
    A: np.ndarray,
    B: np.ndarray,
    M_bar: np.ndarray,
    kappa_tilde: float | None,
    k_max: float | None,
) -> tuple[np.ndarray, float | None]:
    """Con_1 with M̄ given: linear in K (and in κ̃ when κ̃ is searched); scaled so the
    entries are O(1) (K = s·K̃, the LMI divided by c0·‖M̄‖)."""
    n, m = B.shape
    nb = float(np.linalg.norm(B, 2)) if B.size else 0.0
    nm = float(np.linalg.norm(M_bar, 2))
    if kappa_tilde is None:
        assert k_max is not None
        c0 = np.linalg.norm(A, 2) + nb * k_max + 1.0
        sK = k_max
    else:
        c0 = np.linalg.norm(A, 2) + kappa_tilde + 1.0
        sK = float(c0 / nb) if nb > 0 else 1.0
    Kt = cp.Variable((m, n))
    Acl = A + sK * (B @ Kt)
    E = (Acl.T @ M_bar + M_bar @ Acl) / (c0 * nm)
    Mn = M_bar / (c0 * nm)
    cons = []
    obj: cp.Minimize | cp.Maximize
    if kappa_tilde is None:
        kt = cp.Variable()
        cons.append(0.5 * (E + E.T) + kt * Mn << -_lmi.SOLVE_MARGIN * Mn)
        cons.append(cp.norm(Kt, 2) <= 1.0 - 10 * _lmi.SOLVE_MARGIN)
        obj = cp.Maximize(kt)
    else:
        ks = kappa_tilde * (1.0 + 10 * _lmi.SOLVE_MARGIN) + _lmi.SOLVE_MARGIN
        cons.append(0.5 * (E + E.T) + ks * Mn << 0)
        if k_max is not None:
            cons.append(cp.norm(Kt, 2) <= k_max / sK)
        obj = cp.Minimize(cp.norm(Kt, 2))
    prob = cp.Problem(obj, cons)
    _lmi.solve(prob, "Con_1", "the Con_1 LMI in K with the given M_bar")
    kt_val = None if kappa_tilde is not None else float(_lmi.value(kt))
    return sK * _lmi.value(Kt), kt_val


def _con1_fixed_K(A: np.ndarray, B: np.ndarray, K: np.ndarray, kappa_tilde: float) -> np.ndarray:
    """Con_1 with K given: a Lyapunov LMI in M̄."""
    n = A.shape[0]
    Acl = A + B @ K
    Mv = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    ks = kappa_tilde * (1.0 + 10 * _lmi.SOLVE_MARGIN) + _lmi.SOLVE_MARGIN
    c0 = float(np.linalg.norm(Acl, 2)) + kappa_tilde + 1.0
    E = (Acl.T @ Mv + Mv @ Acl + ks * Mv) / c0
    prob = cp.Problem(cp.Minimize(t), [0.5 * (E + E.T) << 0, Mv >> np.eye(n), Mv << t * np.eye(n)])
    _lmi.solve(prob, "Con_1", "the Con_1 Lyapunov LMI in M_bar with the given K")
    return _lmi.sym(_lmi.value(Mv))


def _solve_con1(
    sub: AffineSubsystem,
    kappa_tilde: float | None,
    k_max: float | None,
    M_bar: np.ndarray | None,
    K: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``Con_1``: M̄ ≻ 0 and K with ``(A+BK)ᵀM̄ + M̄(A+BK) ⪯ −κ̃M̄``.

    A given pair (M̄, K) is verified; otherwise the missing ones are synthesized and the
    solver's answer is checked a posteriori.

    Returns
    -------
    M_bar, K : ndarray
    kappa_tilde : float
        The κ̃ used (given, or found).
    kappa_tilde_verified : float
        The largest κ̃ the returned pair satisfies, less the rounding tolerance.

    Raises
    ------
    ConditionError
        ``"M_bar>0"``, ``"Con_1"`` (not stabilizable, or the given pair fails), ``"k_max"``.
    InfeasibleError, SolverError
        The LMI is infeasible, or the solver's answer fails the a posteriori check.

    References
    ----------
    The paper's ``Con_1`` (with ``Eq_7a``'s M̄); docs/method.md §3.
    """
    if M_bar is not None:
        ev = np.linalg.eigvalsh(_lmi.sym(M_bar))
        if ev[0] <= 0:
            raise ConditionError(
                f"M_bar must be positive definite (Eq_7a); its smallest eigenvalue is {ev[0]:.6g}",
                condition="M_bar>0",
            )
        M_bar = _lmi.sym(M_bar)
    if M_bar is not None and K is not None:
        return _verify_given_con1(sub.A, sub.B, M_bar, K, kappa_tilde, k_max)
    _check_stabilizable(sub.A, sub.B, kappa_tilde)
    M_out, Kv, kappa_tilde = _synthesize_con1(sub.A, sub.B, kappa_tilde, k_max, M_bar, K)
    kt_ok = _kappa_tilde_of(sub.A, sub.B, Kv, M_out)
    if kt_ok < kappa_tilde:
        raise SolverError(
            f"Con_1 fails a posteriori: the solver's M_bar, K satisfy Con_1 only for "
            f"κ̃ <= {kt_ok:.9g} < κ̃ = {kappa_tilde:.9g}; the solver's answer is inaccurate"
        )
    if k_max is not None and sub.m and np.linalg.norm(Kv, 2) > k_max:
        raise SolverError(
            f"the solver's K has ‖K‖ = {np.linalg.norm(Kv, 2):.9g} > k_max = {k_max:.9g}"
        )
    return M_out, Kv, float(kappa_tilde), float(kt_ok)


def _verify_given_con1(
    A: np.ndarray,
    B: np.ndarray,
    M_bar: np.ndarray,
    K: np.ndarray,
    kappa_tilde: float | None,
    k_max: float | None,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``Con_1`` for a given pair (M̄, K): the κ̃ it achieves (a generalized eigenvalue),
    at least the asked one and > 0, and ``‖K‖ <= k_max``; returns as :func:`_solve_con1`."""
    kt_ok = _kappa_tilde_of(A, B, K, M_bar)
    if kappa_tilde is None:
        kappa_tilde = kt_ok
    if kt_ok < kappa_tilde:
        raise ConditionError(
            f"Con_1 fails for the given M_bar and K: (A+BK)ᵀM̄ + M̄(A+BK) ⪯ −κ̃M̄ holds "
            f"only for κ̃ <= {kt_ok:.6g}, but κ̃ = {kappa_tilde:.6g} was asked",
            condition="Con_1",
        )
    if k_max is not None and np.linalg.norm(K, 2) > k_max:
        raise ConditionError(
            f"the given K has ‖K‖ = {np.linalg.norm(K, 2):.6g} > k_max = {k_max:.6g}",
            condition="k_max",
        )
    if kt_ok <= 0:
        raise ConditionError(
            f"Con_1 needs κ̃ > 0; the given M_bar, K give at most {kt_ok:.6g}",
            condition="Con_1",
        )
    return M_bar, K, float(kappa_tilde), float(kt_ok)


def _synthesize_con1(
    A: np.ndarray,
    B: np.ndarray,
    kappa_tilde: float | None,
    k_max: float | None,
    M_bar: np.ndarray | None,
    K: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """``Con_1`` with at most one of M̄, K given: the LMI linear in the missing one
    (:func:`_con1_fixed_M`, :func:`_con1_fixed_K`) or in (W, Y) = (M̄⁻¹, K M̄⁻¹)
    (:func:`_con1_free`); without κ̃, the largest one under ``‖K‖ <= k_max`` (or, for a
    given K, just below its spectral abscissa). Returns ``(M̄, K, κ̃)``, not yet checked."""
    if M_bar is not None:
        if kappa_tilde is None and k_max is None:
            raise InvalidArgumentError(
                "with M_bar given, give kappa_tilde or k_max (the largest κ̃ under ‖K‖ <= k_max)",
                argument="kappa_tilde",
            )
        Kv, kt_found = _con1_fixed_M(A, B, M_bar, kappa_tilde, k_max)
        if kappa_tilde is None:
            assert kt_found is not None
            kappa_tilde = kt_found * (1.0 - 1e-6)
        return M_bar, Kv, kappa_tilde
    if K is not None:
        if kappa_tilde is None:
            abscissa = float(np.max(np.linalg.eigvals(A + B @ K).real))
            if abscissa >= 0:
                raise ConditionError(
                    f"Con_1 cannot hold: A + BK is not Hurwitz (spectral abscissa {abscissa:.6g})",
                    condition="Con_1",
                )
            kappa_tilde = -2.0 * abscissa * (1.0 - 1e-3)
        return _con1_fixed_K(A, B, K, kappa_tilde), K, kappa_tilde
    if kappa_tilde is None:
        if k_max is None:
            raise InvalidArgumentError(
                "give kappa_tilde (the decay rate of Con_1), or k_max (then the largest κ̃ "
                "under ‖K‖ <= k_max is found by bisection), or M_bar and K",
                argument="kappa_tilde",
            )
        kappa_tilde, M_out, Kv = _bisect_kappa_tilde(A, B, k_max)
        return M_out, Kv, kappa_tilde
    M_out, Kv = _con1_free(A, B, kappa_tilde, k_max)
    return M_out, Kv, kappa_tilde


def _bisect_kappa_tilde(
    A: np.ndarray, B: np.ndarray, k_max: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """Largest κ̃ for which Con_1 with ‖Y‖ ≤ k_max, W ⪰ I is feasible (quasi-convex);
    a candidate counts as feasible only if its answer passes the a posteriori check."""
    nb = float(np.linalg.norm(B, 2)) if B.size else 0.0
    hi = 2.0 * (float(np.linalg.norm(A, 2)) + nb * k_max) + 1.0
    lo = 0.0
    best: tuple[np.ndarray, np.ndarray] | None = None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        try:
            M_bar, K = _con1_free(A, B, mid, k_max)
            ok = bool(_kappa_tilde_of(A, B, K, M_bar) >= mid and np.linalg.norm(K, 2) <= k_max)
        except (InfeasibleError, SolverError):
            ok = False
        if ok:
            lo, best = mid, (M_bar, K)
        else:
            hi = mid
        if hi - lo <= 1e-6 * max(hi, 1e-9):
            break
    if best is None:
        raise InfeasibleError(
            f"Con_1 is infeasible for every κ̃ > 0 under ‖K‖ <= k_max = {k_max:.6g}",
            condition="Con_1",
        )
    return lo, best[0], best[1]


# ----------------------------------------------------------------------------------------
# Con_2, Con_3


def _range_basis(B: np.ndarray) -> np.ndarray:
    """Orthonormal basis of im(B) (singular values above ``RANK_RTOL·‖B‖₂``)."""
    if B.size == 0:
        return np.zeros((B.shape[0], 0))
    U, sv, _ = np.linalg.svd(B, full_matrices=False)
    r = int(np.sum(sv > RANK_RTOL * sv[0])) if sv[0] > 0 else 0
    return U[:, :r]


def _readable_basis(N: np.ndarray) -> np.ndarray:
    """The orthonormal basis of span(N) in ctabs' convention: pivoted QR of Nᵀ picks for
    each column j a pivot state s_j; column j is the unit vector of the span with a
    positive entry at s_j and zeros at the earlier pivots s_1..s_{j−1}. When the span
    contains state axes, the columns are those axes (a double integrator's P = [1; 0])."""
    if N.shape[1] == 0:
        return N
    Qf, R, _ = sla.qr(N.T, pivoting=True)
    Pm = N @ Qf
    d = np.diag(R)
    Pm = Pm * np.where(d < 0, -1.0, 1.0)[None, :]
    # entries that are zero but for rounding (the pivoting puts exact zeros there in
    # exact arithmetic): snapping them keeps P readable and moves Con_2 by ~1e-15
    Pm[np.abs(Pm) < 64 * np.finfo(float).eps] = 0.0
    return Pm


def con2_basis(A: Any, B: Any) -> tuple[np.ndarray, np.ndarray]:
    """The largest P satisfying ``Con_2`` (``B Q = A P``) and the directions it leaves out.

    ``Con_2`` asks ``im(AP) ⊆ im(B)``: P's columns must lie in the null space of
    ``(I − BB⁺)A``. Its orthonormal basis comes from an SVD of that matrix, singular
    values at most ``RANK_RTOL·‖A‖₂`` counting as zero.

    Parameters
    ----------
    A : array_like, (n, n)
    B : array_like, (n, m)

    Returns
    -------
    P : ndarray, (n, n̂)
        Orthonormal columns spanning that null space in ctabs' convention (column j has a
        positive entry at its pivot state and zeros at the pivots of the columns before
        it; state axes in the span are returned as axes). The identity when the null space
        is all of R^n (fully actuated drift). n̂ = 0 when no nonzero P satisfies ``Con_2``.
    complement : ndarray, (n, n − n̂)
        Orthonormal basis of the orthogonal complement of span(P), same convention: the
        directions a reduced-order abstraction abstracts away.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    Ur = _range_basis(B)
    Rm = A - Ur @ (Ur.T @ A)
    _, sv, Vt = np.linalg.svd(Rm)
    tol = RANK_RTOL * max(float(np.linalg.norm(A, 2)), np.finfo(float).tiny)
    rank = int(np.sum(sv > tol))
    if rank == 0:
        return np.eye(n), np.zeros((n, 0))
    return _readable_basis(Vt[rank:].T), _readable_basis(Vt[:rank].T)


def abstracted_directions(complement: Any, names: Any = None) -> list[str]:
    """The directions of ``complement``'s columns in words: a state's name (or its axis
    ``[0, 1]``) when a column is a state axis, else a combination (``0.71·position −
    0.71·velocity``, or the vector when no names are given)."""
    Cm = np.asarray(complement, dtype=float)
    out = []
    for v in Cm.T:
        nz = np.flatnonzero(np.abs(v) > 1e-12)
        if names is not None and nz.size == 1:
            out.append(str(names[int(nz[0])]))
        elif names is not None:
            terms = [f"{abs(v[j]):.3g}·{names[j]}" for j in nz]
            signs = ["−" if v[j] < 0 else "+" for j in nz]
            text = ("−" if signs[0] == "−" else "") + terms[0]
            for sg, t in zip(signs[1:], terms[1:], strict=True):
                text += f" {sg} {t}"
            out.append(text)
        else:
            out.append("[" + ", ".join(f"{x:.3g}" if x != 0 else "0" for x in v) + "]")
    return out


def _con2_remedy(A: np.ndarray, B: np.ndarray) -> str:
    """What makes Con_2 hold, for its error message."""
    N, _ = con2_basis(A, B)
    if N.shape[1] == 0:
        return (
            "no nonzero P satisfies Con_2: (I − BB⁺)A has full rank, so the drift moves every "
            "state direction outside im(B); actuate more states (enlarge im(B))"
        )
    span = ", ".join(abstracted_directions(N))
    return (
        f"a P with range in span{{{span}}} satisfies Con_2 (n̂ = {N.shape[1]} abstract "
        "coordinates, a reduced-order abstraction); try P='auto'"
    )


def _con3_remedy(B: np.ndarray, D: np.ndarray) -> str:
    Ur = _range_basis(B)
    out = D - Ur @ (Ur.T @ D)
    j = int(np.argmax(np.linalg.norm(out, axis=0)))
    vec = ", ".join(f"{x:.3g}" for x in out[:, j])
    return (
        f"D's columns must lie in im(B), so that the interface's −H w(t) cancels the "
        f"coupling; column {j} of D has the component [{vec}] outside im(B). No choice of P "
        "fixes this: let the coupling enter through the actuated channels, or actuate the "
        "coupled states (add inputs whose columns of B reach them)"
    )


def _parse_P(value: Any, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, str]:
    """P as an (n, n̂) array with 1 ≤ n̂ ≤ n, and where it came from."""
    n = A.shape[0]
    if value is None:
        return np.eye(n), "identity"
    if isinstance(value, str):
        if value != "auto":
            raise InvalidArgumentError(
                f"P must be an (n, n̂) matrix with 1 <= n̂ <= n = {n}, or 'auto', got {value!r}",
                "P",
            )
        N, _ = con2_basis(A, B)
        if N.shape[1] == 0:
            raise ConditionError(
                "P='auto': Con_2 (B Q = A P) holds for no nonzero P: " + _con2_remedy(A, B),
                condition="Con_2",
            )
        return N, "auto"
    arr = _v._numeric_array(value, "P")
    if arr.ndim == 1 and arr.shape[0] == n and n > 1:
        arr = arr.reshape(n, 1)
    if arr.ndim == 2 and arr.shape[0] == n and 1 <= arr.shape[1] < n:
        if not np.all(np.isfinite(arr)):
            raise InvalidArgumentError("P has NaN or infinite entries", argument="P")
        if np.linalg.matrix_rank(arr) < arr.shape[1]:
            raise InvalidArgumentError(
                f"P (shape {arr.shape}) must have independent columns: drop the dependent ones",
                "P",
            )
        return arr, "given"
    if arr.ndim == 2 and arr.shape[0] == n and arr.shape[1] > n:
        raise InvalidArgumentError(
            f"P has shape {arr.shape}, expected (n, n̂) with 1 <= n̂ <= n = {n}", argument="P"
        )
    return _v.matrix(value, "P", n, n, scalar_identity=True), "given"


def _lstsq_condition(
    B: np.ndarray,
    rhs: np.ndarray,
    condition: str,
    words: str,
    remedy: Callable[[], str] | None = None,
) -> np.ndarray:
    m = B.shape[1]
    if rhs.size == 0:
        return np.zeros((m, rhs.shape[1]))
    if m == 0:
        sol = np.zeros((0, rhs.shape[1]))
    else:
        sol = np.linalg.lstsq(B, rhs, rcond=None)[0]
    res = np.linalg.norm(B @ sol - rhs) if m else np.linalg.norm(rhs)
    ref = max(np.linalg.norm(rhs), (np.linalg.norm(B) * np.linalg.norm(sol)) if m else 0.0)
    if res > CON23_RTOL * ref and res > 0:
        raise ConditionError(
            f"{condition} fails: {words}; the least-squares residual is {res:.6g} "
            f"(relative {res / ref:.3g} > {CON23_RTOL:g})"
            + ("" if remedy is None else f"; {remedy()}"),
            condition=condition,
        )
    return sol


# ----------------------------------------------------------------------------------------
# Eq_8a


def _eq8a_lhs(
    sub: AffineSubsystem, M_bar: np.ndarray, F: np.ndarray, pi: float, phi: float
) -> tuple[np.ndarray, np.ndarray]:
    BF = sub.B @ F
    Le = pi * phi * _lmi.sym(BF.T @ M_bar @ BF)
    Lw = pi * phi * _lmi.sym(sub.D.T @ M_bar @ sub.D)
    return Le, Lw


def _eq8a_matrix(
    sub: AffineSubsystem,
    M_bar: np.ndarray,
    F: np.ndarray,
    pi: float,
    phi: float,
    kappa_bar: float,
    X_bar: np.ndarray,
) -> tuple[np.ndarray, float, np.ndarray]:
    """LHS − RHS of Eq_8a (must be ⪯ 0), a reference norm, and the block scaling."""
    n, p = sub.n, sub.p
    C2 = sub.C2
    Le, Lw = _eq8a_lhs(sub, M_bar, F, pi, phi)
    X11, X12, X22 = X_bar[:p, :p], X_bar[:p, p:], X_bar[p:, p:]
    top = Le - kappa_bar * M_bar - C2.T @ X22 @ C2
    off = -(C2.T @ X12.T)
    mat = np.block([[top, off], [off.T, Lw - X11]]) if p else top
    ref = (
        np.linalg.norm(Le)
        + kappa_bar * np.linalg.norm(M_bar)
        + np.linalg.norm(C2) ** 2 * np.linalg.norm(X_bar)
        + np.linalg.norm(Lw)
        + np.linalg.norm(X_bar)
    )
    s_e = kappa_bar * float(np.max(np.linalg.eigvalsh(M_bar)))
    s_w = max(float(np.linalg.norm(Lw, 2)), 1e-6 * s_e)
    scale = np.concatenate([np.full(n, s_e), np.full(p, s_w)])
    return mat, float(ref), scale


def _verify_eq8a(
    sub: AffineSubsystem,
    M_bar: np.ndarray,
    F: np.ndarray,
    pi: float,
    phi: float,
    kappa_bar: float,
    X_bar: np.ndarray,
    *,
    from_solver: bool,
) -> float:
    mat, ref, scale = _eq8a_matrix(sub, M_bar, F, pi, phi, kappa_bar, X_bar)
    return _lmi.verify_nsd(
        mat,
        "Eq_8a",
        "Eq_8a (LHS − RHS)",
        ref_norm=ref,
        scale_diag=scale,
        from_solver=from_solver,
    )


def _largest_nsd_shift(A0: np.ndarray, B: np.ndarray, s_hi: float) -> float:
    """The largest s ≤ ``s_hi`` with λ_max(A0 + sB) ≤ 0 in floating point (B ⪰ 0, so
    λ_max is nondecreasing in s), by doubling back-off then bisection; ``s_hi`` when it
    already holds or no feasible s is found (the a-posteriori check then reports it)."""

    def lam(s: float) -> float:
        return float(np.max(np.linalg.eigvalsh(A0 + s * B)))

    if lam(s_hi) <= 0:
        return s_hi
    step = max(abs(s_hi), 1.0) * 1e-14
    lo = s_hi - step
    while lam(lo) > 0:
        step *= 2.0
        if step > 1e6 * max(abs(s_hi), 1.0):
            return s_hi
        lo = s_hi - step
    hi = s_hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if lam(mid) <= 0:
            lo = mid
        else:
            hi = mid
    return lo


def _solve_eq8a(
    sub: AffineSubsystem,
    M_bar: np.ndarray,
    F: np.ndarray,
    pi: float,
    phi: float,
    kappa_bar: float,
) -> np.ndarray:
    """Default X̄: X̄12 = 0, X̄11 = the w-block's LHS (tight), X̄22 = −s·I with s as large as
    Eq_8a allows (capped at κ̄λ_max(M̄)/λ_max(C2ᵀC2)). Negative X̄22 and small X̄11 are
    what the compositionality condition Con_1a needs; compose(mu=None) re-optimizes X̄
    jointly for the network."""
    n, p, q2 = sub.n, sub.p, sub.q2
    C2 = sub.C2
    Le, Lw = _eq8a_lhs(sub, M_bar, F, pi, phi)
    s_e = kappa_bar * float(np.max(np.linalg.eigvalsh(M_bar)))
    s_w = max(float(np.linalg.norm(Lw, 2)), 1e-6 * s_e)
    X11 = Lw + 2 * _lmi.SOLVE_MARGIN * s_w * np.eye(p)
    cc = float(np.max(np.linalg.eigvalsh(C2.T @ C2))) if q2 else 0.0
    s = cp.Variable()
    top = Le - kappa_bar * M_bar + s * (C2.T @ C2)
    cons = [0.5 * (top + top.T) << -_lmi.SOLVE_MARGIN * s_e * np.eye(n)]
    if cc > 0:
        cons.append(s <= s_e / cc)
    else:
        cons.append(s <= 0)
    prob = cp.Problem(cp.Maximize(s), cons)
    _lmi.solve(prob, "Eq_8a", f"the Eq_8a LMI in X̄ (κ̄ = {kappa_bar:.6g}, π = {pi:.6g})")
    sv = float(_lmi.value(s))
    if cc > 0:
        # The interior-point answer can overshoot the largest feasible s by the solver's
        # tolerance relative to ‖Le‖, more than SOLVE_MARGIN·s_e absorbs when κ̄ ≪ ‖Le‖
        # (found on a scalar system), and then fails the a-posteriori check. λ_max of the
        # e-block is nondecreasing in s (C2ᵀC2 ⪰ 0): back off to where it is ≤ 0, which
        # changes nothing where the answer already passed.
        A0 = _lmi.sym(Le - kappa_bar * M_bar)
        sv = _largest_nsd_shift(A0, _lmi.sym(C2.T @ C2), sv)
    Xb = np.zeros((p + q2, p + q2))
    Xb[:p, :p] = X11
    Xb[p:, p:] = -sv * np.eye(q2)
    return Xb


def _paper_X_bar(
    sub: AffineSubsystem, M_bar: np.ndarray, F: np.ndarray, pi: float, phi: float
) -> np.ndarray:
    """The case study's construction (Eq_22), for an invertible C2: X̄11 = π φ DᵀM̄D,
    X̄12 = 0, C2ᵀX̄22C2 = −π φ FᵀBᵀM̄BF."""
    p, q2 = sub.p, sub.q2
    Le, Lw = _eq8a_lhs(sub, M_bar, F, pi, phi)
    C2i = np.linalg.inv(sub.C2)
    Xb = np.zeros((p + q2, p + q2))
    Xb[:p, :p] = Lw
    Xb[p:, p:] = -_lmi.sym(C2i.T @ Le @ C2i)
    return Xb


# ----------------------------------------------------------------------------------------
# constants


def _lipschitz(M_bar: np.ndarray, P: np.ndarray, X: np.ndarray, X_hat: np.ndarray) -> float:
    """L = ‖√M̄P‖₂ · sup_{x∈X, x',x''∈X̂} ‖√M̄(2x − Px' − Px'')‖₂ (``ASM: 1``).

    Since x' + x'' ranges over 2X̂, the sup is 2·sup_{x∈X, y∈X̂} ‖√M̄(x − P y)‖, a convex
    function over a box: exact at the 2^{n+n̂} vertices for small n, else bounded by the
    triangle inequality over the zonotope's generators (sound, not tight).
    """
    n, nh = P.shape
    R = np.linalg.cholesky(_lmi.sym(M_bar)).T  # M̄ = RᵀR, ‖√M̄ v‖ = ‖R v‖
    first = float(np.linalg.norm(R @ P, 2))
    cx, rx = X.mean(axis=0), 0.5 * (X[1] - X[0])
    cy, ry = X_hat.mean(axis=0), 0.5 * (X_hat[1] - X_hat[0])
    if n + nh <= VERTEX_LIMIT:
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n + nh)))
        x = cx + signs[:, :n] * rx
        y = cy + signs[:, n:] * ry
        v = (x - y @ P.T) @ R.T
        sup = float(np.max(np.linalg.norm(v, axis=1)))
    else:
        c = R @ (cx - P @ cy)
        gens = np.hstack([R * rx[None, :], (R @ P) * ry[None, :]])
        sup = float(np.linalg.norm(c) + np.sum(np.linalg.norm(gens, axis=0)))
    return first * 2.0 * sup


def _best_pi(
    sub: AffineSubsystem, M_bar: np.ndarray, F: np.ndarray, kt: float, tau: float, j: int
) -> float:
    """π minimizing the sound ψ's first term φ(κ̃ − j/π)·(π bᵀM̄b + tr GᵀM̄G) (the rest of ψ
    does not depend on π), among the π for which Eq_8a's e-block leaves room for κ̄."""
    from scipy.optimize import minimize_scalar

    if j == 0:
        return 1.0
    beta = float(sub.b @ M_bar @ sub.b)
    g = float(np.trace(sub.G.T @ M_bar @ sub.G))
    Lm = np.linalg.inv(np.linalg.cholesky(M_bar))
    BF = sub.B @ F
    e_unit = max(_lmi.max_eig(Lm @ (BF.T @ M_bar @ BF) @ Lm.T), 0.0)
    c2_full = sub.q2 > 0 and np.linalg.matrix_rank(sub.C2) == sub.n

    def cost(log_pi: float) -> float:
        p_ = math.exp(log_pi)
        kh = kt - j / p_
        if kh <= 0:
            return math.inf
        phi = -math.expm1(-kh * tau) / kh
        if not c2_full and p_ * phi * e_unit >= -math.expm1(-kh * tau):
            return math.inf
        return phi * (p_ * beta + g)

    lo = math.log(j / kt) + 1e-6
    res = minimize_scalar(
        cost, bounds=(lo, math.log(1e8)), method="bounded", options={"xatol": 1e-6}
    )
    best = float(math.exp(res.x))
    if not math.isfinite(cost(res.x)):
        if math.isfinite(cost(0.0)):
            return 1.0
        raise ConditionError(
            f"no π > j/κ̃ = {j / kt:.6g} makes κ̂ > 0 and leaves room in Eq_8a",
            condition="Eq_8a",
        )
    return best


def _count_young_terms(sub: AffineSubsystem, F: np.ndarray) -> int:
    return int(np.any(sub.B @ F != 0)) + int(np.any(sub.D != 0)) + int(np.any(sub.b != 0))


def synthesize_storage(
    subsystem: AffineSubsystem,
    tau: float,
    *,
    X: Any,
    X_hat: Any,
    mode: str = "sound",
    kappa_tilde: float | None = None,
    k_max: float | None = None,
    M_bar: Any = None,
    K: Any = None,
    P: Any = None,
    F: Any = None,
    pi: float | str | None = None,
    kappa_bar: float | None = None,
    delta: float = 0.0,
    R_tilde: Any = None,
    D_tilde: Any = None,
    W_hat: Any = None,
    X_bar: Any = None,
    eta_bar: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> StorageCertificate:
    """Synthesize a stochastic storage function for one subsystem (Theorem ``Thm_3a``).

    Parameters
    ----------
    subsystem : AffineSubsystem
    tau : float
        Sampling time τ > 0.
    X, X_hat : (lower, upper)
        Compact boxes of concrete (dimension n) and abstract (dimension n̂) states on
        which the constants hold (scalars allowed for dimension 1).
    mode : {"sound", "paper"}
        ``"sound"``: docs/soundness.md; ``"paper"``: the paper's printed formulas (not a
        guarantee, docs/soundness.md).
    kappa_tilde : float, optional
        Decay rate κ̃ of ``Con_1``. If omitted: the largest under ``‖K‖ <= k_max``
        (bisection), or the one the given ``M_bar`` and ``K`` achieve.
    k_max : float, optional
        Gain bound ``‖K‖₂ <= k_max`` (with M̄ free the LMI uses the sufficient condition
        ``‖Y‖ <= k_max``, ``W ⪰ I``).
    M_bar, K : array_like, optional
        Given storage matrix and/or feedback; given ones are checked against ``Con_1``.
    P : array_like or "auto", optional
        The abstraction map of ``Eq_7a``, n × n̂ with 1 ≤ n̂ ≤ n; default the identity.
        With n̂ < n the abstraction is of reduced order: ``X_hat``, ``R_tilde``,
        ``D_tilde`` (and the grid, the abstract inputs ν̂) live in R^n̂. ``"auto"``: the
        maximal-rank P satisfying ``Con_2`` (:func:`con2_basis`: orthonormal columns, the
        identity for a fully actuated drift, ``[1; 0]`` (the position) for a double
        integrator). Paper mode runs the same formulas with a rectangular P (the paper
        assumes P square; nothing in its derivation needs it).
    F : array_like, optional
        Interface feedback (m × n) on the sampled error ``ξ(kτ) − Pξ̂(k)``; default I
        when m = n, else 0. ``F = 0`` only removes a penalty from ``Eq_8a``.
    pi : float or "auto", optional
        Young's-inequality weight π > 0; default 1. ``"auto"`` (sound mode) picks the π
        that minimizes ψ (larger π keeps more decay rate, κ̂ = κ̃ − j/π, but weighs b
        and the Eq_8a penalties more).
    kappa_bar : float, optional
        κ̄ of ``Eq_8a``, ``0 < κ̄ < 1 − e^{−κ̂τ}``; default the middle between the least
        value ``Eq_8a`` allows with X̄22 = 0 (``λ_max(πφ FᵀBᵀM̄BF, M̄)``) and ``1 − e^{−κ̂τ}``.
    delta : float
        Quantization bound δ = sup‖Π(x) − x‖ of the finite abstraction (0 for Σ̃).
    R_tilde, D_tilde : array_like, optional
        The abstraction's noise (n̂ × r̃) and internal-input (n̂ × p) matrices; default 0.
    W_hat : (lower, upper), optional
        Box of abstract internal inputs Ŵ; needed when ``D_tilde != 0`` (and for the
        ``Con111`` check).
    X_bar : array_like or {"sdp", "paper"}, optional
        ``Eq_8a``'s X̄. An array is checked; ``"sdp"`` (sound default) solves the LMI;
        ``"paper"`` (paper-mode default when C2 is invertible) uses the case study's
        construction ``X̄11 = πφDᵀM̄D, X̄12 = 0, C2ᵀX̄22C2 = −πφFᵀBᵀM̄BF``.
    eta_bar : (float, float, float)
        The paper's splitting constants η̄, η̄', η̄'' (paper mode only; with linear γ the
        sound mode does not need them).

    Returns
    -------
    StorageCertificate

    Raises
    ------
    ConditionError
        With ``condition`` ``"Con_1"`` (not stabilizable, or the given M̄, K fail),
        ``"Con_2"`` (im AP ⊄ im B), ``"Con_3"`` (im D ⊄ im B), ``"kappa_hat>0"``,
        ``"kappa<1"``, ``"Eq_8a"`` (a given X̄ fails).
    InfeasibleError
        An LMI is infeasible.
    SolverError
        A solver answer is not optimal or fails its a posteriori check.
    InvalidArgumentError
        Shapes or values that do not fit.
    """
    a = _check_storage_arguments(
        subsystem,
        tau,
        X=X,
        X_hat=X_hat,
        mode=mode,
        kappa_tilde=kappa_tilde,
        k_max=k_max,
        M_bar=M_bar,
        K=K,
        P=P,
        F=F,
        pi=pi,
        kappa_bar=kappa_bar,
        delta=delta,
        R_tilde=R_tilde,
        D_tilde=D_tilde,
        W_hat=W_hat,
        eta_bar=eta_bar,
    )
    sub, md, tau = a.subsystem, a.mode, a.tau
    M_out, K_out, kt, kt_verified = _solve_con1(sub, a.kappa_tilde, a.k_max, a.M_bar, a.K)
    Q, H = _solve_con2_con3(sub, a.P)
    # Young's inequality and the Gronwall factor: the mode's constant set
    j = _count_young_terms(sub, a.F)
    pi_v = _best_pi(sub, M_out, a.F, kt, tau, j) if a.pi is None else a.pi
    kh = md.kappa_hat(kt, j, pi_v)
    phi = md.gronwall_factor(kh, tau)
    decay = math.exp(-kh * tau)
    kb = _choose_kappa_bar(sub, M_out, a.F, pi_v, phi, kh, tau, decay, a.kappa_bar)
    Xbar, lam8 = _choose_X_bar(sub, md, X_bar, M_out, a.F, pi_v, phi, kb)
    alpha_gain, kappa, rho, psi = _storage_constants(a, M_out, pi_v, phi, kb, decay)
    return StorageCertificate(
        subsystem=sub,
        M_bar=M_out,
        K=K_out,
        P=a.P,
        Q=Q,
        H=H,
        F=a.F,
        X_bar=Xbar,
        kappa=float(kappa),
        psi=float(psi),
        alpha_gain=float(alpha_gain),
        rho_gain=float(rho),
        kappa_tilde=float(kt),
        kappa_hat=float(kh),
        kappa_bar=float(kb),
        pi=float(pi_v),
        phi=float(phi),
        j=j,
        tau=float(tau),
        mode=md.name,
        X=a.X,
        X_hat=a.X_hat,
        delta=float(a.delta),
        R_tilde=a.R_tilde,
        D_tilde=a.D_tilde,
        W_hat=a.W_hat,
        margins={"Con_1_kappa_tilde_verified": kt_verified, "Eq_8a": lam8},
        eta_bar=(float(a.eta[0]), float(a.eta[1]), float(a.eta[2])),
        P_source=a.P_source,
    )


# ----------------------------------------------------------------------------------------
# the steps of synthesize_storage


@dataclass(frozen=True, eq=False)
class _StorageArguments:
    """The checked arguments of :func:`synthesize_storage` (arrays in their final shapes;
    ``pi is None`` stands for ``pi="auto"``)."""

    subsystem: AffineSubsystem
    mode: Mode
    tau: float
    P: np.ndarray
    P_source: str
    X: np.ndarray
    X_hat: np.ndarray
    W_hat: np.ndarray | None
    delta: float
    kappa_tilde: float | None
    k_max: float | None
    pi: float | None
    F: np.ndarray
    M_bar: np.ndarray | None
    K: np.ndarray | None
    R_tilde: np.ndarray
    D_tilde: np.ndarray
    eta: tuple[float, float, float]
    kappa_bar: float | None


def _check_storage_arguments(
    subsystem: Any,
    tau: Any,
    *,
    X: Any,
    X_hat: Any,
    mode: Any,
    kappa_tilde: Any,
    k_max: Any,
    M_bar: Any,
    K: Any,
    P: Any,
    F: Any,
    pi: Any,
    kappa_bar: Any,
    delta: Any,
    R_tilde: Any,
    D_tilde: Any,
    W_hat: Any,
    eta_bar: Any,
) -> _StorageArguments:
    """Check and coerce the arguments of :func:`synthesize_storage`, in the order of its
    signature, before any LMI is solved.

    Returns
    -------
    _StorageArguments

    Raises
    ------
    InvalidArgumentError
        A shape or value that does not fit, naming the argument.
    ConditionError
        ``P="auto"`` and no nonzero P satisfies ``Con_2``.

    References
    ----------
    The paper's ``Eq_7a`` (P, M̄), ``Con_1`` (κ̃, K), ``Eq_405a`` (F), ``Eq_8a`` (π, κ̄),
    ``eq:Pi_delta`` (δ) and ``Thm_3a`` (η̄).
    """
    if not isinstance(subsystem, AffineSubsystem):
        raise InvalidArgumentError(
            f"subsystem must be an AffineSubsystem, got {type(subsystem).__name__}", "subsystem"
        )
    md = mode_of(mode)
    sub = subsystem
    n, m, p = sub.n, sub.m, sub.p
    tau = _v.positive(tau, "tau")
    Pm, P_source = _parse_P(P, sub.A, sub.B)
    nh = Pm.shape[1]
    Xb = _box("X", X, n)
    Xh = _box("X_hat", X_hat, nh)
    assert Xb is not None and Xh is not None
    Wh = _box("W_hat", W_hat, p, allow_none=True)
    delta = _v.positive(delta, "delta", allow_zero=True)
    if kappa_tilde is not None:
        kappa_tilde = _v.positive(kappa_tilde, "kappa_tilde")
    if k_max is not None:
        k_max = _v.positive(k_max, "k_max")
    pi_v = _parse_pi(pi, md)
    Fm = (
        (np.eye(n) if m == n else np.zeros((m, n)))
        if F is None
        else _v.matrix(F, "F", m, n, scalar_identity=True)
    )
    Mb = None if M_bar is None else _v.matrix(M_bar, "M_bar", n, n, scalar_identity=True)
    Km = None if K is None else _v.matrix(K, "K", m, n, scalar_identity=True)
    Rt = _parse_R_tilde(R_tilde, n, nh)
    Dt = (
        np.zeros((nh, p))
        if D_tilde is None
        else _v.matrix(D_tilde, "D_tilde", nh, p, scalar_identity=True)
    )
    eta = _parse_eta_bar(eta_bar)
    kb = None if kappa_bar is None else _v.positive(kappa_bar, "kappa_bar")
    _lmi.check_scale(
        "Con_1",
        A=sub.A,
        B=sub.B,
        C1=sub.C1,
        C2=sub.C2,
        D=sub.D,
        G=sub.G,
        b=sub.b,
        X=Xb,
        X_hat=Xh,
        W_hat=Wh,
        delta=delta,
        tau=tau,
        kappa_tilde=kappa_tilde,
        k_max=k_max,
        P=Pm,
        F=Fm,
        M_bar=Mb,
        K=Km,
        R_tilde=Rt,
        D_tilde=Dt,
        pi=pi_v,
        kappa_bar=kb,
    )
    if np.any(Dt != 0) and Wh is None:
        raise InvalidArgumentError(
            "D_tilde != 0 needs W_hat, the box of abstract internal inputs: ψ contains "
            "‖D̃‖·max_{ŵ∈Ŵ}‖ŵ‖",
            "W_hat",
        )
    return _StorageArguments(
        subsystem=sub,
        mode=md,
        tau=tau,
        P=Pm,
        P_source=P_source,
        X=Xb,
        X_hat=Xh,
        W_hat=Wh,
        delta=delta,
        kappa_tilde=kappa_tilde,
        k_max=k_max,
        pi=pi_v,
        F=Fm,
        M_bar=Mb,
        K=Km,
        R_tilde=Rt,
        D_tilde=Dt,
        eta=eta,
        kappa_bar=kb,
    )


def _parse_pi(pi: Any, mode: Mode) -> float | None:
    """Young's-inequality weight π: a positive number (default 1), or None for ``"auto"``
    (only where the mode has the trade-off, see :attr:`ctabs.certificates.modes.Mode.pi_auto`)."""
    if isinstance(pi, str):
        if pi != "auto":
            raise InvalidArgumentError(f"pi must be a number or 'auto', got {pi!r}", "pi")
        if not mode.pi_auto:
            raise InvalidArgumentError(
                "pi='auto' minimizes the sound ψ over π; paper mode has no such trade-off "
                "(its ψ decreases to 0 with π, another symptom of the dropped Young terms)",
                "pi",
            )
        return None
    return 1.0 if pi is None else _v.positive(pi, "pi")


def _parse_R_tilde(R_tilde: Any, n: int, nh: int) -> np.ndarray:
    """R̃ as an (n̂, r̃) matrix: the abstraction lives in R^n̂ (n̂ = P's columns), so its
    noise matrix has n̂ rows; a scalar is a multiple of the identity; default 0."""
    if R_tilde is None:
        return np.zeros((nh, nh))
    Rt = _v._numeric_array(R_tilde, "R_tilde")
    if Rt.ndim == 0:
        Rt = float(Rt) * np.eye(nh)
    elif Rt.ndim == 1:
        Rt = Rt.reshape(nh, -1) if Rt.shape[0] == nh else Rt
    if Rt.ndim != 2 or Rt.shape[0] != nh or not np.all(np.isfinite(Rt)):
        what = f"n = {n}" if nh == n else f"n̂ = {nh} (P's columns)"
        raise InvalidArgumentError(
            f"R_tilde must be a finite (n̂, r) matrix with {what}, got shape {Rt.shape}",
            "R_tilde",
        )
    return Rt


def _parse_eta_bar(eta_bar: Any) -> tuple[float, float, float]:
    """The paper's splitting constants (η̄, η̄', η̄''), each > 0."""
    if isinstance(eta_bar, str) or np.ndim(eta_bar) != 1 or len(eta_bar) != 3:
        raise InvalidArgumentError(
            f"eta_bar: need three positive numbers (η̄1, η̄2, η̄3), got {eta_bar!r}", "eta_bar"
        )
    e1, e2, e3 = (_v.positive(e, "eta_bar") for e in eta_bar)
    return e1, e2, e3


def _solve_con2_con3(sub: AffineSubsystem, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q of ``Con_2`` (``B Q = A P``) and H of ``Con_3`` (``D = B H``), by least squares
    with a residual check.

    Raises
    ------
    ConditionError
        ``condition="Con_2"`` or ``"Con_3"``, with the remedy in the message.

    References
    ----------
    The paper's ``Con_2`` and ``Con_3``; docs/conditions.md.
    """
    Q = _lstsq_condition(
        sub.B,
        sub.A @ P,
        "Con_2",
        "B Q = A P needs im(AP) ⊆ im(B), and im(AP) is not inside im(B) (no Q solves it)",
        lambda: _con2_remedy(sub.A, sub.B),
    )
    H = _lstsq_condition(
        sub.B,
        sub.D,
        "Con_3",
        "D = B H needs im(D) ⊆ im(B), and im(D) is not inside im(B) (no H solves it)",
        lambda: _con3_remedy(sub.B, sub.D),
    )
    return Q, H


def _choose_kappa_bar(
    sub: AffineSubsystem,
    M_bar: np.ndarray,
    F: np.ndarray,
    pi: float,
    phi: float,
    kappa_hat: float,
    tau: float,
    decay: float,
    kappa_bar: float | None,
) -> float:
    """κ̄ of ``Eq_8a``, checked against ``κ = κ̄ + e^{−κ̂τ} < 1``.

    Default: the middle of the range ``Eq_8a`` leaves with X̄22 = 0, between the least
    value its e-block needs (``λ_max(πφ FᵀBᵀM̄BF, M̄)``) and ``1 − e^{−κ̂τ}``.

    Raises
    ------
    ConditionError
        ``"Eq_8a"`` (no κ̄ fits) or ``"kappa<1"``.

    References
    ----------
    The paper's ``Eq_8a`` and ``Thm_3a`` (``κ = κ̄ + e^{−κ̂τ}``; paper mode κ̂ = κ̃).
    """
    room = -math.expm1(-kappa_hat * tau)  # 1 − e^{−κ̂τ}
    if kappa_bar is None:
        # κ̄ must cover the e-block's LHS; the rest is slack for a negative X̄22
        Le, _ = _eq8a_lhs(sub, M_bar, F, pi, phi)
        Lm = np.linalg.cholesky(M_bar)
        Li = np.linalg.inv(Lm)
        need = max(_lmi.max_eig(Li @ Le @ Li.T), 0.0)
        if need < room:
            kb = 0.5 * (need + room)
        elif sub.q2 and np.linalg.matrix_rank(sub.C2) == sub.n:
            kb = 0.5 * room  # only a positive X̄22 can help; let the SDP decide
        else:
            raise ConditionError(
                f"Eq_8a cannot hold: its e-block needs κ̄ >= λ_max(πφ FᵀBᵀM̄BF, M̄) = "
                f"{need:.6g}, but κ < 1 needs κ̄ < 1 − e^{{−κ̂τ}} = {room:.6g} (and C2 has "
                f"rank < n, so X̄22 cannot make up the difference); use F = 0, a larger "
                f"kappa_tilde or a smaller pi",
                condition="Eq_8a",
            )
    else:
        kb = kappa_bar
    if not kb < room:
        raise ConditionError(
            f"κ = κ̄ + e^{{−κ̂τ}} = {kb:.6g} + {decay:.6g} = {kb + decay:.6g} must be < 1 "
            f"(κ̄ < 1 − e^{{−κ̂τ}} = {room:.6g})",
            condition="kappa<1",
        )
    return kb


def _choose_X_bar(
    sub: AffineSubsystem,
    mode: Mode,
    X_bar: Any,
    M_bar: np.ndarray,
    F: np.ndarray,
    pi: float,
    phi: float,
    kappa_bar: float,
) -> tuple[np.ndarray, float]:
    """X̄ of ``Eq_8a`` (given, ``"sdp"`` or the case study's ``"paper"``, ``Eq_22``; the
    default is the mode's) and its verified margin, the largest eigenvalue of Eq_8a's
    scaled LHS − RHS.

    Raises
    ------
    InvalidArgumentError
        ``X_bar`` is neither an array nor ``"sdp"``/``"paper"``, or ``"paper"`` without an
        invertible C2.
    ConditionError
        ``Eq_8a`` fails for a given X̄.

    References
    ----------
    The paper's ``Eq_8a`` and the case study's ``Eq_22``.
    """
    n, p = sub.n, sub.p
    if isinstance(X_bar, str):
        choice = X_bar
        if choice not in ("sdp", "paper"):
            raise InvalidArgumentError(
                f"X_bar must be an array, 'sdp' or 'paper', got {X_bar!r}", "X_bar"
            )
    elif X_bar is None:
        invertible_c2 = sub.q2 == n and abs(np.linalg.det(sub.C2)) > 0
        choice = mode.default_X_bar(bool(invertible_c2))
    else:
        choice = "given"
    if choice == "paper":
        if sub.q2 != n or np.linalg.matrix_rank(sub.C2) < n:
            raise InvalidArgumentError("X_bar='paper' needs an invertible C2 (q2 = n)", "X_bar")
        Xbar = _paper_X_bar(sub, M_bar, F, pi, phi)
        from_solver = False
    elif choice == "sdp":
        Xbar = _solve_eq8a(sub, M_bar, F, pi, phi, kappa_bar)
        from_solver = True
    else:
        Xbar = _lmi.sym(_v.matrix(X_bar, "X_bar", p + sub.q2, p + sub.q2, scalar_identity=True))
        from_solver = False
    lam8 = _verify_eq8a(sub, M_bar, F, pi, phi, kappa_bar, Xbar, from_solver=from_solver)
    return Xbar, lam8


def _alpha_gain(sub: AffineSubsystem, M_bar: np.ndarray) -> float:
    """c of ``α(s) = c s²`` (``eq:V_dec1``): ``λ_min(M̄)/λ_max(C1ᵀC1)``."""
    c1 = float(np.max(np.linalg.eigvalsh(sub.C1.T @ sub.C1)))
    if c1 <= 0:
        raise InvalidArgumentError("C1 is zero: α(s) = c s² is undefined", "C1")
    return float(np.min(np.linalg.eigvalsh(M_bar))) / c1


def _storage_constants(
    a: _StorageArguments,
    M_bar: np.ndarray,
    pi: float,
    phi: float,
    kappa_bar: float,
    decay: float,
) -> tuple[float, float, float, float]:
    """The constants of ``Thm_3a``: ``(alpha_gain, κ, rho_gain, ψ)``, ρ_ext and ψ in the
    mode's formulas (:meth:`ctabs.certificates.modes.Mode.rho_psi`).

    Raises
    ------
    InvalidArgumentError
        C1 = 0 (α undefined).
    ConditionError
        ``κ = κ̄ + e^{−κ̂τ} >= 1``.
    SolverError
        A constant is not finite.

    References
    ----------
    The paper's ``Thm_3a``, ``eq:V_dec``, ``eq:V_dec1`` and ``ASM: 1`` (the Lipschitz
    constant L); docs/soundness.md for the sound ψ.
    """
    sub = a.subsystem
    alpha_gain = _alpha_gain(sub, M_bar)
    L = _lipschitz(M_bar, a.P, a.X, a.X_hat)
    kappa = kappa_bar + decay
    if not kappa < 1:
        raise ConditionError(f"κ = {kappa:.9g} must be < 1", condition="kappa<1")
    Wh, Rt, Dt = a.W_hat, a.R_tilde, a.D_tilde
    w_sup = 0.0 if Wh is None else float(np.linalg.norm(np.max(np.abs(Wh), axis=0)))
    rho, psi = a.mode.rho_psi(
        L=L,
        phi=phi,
        noise=float(np.trace(sub.G.T @ M_bar @ sub.G)),
        bterm=pi * float(sub.b @ M_bar @ sub.b),
        delta=a.delta,
        r_term=math.sqrt(float(np.trace(Rt.T @ Rt))),
        d_term=float(np.linalg.norm(Dt, 2)) * w_sup if Dt.size else 0.0,
        eta=a.eta,
    )
    for name, val in (("psi", psi), ("rho_gain", rho), ("alpha_gain", alpha_gain)):
        if not math.isfinite(val):
            raise SolverError(f"{name} is not finite ({val})")
    return alpha_gain, kappa, rho, psi
