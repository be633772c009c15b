"""Gain presets for the position controllers, validated with pydantic (unknown keys are errors).

Every controller's default preset is ``spec``: its gains derive, at ``reset``, from the vehicle's
closed-loop specification (``[position_loop]``: bandwidth and damping per axis, per kg), so that every
controller regulates the same error dynamics (:mod:`ddbench.control.spec`). A gain given explicitly
(a keyword override) always wins over the derived one.

Sliding family (paper §II-D, Appendix B–C; REFERENCE §5.1):

* ``paper``: Φ = diag(1.5, 1.5, 1.2) s⁻¹, Λ = diag(2, 2, 4) N·s/m, σ̂(0) = 0.1 N, ν = 2 s⁻¹,
  smooth switch s/√(‖s‖² + ϖ) with ϖ = 0.1 (m/s)², scalar σ̂, exact (zero-order-hold) σ̂ integration.
  m̄ is the vehicle's mass in every preset (the paper's m̄ = 1 kg on the 1.545 kg Iris is the named
  scenario ``mass-mismatch``, :mod:`ddbench.sim.scenario`, so that every controller is told the same mass).
* ``spec``: the same law, Φ and Λ from the vehicle's specification; everything else as ``paper``.
* ``reference-code``: the public DroneDiffusion code — Λ = (2, 2, 8), Φ = 1.5 on every axis, ν = 1,
  σ̂(0) = 0.1 with floor 1e-4, a per-axis adaptive gain with boundary-layer switch sat(s/0.1), forward-Euler
  adaptation with its step capped at 0.01 s, and ‖u‖ ≤ 16 N (the code's ‖a_des‖ ≤ 16 with m̄ = 1).

Geometric baseline (L1 off; REFERENCE §5.2): ``paper`` / ``l1quad-sitl`` are L1Quad's SITL gains, forces
for a 3 kg vehicle (k_p = 18, 18, 27.6 N/m; k_v = 4, 4, 6 N·s/m); ddbench's law is
u = m_v(−k_p e − k_v ė + p̈_d) − m_v g_v, so the per-kilogram gains are k_p = (6, 6, 9.2) s⁻², k_v = (4/3, 4/3, 2) s⁻¹.

L1 (REFERENCE §5.2–5.3): A_v = −5 s⁻¹, ω_c = 10 rad/s (L1Quad SITL thrust channel) in every preset.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from ddbench.config import StrictModel, validate
from ddbench.errors import UserError

Vec3 = tuple[float, float, float]


def _vec3(v: Any) -> Vec3:
    """Accept a scalar (same on every axis) or a 3-sequence."""
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)):
        raise ValueError("expected a finite number or a list of 3 finite numbers")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


class _Vec3Model(StrictModel):
    @staticmethod
    def _positive3(v: Any) -> Vec3:
        out = _vec3(v)
        if min(out) <= 0:
            raise ValueError("every entry must be > 0")
        return out


class SlidingGains(_Vec3Model):
    """Gains of u = −Λs + m̄(p̈_d − Φė) + Ĥ − k·switch(s) (AC: k = σ̂, RC: k = σ_m, SMC: k = 0)."""

    Lambda: Vec3 | None = None              # N·s/m, diagonal of Λ (None: from the vehicle's spec)
    Phi: Vec3 | None = None                 # 1/s, diagonal of Φ (None: from the vehicle's spec)
    m_bar: float | None = Field(None, gt=0)  # kg, nominal mass m̄ (None: the vehicle's mass)
    nu: float = Field(2.0, gt=0)            # 1/s, σ̂ leakage ν
    sigma0: float = Field(0.1, ge=0)        # N, σ̂(0)
    varpi: float = Field(0.1, gt=0)         # (m/s)², smoothing ϖ of s/√(‖s‖² + ϖ)
    sigma_m: float = Field(1.0, ge=0)       # N, fixed robust gain of DM-RC
    switch: Literal["smooth", "sat"] = "smooth"
    boundary: float = Field(0.1, gt=0)      # m/s, boundary layer of sat(s / boundary)
    per_axis: bool = False                  # one σ̂ per axis (σ̂_i' = |s_i| − ν σ̂_i) instead of a scalar
    sigma_floor: float = Field(0.0, ge=0)   # N, σ̂ ≥ floor after each update
    sigma_max: float | None = Field(None, gt=0)   # N, optional cap on σ̂ (None: no cap)
    adapt_dt_max: float | None = Field(None, gt=0)  # s, cap on the adaptation step
    integrator: Literal["exact", "euler"] = "exact"
    u_max: float | None = Field(None, gt=0)  # N, optional cap on ‖u‖
    gravity_feedforward: bool = False       # add m_v g ẑ when no model is given (h_hat None)

    @field_validator("Lambda", "Phi", mode="before")
    @classmethod
    def _pos(cls, v: Any) -> Vec3 | None:
        return None if v is None else cls._positive3(v)


class GeometricGains(_Vec3Model):
    """Per-kilogram gains of u = m_v(−k_p e − k_v ė + p̈_d) − m_v g_v (None: from the vehicle's spec)."""

    kp: Vec3 | None = None                  # 1/s²
    kv: Vec3 | None = None                  # 1/s
    mass: float | None = Field(None, gt=0)  # kg; None: the vehicle's nominal mass

    @field_validator("kp", "kv", mode="before")
    @classmethod
    def _pos(cls, v: Any) -> Vec3 | None:
        return None if v is None else cls._positive3(v)


class L1Gains(GeometricGains):
    """Geometric gains plus the translational L1 parameters."""

    a_v: float = Field(-5.0, lt=0)          # 1/s, Hurwitz predictor gain A_v
    omega_c: float = Field(10.0, gt=0)      # rad/s, low-pass cut-off ω_c


SLIDING_PRESETS: dict[str, dict[str, Any]] = {
    "spec": {},
    "paper": {"Lambda": (2.0, 2.0, 4.0), "Phi": (1.5, 1.5, 1.2)},
    "reference-code": {
        "Lambda": (2.0, 2.0, 8.0),
        "Phi": (1.5, 1.5, 1.5),
        "nu": 1.0,
        "sigma0": 0.1,
        "sigma_floor": 1e-4,
        "switch": "sat",
        "boundary": 0.1,
        "per_axis": True,
        "adapt_dt_max": 0.01,
        "integrator": "euler",
        "u_max": 16.0,
    },
}
_L1QUAD = {"kp": (6.0, 6.0, 9.2), "kv": (4.0 / 3.0, 4.0 / 3.0, 2.0)}
GEOMETRIC_PRESETS: dict[str, dict[str, Any]] = {"spec": {}, "paper": _L1QUAD, "l1quad-sitl": _L1QUAD}
L1_PRESETS: dict[str, dict[str, Any]] = {"spec": {}, "paper": _L1QUAD, "l1quad-sitl": _L1QUAD}
#: the gain preset every controller flies unless told otherwise
DEFAULT_PRESET = "spec"


def check_preset_and_keys(who: str, preset: str, presets: dict[str, Any], gains: dict[str, Any],
                          keys: Any) -> None:
    """One-line UserError unless ``preset`` is one of ``presets`` and every key of ``gains`` one of ``keys``
    (the one check of every controller's gains)."""
    if preset not in presets:
        raise UserError(f"{who}: unknown gain preset '{preset}'; expected one of {', '.join(presets)}")
    unknown = sorted(set(gains) - set(keys))
    if unknown:
        raise UserError(f"{who}: unknown gain key(s) {', '.join(unknown)}; allowed: {', '.join(keys)}")


def _resolve(model, presets: dict[str, dict[str, Any]], preset: str, overrides: dict[str, Any], who: str):
    check_preset_and_keys(who, preset, presets, overrides, model.model_fields)
    return validate(model, {**presets[preset], **overrides}, f"{who} gains (preset '{preset}')")


def sliding_gains(preset: str = DEFAULT_PRESET, who: str = "controller", **overrides: Any) -> SlidingGains:
    """Preset values updated by keyword overrides; UserError on an unknown preset/key or a bad value."""
    return _resolve(SlidingGains, SLIDING_PRESETS, preset, overrides, who)


def geometric_gains(preset: str = DEFAULT_PRESET, who: str = "geometric", **overrides: Any) -> GeometricGains:
    return _resolve(GeometricGains, GEOMETRIC_PRESETS, preset, overrides, who)


def l1_gains(preset: str = DEFAULT_PRESET, who: str = "l1", **overrides: Any) -> L1Gains:
    return _resolve(L1Gains, L1_PRESETS, preset, overrides, who)
