"""Frame conversions for imported logs: PX4 NED/FRD -> ddbench ENU/FLU, Euler angles -> quaternions.

World frames. NED (x north, y east, z down) and ENU (x east, y north, z up) are related by the
permutation ``P`` (a proper rotation, det P = +1, and its own inverse)::

    x_enu = y_ned,   y_enu = x_ned,   z_enu = -z_ned          v_enu = P v_ned

Body frames. FRD (x forward, y right, z down) and FLU (x forward, y left, z up)::

    v_flu = F v_frd,   F = diag(1, -1, -1)   (also its own inverse)

Attitude. A rotation R_ned_frd maps body FRD vectors into NED; the same physical attitude in
ddbench's convention maps FLU vectors into ENU::

    R_enu_flu = P · R_ned_frd · F

All quaternions are (w, x, y, z), rotating body vectors into the world frame (Hamilton product).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ddbench.types import quat_to_rot, rot_to_quat

#: NED <-> ENU world-frame change (x and y swapped, z negated).
P_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FRD <-> FLU body-frame change (y and z negated).
F_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """World vectors (…, 3) from NED to ENU: (x, y, z)_enu = (y, x, -z)_ned. Units unchanged."""
    v = np.asarray(v, dtype=float)
    return v @ P_NED_ENU.T


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """Body vectors (…, 3) from FRD to FLU: (x, y, z)_flu = (x, -y, -z)_frd. Units unchanged."""
    v = np.asarray(v, dtype=float)
    return v @ F_FRD_FLU.T


def quat_ned_frd_to_enu_flu(q: np.ndarray) -> np.ndarray:
    """Attitude quaternions (…, 4) FRD->NED to FLU->ENU: R_enu_flu = P R_ned_frd F. Returns w >= 0."""
    q = np.asarray(q, dtype=float)
    R = quat_to_rot(q)
    return rot_to_quat(P_NED_ENU @ R @ F_FRD_FLU)


def euler_zyx_to_quat(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Intrinsic Z-Y-X (yaw, then pitch, then roll) Euler angles in rad -> quaternions (…, 4) (w,x,y,z).

    R = Rz(yaw) · Ry(pitch) · Rx(roll), right-handed rotations about the body axes of whichever
    frame pair the angles are given in (FLU->ENU for ddbench; FRD->NED for PX4). In FLU/ENU a
    positive pitch tips the nose *down* (thrust then accelerates +x); logs that use nose-up-positive
    pitch (the Crazyflie's ``stateEstimate.pitch``) must negate it first.
    """
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (roll, pitch, yaw)))
    shape = roll.shape
    ang = np.stack([yaw.ravel(), pitch.ravel(), roll.ravel()], axis=1)
    xyzw = Rotation.from_euler("ZYX", ang).as_quat()
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """Quaternions (…, 4) (w,x,y,z) -> (…, 3) Euler angles (roll, pitch, yaw) in rad, Z-Y-X intrinsic."""
    q = np.asarray(q, dtype=float)
    shape = q.shape[:-1]
    flat = q.reshape(-1, 4)
    ypr = Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_euler("ZYX")
    return ypr[:, ::-1].reshape(shape + (3,))


def thrust_force_world(q: np.ndarray, thrust_body: np.ndarray) -> np.ndarray:
    """u = R(q) · T_b: body-frame thrust vectors (…, 3) in N (FLU) -> world-frame force (ENU), N.

    For a scalar collective thrust T along body z, pass ``T_b = [0, 0, T]``.
    """
    R = quat_to_rot(q)
    return np.einsum("...ij,...j->...i", R, np.asarray(thrust_body, dtype=float))
