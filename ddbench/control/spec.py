"""Controller gains from one closed-loop specification per vehicle (``[position_loop]`` in its file,
:class:`ddbench.sim.vehicle.PositionLoopSpec`): per axis a bandwidth ω (rad/s), a damping ζ ≥ 1 and
PID's integral ratio r. Every controller's ``spec`` gain preset (the default) is derived here, so that
PID, geometric, L1 and the sliding family regulate the same error dynamics per kilogram,

    ë + 2ζω ė + ω² e = 0.

* PD (geometric, the L1 baseline), per kg:  k_p = ω²,  k_v = 2ζω.
* PID, per kg, poles at −rω and at the PD pair:  (s + rω)(s² + 2ζωs + ω²)
      k_d = (2ζ + r) ω,   k_p = (1 + 2ζr) ω²,   k_i = r ω³.
  Integral clamp (anti-windup): the integral may supply at most the vehicle's spare thrust,
      |I_j| ≤ (T_max − m g) / (m k_i,j)      (m·s)
  so it covers any payload and wind the vehicle can carry (derived, not hand-set).
* Sliding family (DM-AC/SMC/RC): with Ĥ = H the law u = −Λs + m̄(p̈_d − Φė) + Ĥ, s = ė + Φe gives
  m̄ṡ = −Λs, i.e. ë + (Φ + λ)ė + Φλ e = 0 with λ = Λ/m̄; matching the spec,
      Φ = ω (ζ − √(ζ² − 1)),   λ = ω (ζ + √(ζ² − 1)),   Λ = m̄ λ.
The ``paper`` presets keep the paper's numbers (:mod:`ddbench.control.gains`).

Choosing ω (what a vehicle file records): the loop gain of those error dynamics with the attitude
loop's measured delay τ (:mod:`ddbench.control.lag`) is L(s) = (2ζω s + ω²) e^{−τs} / s²; ω is the
largest bandwidth whose phase margin, 180° + ∠L(jω_c) at |L(jω_c)| = 1, is at least 45°
(:func:`bandwidth_for_margin`; tested against each vehicle file).
"""

from __future__ import annotations

import numpy as np

from ddbench import GRAVITY


def _wz(spec) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(spec.bandwidth, dtype=float), np.asarray(spec.damping, dtype=float)


def pd_per_kg(spec) -> tuple[np.ndarray, np.ndarray]:
    """(k_p 1/s², k_v 1/s) per axis."""
    w, z = _wz(spec)
    return w * w, 2.0 * z * w


def pid_per_kg(spec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k_p 1/s², k_d 1/s, k_i 1/s³) per axis."""
    w, z = _wz(spec)
    r = float(spec.integral_ratio)
    return (1.0 + 2.0 * z * r) * w * w, (2.0 * z + r) * w, r * w ** 3


def sliding_per_kg(spec) -> tuple[np.ndarray, np.ndarray]:
    """(Φ 1/s, λ = Λ/m̄ 1/s) per axis."""
    w, z = _wz(spec)
    root = np.sqrt(np.maximum(z * z - 1.0, 0.0))
    return w * (z - root), w * (z + root)


def integral_limit(vehicle, ki: np.ndarray) -> np.ndarray:
    """|I| bound (m·s) per axis: the vehicle's spare thrust (T_max − m g) over m·k_i."""
    spare = float(vehicle.max_thrust) - float(vehicle.mass) * GRAVITY
    return spare / (float(vehicle.mass) * np.asarray(ki, dtype=float))


def phase_margin_deg(omega: float, zeta: float, tau: float) -> float:
    """Phase margin (deg) of L(s) = (2ζω s + ω²) e^{−τs} / s²: crossover |L(jw)| = 1 at
    w = ω·x with x⁴ = 4ζ²x² + 1, margin = atan(2ζx) − τw (in degrees)."""
    x = float(np.sqrt(2.0 * zeta * zeta + np.sqrt(4.0 * zeta ** 4 + 1.0)))
    return float(np.degrees(np.arctan(2.0 * zeta * x) - tau * omega * x))


def bandwidth_for_margin(tau: float, zeta: float = 1.0, margin_deg: float = 45.0) -> float:
    """The ω (rad/s) at which :func:`phase_margin_deg` equals ``margin_deg`` (it falls linearly in ω)."""
    x = float(np.sqrt(2.0 * zeta * zeta + np.sqrt(4.0 * zeta ** 4 + 1.0)))
    return float((np.arctan(2.0 * zeta * x) - np.radians(margin_deg)) / (tau * x))
