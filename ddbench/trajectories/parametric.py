"""Trajectories defined by a table instead of a name: a parametric figure-8 and inline waypoints.

A task names them under ``[define.trajectory.<name>]`` (:mod:`ddbench.definitions`); the table
travels with every flight condition (``FlightSpec.trajectory_spec``), so a flight is reproducible from
its record alone and the condition id hashes the path's content, not a file's location.

Figure-8 (lemniscate of Gerono) in a plane spanned by the unit axes (e_u, e_w) through ``centre`` c:

    p(t) = c + A_u sin(phi(t)) e_u + A_w sin(2 phi(t)) e_w        (m)

with phase phi(t) (rad). The phase rate ramps up over the first period P and down over the last one
with the quintic smoothstep s(x) = 10x^3 - 15x^4 + 6x^5 (s, s', s'' zero at both ends), so the
reference starts and ends at rest at c with continuous velocity, acceleration and jerk:

    phi'(t) = omega s(t / P)                   0 <= t < P             (ramp up, omega = 2 pi / P)
    phi'(t) = omega                            P <= t < P + n P       (n full loops)
    phi'(t) = omega s((T - t) / P)             T - P <= t <= T        (ramp down), T = (n + 2) P

phi(T) = omega (n + 1) P = 2 pi (n + 1), so the path closes. Derivatives of p come from the chain rule
(Faa di Bruno) on sin(k phi) up to the fourth order; yaw is held at ``yaw`` (rad).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field, PositiveFloat, field_validator, model_validator

from ddbench.config import StrictModel, validate
from ddbench.errors import ConfigError
from ddbench.trajectories.trajectory import PolynomialTrajectory, Trajectory
from ddbench.types import RefSample

#: Lowest allowed waypoint height, m (start: ``MIN_START_Z``).
MIN_Z = 0.3
MIN_START_Z = 0.5


class WaypointFile(StrictModel):
    """A waypoint TOML file: ``name``, optional ``description``, ``waypoints`` [[x, y, z], ...] (m),
    optional ``yaw`` (rad, one per waypoint)."""

    name: str
    description: str = ""
    waypoints: list[tuple[float, float, float]] = Field(min_length=2)
    yaw: list[float] | None = None

    @field_validator("waypoints")
    @classmethod
    def _heights(cls, wp):
        a = np.asarray(wp, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError("waypoints must be finite numbers (m)")
        if a[0, 2] < MIN_START_Z:
            raise ValueError(f"the first waypoint must have z >= {MIN_START_Z} m, got z = {a[0, 2]}")
        low = np.flatnonzero(a[:, 2] < MIN_Z)
        if low.size:
            raise ValueError(f"waypoint {low[0]} has z = {a[low[0], 2]} m, expected z >= {MIN_Z} m")
        d = np.linalg.norm(np.diff(a, axis=0), axis=1)
        same = np.flatnonzero(d < 1e-6)
        if same.size:
            raise ValueError(f"waypoints {same[0]} and {same[0] + 1} coincide; consecutive waypoints "
                             "must differ")
        return wp

    @model_validator(mode="after")
    def _yaw_len(self):
        if self.yaw is not None and len(self.yaw) != len(self.waypoints):
            raise ValueError(f"yaw has {len(self.yaw)} entries, expected one per waypoint "
                             f"({len(self.waypoints)})")
        return self

#: plane name -> the (e_u, e_w) world axes (indices)
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


class Figure8Spec(StrictModel):
    """``type = "figure-8"``: amplitudes (A_u, A_w) m, period P s, plane, centre (m), loops n."""

    type: Literal["figure-8"]
    amplitude: tuple[PositiveFloat, PositiveFloat] = Field(description="(A_u along the plane's first axis, "
                                                                       "A_w along its second), m")
    period: PositiveFloat = Field(description="one loop at full speed, s")
    plane: Literal["xy", "xz", "yz"] = "yz"
    centre: tuple[float, float, float] = (0.0, 0.0, 1.5)
    loops: int = Field(3, ge=1, le=1000, description="full-speed loops between the ramps")
    yaw: float = 0.0


class WaypointSpec(StrictModel):
    """``type = "waypoints"``: a min-snap path through ``waypoints`` (m) as in a waypoint file."""

    type: Literal["waypoints"]
    waypoints: list[tuple[float, float, float]] = Field(min_length=2)
    yaw: list[float] | None = None


_SPECS = {"figure-8": Figure8Spec, "waypoints": WaypointSpec}


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, ...]:
    """S = int_0^x s, s, s', s'', s''' of the quintic smoothstep, x in [0, 1]."""
    x2 = x * x
    return (x2 * x2 * (2.5 - 3.0 * x + x2), x2 * x * (10.0 - 15.0 * x + 6.0 * x2),
            30.0 * x2 * (1.0 - 2.0 * x + x2), 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2), 60.0 - 360.0 * x + 360.0 * x2)


class Figure8Trajectory(Trajectory):
    """The figure-8 of :class:`Figure8Spec` (module docstring for the equations)."""

    def __init__(self, name: str, spec: Figure8Spec):
        self.name = name
        self.spec = spec
        self.P = float(spec.period)
        self.omega = 2.0 * np.pi / self.P
        self.duration = (spec.loops + 2) * self.P
        self.c = np.asarray(spec.centre, dtype=float)
        self.Au, self.Aw = (float(a) for a in spec.amplitude)
        self.iu, self.iw = PLANES[spec.plane]

    def phase(self, t: np.ndarray) -> np.ndarray:
        """(N, 5): phi and its first four time derivatives at t (clipped to [0, T])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        P, w, T = self.P, self.omega, self.duration
        out = np.empty(t.shape + (5,))
        up, down = t < P, t > T - P
        mid = ~(up | down)
        out[mid] = np.stack([w * (t[mid] - 0.5 * P), np.full(mid.sum(), w), *(np.zeros((3, mid.sum())))], -1)
        S, s, s1, s2, s3 = _smoothstep(t[up] / P)
        out[up] = np.stack([w * P * S, w * s, w * s1 / P, w * s2 / P ** 2, w * s3 / P ** 3], -1)
        S, s, s1, s2, s3 = _smoothstep((T - t[down]) / P)
        phi_end = w * (T - P)
        out[down] = np.stack([phi_end - w * P * S, w * s, -w * s1 / P, w * s2 / P ** 2, -w * s3 / P ** 3], -1)
        return out

    @staticmethod
    def _chain(k: float, ph: np.ndarray) -> np.ndarray:
        """(N, 5): d^j/dt^j sin(k phi(t)), j = 0..4 (Faa di Bruno up to the fourth order)."""
        phi, p1, p2, p3, p4 = ph.T
        sn, cs = np.sin(k * phi), np.cos(k * phi)
        f1, f2, f3, f4 = k * cs, -k * k * sn, -k ** 3 * cs, k ** 4 * sn
        return np.stack([sn, f1 * p1, f2 * p1 ** 2 + f1 * p2, f3 * p1 ** 3 + 3.0 * f2 * p1 * p2 + f1 * p3,
                         f4 * p1 ** 4 + 6.0 * f3 * p1 ** 2 * p2 + f2 * (4.0 * p1 * p3 + 3.0 * p2 ** 2) + f1 * p4], -1)

    def at(self, t):
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        ph = self.phase(tt)
        D = np.zeros((len(tt), 5, 3))
        D[:, :, self.iu] = self.Au * self._chain(1.0, ph)
        D[:, :, self.iw] = self.Aw * self._chain(2.0, ph)
        D[:, 0, :] += self.c
        yaw = np.full(len(tt), float(self.spec.yaw))
        if scalar:
            return RefSample(D[0, 0], D[0, 1], D[0, 2], D[0, 3], D[0, 4], float(yaw[0]))
        return RefSample(D[:, 0], D[:, 1], D[:, 2], D[:, 3], D[:, 4], yaw)

    def length(self) -> float:
        tt = np.linspace(0.0, self.duration, max(int(self.duration * 200), 400))
        return float(np.linalg.norm(np.diff(self.at(tt).p, axis=0), axis=1).sum())

    def waypoints(self) -> np.ndarray:
        return self.at(np.linspace(0.0, self.duration, 33)).p


def check_spec(spec: Any, source: str) -> StrictModel:
    """The validated spec model of an inline trajectory table (ConfigError naming ``source`` and the key)."""
    if not isinstance(spec, dict):
        raise ConfigError(f"{source}: expected a table with 'type' (one of {', '.join(_SPECS)}), "
                          f"got {type(spec).__name__}")
    kind = spec.get("type")
    if kind not in _SPECS:
        raise ConfigError(f"{source}: type: unknown trajectory type {kind!r}; expected one of {', '.join(_SPECS)}")
    if kind == "waypoints":
        validate(WaypointFile, {"name": "inline", **{k: v for k, v in spec.items() if k != "type"}}, source)
    return validate(_SPECS[kind], spec, source)


def from_spec(name: str, spec: dict[str, Any], speed: float | None = None, source: str = "trajectory") -> Trajectory:
    """The trajectory of an inline table (``speed`` m/s applies to waypoints only; a figure-8's timing is
    its period)."""
    s = check_spec(spec, source)
    if isinstance(s, Figure8Spec):
        return Figure8Trajectory(name, s)

    return PolynomialTrajectory.from_waypoints(name, np.asarray(s.waypoints, dtype=float), speed=speed, yaw=s.yaw)
