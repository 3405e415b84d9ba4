"""Probabilistic closeness of the network and its abstraction.

Two sound methods bound ``P{sup_{0≤k≤T} ‖ζ(kτ) − ζ̂(k)‖ ≥ ε}``:

* ``"gaussian"``: the exact law of the sampled error (Gaussian plus a bounded part),
  ctabs' own bound (:mod:`ctabs.certificates.exact`, docs/exact-law.md), in the 2-norm or the
  ∞-norm;
* ``"kushner"``: Theorem ``Thm_1a``. The SSF inequality ``E[V'] ≤ κ V + ψ̂``
  (``ψ̂ = ρ_ext(‖ν̂‖∞) + ψ``) is fed to Kushner's supermartingale bounds, which are stated
  for ``E[V'] − V ≤ −κ_K V + ψ̂``; hence ``κ_K = 1 − κ`` (sound mode). Paper mode uses
  ``κ_K = κ`` as the paper does (docs/soundness.md; invisible in the case study where
  κ = 0.5).

``"best"`` takes the smaller; paper-mode certificates allow only Kushner."""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import brentq

from ctabs import _validation as _v
from ctabs.certificates import exact
from ctabs.certificates.composition import NetworkCertificate, compose
from ctabs.certificates.exact import ErrorLaw
from ctabs.certificates.modes import mode_of
from ctabs.certificates.storage import synthesize_storage
from ctabs.exceptions import ConditionError, CtabsError, InvalidArgumentError
from ctabs.systems import Network

__all__ = [
    "Closeness",
    "closeness_bound",
    "epsilon_for_confidence",
    "kappa_tilde_for_confidence",
    "KappaTildeResult",
]


def _check_cert(cert: Any) -> NetworkCertificate:
    if not isinstance(cert, NetworkCertificate):
        raise InvalidArgumentError(
            f"network_certificate must be a NetworkCertificate (from ctabs.compose), got "
            f"{type(cert).__name__}; a single subsystem is a network of one",
            argument="network_certificate",
        )
    if not cert.holds:
        raise ConditionError(
            f"the network certificate does not hold (Con_1a largest eigenvalue "
            f"{cert.margin:.6g} > 0): no closeness bound",
            condition="Con_1a",
        )
    if not 0 < cert.kappa < 1:
        raise ConditionError(f"κ = {cert.kappa} must be in (0, 1)", condition="kappa<1")
    return cert


def _bound(
    kappa_K: float, alpha_gain: float, psi_hat: float, eps: float, horizon: int, V0: float
) -> float:
    lam = alpha_gain * eps * eps
    if lam <= 0:
        return 1.0
    if lam >= psi_hat / kappa_K:
        val = 1.0 - (1.0 - V0 / lam) * (1.0 - psi_hat / lam) ** horizon
    else:
        q = (1.0 - kappa_K) ** horizon
        val = (V0 / lam) * q + (psi_hat / (kappa_K * lam)) * (1.0 - q)
    return min(1.0, max(0.0, val))


def _args(eps: Any, horizon: Any, nu_hat_sup: Any, V0: Any) -> tuple[float, int, float, float]:
    e = _v.positive(eps, "eps")
    h = _v.horizon(horizon)
    nu = _v.positive(nu_hat_sup, "nu_hat_sup", allow_zero=True)
    v0 = _v.positive(V0, "V0", allow_zero=True)
    return e, h, nu, v0


def kushner_kappa(cert: NetworkCertificate) -> float:
    """κ_K of Kushner's bound: ``1 − κ`` (sound), ``κ`` (paper)."""
    return mode_of(cert.mode).kushner_kappa(cert.kappa)


_EPS = float(np.finfo(float).eps)

METHODS = ("best", "gaussian", "kushner")
"""Closeness methods: the exact law of the sampled error (``"gaussian"``), Kushner's
supermartingale bound of ``Thm_1a`` (``"kushner"``), and the smaller of the two."""
NORMS = ("2", "inf")
"""The 2-norm of the stacked external outputs (the paper's), or the largest coordinate
(what ε-deflation of a box needs)."""

_LAWS: weakref.WeakKeyDictionary[NetworkCertificate, ErrorLaw] = weakref.WeakKeyDictionary()


