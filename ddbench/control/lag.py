"""The attitude loop's delay, measured, for the attitude-lag feed-forward of every controller.

A position controller commands a force F; the thrust reaches F's direction only after the attitude
and rate loops have turned the vehicle. The delay τ is measured in the simulator, never set by hand:
a PID flight (at its fixed ``paper`` gains, no model) on the training primitive ``kite-xy`` at 0.4 m/s
(never a test path), and the
lag that maximises the normalised cross-correlation between the commanded thrust direction
(F_x/F_z, F_y/F_z of ``u_cmd``) and the realised one (of u = R [0, 0, T], the measured attitude),
refined by a parabola through the peak and its two neighbours (the attitude loop is not a pure delay:
the same measurement gives 0.16–0.19 s on other paths, docs/tracking-validity.md):

    τ = dt · (k* + (c_{k*−1} − c_{k*+1}) / (2 (c_{k*−1} − 2 c_{k*} + c_{k*+1}))),
    c_k = Σ_t a_t · b_{t+k} / √(Σ a_t² · Σ b_{t+k}²)      (a, b: centred direction signals)

With ``FlightSpec.lead_s = "measured"`` the runner gives every controller a_ref(t + τ)
(:func:`ddbench.eval.closed_loop.lead_reference`; the flight: :func:`ddbench.eval.closed_loop.measured_attitude_lag`).
The value depends only on the vehicle file and the simulator (the flight is seeded and flown without
the feed-forward), so it is computed once per vehicle and process.
"""

from __future__ import annotations

import numpy as np

#: Lags searched, in outer periods.
MAX_LAG_STEPS = 30


def direction_lag(commanded: np.ndarray, realised: np.ndarray, dt: float) -> float:
    """Delay (s) of ``realised`` behind ``commanded`` thrust forces ((T, 3) world N each), from their
    horizontal directions (x/z, y/z): the cross-correlation peak, parabola-refined (module docstring)."""
    a = commanded[:, :2] / commanded[:, 2:3]
    b = realised[:, :2] / realised[:, 2:3]
    a, b = a - a.mean(0), b - b.mean(0)
    n = len(a)
    lags = range(0, min(MAX_LAG_STEPS, n // 2))
    c = np.array([np.sum(a[:n - k] * b[k:]) / np.sqrt(np.sum(a[:n - k] ** 2) * np.sum(b[k:] ** 2) + 1e-300)
                  for k in lags])
    k = int(np.argmax(c))
    off = 0.0
    if 0 < k < len(c) - 1:
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        off = 0.5 * (c[k - 1] - c[k + 1]) / den if den != 0 else 0.0
    return float((k + off) * dt)
