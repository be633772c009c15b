"""Resampling of irregular log streams onto the uniform control-rate grid (default 30 Hz).

Every imported quantity is brought onto the grid ``t_k = t_start + k / rate_hz`` (k = 0, 1, …,
t_k <= t_end) *before* anything else is derived from it, so that one FlightLog row is one control
step and the horizon index of a window means 1/rate seconds, exactly as in simulated logs.

* Continuous signals (position, velocity, acceleration, rates, thrust): linear interpolation
  (:func:`interp_linear`). Down-sampling 100 Hz to 30 Hz this way does no anti-alias filtering; the
  estimator outputs being resampled are already smooth.
* Set-points (piecewise constant by nature): zero-order hold, the last value at or before t
  (:func:`interp_hold`).
* Attitude quaternions: spherical linear interpolation (:func:`slerp`, scipy ``Slerp``), which
  takes the shorter arc, so q and -q in the source do not matter.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import interp1d
from scipy.spatial.transform import Rotation, Slerp

from ddbench.errors import DataError


def uniform_grid(t_start: float, t_end: float, rate_hz: float) -> np.ndarray:
    """Uniform time grid t_k = t_start + k / rate_hz, k = 0…floor((t_end - t_start)·rate_hz), in s."""
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise DataError(f"resample: rate_hz must be a positive number (got {rate_hz})")
    # a last step within 0.1 % of a period of t_end counts (time stamps are rounded to us or ms)
    n = int(np.floor((t_end - t_start) * rate_hz + 1e-3)) + 1
    if n < 2:
        raise DataError(f"resample: time span {t_end - t_start:.3f} s is too short for one step at {rate_hz} Hz")
    return t_start + np.arange(n) / rate_hz


def infer_rate(t: np.ndarray, source: str, column: str) -> float:
    """The log's own sample rate, Hz: 1 / median(t_{k+1} - t_k) over the source time stamps ``t`` (s).

    The median ignores dropped samples and jitter (Crazyflie: 9.875 ms -> 101.27 Hz); the value is
    what ``data import`` resamples to unless ``--rate`` is given."""
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if dt.size == 0:
        raise DataError(f"{source}: cannot infer a sample rate from time column '{column}' "
                        f"(fewer than 2 increasing time stamps); give --rate HZ")
    return float(1.0 / np.median(dt))


def check_increasing(t: np.ndarray, source: str, column: str, rows: np.ndarray | None = None) -> None:
    """Raise DataError unless ``t`` is finite and strictly increasing (names the first bad row).

    ``rows`` maps positions in ``t`` to the data rows of the source file (when rows were dropped).
    """
    t = np.asarray(t, dtype=float)
    rows = np.arange(len(t)) if rows is None else np.asarray(rows)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise DataError(f"{source}: time column '{column}' has {bad.size} non-finite values "
                        f"(first at data row {rows[bad[0]]})")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = back[0] + 1
        raise DataError(f"{source}: time column '{column}' is not strictly increasing: "
                        f"data row {rows[i]} has t={t[i]:g} after t={t[i - 1]:g} at row {rows[i - 1]} "
                        f"({back.size} such rows)")


def interp_linear(t_src: np.ndarray, x_src: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N, …) samples onto ``t_grid``; outside the source span the end values hold."""
    x_src = np.asarray(x_src, dtype=float)
    if len(t_src) == 1:
        return np.broadcast_to(x_src[0], (len(t_grid),) + x_src.shape[1:]).copy()
    f = interp1d(t_src, x_src, axis=0, kind="linear", bounds_error=False,
                 fill_value=(x_src[0], x_src[-1]), assume_sorted=True)
    return f(t_grid)


def interp_hold(t_src: np.ndarray, x_src: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last sample at or before each grid time (the first sample before the start)."""
    x_src = np.asarray(x_src, dtype=float)
    idx = np.searchsorted(t_src, t_grid, side="right") - 1
    return x_src[np.clip(idx, 0, len(t_src) - 1)]


def slerp(t_src: np.ndarray, q_src: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Slerp of (N, 4) quaternions (w, x, y, z) onto ``t_grid`` (clamped to the source span); w >= 0."""
    q_src = np.asarray(q_src, dtype=float)
    norm = np.linalg.norm(q_src, axis=1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-6):
        raise DataError("resample: attitude contains zero-length or non-finite quaternions")
    q_src = q_src / norm
    rot = Rotation.from_quat(np.concatenate([q_src[:, 1:], q_src[:, :1]], axis=1))
    tg = np.clip(t_grid, t_src[0], t_src[-1])
    if len(t_src) == 1:
        xyzw = np.repeat(rot.as_quat()[None], len(tg), axis=0).reshape(len(tg), 4)
    else:
        xyzw = Slerp(t_src, rot)(tg).as_quat()
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)
