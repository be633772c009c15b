"""Rotor speed dynamics: first-order lag with separate spin-up / spin-down time constants.

Exact discrete update over a step dt with the command held (no stiffness problem at any dt):
    w_{k+1} = w_k + (w_cmd - w_k)(1 - e^{-dt/tau}),   tau = tau_up if w_cmd > w_k else tau_down,
and w_cmd is clipped to [0, w_max] (rad/s).
"""

from __future__ import annotations

import numpy as np

from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import Vehicle


class MotorStage(Stage):
    name = "motors"

    def __init__(self, vehicle: Vehicle, dt: float):
        self.a_up = 1.0 - np.exp(-dt / vehicle.tau_up)
        self.a_down = 1.0 - np.exp(-dt / vehicle.tau_down)
        self.w_max = vehicle.omega_max

    def reset(self, st: StepState, rngs) -> None:
        self._wmax = np.full(st.rotor_omega.shape, self.w_max)
        self._zero = np.zeros(st.rotor_omega.shape)

    def __call__(self, st: StepState) -> None:
        err = np.minimum(np.maximum(st.omega_cmd, self._zero), self._wmax) - st.rotor_omega
        st.rotor_omega += err * (self.a_down + (self.a_up - self.a_down) * (err > 0))
