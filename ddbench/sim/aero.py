"""Rotor and body aerodynamics from the air-relative velocity (PX4 gazebo_motor_model laws).

For rotor i at hub r_i (body), speed w_i (rad/s), spin sign d_i (+1 ccw):
    v_b   = R^T (v - w_wind)                         body airspeed of the CoM, m/s
    v_i   = v_b + Omega x r_i                        airspeed at the hub
    v_par = v_i . z_b,  v_perp = v_i - v_par z_b
    T_i   = s k_f w_i^2 clamp(1 - |v_par|/V_loss, 0, 1) g_i        thrust (N) along z_b
    g_i   = 1 / (1 - (R_r / (4 h_i))^2)              Cheeseman-Bennett ground effect, h_i = rotor height
                                                    above z = 0, clamped to h >= R_r/2 (g <= 4/3);
                                                    (no upright test: a trial crashes at 80 deg tilt)
    F_i   = -|w_i| lambda v_perp                     rotor drag (N)
    M_i   = -|w_i| d_i mu v_perp                     rolling moment (N m)
    Q_i   = -d_i (k_m/k_f) T_i z_b                   reaction yaw torque (N m)
    D     = -(c_1 + c |v_b|) (.) v_b + f_0           linear + quadratic body drag at the CoM (N), c_1, c per
                                                    body axis, and a constant body force f_0 (still-air offset)
Total body wrench: F = sum(T_i z_b + F_i) + D,  M = sum(r_i x (T_i z_b + F_i) + M_i + Q_i); both are
rotated to the world. ``s`` is the per-trial thrust scale (motor health, air density, battery).
"""

from __future__ import annotations

import numpy as np

from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import Vehicle


def skew(r: np.ndarray) -> np.ndarray:
    """[r]x such that [r]x f = r x f."""
    x, y, z = r
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def ground_effect_ratio(height: np.ndarray | float, rotor_radius: float) -> np.ndarray:
    """Cheeseman-Bennett T_IGE / T_OGE = 1 / (1 - (R/(4 z))^2), z clamped to >= R/2 (ratio <= 4/3)."""
    z = np.maximum(np.asarray(height, dtype=float), 0.5 * rotor_radius)
    return 1.0 / (1.0 - (rotor_radius / (4.0 * z)) ** 2)


def rotor_heights(p: np.ndarray, R: np.ndarray, rT: np.ndarray, h_min: float) -> np.ndarray:
    """(B, n) rotor hub heights above z = 0, p_z + (R r_i)_z, clamped to >= h_min (m)."""
    return np.maximum(p[:, 2:3] + R[:, 2, :] @ rT, h_min)


def with_ground_effect(T: np.ndarray, h: np.ndarray, ge_c: float) -> np.ndarray:
    """T / (1 - ge_c / h^2) with ge_c = (R_r/4)^2: :func:`ground_effect_ratio` on clamped heights."""
    return T / (1.0 - ge_c / (h * h))


