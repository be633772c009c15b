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
    if not np.isfinite(u).all():
        raise UserError("force_to_attitude: u contains NaN or inf")
    B = u.shape[0]
    yaw = np.asarray(yaw, dtype=float)
    if yaw.shape != (B,):
        yaw = np.broadcast_to(yaw, (B,))
    # Component-wise (the same arithmetic as the vector formulas above, ≈ 4× fewer numpy calls).
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    nh = np.sqrt(ux * ux + uy * uy)
    tilt = np.minimum(np.arctan2(nh, uz), max_tilt_rad)
    den = np.maximum(nh, 1e-12)[:, None]
    st, zz = np.sin(tilt), np.cos(tilt)
    zxy = st[:, None] * np.where(den > 1e-12, u[:, :2] / den, 0.0)      # (B, 2): z_b's horizontal part
    zx, zy = zxy[:, 0], zxy[:, 1]
    cx, cy = np.cos(yaw), np.sin(yaw)
    yx, yy, yz = zy * 0.0 - zz * cy, zz * cx - zx * 0.0, zx * cy - zy * cx          # z_b × x_c
    ny = np.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / ny, yy / ny, yz / ny
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx           # y_b × z_b
    T = np.clip(ux * zx + uy * zy + uz * zz, 0.0, max_thrust)
    return T, _quat_of(xx, yy, zz, yz - zy, zx - xz, xy - yx)


#: the signs of (R00, R11, R22) in 1 ± R00 ± R11 ± R22 for |w|, |x|, |y|, |z|: a product with ±1 is
#: exact and a + (-b) is a - b, so each row gives the number its expression written out gives
_QUAT_SIGNS = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def _quat_of(d0, d1, d2, s21, s02, s10) -> np.ndarray:
    """(B, 4) (w, x, y, z), w >= 0, of a rotation matrix given its diagonal d and skew differences
    s21 = R21 - R12, s02 = R02 - R20, s10 = R10 - R01: magnitudes from the diagonal,
    |q_i| = sqrt(max(0, 1 ± R00 ± R11 ± R22))/2 (the four at once), signs from the skew part;
    stable for every rotation."""
    S = _QUAT_SIGNS
    mag = 0.5 * np.sqrt(np.maximum(0.0, 1 + S[:, 0:1] * d0 + S[:, 1:2] * d1 + S[:, 2:3] * d2))   # (4, B)
    q = np.empty((len(d0), 4))
    q[:, 0] = mag[0]
    q[:, 1] = np.copysign(mag[1], s21)
    q[:, 2] = np.copysign(mag[2], s02)
    q[:, 3] = np.copysign(mag[3], s10)
    return q / np.sqrt(np.add.reduce(q * q, axis=1))[:, None]