def error_law_of(cert: NetworkCertificate) -> ErrorLaw:
    """The certificate's sampled-error law (computed once per certificate)."""
    law = _LAWS.get(cert)
    if law is None:
        law = _LAWS[cert] = exact.error_law(cert)
    return law


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    v: str | None = None
    if isinstance(value, str):
        v = value
    elif name == "norm" and not isinstance(value, bool) and isinstance(value, int | float):
        # the numeric spellings numpy uses for the same norms: 2 and inf
        v = "2" if value == 2 else "inf" if value == math.inf else None
    if v not in allowed:
        raise InvalidArgumentError(
            f"{name} must be one of {', '.join(repr(a) for a in allowed)}, got {value!r}", name
        )
    return v


class Closeness:
    """Closeness bounds of one network certificate for one horizon, input bound and
    initial error, for every method and norm; the moments of the exact law are computed
    once and every ε is then cheap (bisections, curves).

    Parameters are those of :func:`closeness_bound`.
    """

    def __init__(
        self,
        network_certificate: NetworkCertificate,
        horizon: int,
        nu_hat_sup: Any,
        V0: float = 0.0,
        *,
        e0: Any = None,
        eta: Any = None,
    ) -> None:
        cert = _check_cert(network_certificate)
        self.cert = cert
        N = cert.n_subsystems
        _, T, _, v0 = _args(1.0, horizon, 0.0, V0)
        self.horizon = T
        self.nu_sub = exact._per_subsystem("nu_hat_sup", nu_hat_sup, N)
        scalar = np.ndim(nu_hat_sup) == 0
        # Kushner's ρ_ext acts on ‖ν̂‖ of the stacked input
        self.nu_net = float(self.nu_sub[0]) if scalar else float(np.linalg.norm(self.nu_sub))
        self._e0_raw, self._eta_raw = e0, eta
        self.V0 = v0
        self._law: ErrorLaw | None = None
        self._mo: exact.Moments | None = None
        self.e0_given = e0 is not None
        if self.e0_given and mode_of(cert.mode).guarantee:
            self.V0 = max(v0, cert.simulation_function_of_error(self.e0))

    # -- the exact law --------------------------------------------------------------
    @property
    def law(self) -> ErrorLaw:
        if self._law is None:
            self._law = error_law_of(self.cert)
        return self._law

    @property
    def e0(self) -> np.ndarray:
        law_n = self.law.n
        if self._e0_raw is None:
            return np.zeros(law_n)
        e = _v._numeric_array(self._e0_raw, "e0").reshape(-1)
        if e.size != law_n or not np.all(np.isfinite(e)):
            raise InvalidArgumentError(
                f"e0 must be the stacked initial error ξ(0) − Pξ̂(0) with Σn_i = {law_n} finite "
                f"entries, got {e.size}",
                "e0",
            )
        return e

    @property
    def moments(self) -> exact.Moments:
        if self._mo is None:
            law = self.law
            default_eta = np.zeros(law.n_hat)
            for k, c in enumerate(law.classes):
                # |q_j| ≤ ‖q‖ ≤ δ: sound on every axis when the widths are not given
                members = law.groups.members[k]
                ni = c.n_hat
                idx = (law.abstract_off[:-1][members][:, None] + np.arange(ni)[None, :]).ravel()
                default_eta[idx] = 2.0 * c.delta
            eta = exact._stacked("eta", self._eta_raw, law, default_eta)
            self._mo = exact.moments(law, self.horizon, self.nu_sub, self.e0, eta)
            self._eta = eta
        return self._mo

    def gaussian_available(self) -> str | None:
        """None, or why the exact-law method does not apply."""
        if not mode_of(self.cert.mode).exact_law:
            return "paper-mode certificates allow only method='kushner'"
        if self.V0 > 0 and not self.e0_given:
            return "V0 > 0 without e0: the exact law needs the initial error e0 itself"
        return None

    # -- bounds ---------------------------------------------------------------------
    def kushner(self, eps: float) -> float:
        e, _, _, _ = _args(eps, 0, 0.0, 0.0)
        psi_hat = self.cert.rho_gain * self.nu_net + self.cert.psi
        return _bound(
            kushner_kappa(self.cert), self.cert.alpha_gain, psi_hat, e, self.horizon, self.V0
        )

    def gaussian(self, eps: float, norm: str = "2") -> float:
        e, _, _, _ = _args(eps, 0, 0.0, 0.0)
        norm = _choice("norm", norm, NORMS)
        why = self.gaussian_available()
        if why is not None:
            raise InvalidArgumentError(f"method='gaussian' is not available: {why}", "method")
        return exact.gaussian_bound(self.law, self.moments, e, norm)

    def bound(self, eps: float, method: str = "best", norm: str = "2") -> float:
        """The bound of one method; ``"best"`` is the smallest sound one (in paper mode:
        Kushner). Kushner's 2-norm bound also bounds the ∞-norm event."""
        method = _choice("method", method, METHODS)
        norm = _choice("norm", norm, NORMS)
        if method == "kushner":
            return self.kushner(eps)
        if method == "gaussian":
            return self.gaussian(eps, norm)
        b = self.kushner(eps)
        if self.gaussian_available() is None:
            b = min(b, self.gaussian(eps, norm))
            if norm == "inf":
                b = min(b, self.gaussian(eps, "2"))
        return b

    def smallest_eps(
        self, target: float, method: str = "best", norm: str = "2", rtol: float = 1e-10
    ) -> float:
        """The smallest ε with ``bound(ε) ≤ target`` (rounded up, never down)."""

        def f(e: float) -> float:
            return self.bound(e, method, norm)

        hi = 1.0
        while f(hi) > target:
            hi *= 2.0
            if hi > 1e300:
                raise ConditionError(
                    f"no ε brings the closeness bound to {target}", condition="closeness"
                )
        lo = hi / 2.0
        while lo > 1e-300 and f(lo) <= target:
            lo /= 2.0
        if lo <= 1e-300:
            return lo
        # f decreases in ε: brentq on f − target in [lo, hi], then the root is moved up
        # until it meets the target (rounded up, never down)
        tol = rtol * hi
        root = float(brentq(lambda e: f(e) - target, lo, hi, xtol=tol, rtol=4 * _EPS))
        for _ in range(64):
            if f(root) <= target:
                return min(root, hi)
            root += tol
        return hi

    def budget(self) -> dict[str, Any]:
        """The error budget of the exact law (see ``exact.error_budget``)."""
        mo = self.moments
        return exact.error_budget(self.law, mo, self.nu_sub, self._eta)


