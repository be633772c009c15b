"""Geometric position controller (Lee et al. SE(3), translational part) — the "L1 off" baseline.

World-frame force command (N), ENU with g_v = [0, 0, −g]:

    u = m_v (−k_p e_p − k_v ė_p + p̈_d) − m_v g_v,      e_p = p − p_d,  ė_p = ṗ − ṗ_d

k_p (s⁻²) and k_v (s⁻¹) are per kilogram: by default (preset ``spec``) ω² and 2ζω of the vehicle's
closed-loop specification (:mod:`ddbench.control.spec`); preset ``paper``: L1Quad's SITL force gains
(18, 18, 27.6 N/m; 4, 4, 6 N·s/m for a 3 kg vehicle) divided by its mass (REFERENCE §5.2). m_v is the
vehicle's nominal mass unless the gain ``mass`` overrides it. The model estimate h_hat is ignored.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.base import Controller, check_reset
from ddbench.control.gains import DEFAULT_PRESET, GeometricGains, geometric_gains
from ddbench.control.sliding import broadcast_ref
from ddbench.control.spec import pd_per_kg
from ddbench.errors import UserError
from ddbench.types import RefSample, State

G_V = np.array([0.0, 0.0, -GRAVITY])


class GeometricController(Controller):
    """u = m_v(−k_p e − k_v ė + p̈_d) − m_v g_v; gains from :func:`ddbench.control.gains.geometric_gains`."""

    name: ClassVar[str] = "geometric"
    uses_model: ClassVar[bool] = False

    def __init__(self, preset: str = DEFAULT_PRESET, **gains: Any):
        super().__init__(preset, **gains)
        self.g: GeometricGains = self._gains(preset, gains)
        #: per-kg k_p (1/s²), k_v (1/s): the preset's, or from the vehicle's spec at :meth:`reset`
        self.kp = None if self.g.kp is None else np.asarray(self.g.kp)
        self.kv = None if self.g.kv is None else np.asarray(self.g.kv)
        self._batch: int | None = None

    def _gains(self, preset: str, gains: dict[str, Any]) -> GeometricGains:
        return geometric_gains(preset, who=f"controller '{self.name}'", **gains)

    def reset(self, batch: int, vehicle, dt: float) -> None:
        check_reset(f"controller '{self.name}'", batch, dt)
        mass = self.g.mass if self.g.mass is not None else getattr(vehicle, "mass", None)
        if mass is None or not mass > 0:
            raise UserError(f"controller '{self.name}': vehicle.mass must be > 0 kg, got {mass}")
        self._batch, self.dt, self.mass = int(batch), float(dt), float(mass)
        kp, kv = pd_per_kg(vehicle.position_loop)
        self.kp = kp if self.g.kp is None else np.asarray(self.g.kp)
        self.kv = kv if self.g.kv is None else np.asarray(self.g.kv)

    def baseline(self, est: State, ref: RefSample) -> np.ndarray:
        """The geometric force command (B, 3) in N."""
        if self._batch is None:
            raise UserError(f"controller '{self.name}': call reset(batch, vehicle, dt) before command()")
        if est.p.shape != (self._batch, 3):
            raise UserError(
                f"controller '{self.name}': state batch {est.p.shape} differs from reset batch {self._batch}"
            )
        ref = broadcast_ref(ref, self._batch)
        e = est.p - ref.p
        de = est.v - ref.v
        return self.mass * (-self.kp * e - self.kv * de + ref.a) - self.mass * G_V

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        return self.baseline(est, ref)
