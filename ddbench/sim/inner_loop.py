"""PX4-like inner loop at the physics rate: attitude P on the quaternion error -> body-rate PID ->
mixer (allocation inverse) with rotor limits.

    q_e     = q^{-1} (x) q_des                         (body frame error, w >= 0 branch)
    w_sp    = clip(2 K_att sign(q_e,w) q_e,xyz, +-w_max)          rad/s
    tau_n   = K_p (w_sp - w) + I + K_d d/dt(-w),  I += K_i (w_sp - w) dt,  |I| <= I_lim   (normalised)
    tau     = tau_n (.) M_max                          N m, M_max = vehicle.max_moments (the mixer's
                                                      per-axis moment at +-T_max/2 differential thrust)
    T_i     = clip(A^+ [T, tau], 0, k_f w_max^2),  w_cmd,i = sqrt(T_i / k_f)
Gains are PX4's defaults from the vehicle file (normalised torque; the D term acts on the measured
rate, as in PX4). The loop reads the true attitude and rate (its estimator noise is not modelled).
"""

from __future__ import annotations

import numpy as np

from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import Vehicle

_IDX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SGN = np.array([[1.0, 1, 1, 1], [-1, 1, 1, -1], [-1, -1, 1, 1], [-1, 1, -1, 1]])
# bilinear form: (q^{-1} (x) p)_k = sum_ij C[i*4+j, k] q_i p_j  (row k of L(q^{-1}) is SGN[k] * q[IDX[k]])
_C = np.zeros((16, 4))
for _k in range(4):
    for _j in range(4):
        _C[_IDX[_k, _j] * 4 + _j, _k] = _SGN[_k, _j]


def quat_error(q: np.ndarray, q_des: np.ndarray) -> np.ndarray:
    """(B, 4) q^{-1} (x) q_des (w, x, y, z): the rotation from the body to the desired attitude."""
    return (q[:, :, None] * q_des[:, None, :]).reshape(-1, 16) @ _C


class InnerLoopStage(Stage):
    name = "inner_loop"

    def __init__(self, vehicle: Vehicle, dt: float):
        g = vehicle.inner_loop
        self.dt = dt
        m_max = vehicle.max_moments
        self.k2 = 2.0 * np.asarray(g.att_p)
        self.rate_max = np.radians(g.rate_max_deg)
        self.neg_rate_max = -self.rate_max
        # gains folded with the per-axis moment scale: physical N m out
        self.kp = np.asarray(g.rate_p, float) * m_max
        self.ki_dt = np.asarray(g.rate_i, float) * m_max * dt
        self.kd_dt = np.asarray(g.rate_d, float) * m_max / dt
        self.ilim = np.asarray(g.rate_i_limit, float) * m_max
        self.neg_ilim = -self.ilim
        mixT = vehicle.allocation_pinv.T
        self.mix_T = mixT[0].copy()                           # collective -> rotor thrusts
        self.mix_M = mixT[1:].copy()                          # moments -> rotor thrusts
        self.t_max = vehicle.rotor_max_thrust
        self.inv_kf = 1.0 / vehicle.k_f

    def reset(self, st: StepState, rngs) -> None:
        self.integ = np.zeros((st.batch, 3))
        self.w_prev = st.omega.copy()
        self._zero = np.zeros((st.batch, len(self.mix_T)))
        self._tmax = np.full((st.batch, len(self.mix_T)), self.t_max)

    def __call__(self, st: StepState) -> None:
        qe = quat_error(st.q, st.cmd_q)
        w_sp = np.copysign(self.k2, qe[:, :1]) * qe[:, 1:]
        w_sp = np.minimum(np.maximum(w_sp, self.neg_rate_max), self.rate_max)
        om = st.omega
        e = w_sp - om
        self.integ = np.minimum(np.maximum(self.integ + self.ki_dt * e, self.neg_ilim), self.ilim)
        tau = self.kp * e + self.integ - self.kd_dt * (om - self.w_prev)
        self.w_prev = om.copy()
        Ti = st.cmd_thrust[:, None] * self.mix_T + tau @ self.mix_M
        Ti = np.minimum(np.maximum(Ti, self._zero), self._tmax)
        st.omega_cmd = np.sqrt(Ti * self.inv_kf)
