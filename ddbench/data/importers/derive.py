"""Acceleration derived from velocity, for logs that record none: a Kalman filter plus
Rauch-Tung-Striebel smoother (filterpy) on a constant-acceleration model, per world axis.

State x = (v, a) (m/s, m/s²); between samples k and k+1, dt_k = t_{k+1} - t_k (any spacing):

    x_{k+1} = F_k x_k + w_k,   F_k = [[1, dt], [0, 1]]
    w_k ~ N(0, Q_k),           Q_k = q · [[dt³/3, dt²/2], [dt²/2, dt]]      (white jerk of PSD q)
    z_k = v_k + e_k,           e_k ~ N(0, r),  r = σ_v²                      (logged velocity)

q = ``jerk_psd`` ((m/s³)²/Hz = m²/s⁵) sets how fast the acceleration may change, σ_v = ``velocity_std``
(m/s) the noise of the logged velocity. The forward filter is run over the whole log, then the RTS
smoother (``KalmanFilter.rts_smoother``) conditions every estimate on the whole log, past and
future, so the derived a has no filter lag. Initial state (v_0, 0) with P_0 = diag(σ_v², (10 m/s²)²).

Defaults σ_v = 0.05 m/s, q = 10 m²/s⁵ (``[derive_acceleration]`` in a mapping overrides them). Measured
on 100 Hz velocity: the smoothed acceleration keeps 99.6 % of a 1 Hz sinusoid's amplitude, 94 % at
2 Hz, 76 % at 3 Hz, 29 % at 5 Hz (a larger q passes more, and more noise); with 0.05 m/s velocity
noise its error is ≈ 0.17–0.19 m/s² RMS where finite differences give ≈ 3.8 m/s². The test
(tests/integration/test_import_real_csv.py) asserts an RMS error below 0.25 m/s² on a 2 m/s², 1 Hz sinusoid.
Cost: one filterpy pass over the log (≈ 0.2 s per 1 000 samples).

Smoothers (``ddbench data import --smoother NAME``, :data:`SMOOTHERS`): how the acceleration p̈ of an
imported flight is obtained. Whichever is used is recorded in the flight's metadata (``smoother``,
``smoother_params``, ``a_source``).

* ``logged``      the log's own acceleration columns, as logged (no smoothing here). The default when
  the log has them (a mapping's ``[acceleration]``; ULog ``vehicle_local_position.ax..az``).
* ``kalman-rts``  the Kalman filter + RTS smoother above (:func:`acceleration_from_velocity`). The
  default when the log has no acceleration.
* ``savgol``      Savitzky-Golay derivative of velocity: a least-squares polynomial of degree
  :data:`SAVGOL_ORDER` fitted to each window of :data:`SAVGOL_WINDOW_S` seconds (an odd number of
  samples, at least order + 2) at the log's median sample spacing, p̈_k = d/dt of the fit at t_k
  (``scipy.signal.savgol_filter``, ``deriv=1``); velocity on an irregular time base is interpolated
  onto a uniform one first and the result back onto the log's times.
* ``gradient``    central differences of velocity, no smoothing:
  p̈_k = second-order accurate finite difference on the (possibly non-uniform) times
  (``numpy.gradient``); one-sided at the ends. Noisy: a baseline to compare the others with.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.signal import savgol_filter

from ddbench.errors import DataError, UserError

VELOCITY_STD = 0.05     # m/s
JERK_PSD = 10.0         # (m/s^3)^2 / Hz
SAVGOL_WINDOW_S = 0.2   # s
SAVGOL_ORDER = 2        # polynomial degree

#: name -> what it does (one line each; ``--smoother`` lists these)
SMOOTHERS = {
    "logged": "the log's own acceleration columns, unsmoothed (default when the log has them)",
    "kalman-rts": "Kalman filter + RTS smoother on velocity, constant-acceleration model "
                  "(default when the log has no acceleration)",
    "savgol": f"Savitzky-Golay derivative of velocity ({SAVGOL_WINDOW_S:g} s window, degree {SAVGOL_ORDER})",
    "gradient": "central differences of velocity (numpy.gradient), no smoothing",
}


def check_smoother(name: str | None, where: str = "--smoother") -> str | None:
    """``name`` if it is one of :data:`SMOOTHERS` (None passes); a one-line UserError listing them otherwise."""
    if name is not None and name not in SMOOTHERS:
        raise UserError(f"{where}: unknown smoother {name!r}; expected one of {', '.join(SMOOTHERS)}")
    return name


def derive_acceleration(smoother: str, t: np.ndarray, v: np.ndarray, *, velocity_std: float = VELOCITY_STD,
                        jerk_psd: float = JERK_PSD) -> tuple[np.ndarray, dict[str, float], str]:
    """(p̈ (N, 3) in m/s², the smoother's parameters, a one-line description) from velocity ``v``
    (N, 3, m/s) at times ``t`` (s) with one of the deriving :data:`SMOOTHERS` (not ``logged``)."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if smoother == "kalman-rts":
        a = acceleration_from_velocity(t, v, velocity_std=velocity_std, jerk_psd=jerk_psd)
        params = {"velocity_std": float(velocity_std), "jerk_psd": float(jerk_psd)}
        text = (f"derived from velocity: Kalman/RTS smoother, constant-acceleration model, "
                f"velocity_std {velocity_std:g} m/s, jerk_psd {jerk_psd:g} m^2/s^5")
        return a, params, text
    if len(t) < 3:
        raise DataError(f"derive acceleration ({smoother}): need at least 3 velocity samples")
    if smoother == "gradient":
        return np.gradient(v, t, axis=0), {}, "derived from velocity: central differences (numpy.gradient)"
    if smoother == "savgol":
        dt = float(np.median(np.diff(t)))
        n = max(SAVGOL_ORDER + 2, int(round(SAVGOL_WINDOW_S / dt)))
        n += 1 - n % 2                                   # odd
        if n > len(t):
            raise DataError(f"derive acceleration (savgol): a {n}-sample window is longer than the "
                            f"log's {len(t)} samples")
        tu = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-6)) + 1)
        vu = np.stack([np.interp(tu, t, v[:, i]) for i in range(v.shape[1])], axis=1)
        au = savgol_filter(vu, n, SAVGOL_ORDER, deriv=1, delta=dt, axis=0, mode="interp")
        a = np.stack([np.interp(t, tu, au[:, i]) for i in range(v.shape[1])], axis=1)
        params = {"window_s": float(n * dt), "window_samples": n, "order": SAVGOL_ORDER, "dt_s": dt}
        return a, params, (f"derived from velocity: Savitzky-Golay derivative, {n} samples "
                           f"({n * dt:.3f} s), degree {SAVGOL_ORDER}")
    raise DataError(f"derive acceleration: smoother {smoother!r} does not derive from velocity "
                    f"(one of {', '.join(s for s in SMOOTHERS if s != 'logged')})")


