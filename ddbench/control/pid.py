"""Position PID (the data-collection controller).

    e = p_d - p,  e_dot = v_d - v,  I += e dt (|I_j| <= i_max_j, anti-windup clamp)
    u = m_v (a_d + K_p e + K_d e_dot + K_i I) - m_v g_v          (world force, N)

with m_v the nominal vehicle mass and g_v = [0, 0, -g]. Gains are per kilogram (1/s^2, 1/s, 1/s^3).
Preset ``spec`` (the default): K_p, K_d, K_i from the vehicle's closed-loop specification and i_max from
its spare thrust (:mod:`ddbench.control.spec`), at ``reset``. Preset ``paper``: ddbench's earlier fixed
defaults (K_p = 6, 6, 8; K_d = 4, 4, 5; K_i = 1.5, 1.5, 2; i_max = 1 m·s) — the paper gives no PID gains;
these are what the paper-reproduction tables flew before the specification. A gain given explicitly
always wins.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.base import Controller
from ddbench.control.gains import DEFAULT_PRESET, check_preset_and_keys
from ddbench.control.spec import integral_limit, pid_per_kg
from ddbench.errors import UserError
from ddbench.types import RefSample, State

GAIN_KEYS = ("kp", "kd", "ki", "i_max")
PRESETS: dict[str, dict[str, Any]] = {
    "spec": {},
    "paper": {"kp": (6.0, 6.0, 8.0), "kd": (4.0, 4.0, 5.0), "ki": (1.5, 1.5, 2.0), "i_max": 1.0},
}


class PIDController(Controller):
    name: ClassVar[str] = "pid"
    uses_model: ClassVar[bool] = False

    def __init__(self, preset: str = DEFAULT_PRESET, **gains: Any):
        check_preset_and_keys("pid", preset, PRESETS, gains, GAIN_KEYS)
        super().__init__(preset, **gains)
        self._given = {**PRESETS[preset], **gains}
        self.kp = self.kd = self.ki = self.i_max = None
        self.mass = None

    def reset(self, batch: int, vehicle, dt: float) -> None:
        self.mass = float(vehicle.mass)
        self.dt = float(dt)
        self.integ = np.zeros((batch, 3))
        spec = dict(zip(("kp", "kd", "ki"), pid_per_kg(vehicle.position_loop)))
        for k in ("kp", "kd", "ki"):
            v = self._given.get(k, spec[k])
            setattr(self, k, np.broadcast_to(np.asarray(v, float), (3,)).copy())
        i_max = self._given.get("i_max")
        self.i_max = integral_limit(vehicle, self.ki) if i_max is None else np.full(3, float(i_max))

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        if self.mass is None:
            raise UserError("pid: call reset(batch, vehicle, dt) before command()")
        ref = ref.broadcast(est.batch)
        e = ref.p - est.p
        self.integ = np.clip(self.integ + e * self.dt, -self.i_max, self.i_max)
        a = ref.a + self.kp * e + self.kd * (ref.v - est.v) + self.ki * self.integ
        u = self.mass * a
        u[:, 2] += self.mass * GRAVITY
        return u
