"""Sensing at the outer rate: noisy pose / velocity / rate, and acceleration from a Kalman filter.

Measurements z = (p + n_p, v + n_v, a_imu + n_a) per axis, where a_imu is the accelerometer's
acceleration (gravity removed, world frame) averaged over the outer period — what a PX4 IMU
delivers at 30 Hz; with ``noise.imu = false`` only (p, v) are measured. The acceleration is the
third state of a constant-acceleration Kalman filter per axis (x = [p, v, a], F = [[1, dt, dt^2/2],
[0, 1, dt], [0, 0, 1]], H = I (or its first two rows), Q = filterpy's
Q_discrete_white_noise(3, dt, var)), never by differencing noise. Without the accelerometer the
estimate lags fast manoeuvres by several periods (about 1 m/s^2 RMS on a 0.5 m/s circle), which
would put that lag into every residual label H = u - m_bar a. The covariance and gain do not depend on the data, so one filterpy
KalmanFilter propagates P and gives K (until the Riccati recursion converges; the steady gain
is then reused), and the B x 3 channel states are updated with it in numpy.
Attitude: q_meas = q (x) [1, delta/2] normalised, delta ~ N(0, sigma_att^2 I); rate: omega + N(0, sigma_g^2).
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from ddbench.sim.rng import NoiseBuffer
from ddbench.sim.scenario import KalmanSpec, NoiseSpec
from ddbench.types import State

_VAR_FLOOR = 1e-12


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product (..., 4) (w, x, y, z)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(a.shape if a.shape == b.shape else np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - (ax * bx + ay * by + az * bz)
    out[..., 1] = aw * bx + bw * ax + (ay * bz - az * by)        # w_a v_b + w_b v_a + v_a × v_b
    out[..., 2] = aw * by + bw * ay + (az * bx - ax * bz)
    out[..., 3] = aw * bz + bw * az + (ax * by - ay * bx)
    return out


class Sensors:
    def __init__(self, noise: NoiseSpec, kalman: KalmanSpec, dt: float, rngs,
                 vibration: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        """``vibration``: the vehicle's accelerometer vibration (m/s^2 per world axis), added in quadrature
        to ``noise.accel`` on the same draws (a vehicle without it gets the very same numbers); the
        filter's R stays the scenario's, as a flight stack's filter is tuned without the airframe's."""
        self.noise = noise
        self.batch = len(rngs)
        acc = [float(np.hypot(noise.accel, v)) if v else noise.accel for v in vibration]
        self.sig = np.array([noise.position] * 3 + [noise.velocity] * 3 + [noise.attitude] * 3 + [noise.gyro] * 3
                            + acc)
        self.buf = NoiseBuffer(rngs, 15, chunk=64)
        self.nz = 3 if noise.imu else 2
        kf = KalmanFilter(dim_x=3, dim_z=self.nz)
        kf.F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        kf.H = np.eye(3)[: self.nz]
        kf.Q = Q_discrete_white_noise(dim=3, dt=dt, var=kalman.accel_var)
        kf.R = np.diag([max(noise.position**2, _VAR_FLOOR), max(noise.velocity**2, _VAR_FLOOR),
                        max(noise.accel**2, _VAR_FLOOR)][: self.nz])
        kf.P = np.diag([kf.R[0, 0], kf.R[1, 1], 10.0])
        self.kf = kf
        self._FT, self._HT = kf.F.T, kf.H.T            # views, as the products always took them
        self._K = None          # steady-state gain once P has converged
        self.x = None  # (B, 3 axes, 3 states)

    def measure(self, truth: State) -> State:
        """One outer tick: draw measurement noise, run the Kalman filter, return the estimate."""
        n = self.buf.next() * self.sig
        p = truth.p + n[:, 0:3]
        v = truth.v + n[:, 3:6]
        z = np.empty((self.batch, 3, self.nz))               # (B, 3 axes, nz)
        z[..., 0], z[..., 1] = p, v
        if self.nz == 3:
            z[..., 2] = truth.a + n[:, 12:15]
        kf = self.kf
        if self.x is None:
            self.x = z.copy() if self.nz == 3 else np.concatenate([z, np.zeros(z.shape[:-1] + (1,))], axis=-1)
        else:
            if self._K is None:
                K_old = kf.K.copy()
                kf.predict()
                kf.update(np.zeros(self.nz))                      # P and K only; states updated below
                if np.allclose(kf.K, K_old, rtol=1e-12, atol=1e-15):
                    self._K = kf.K.copy()                   # Riccati recursion converged
            K = kf.K if self._K is None else self._K
            self.x = self.x @ self._FT
            self.x = self.x + (z - self.x @ self._HT) @ K.T
        q = truth.q
        if self.noise.attitude > 0:
            dq = np.empty((self.batch, 4))
            dq[:, 0] = 1.0
            dq[:, 1:] = 0.5 * n[:, 6:9]
            q = quat_mul(q, dq)
            q /= np.sqrt(np.add.reduce(q * q, axis=1))[:, None]
        return State(p=p, v=v, a=self.x[:, :, 2].copy(), q=q.copy(), omega=truth.omega + n[:, 9:12])
