"""Segment-time allocation and uniform time scaling to a requested mean speed.

Allocation (mav_trajectory_generation, ``estimateSegmentTimes``, "magic Fabian constant" 6.5):

    T_i = (2 d_i / v_max) (1 + 6.5 (v_max / a_max) exp(-2 d_i / v_max)),   d_i = |w_{i+1} - w_i| (m).

Departure (start/stop allowance): with every derivative zero at both ends, the first and last
segments must accelerate from rest to cruise; with the formula's times alone, densely sampled
curves (circle, sine, spiral, double infinity) ring at their ends (peak |a| 2.1–2.8 m/s^2 at
0.4 m/s for a circle that needs 0.2 m/s^2 at cruise). For those sampled curves we stretch the first
and last segment times by ``END_STRETCH = 2`` before solving, which cuts the peaks about 3×
(circle 2.12 -> 0.69 m/s^2) and keeps waypoints, continuity and the requested mean speed. Waypoint
paths (line, square, kite, complex A–D) keep the plain formula (``end_stretch = 1``).

Uniform scaling t -> k t keeps the path (and min-snap optimality) and scales v by 1/k, a by 1/k^2,
jerk by 1/k^3, snap by 1/k^4. We choose k so that the mean speed L / duration equals the request,
L being the arc length of the polynomial path (which does not depend on k).
"""

from __future__ import annotations

import numpy as np

from ddbench.errors import UserError

#: Allocation parameters (mav_trajectory_generation's README example uses v_max = a_max = 2).
V_MAX = 2.0   # m/s
A_MAX = 2.0   # m/s^2
FABIAN = 6.5
#: factor on the first and last segment times (see the module docstring)
END_STRETCH = 2.0
#: Default mean speed, m/s (paper: training demonstrations at 0.4 m/s).
DEFAULT_SPEED = 0.4

_GL_X, _GL_W = np.polynomial.legendre.leggauss(48)
_GL_TAU = 0.5 * (_GL_X + 1.0)
_GL_WT = 0.5 * _GL_W


def segment_times(waypoints: np.ndarray, v_max: float = V_MAX, a_max: float = A_MAX,
                  end_stretch: float = 1.0) -> np.ndarray:
    """Segment durations T (W-1,) in s for ``waypoints`` (W, 3) in m (equation above)."""
    wp = np.asarray(waypoints, dtype=float)
    d = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    if np.any(d <= 1e-9):
        i = int(np.argmax(d <= 1e-9))
        raise UserError(f"waypoints {i} and {i + 1} coincide ({wp[i].tolist()}); "
                        "consecutive waypoints must differ")
    T = (2.0 * d / v_max) * (1.0 + FABIAN * (v_max / a_max) * np.exp(-2.0 * d / v_max))
    if len(T) > 2 and end_stretch != 1.0:
        T[0] *= end_stretch
        T[-1] *= end_stretch
    return T


def path_length(coeffs: np.ndarray) -> float:
    """Arc length L = sum_i int_0^1 |dp_i/dtau| dtau (m) of tau-domain ``coeffs`` (S, 10, 3).

    Independent of the segment times; 48-point Gauss-Legendre per segment.
    """
    K = coeffs.shape[1]
    k = np.arange(1, K)
    # dp/dtau = sum_{k>=1} k c_k tau^(k-1)
    basis = k[None, :] * _GL_TAU[:, None] ** (k - 1)[None, :]        # (G, K-1)
    dp = np.einsum("gk,skd->sgd", basis, coeffs[:, 1:, :3])
    return float(np.sum(np.linalg.norm(dp, axis=-1) @ _GL_WT))


def check_positive(value: float, name: str, what: str, unit: str) -> float:
    """``value`` as a finite float > 0, else a UserError naming ``name`` (e.g. speed, m/s)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{name}: expected a number in {unit}, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise UserError(f"{name}: expected a {what} > 0 {unit}, got {value!r}")
    return v


def check_speed(speed: float) -> float:
    """Validate a requested mean speed (m/s): finite and > 0."""
    return check_positive(speed, "speed", "mean speed", "m/s")


def check_duration(duration: float) -> float:
    """Validate a requested duration (s): finite and > 0."""
    return check_positive(duration, "duration", "duration", "s")


def scale_times(times: np.ndarray, length: float, speed: float) -> np.ndarray:
    """Segment times multiplied by k = (L / speed) / sum(T), so that L / sum(k T) = speed (m/s)."""
    times = np.asarray(times, dtype=float)
    k = (length / check_speed(speed)) / times.sum()
    return times * k
