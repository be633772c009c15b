"""Crash criteria. A crashed trial ends with its time and is frozen while the others go on."""

from __future__ import annotations

import numpy as np

from ddbench.types import row_norm

MAX_DISTANCE = 1.5           # m from the reference
MAX_TILT = np.radians(80.0)  # rad, angle between body z and world z
GROUND_Z = 0.02              # m


def too_far(p: np.ndarray, ref_p: np.ndarray, max_distance: float = MAX_DISTANCE) -> np.ndarray:
    """(B,) ||p - p_ref|| > max_distance."""
    return row_norm(p - ref_p) > max_distance


def tilted(R: np.ndarray, max_tilt: float = MAX_TILT) -> np.ndarray:
    """(B,) tilt = arccos(R_zz) > max_tilt."""
    return R[:, 2, 2] < np.cos(max_tilt)


def ground_impact(p: np.ndarray, v: np.ndarray, ground_z: float = GROUND_Z) -> np.ndarray:
    """(B,) below ground, or within ``ground_z`` of it while descending."""
    z, vz = p[:, 2], v[:, 2]
    return (z < 0.0) | ((z < ground_z) & (vz < 0.0))
