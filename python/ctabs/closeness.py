"""Probabilistic closeness of the network and its abstraction (Theorem ``Thm_1a``, SPEC §7).

The SSF inequality ``E[V'] ≤ κ V + ψ̂`` (``ψ̂ = ρ_ext(‖ν̂‖∞) + ψ``) is fed to Kushner's
supermartingale bounds, which are stated for ``E[V'] − V ≤ −κ_K V + ψ̂``; hence
``κ_K = 1 − κ`` (sound mode). Paper mode uses ``κ_K = κ`` as the paper does (SPEC §9
item 3; invisible in the case study where κ = 0.5).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ctabs.composition import NetworkCertificate, compose
from ctabs.exceptions import ConditionError, CtabsError, InvalidArgumentError
from ctabs.storage import synthesize_storage
from ctabs.systems import Network

__all__ = [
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
    try:
        e = float(eps)
        nu = float(nu_hat_sup)
        v0 = float(V0)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"non-numeric argument: {exc}") from exc
    if not (math.isfinite(e) and e > 0):
        raise InvalidArgumentError(f"eps must be > 0, got {eps}", argument="eps")
    if isinstance(horizon, bool) or int(horizon) != horizon or int(horizon) < 0:
        raise InvalidArgumentError(
            f"horizon must be an integer >= 0, got {horizon}", argument="horizon"
        )
    if not (math.isfinite(nu) and nu >= 0):
        raise InvalidArgumentError(f"nu_hat_sup must be >= 0, got {nu_hat_sup}", "nu_hat_sup")
    if not (math.isfinite(v0) and v0 >= 0):
        raise InvalidArgumentError(f"V0 must be >= 0, got {V0}", argument="V0")
    return e, int(horizon), nu, v0


def kushner_kappa(cert: NetworkCertificate) -> float:
    """κ_K of Kushner's bound: ``1 − κ`` (sound), ``κ`` (paper)."""
    return 1.0 - cert.kappa if cert.mode == "sound" else cert.kappa


def closeness_bound(
    network_certificate: NetworkCertificate,
    eps: float,
    horizon: int,
    nu_hat_sup: float,
    V0: float = 0.0,
) -> float:
    """Upper bound on ``P{sup_{0≤k≤T_d} ‖ζ(kτ) − ζ̂(k)‖ ≥ ε}`` (Theorem ``Thm_1a``).

    Parameters
    ----------
    network_certificate : NetworkCertificate
    eps : float
        ε > 0 (2-norm of the stacked external outputs).
    horizon : int
        T_d, the number of sampling steps.
    nu_hat_sup : float
        ``‖ν̂‖∞``: the largest 2-norm of the stacked abstract input the policy can apply
        over the reachable states (not a guess).
    V0 : float
        ``V(a, â)``, the simulation function at the initial states.

    Returns
    -------
    float
        In [0, 1]. Sound mode: a guarantee at sampling instants, for trajectories in the
        compact sets. Paper mode: the paper's formula (κ_K = κ), not a guarantee.
    """
    cert = _check_cert(network_certificate)
    e, T, nu, v0 = _args(eps, horizon, nu_hat_sup, V0)
    psi_hat = cert.rho_gain * nu + cert.psi
    return _bound(kushner_kappa(cert), cert.alpha_gain, psi_hat, e, T, v0)


def epsilon_for_confidence(
    network_certificate: NetworkCertificate,
    confidence: float,
    horizon: int,
    nu_hat_sup: float,
    V0: float = 0.0,
    rtol: float = 1e-10,
) -> float:
    """The smallest ε with ``1 − closeness_bound(ε) ≥ confidence``.

    The bound decreases in ε, so the answer is found by bisection; the returned ε
    satisfies the target (it is rounded up, never down).
    """
    cert = _check_cert(network_certificate)
    if not 0 < float(confidence) < 1:
        raise InvalidArgumentError(
            f"confidence must be in (0, 1), got {confidence}", argument="confidence"
        )
    target = 1.0 - float(confidence)
    _, T, nu, v0 = _args(1.0, horizon, nu_hat_sup, V0)
    kK = kushner_kappa(cert)
    psi_hat = cert.rho_gain * nu + cert.psi

    def f(e: float) -> float:
        return _bound(kK, cert.alpha_gain, psi_hat, e, T, v0)

    hi = 1.0
    while f(hi) > target:
        hi *= 2.0
        if hi > 1e300:
            raise ConditionError(f"no ε reaches confidence {confidence}", condition="closeness")
    lo = hi / 2.0
    while lo > 1e-300 and f(lo) <= target:
        lo /= 2.0
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        if f(mid) <= target:
            hi = mid
        else:
            lo = mid
    return hi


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
    **storage_kwargs: Any,
) -> KappaTildeResult:
    """The smallest κ̃ (found by bisection on log κ̃) whose certificate gives
    ``1 − closeness_bound ≥ confidence``.

    Every distinct subsystem of the network gets a certificate with that κ̃ and the same
    ``X``, ``X_hat`` and ``storage_kwargs``; or pass ``build(kappa_tilde) ->
    NetworkCertificate`` for anything else. The bound is not guaranteed monotone in κ̃
    (K and M̄ change with it); the returned κ̃ is verified to meet the target.
    """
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
        return closeness_bound(nc, eps, horizon, nu_hat_sup, V0), nc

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