def acceleration_from_velocity(t: np.ndarray, v: np.ndarray, *, velocity_std: float = VELOCITY_STD,
                               jerk_psd: float = JERK_PSD) -> np.ndarray:
    """Smoothed acceleration (N, 3) in m/s² from velocity samples ``v`` (N, 3) in m/s at times ``t`` (s)."""

    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if v.ndim != 2 or len(v) != len(t):
        raise DataError(f"derive acceleration: velocity must be (N, k) beside N times; got {v.shape}, {t.shape}")
    if len(t) < 3:
        raise DataError("derive acceleration: need at least 3 velocity samples")
    if not (velocity_std > 0 and jerk_psd > 0):
        raise DataError(f"derive acceleration: velocity_std and jerk_psd must be > 0 "
                        f"(got {velocity_std}, {jerk_psd})")
    dt = np.diff(t)
    k = v.shape[1]
    eye = np.eye(k)
    # all axes in one filter, state (v_1..v_k, a_1..a_k); filterpy's convention: batch_filter predicts
    # with Fs[j] (x_{j-1} -> x_j) before update j, and its rts_smoother method reads Fs[j+1] for
    # j -> j+1; step 0 predicts nothing (F = I, Q = 0)
    n = len(t)
    Fs = np.tile(np.eye(2 * k), (n, 1, 1))
    Qs = np.zeros((n, 2 * k, 2 * k))
    for j in range(1, n):
        h = dt[j - 1]
        Fs[j, :k, k:] = h * eye
        Qs[j] = jerk_psd * np.kron(np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]]), eye)
    kf = KalmanFilter(dim_x=2 * k, dim_z=k)
    kf.x = np.concatenate([v[0], np.zeros(k)])
    kf.P = np.diag([velocity_std**2] * k + [100.0] * k)
    kf.H = np.hstack([eye, np.zeros((k, k))])
    kf.R = velocity_std**2 * eye
    mu, cov, _, _ = kf.batch_filter(v, Fs=Fs, Qs=Qs)
    xs, _, _, _ = kf.rts_smoother(mu, cov, Fs=Fs, Qs=Qs)
    out = xs[:, k:].copy()
    return out