def body_drag_force(c_body: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """Quadratic body drag D = -c (.) |v_b| v_b (N, body axes) for the body airspeed v_b (B, 3)."""
    return -(c_body * np.sqrt((vb * vb).sum(axis=1, keepdims=True)) * vb)


def linear_body_force(c_lin: np.ndarray, f_offset: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """The body force's terms beyond the quadratic drag: -c_1 (.) v_b + f_0 (N, body axes), (B, 3)."""
    return f_offset - c_lin * vb


class BodyForce:
    """The body drag D = -(c_1 + c |v_b|) (.) v_b + f_0 of a vehicle (N, body axes), shared by the linear
    and the blade-element stages. Each term is added only when the vehicle has it, so that a vehicle
    without linear drag or offset gets exactly the quadratic drag's numbers."""

    def __init__(self, vehicle: Vehicle):
        self.c_body = np.asarray(vehicle.body_drag, float)
        self.body_drag = bool(np.any(self.c_body > 0))
        self.c_lin = np.asarray(vehicle.body_drag_linear, float)
        self.f_offset = np.asarray(vehicle.force_offset, float)
        self.linear = bool(np.any(self.c_lin > 0) or np.any(self.f_offset != 0))

    def add_to(self, F: np.ndarray, vb: np.ndarray) -> None:
        """F (B, 3) body force += D(v_b)."""
        if self.body_drag:
            F += body_drag_force(self.c_body, vb)
        if self.linear:
            F += linear_body_force(self.c_lin, self.f_offset, vb)


def hub_velocity_matrix(r: np.ndarray) -> np.ndarray:
    """(6, 3n) Mv with [v_b, Omega] @ Mv = the hub airspeeds v_i = v_b + Omega x r_i = v_b - [r_i]x Omega,
    laid out [x(n), y(n), z(n)] (body frame, m/s)."""
    n = len(r)
    Mv = np.zeros((6, 3 * n))
    for i, ri in enumerate(r):
        S = -skew(ri)
        for j in range(3):
            Mv[j, j * n + i] = 1.0
            Mv[3:, j * n + i] = S[j]
    return Mv


class AeroStage(Stage):
    """Vectorised over trials and rotors. Everything linear is folded into two constant matrices:
    [v_b, Omega] @ Mv gives the hub airspeeds (x, y, z blocks of n), and
    [w_i v_x,i, w_i v_y,i, T_i] @ K gives the body rotor-drag force and the total body moment."""

    name = "aero"

    def __init__(self, vehicle: Vehicle):
        r = vehicle.rotor_positions
        n = self.n = len(r)
        self.r = r
        self.k_f = vehicle.k_f
        self.inv_vloss = 1.0 / vehicle.thrust_loss_speed
        self.body = BodyForce(vehicle)
        self.Rr = vehicle.rotor_radius
        self.ground = vehicle.ground_effect
        self.ge_c = (vehicle.rotor_radius / 4.0) ** 2
        self.h_min = 0.5 * vehicle.rotor_radius
        self.rT = r.T.copy()
        self.Mv = hub_velocity_matrix(r)
        # features Z = [w_i v_x,i (n), w_i v_y,i (n), T_i (n)] -> [F_drag (3), M (3)] body
        lam, mu, dirs, kmkf = vehicle.rotor_drag, vehicle.rolling_moment, vehicle.rotor_dirs, vehicle.km_over_kf
        K = np.zeros((3 * n, 6))
        for i, ri in enumerate(r):
            Sk = skew(ri)
            fx = np.array([-lam, 0.0, 0.0])          # drag force per unit w v_x
            fy = np.array([0.0, -lam, 0.0])
            K[i, :3], K[n + i, :3] = fx, fy
            K[i, 3:] = Sk @ fx + np.array([-mu * dirs[i], 0.0, 0.0])
            K[n + i, 3:] = Sk @ fy + np.array([0.0, -mu * dirs[i], 0.0])
            K[2 * n + i, 3:] = Sk @ np.array([0.0, 0.0, 1.0]) + np.array([0.0, 0.0, -dirs[i] * kmkf])
        self.K = K

    def __call__(self, st: StepState) -> None:
        n = self.n
        R = st.R
        vb = ((st.v - st.wind)[:, None, :] @ R)[:, 0]                   # R^T (v - w)
        vi = np.concatenate((vb, st.omega), axis=1) @ self.Mv            # (B, 3n)
        w = st.rotor_omega
        loss = 1.0 - np.abs(vi[:, 2 * n:]) * self.inv_vloss
        T = (self.k_f * st.thrust_scale) * (w * w) * np.maximum(loss, 0.0)
        if self.ground:
            T = with_ground_effect(T, rotor_heights(st.p, R, self.rT, self.h_min), self.ge_c)
        wv = (vi[:, :2 * n].reshape(-1, 2, n) * w[:, None, :]).reshape(-1, 2 * n)
        W = np.concatenate((wv, T), axis=1) @ self.K                     # (B, 6) body
        self.body.add_to(W[:, :3], vb)
        st.force_thrust = R[:, :, 2] * T.sum(axis=1, keepdims=True)
        out = R @ W.reshape(-1, 2, 3).transpose(0, 2, 1)                  # (B, 3, 2): force, moment
        st.force_aero = out[:, :, 0]
        st.torque = out[:, :, 1]
        st.extra["rotor_thrust"] = T
