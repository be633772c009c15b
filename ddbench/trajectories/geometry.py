"""Shape measures of a trajectory's path: arc-length resampling and sharp-turn counting."""

from __future__ import annotations

import numpy as np

from ddbench.trajectories.trajectory import Trajectory


def resample_by_arc(traj: Trajectory, ds: float = 0.01, sample_hz: float = 400.0) -> np.ndarray:
    """Points (N, 3) spaced ``ds`` m apart along the path (linear interpolation of a dense sampling)."""
    t = np.linspace(0.0, traj.duration, max(2, int(traj.duration * sample_hz) + 1))
    p = traj.at(t).p
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if s[-1] < ds:
        return p[:1]
    q = np.arange(0.0, s[-1], ds)
    return np.column_stack([np.interp(q, s, p[:, k]) for k in range(3)])


def sharp_turns(traj: Trajectory, angle_deg: float = 90.0, arc: float = 0.5, ds: float = 0.01) -> int:
    """Number of separate places where the path direction turns by more than ``angle_deg`` within
    ``arc`` m of path: angle(tangent(s - arc/2), tangent(s + arc/2)) > angle_deg."""
    pts = resample_by_arc(traj, ds)
    if len(pts) < 3:
        return 0
    tan = np.diff(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    h = max(1, round(arc / (2 * ds)))
    if len(tan) <= 2 * h:
        return 0
    cosang = np.sum(tan[:-2 * h] * tan[2 * h:], axis=1)
    sharp = cosang < np.cos(np.radians(angle_deg))
    return int(np.sum(sharp[1:] & ~sharp[:-1]) + sharp[0])
