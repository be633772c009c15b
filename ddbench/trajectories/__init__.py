"""Reference trajectories: min-snap primitives (training), complex A-D (test), double infinity, hover.

    >>> from ddbench.trajectories import get_trajectory, sample
    >>> traj = get_trajectory("circle-xz", speed=0.4)
    >>> ref = traj.at(1.0)            # RefSample: p, v, a, jerk, snap (3,), yaw (float)
    >>> t, refs = sample(traj, 30.0)  # batched over time

See docs/trajectories.md.
"""

from ddbench.trajectories.library import (
                                             DEFAULT_SPEED,
                                             complex_names,
                                             from_file,
                                             get_trajectory,
                                             load_waypoint_file,
                                             names,
                                             path_scale,
                                             peak_acceleration,
                                             primitive_names,
                                             sample,
)
from ddbench.trajectories.trajectory import (
                                             HOVER_POINT,
                                             HoverTrajectory,
                                             PolynomialTrajectory,
                                             ScaledTrajectory,
                                             Trajectory,
)

__all__ = [
                                             "DEFAULT_SPEED",
                                             "HOVER_POINT",
                                             "HoverTrajectory",
                                             "PolynomialTrajectory",
                                             "ScaledTrajectory",
                                             "Trajectory",
                                             "complex_names",
                                             "from_file",
                                             "get_trajectory",
                                             "load_waypoint_file",
                                             "names",
                                             "path_scale",
                                             "peak_acceleration",
                                             "primitive_names",
                                             "sample",
]
