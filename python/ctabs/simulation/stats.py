"""Confidence intervals for Monte Carlo estimates of probabilities."""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest

from ctabs.exceptions import InvalidArgumentError

__all__ = ["clopper_pearson"]


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper–Pearson) two-sided confidence interval of a binomial proportion.

    Parameters
    ----------
    successes : int
        Number of successes ``k``, ``0 <= k <= trials``.
    trials : int
        Number of independent trials ``n >= 1``.
    confidence : float
        Coverage of the interval, in (0, 1).

    Returns
    -------
    (lower, upper) : tuple of float
        ``lower = Beta⁻¹(α/2; k, n-k+1)`` (0 if k = 0) and
        ``upper = Beta⁻¹(1-α/2; k+1, n-k)`` (1 if k = n), α = 1 - confidence, as
        ``scipy.stats.binomtest(k, n).proportion_ci(method="exact")`` computes them,
        each moved outwards by its root-finding tolerance (≤ 2.1e-12) so that the
        interval contains the exact one. It covers the true proportion with probability
        at least ``confidence``.
    """
    k = int(successes)
    n = int(trials)
    if n < 1:
        raise InvalidArgumentError(f"trials must be >= 1, got {n}", argument="trials")
    if not 0 <= k <= n:
        raise InvalidArgumentError(
            f"successes must be in [0, trials = {n}], got {k}", argument="successes"
        )
    if not 0.0 < confidence < 1.0:
        raise InvalidArgumentError(
            f"confidence must be in (0, 1), got {confidence}", argument="confidence"
        )
    ci = binomtest(k, n).proportion_ci(confidence_level=float(confidence), method="exact")
    # SciPy finds the two ends by brentq on the binomial tail (xtol 2e-12, rtol 4 ulp), so
    # each may sit up to that far on either side of the exact quantile; moving them out
    # by that much keeps the interval a superset of the exact one (never narrower).
    lo = 0.0 if k == 0 else float(ci.low) - (_BRENTQ_XTOL + _BRENTQ_RTOL * float(ci.low))
    hi = 1.0 if k == n else float(ci.high) + (_BRENTQ_XTOL + _BRENTQ_RTOL * float(ci.high))
    return (float(np.clip(lo, 0.0, 1.0)), float(np.clip(hi, 0.0, 1.0)))


# scipy.optimize.brentq's default tolerances (what binomtest's exact interval uses)
_BRENTQ_XTOL = 2e-12
_BRENTQ_RTOL = 4 * np.finfo(float).eps
