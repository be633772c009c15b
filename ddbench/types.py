"""Batched data types shared by the simulator, controllers, models and the closed-loop runner.

Every array is batched over trials on axis 0 (B). Units SI; world ENU z-up; body FLU;
quaternions (w, x, y, z), rotating body vectors into the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

#: Model condition per step: zeta = (p, p_dot, p_ddot) and the previous command u_{t-1}: 12 numbers.
COND_DIM = 12
#: Residual force H (N), world frame.
H_DIM = 3


@dataclass
class State:
    """Vehicle state (estimated or true). Shapes: p, v, a, omega (B, 3); q (B, 4)."""

    p: np.ndarray          # position, m (world)
    v: np.ndarray          # velocity, m/s (world)
    a: np.ndarray          # acceleration, m/s^2 (world); estimated by the Kalman filter for `est`
    q: np.ndarray          # attitude quaternion (w, x, y, z), body -> world
    omega: np.ndarray      # body angular rate, rad/s (FLU)

    @property
    def batch(self) -> int:
        return self.p.shape[0]

    def rotation(self) -> np.ndarray:
        """Rotation matrices R (B, 3, 3), body -> world."""
        return quat_to_rot(self.q)

    def body_z(self) -> np.ndarray:
        """(B, 3) the body z axis in the world frame: ``rotation()[:, :, 2]``, alone."""
        return body_z(self.q)


@dataclass
class RefSample:
    """Reference at time t. p, v, a, jerk, snap: (B, 3) or (3,); yaw: (B,) or scalar (rad)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray | float = 0.0

    def broadcast(self, batch: int) -> "RefSample":
        def b(x):                              # a (batch, …) copy (filled in place: cheaper per call)
            x = np.asarray(x, dtype=float)
            out = np.empty((batch,) + x.shape[-1:] if x.ndim else (batch,))
            out[...] = x
            return out

        return RefSample(b(self.p), b(self.v), b(self.a), b(self.jerk), b(self.snap), b(self.yaw))


@dataclass
class Context:
    """What a residual model sees at one control step.

    cond:      (B, 12)  current zeta_t = (p, v, a) and u_{t-1} (zero at the first step)
    hist_cond: (B, C, 12) the C previous conds, oldest first (zero-padded), may be C = 0
    hist_H:    (B, C, 3)  the measured residuals H at those previous steps
    hist_mask: (B, C) bool, True where the history entry is real (False = padding)
    h_true:    (B, 3) or None — the simulator's true residual (N), given only to models that declare
               ``requires_truth`` (the oracles): in closed loop H_now (``truth_timing = "same-step"``) or
               the latest completed period's (``"delayed"``); scoring a log (B, horizon, 3) ``H_oracle``
    m_bar:     the flight's nominal mass m̄ (kg) of H = u − m̄ p̈, or None (then a reference uses its own)
    """

    cond: np.ndarray
    hist_cond: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, COND_DIM)))
    hist_H: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, H_DIM)))
    hist_mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    h_true: np.ndarray | None = None
    m_bar: float | None = None

    def __post_init__(self):
        self.cond = np.asarray(self.cond, dtype=float)
        if self.cond.ndim == 1:
            self.cond = self.cond[None]
        B = self.cond.shape[0]
        if self.hist_cond.shape[0] != B:
            self.hist_cond = np.zeros((B, 0, COND_DIM))
            self.hist_H = np.zeros((B, 0, H_DIM))
            self.hist_mask = np.zeros((B, 0), dtype=bool)

    @property
    def batch(self) -> int:
        return self.cond.shape[0]


def make_cond(p: np.ndarray, v: np.ndarray, a: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """Stack zeta = (p, v, a) and u_{t-1} into the (B, 12) model condition."""
    return np.concatenate([p, v, a, u_prev], axis=-1)


def row_norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm over the last axis, sqrt(sum_i x_i^2): ``numpy.linalg.norm(x, axis=-1)``'s own
    arithmetic (the same products summed in the same order, so equal to the bit) without its argument
    handling, which costs as much as the arithmetic on the (B, 3) rows of a control step."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=keepdims))


def _unit_components(q: np.ndarray) -> tuple[np.ndarray, ...]:
    q = np.asarray(q, dtype=float)
    q = q / row_norm(q, keepdims=True)
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def _fill_z_column(out: np.ndarray, w, x, y, z) -> None:
    """out[..., i] = R_i2 of the unit quaternion (w, x, y, z): the body z axis in the world."""
    out[..., 0] = 2 * (x * z + w * y)
    out[..., 1] = 2 * (y * z - w * x)
    out[..., 2] = 1 - 2 * (x * x + y * y)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions (w, x, y, z) -> (…, 3, 3) rotation matrices."""
    w, x, y, z = _unit_components(q)
    R = np.empty(w.shape + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    _fill_z_column(R[..., :, 2], w, x, y, z)
    return R


def body_z(q: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions -> (…, 3) the third column of :func:`quat_to_rot` (the body z axis in the
    world, along which the rotors push), computed alone: the same arithmetic, a third of the work."""
    w, x, y, z = _unit_components(q)
    out = np.empty(w.shape + (3,))
    _fill_z_column(out, w, x, y, z)
    return out


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation matrices -> (…, 4) quaternions (w, x, y, z) with w >= 0."""

    shape = R.shape[:-2]
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))