def closeness_bound(
    network_certificate: NetworkCertificate,
    eps: float,
    horizon: int,
    nu_hat_sup: Any,
    V0: float = 0.0,
    *,
    method: str = "best",
    norm: str = "2",
    e0: Any = None,
    eta: Any = None,
) -> float:
    """Upper bound on ``P{sup_{0≤k≤T_d} ‖ζ(kτ) − ζ̂(k)‖ ≥ ε}``.

    Parameters
    ----------
    network_certificate : NetworkCertificate
    eps : float
        ε > 0.
    horizon : int
        T_d, the number of sampling steps.
    nu_hat_sup : float or array_like (N,)
        ``‖ν̂‖∞``: the largest 2-norm of the abstract input the policy can apply over the
        states it can reach (not a guess). A float bounds the stacked input (Kushner) and
        hence every subsystem's; an array gives one bound per subsystem (the exact law
        uses it per subsystem, Kushner the 2-norm of the array).
    V0 : float
        ``V(a, â)`` for Kushner's bound. With ``e0`` given, ``V(e0)`` is used when larger.
    method : {"best", "gaussian", "kushner"}
        ``"gaussian"``: the exact law of the sampled error (docs/exact-law.md);
        ``"kushner"``: Theorem ``Thm_1a`` with ``κ_K = 1 − κ`` (paper mode: as printed);
        ``"best"``: the smallest sound one. Paper-mode certificates allow only Kushner.
    norm : {"2", "inf"}
        The 2-norm of the stacked external outputs, or their largest coordinate (each
        output coordinate within ε, what ε-deflation needs).
    e0 : array_like (Σn_i,), optional
        The initial error ``ξ(0) − P ξ̂(0)`` stacked over the subsystems; default zero.
    eta : array_like, optional
        Cell widths η (stacked (Σn̂_i,) over the abstract states, n̂_i = n_i unless P_i is
        rectangular, or one per-axis vector for subsystems of equal abstract dimension): the
        quantization error is ``|q_j| ≤ η_j/2``. Default: ``δ`` on every
        axis (sound, looser for n > 1); zeros where Π moves no reachable point.

    Returns
    -------
    float
        In [0, 1]. Sound mode: a guarantee at the sampling instants, for trajectories in
        the compact sets X, X̂ (and Ŵ). Paper mode: the paper's formula, not a guarantee.

    References
    ----------
    ``Thm_1a`` (Kushner); docs/exact-law.md (the exact law, ctabs' own bound).
    """
    cl = Closeness(network_certificate, horizon, nu_hat_sup, V0, e0=e0, eta=eta)
    return cl.bound(_args(eps, 0, 0.0, 0.0)[0], method, norm)


