"""Hartigan's dip test of unimodality (part of :mod:`ddbench.metrics`): the statistic behind Table III."""

from __future__ import annotations

import diptest
import numpy as np

from ddbench.errors import UserError


def dip_pvalue(x: np.ndarray) -> tuple[float, float]:
    """(dip statistic, p-value) of Hartigan's dip test (``diptest.diptest``, tabulated p-values).

    The dip is the sup-distance between the empirical CDF and the closest unimodal CDF
    (dimensionless, in [0, 1/4]); the p-value is calibrated against the uniform distribution, the
    least favourable unimodal null, so it is conservative for peaked unimodal data.
    """
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) < 4:
        raise UserError(f"dip test needs >= 4 finite samples; got {len(x)}")
    dip, p = diptest.diptest(x)
    return float(dip), float(p)
