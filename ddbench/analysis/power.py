"""Power of Hartigan's dip test at a given sample size, by Monte-Carlo simulation.

Question answered: *how far apart must two modes be before the dip test can see them with n samples?*

Alternative used: an equal two-component Gaussian mixture

    X ~ 0.5 N(0, 1) + 0.5 N(delta, 1),

with ``delta`` the separation of the component means in units of the common component standard
deviation sigma (dimensionless). The mixture density itself is bimodal only for delta > 2.
``min_detectable_separation(n)`` returns the smallest delta at which the dip test rejects
unimodality at level ``alpha`` in at least ``target`` (default 80 %) of ``draws`` simulated samples.

Common random numbers are used (the same N(0,1) draws and component labels for every delta), so
the estimated power is a smooth, in practice monotone, function of delta and bisection is reliable.
Results are cached per (n, alpha, target, draws, seed).
"""

from __future__ import annotations

from functools import lru_cache

import diptest
import numpy as np

from ddbench.errors import UserError

#: Largest separation searched (sigma units); above it we report ``inf`` ("not detectable").
MAX_SEPARATION = 12.0


def dip_power(n: int, separation: float, alpha: float = 0.05, draws: int = 200, seed: int = 0) -> float:
    """Fraction of ``draws`` mixture samples of size ``n`` (separation in sigma) with dip p < alpha."""
    z, lab = _crn(int(n), int(draws), int(seed))
    return _power(z, lab, float(separation), float(alpha))


@lru_cache(maxsize=512)
def min_detectable_separation(n: int, alpha: float = 0.05, target: float = 0.8, draws: int = 200,
                              seed: int = 0, tol: float = 0.05) -> float:
    """Smallest separation delta (in sigma of each component) detected with power >= ``target``.

    Bisection on delta in [0, MAX_SEPARATION] to within ``tol``; returns ``inf`` when even
    MAX_SEPARATION is not detected ``target`` of the time (tiny n).
    """
    n = int(n)
    if n < 4:
        raise UserError(f"dip-test power needs n >= 4 samples; got {n}")
    if not 0 < alpha < 1 or not 0 < target < 1:
        raise UserError(f"alpha and target must be in (0, 1); got alpha={alpha}, target={target}")
    z, lab = _crn(n, int(draws), int(seed))
    lo, hi = 0.0, MAX_SEPARATION
    if _power(z, lab, hi, alpha) < target:
        return float("inf")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if _power(z, lab, mid, alpha) >= target:
            hi = mid
        else:
            lo = mid
    return float(hi)


def _crn(n: int, draws: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([seed, n, draws])
    z = rng.standard_normal((draws, n))
    # exactly balanced labels (equal mixture), shuffled per draw
    lab = np.zeros((draws, n))
    lab[:, : n // 2] = 1.0
    lab = rng.permuted(lab, axis=1)
    return z, lab


def _power(z: np.ndarray, lab: np.ndarray, separation: float, alpha: float) -> float:
    x = z + separation * lab
    rej = sum(diptest.diptest(row)[1] < alpha for row in x)
    return rej / len(x)
