"""Position PID (the data-collection controller).

    e = p_d - p,  e_dot = v_d - v,  I += e dt (|I_j| <= i_max, anti-windup clamp)
    u = m_v (a_d + K_p e + K_d e_dot + K_i I) - m_v g_v          (world force, N)
with m_v the nominal vehicle mass and g_v = [0, 0, -g]. Default gains (1/s^2, 1/s, 1/s^3) give a
critically damped-ish loop well inside the 30 Hz outer rate.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.base import Controller
from ddbench.errors import UserError
from ddbench.types import RefSample, State

DEFAULTS = {"kp": (6.0, 6.0, 8.0), "kd": (4.0, 4.0, 5.0), "ki": (1.5, 1.5, 2.0), "i_max": 1.0}


class PIDController(Controller):
    name: ClassVar[str] = "pid"
    uses_model: ClassVar[bool] = False

    def __init__(self, preset: str = "paper", **gains: Any):
        unknown = set(gains) - set(DEFAULTS)
        if unknown:
            raise UserError(f"pid: unknown gain(s) {sorted(unknown)}; allowed: {sorted(DEFAULTS)}")
        super().__init__(preset, **gains)
        g = {**DEFAULTS, **gains}
        self.kp, self.kd, self.ki = (np.broadcast_to(np.asarray(g[k], float), (3,)).copy() for k in ("kp", "kd", "ki"))
        self.i_max = float(g["i_max"])
        self.mass = None

    def reset(self, batch: int, vehicle, dt: float) -> None:
        self.mass = float(vehicle.mass)
        self.dt = float(dt)
        self.integ = np.zeros((batch, 3))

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