def epsilon_for_confidence(
    network_certificate: NetworkCertificate,
    confidence: float,
    horizon: int,
    nu_hat_sup: Any,
    V0: float = 0.0,
    rtol: float = 1e-10,
    *,
    method: str = "best",
    norm: str = "2",
    e0: Any = None,
    eta: Any = None,
) -> float:
    """The smallest ε with ``1 − closeness_bound(ε) ≥ confidence`` (same ``method``,
    ``norm``, ``e0``, ``eta`` as :func:`closeness_bound`).

    Every bound decreases in ε, so the answer is found by bisection; the returned ε
    satisfies the target (it is rounded up, never down).
    """
    _check_cert(network_certificate)
    try:
        conf = float(confidence)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"confidence must be a number: {exc}", "confidence") from exc
    if not 0 < conf < 1:
        raise InvalidArgumentError(
            f"confidence must be in (0, 1), got {confidence}", argument="confidence"
        )
    cl = Closeness(network_certificate, horizon, nu_hat_sup, V0, e0=e0, eta=eta)
    return cl.smallest_eps(1.0 - conf, method, norm, rtol)


@dataclass(frozen=True)
class KappaTildeResult:
    """Answer of :func:`kappa_tilde_for_confidence`."""

    kappa_tilde: float
    bound: float
    network_certificate: NetworkCertificate


def kappa_tilde_for_confidence(
    network: Network,
    tau: float,
    confidence: float,
    eps: float,
    horizon: int,
    nu_hat_sup: float,
    *,
    X: Any,
    X_hat: Any,
    V0: float = 0.0,
    mu: Any = None,
    kappa_tilde_range: tuple[float, float] | None = None,
    rtol: float = 1e-3,
    build: Callable[[float], NetworkCertificate] | None = None,
    method: str = "best",
    norm: str = "2",
    e0: Any = None,
    **storage_kwargs: Any,
) -> KappaTildeResult:
    """The smallest κ̃ (found by bisection on log κ̃) whose certificate gives
    ``1 − closeness_bound ≥ confidence``.

    Every distinct subsystem of the network gets a certificate with that κ̃ and the same
    ``X``, ``X_hat`` and ``storage_kwargs``; or pass ``build(kappa_tilde) ->
    NetworkCertificate`` for anything else. ``method``, ``norm`` and ``e0`` are those of
    :func:`closeness_bound`. The bound is not guaranteed monotone in κ̃
    (K and M̄ change with it); the returned κ̃ is verified to meet the target.
    """
    _choice("method", method, METHODS)
    _choice("norm", norm, NORMS)
    target = 1.0 - float(confidence)
    if not 0 < target < 1:
        raise InvalidArgumentError(
            f"confidence must be in (0, 1), got {confidence}", argument="confidence"
        )

    def default_build(kt: float) -> NetworkCertificate:
        certs = [
            synthesize_storage(rep, tau, X=X, X_hat=X_hat, kappa_tilde=kt, **storage_kwargs)
            for rep in network.representatives
        ]
        per = [certs[g] for g in network.group_of]
        return compose(network, per, mu=mu, nu_hat_sup=nu_hat_sup)

    make = build or default_build

    def evaluate(kt: float) -> tuple[float, NetworkCertificate | None]:
        try:
            nc = make(kt)
        except CtabsError:
            return 1.0, None
        b = closeness_bound(nc, eps, horizon, nu_hat_sup, V0, method=method, norm=norm, e0=e0)
        return b, nc

    lo, hi = kappa_tilde_range if kappa_tilde_range is not None else (1e-3, 1e9)
    b_hi, nc_hi = evaluate(hi)
    if nc_hi is None or b_hi > target:
        raise ConditionError(
            f"even κ̃ = {hi:.3g} gives a bound {b_hi:.6g} > {target:.6g} (confidence "
            f"{confidence}); the target is out of reach (ρ_ext(‖ν̂‖∞) alone may exceed it)",
            condition="closeness",
        )
    b_lo, nc_lo = evaluate(lo)
    if nc_lo is not None and b_lo <= target:
        return KappaTildeResult(lo, b_lo, nc_lo)
    while hi / lo > 1 + rtol:
        mid = math.sqrt(lo * hi)
        b, nc = evaluate(mid)
        if nc is not None and b <= target:
            hi, b_hi, nc_hi = mid, b, nc
        else:
            lo = mid
    assert nc_hi is not None
    return KappaTildeResult(hi, b_hi, nc_hi)
