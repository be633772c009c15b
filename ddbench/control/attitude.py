"""World force command -> collective thrust and desired attitude (Mellinger & Kumar 2011).

    z_b = u/|u|, tilt-limited: the angle between z_b and world z is clipped to max_tilt (the
          horizontal direction of u is kept); u with zero/negative z therefore gives a tilted,
          upright z_b; u = 0 gives z_b = world z.
    x_c = [cos psi, sin psi, 0],  y_b = z_b x x_c / |z_b x x_c|,  x_b = y_b x z_b
    R_des = [x_b y_b z_b],  T = clip(u . z_b, 0, max_thrust)   (N)
"""

from __future__ import annotations

import numpy as np

from ddbench.errors import UserError


def force_to_attitude(u: np.ndarray, yaw: np.ndarray | float, max_thrust: float,
                      max_tilt_rad: float = np.radians(35.0)) -> tuple[np.ndarray, np.ndarray]:
    """u (B, 3) world force (N), yaw (B,) or scalar (rad) -> (T (B,) N, q_des (B, 4) (w, x, y, z))."""
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or u.shape[1] != 3:
        raise UserError(f"force_to_attitude: u must have shape (B, 3), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise UserError("force_to_attitude: u contains NaN or inf")
    B = u.shape[0]
    yaw = np.broadcast_to(np.asarray(yaw, dtype=float), (B,))
    uh = u[:, :2]
    nh = np.linalg.norm(uh, axis=1)
    tilt = np.minimum(np.arctan2(nh, u[:, 2]), max_tilt_rad)
    dirh = np.where(nh[:, None] > 1e-12, uh / np.maximum(nh, 1e-12)[:, None], 0.0)
    zb = np.column_stack([np.sin(tilt)[:, None] * dirh, np.cos(tilt)])
    xc = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(B)])
    yb = np.cross(zb, xc)
    yb /= np.linalg.norm(yb, axis=1, keepdims=True)
    xb = np.cross(yb, zb)
    R = np.stack([xb, yb, zb], axis=-1)
    T = np.clip(np.einsum("bi,bi->b", u, zb), 0.0, max_thrust)
    return T, _rot_to_quat(R)


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(B, 3, 3) -> (B, 4) (w, x, y, z), w >= 0: magnitudes from the diagonal, signs from the
    skew part (|q_i| = sqrt(max(0, 1 +- R00 +- R11 +- R22))/2), stable for every rotation."""
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    w = 0.5 * np.sqrt(np.maximum(0.0, 1 + d0 + d1 + d2))
    x = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1 + d0 - d1 - d2)), R[:, 2, 1] - R[:, 1, 2])
    y = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1 - d0 + d1 - d2)), R[:, 0, 2] - R[:, 2, 0])
    z = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1 - d0 - d1 + d2)), R[:, 1, 0] - R[:, 0, 1])
    q = np.stack([w, x, y, z], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
