"""Built-in trajectories by name, waypoint files, plugins from ``ddbench.registry.trajectories``.

Names: 18 primitives ``{shape}-{plane}``, ``complex-a`` .. ``complex-d`` (waypoints in
``trajectories/data/*.toml``), ``double-infinity`` and ``hover``. A path to a ``.toml`` waypoint file
in the same format also works as a name.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from ddbench import OUTER_RATE_HZ, registry
from ddbench.config import load_config
from ddbench.errors import UserError
from ddbench.trajectories import primitives
from ddbench.trajectories.parametric import WaypointFile, from_spec
from ddbench.trajectories.scaling import (  # noqa: F401
    DEFAULT_SPEED,
    END_STRETCH,
    check_duration,
    check_positive,
    check_speed,
)
from ddbench.trajectories.trajectory import (
    HoverTrajectory,
    PolynomialTrajectory,
    ScaledTrajectory,
    Trajectory,
)
from ddbench.types import RefSample

#: Default hover duration, s.
DEFAULT_HOVER_S = 30.0
_COMPLEX = ("complex-a", "complex-b", "complex-c", "complex-d")


def primitive_names() -> list[str]:
    """The 18 primitives ``{shape}-{plane}`` (training set)."""
    return [f"{s}-{p}" for s in primitives.SHAPES for p in primitives.PLANES]


def complex_names() -> list[str]:
    """The four complex test trajectories."""
    return list(_COMPLEX)


def names() -> list[str]:
    """All built-in names."""
    return primitive_names() + complex_names() + ["double-infinity", "hover"]


def load_waypoint_file(path: str | Path) -> WaypointFile:
    """Read and validate a waypoint TOML file (ConfigError naming file and key on bad input)."""
    return load_config(WaypointFile, path)


def _data_path(name: str) -> Path:
    return Path(str(resources.files("ddbench.trajectories") / "data" / f"{name}.toml"))


def from_file(path: str | Path, speed: float | None = None) -> Trajectory:
    """Min-snap trajectory through the waypoints of a TOML file, at mean ``speed`` m/s (default 0.4)."""
    wf = load_waypoint_file(path)
    return PolynomialTrajectory.from_waypoints(wf.name, np.asarray(wf.waypoints), speed=speed, yaw=wf.yaw)


#: primitives defined by densely sampled curves rather than corner waypoints
SAMPLED_SHAPES = ("circle", "sine", "spiral")


@lru_cache(maxsize=256)
def _builtin(name: str, speed: float | None, duration: float | None) -> Trajectory:
    if name == "hover":
        return HoverTrajectory("hover", duration=DEFAULT_HOVER_S if duration is None else duration)
    if name in _COMPLEX:
        return from_file(_data_path(name), speed)
    if name == "double-infinity":
        wp, sampled = primitives.double_infinity_waypoints(), True
    else:
        shape, plane = name.rsplit("-", 1)
        wp, sampled = primitives.primitive_waypoints(shape, plane), shape in SAMPLED_SHAPES
    # sampled curves get the start/stop allowance (scaling.END_STRETCH; see its module docstring)
    return PolynomialTrajectory.from_waypoints(name, wp, speed=speed,
                                               end_stretch=END_STRETCH if sampled else 1.0)


def get_trajectory(name: str, speed: float | None = None, duration: float | None = None,
                   scale: float | None = None, a_max: float | None = None,
                   spec: dict | None = None) -> Trajectory:
    """Trajectory ``name`` at mean ``speed`` (m/s, default 0.4; path length / duration).

    ``spec``: an inline table (:mod:`ddbench.trajectories.parametric`: a figure-8 or waypoints) that
    defines ``name``; a figure-8 ignores ``speed`` and ``duration`` (its timing is its period).

    ``duration`` (s) applies only to ``hover`` (default 30 s) and is ignored by the speed-scaled
    trajectories; ``hover`` ignores ``speed``. Both are validated (> 0) whenever given, so one task
    matrix may pass both to every trajectory. Unknown names raise UserError listing the known ones.
    Returned built-ins are shared (cached) and must not be modified.

    Speed-scaled paths (agile tasks; :class:`ScaledTrajectory`): ``scale`` s enlarges the path by s at
    the same mean speed (peak acceleration / s); ``a_max`` (m/s^2) picks s = max(1, a_peak(speed) /
    a_max) (:func:`path_scale`), so that the peak acceleration is at most a_max. At most one of the two;
    ``hover`` ignores both.
    """
    if scale is not None and a_max is not None:
        raise UserError(f"trajectory '{name}': give scale or a_max, not both")
    if spec is not None:
        if scale is not None or a_max is not None:
            raise UserError(f"trajectory '{name}': an inline trajectory takes no scale or a_max")

        return from_spec(name, spec, None if speed is None else check_speed(speed), f"trajectories.{name}")
    if a_max is not None:
        scale = path_scale(name, speed, a_max)
    if scale is not None:
        scale = check_positive(scale, "scale", "path scale factor", "(dimensionless)")
        if name != "hover" and scale != 1.0:
            v = DEFAULT_SPEED if speed is None else check_speed(speed)
            return ScaledTrajectory(get_trajectory(name, speed=v / scale), scale)
    if speed is not None:
        speed = check_speed(speed)
    if duration is not None:
        duration = check_duration(duration)
    if name in registry.trajectories:
        traj = registry.trajectories.get(name)(speed=speed, duration=duration)
        if not isinstance(traj, Trajectory):
            raise UserError(f"trajectory plugin '{name}' returned {type(traj).__name__}, expected a "
                            "ddbench.trajectories.Trajectory")
        return traj
    if str(name).endswith(".toml") and Path(name).is_file():
        return from_file(name, speed)
    raise UserError(f"unknown trajectory '{name}'; known trajectories: {', '.join(registry.trajectories.names())} "
                    "(or a path to a waypoint .toml file)")


def builtin_trajectories() -> dict[str, Callable[..., Trajectory]]:
    """name -> factory(speed=None, duration=None) of each built-in (:func:`names`): the built-ins of
    ``registry.trajectories``. ``hover`` takes only the duration, the others only the speed."""
    return {name: functools.partial(_builtin_factory, name) for name in names()}


def _builtin_factory(name: str, speed: float | None = None, duration: float | None = None) -> Trajectory:
    return _builtin(name, None, duration) if name == "hover" else _builtin(name, speed, None)


#: samples per polynomial segment in :func:`peak_acceleration`
PEAK_SAMPLES_PER_SEGMENT = 256


def peak_acceleration(traj: Trajectory) -> float:
    """max_t |a(t)| (m/s^2): a min-snap trajectory on 256 points of normalised time per segment (the same
    points at every speed, so the peak scales exactly as v^2), a scaled one as s times its base's, any
    other on 2000 uniform samples per second."""
    if isinstance(traj, ScaledTrajectory):
        return traj.scale * peak_acceleration(traj.base)
    if traj.duration <= 0:
        return 0.0
    if isinstance(traj, PolynomialTrajectory):
        tau = np.linspace(0.0, 1.0, PEAK_SAMPLES_PER_SEGMENT)
        t0, T = traj.breakpoints[:-1], traj.segment_times
        t = (t0[:, None] + tau[None, :] * T[:, None]).ravel()
        t = np.clip(t, 0.0, traj.duration * (1.0 - 1e-12))
    else:
        t = np.linspace(0.0, traj.duration, max(int(traj.duration * 2000), 2000))
    return float(np.linalg.norm(traj.at(t).a, axis=1).max())


@lru_cache(maxsize=256)
def acceleration_constant(name: str) -> float:
    """c = a_peak / v^2 (1/m) of trajectory ``name``: uniform time scaling gives a_peak(v) = c v^2
    exactly, so c is the peak at 1 m/s (:func:`peak_acceleration`)."""
    if name == "hover":
        return 0.0
    return peak_acceleration(get_trajectory(name, speed=1.0))


def path_scale(name: str, speed: float | None, a_max: float) -> float:
    """The agile-task rule: s = max(1, c v^2 / a_max) (dimensionless), the smallest enlargement of the
    path ``name`` at mean speed v (m/s, default 0.4) whose peak acceleration c v^2 / s is <= a_max
    (m/s^2); c from :func:`acceleration_constant`. s = 1 (the path as is) when it already complies."""
    a_max = check_positive(a_max, "a_max", "peak acceleration", "m/s^2")
    v = DEFAULT_SPEED if speed is None else check_speed(speed)
    return max(1.0, acceleration_constant(name) * v * v / a_max)


def sample(traj: Trajectory, rate_hz: float = OUTER_RATE_HZ) -> tuple[np.ndarray, RefSample]:
    """Times t_k = k / rate_hz for k = 0 .. floor(duration * rate_hz) (s) and the batched RefSample."""
    rate = check_positive(rate_hz, "rate_hz", "rate", "Hz")
    n = int(np.floor(traj.duration * rate + 1e-9)) + 1
    t = np.arange(n) / rate
    return t, traj.at(t)
