"""Confidence intervals for Monte Carlo estimates of probabilities."""

from __future__ import annotations

import numpy as np
from scipy.stats import beta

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
        ``upper = Beta⁻¹(1-α/2; k+1, n-k)`` (1 if k = n), α = 1 - confidence. The
        interval covers the true proportion with probability at least ``confidence``.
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
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return (float(np.clip(lo, 0.0, 1.0)), float(np.clip(hi, 0.0, 1.0)))
