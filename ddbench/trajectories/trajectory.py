"""Reference trajectories: the shared ``Trajectory`` interface, piecewise min-snap and hover.

``at(t)`` returns a :class:`ddbench.types.RefSample`: position p (m), velocity v (m/s), acceleration
a (m/s^2), jerk (m/s^3), snap (m/s^4), all world ENU, and yaw (rad). Before t = 0 and after
``duration`` a trajectory holds its first / last point at rest.
"""

from __future__ import annotations

import bisect
from abc import ABC, abstractmethod

import numpy as np

from ddbench.errors import UserError
from ddbench.trajectories import minsnap, scaling
from ddbench.types import RefSample

#: Hover point of every built-in trajectory, m (world ENU).
HOVER_POINT = (0.0, 0.0, 0.8)


class Trajectory(ABC):
    """A reference p(t), its derivatives up to snap, and yaw(t)."""

    name: str
    duration: float   # s

    @abstractmethod
    def at(self, t: float | np.ndarray) -> RefSample:
        """Scalar t -> arrays (3,) and float yaw; t (N,) -> arrays (N, 3) and yaw (N,)."""

    @abstractmethod
    def length(self) -> float:
        """Path length, m."""

    @abstractmethod
    def waypoints(self) -> np.ndarray:
        """Defining waypoints (W, 3), m."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, duration={self.duration:.3f} s, " \
               f"length={self.length():.3f} m)"


class PolynomialTrajectory(Trajectory):
    """Piecewise degree-9 min-snap trajectory through waypoints (see :mod:`minsnap`).

    Position and yaw share the segment times; yaw is fitted with the same closed form (rest at ends).
    """

    def __init__(self, name: str, waypoints: np.ndarray, times: np.ndarray,
                 yaw: np.ndarray | None = None, coeffs: np.ndarray | None = None):
        wp = np.asarray(waypoints, dtype=float)
        T = np.asarray(times, dtype=float)
        yaw_wp = np.zeros(len(wp)) if yaw is None else np.asarray(yaw, dtype=float)
        if coeffs is None:
            coeffs = minsnap.solve_minsnap(np.column_stack([wp, yaw_wp]), T)
        self.name = name
        self._wp = wp.copy()
        self._wp.flags.writeable = False
        self._yaw_wp = yaw_wp
        self._coeffs = coeffs                       # (S, 10, 4): tau-domain, columns x, y, z, yaw
        self._T = T.copy()
        self._t0 = np.concatenate([[0.0], np.cumsum(T)])
        self._t0_list = self._t0.tolist()
        self._T_list = self._T.tolist()
        self.duration = float(self._t0[-1])
        E = minsnap.derivative_tables(coeffs, T)          # (S, 5, 10, 4)
        self._E = E
        # (S, 10, 5*4): one (10,) @ (10, 20) product gives orders 0..4 of x, y, z, yaw
        self._E2 = np.ascontiguousarray(E.transpose(0, 2, 1, 3).reshape(E.shape[0], E.shape[2], -1))
        self._pow = np.arange(minsnap.N_COEFF, dtype=float)
        self._length = scaling.path_length(coeffs)
        self._start = self._rest(0)
        self._end = self._rest(-1)

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def from_waypoints(cls, name: str, waypoints: np.ndarray, speed: float | None = None,
                       duration: float | None = None, yaw: np.ndarray | None = None,
                       v_max: float = scaling.V_MAX, a_max: float = scaling.A_MAX,
                       end_stretch: float = 1.0) -> PolynomialTrajectory:
        """Allocate times (``scaling.segment_times``), solve min-snap, scale to ``speed`` (mean, m/s)
        or to a total ``duration`` (s); default speed 0.4 m/s."""
        if speed is not None and duration is not None:
            raise UserError(f"trajectory '{name}': give speed or duration, not both")
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[0] < 2 or wp.shape[1] != 3 or not np.all(np.isfinite(wp)):
            raise UserError(f"trajectory '{name}': waypoints must be finite (W >= 2, 3) in m, "
                            f"got shape {wp.shape}")
        T = scaling.segment_times(wp, v_max, a_max, end_stretch)
        yaw_wp = np.zeros(len(wp)) if yaw is None else np.asarray(yaw, dtype=float).reshape(-1)
        if yaw_wp.shape != (len(wp),) or not np.all(np.isfinite(yaw_wp)):
            raise UserError(f"trajectory '{name}': yaw must be {len(wp)} finite angles (rad), one per "
                            f"waypoint, got {yaw_wp.size}")
        coeffs = minsnap.solve_minsnap(np.column_stack([wp, yaw_wp]), T)   # tau-domain: scale-free
        if duration is not None:
            T = T * (scaling.check_duration(duration) / T.sum())
        else:
            T = scaling.scale_times(T, scaling.path_length(coeffs), scaling.DEFAULT_SPEED if speed is None else speed)
        return cls(name, wp, T, yaw_wp, coeffs)

    def scaled(self, speed: float) -> PolynomialTrajectory:
        """The same path, uniformly time-scaled to mean speed ``speed`` (m/s)."""
        T = scaling.scale_times(self._T, self._length, speed)
        return PolynomialTrajectory(self.name, self._wp, T, self._yaw_wp, self._coeffs)

    # -- queries -----------------------------------------------------------------------------------
    def length(self) -> float:
        return self._length

    def waypoints(self) -> np.ndarray:
        return self._wp

    @property
    def segment_times(self) -> np.ndarray:
        """Segment durations (S,), s."""
        return self._T.copy()

    @property
    def breakpoints(self) -> np.ndarray:
        """Times at which the trajectory reaches each waypoint (W,), s."""
        return self._t0.copy()

    def mean_speed(self) -> float:
        """Path length / duration, m/s."""
        return self._length / self.duration

    def segment_derivatives(self, i: int, tau: float) -> np.ndarray:
        """(5, 4): orders 0..4 (p..snap) of segment ``i`` at normalised time tau in [0, 1];
        columns x, y, z, yaw. Used to check one-sided limits at joins."""
        return (float(tau) ** self._pow) @ self._E[i]

    def _rest(self, i: int) -> np.ndarray:
        out = np.zeros((minsnap.N_DERIV, 4))
        out[0, :3] = self._wp[i]
        out[0, 3] = self._yaw_wp[i]
        return out

    def at(self, t):
        if isinstance(t, (float, int)) or np.ndim(t) == 0:
            t = float(t)
            if t <= 0.0:
                D = self._start.copy()
            elif t >= self.duration:
                D = self._end.copy()
            else:
                i = bisect.bisect_right(self._t0_list, t) - 1
                tau = (t - self._t0_list[i]) / self._T_list[i]
                D = (tau ** self._pow) @ self._E[i]         # fresh (5, 4): rows p, v, a, jerk, snap
            return RefSample(D[0, :3], D[1, :3], D[2, :3], D[3, :3], D[4, :3], float(D[0, 3]))
        t = np.asarray(t, dtype=float).reshape(-1)
        i = np.clip(np.searchsorted(self._t0, t, side="right") - 1, 0, len(self._T) - 1)
        tau = np.clip((t - self._t0[i]) / self._T[i], 0.0, 1.0)
        pw = tau[:, None, None] ** self._pow[None, None, :]                  # (N, 1, 10)
        D = np.matmul(pw, self._E2[i]).reshape(len(t), minsnap.N_DERIV, 4)
        before, after = t <= 0.0, t >= self.duration
        D[before] = self._start
        D[after] = self._end
        return RefSample(D[:, 0, :3], D[:, 1, :3], D[:, 2, :3], D[:, 3, :3], D[:, 4, :3], D[:, 0, 3])


class HoverTrajectory(Trajectory):
    """Constant reference at ``point`` (m) for ``duration`` s (default 30 s); all derivatives zero."""

    def __init__(self, name: str = "hover", point=HOVER_POINT, duration: float = 30.0, yaw: float = 0.0):
        self.name = name
        self.duration = scaling.check_duration(duration)
        self._p = np.asarray(point, dtype=float).reshape(3)
        self._yaw = float(yaw)

    def length(self) -> float:
        return 0.0

    def waypoints(self) -> np.ndarray:
        return self._p[None].copy()

    def at(self, t):
        z = np.zeros(3)
        if np.ndim(t) == 0:
            return RefSample(self._p.copy(), z, z.copy(), z.copy(), z.copy(), self._yaw)
        n = np.asarray(t).reshape(-1).shape[0]
        zz = np.zeros((n, 3))
        return RefSample(np.tile(self._p, (n, 1)), zz, zz.copy(), zz.copy(), zz.copy(),
                         np.full(n, self._yaw))


class ScaledTrajectory(Trajectory):
    """A path enlarged by a geometric factor s >= 1 at the same mean speed (agile tasks).

    From ``base``, the trajectory at mean speed v/s (so the result flies at v):

        p_s(t) = p_0 + s (p_b(t) - p_0) + h z,   h = max(0, s z_min - min_t z_s),
        v_s = s v_b,  a_s = s a_b,  jerk_s = s jerk_b,  snap_s = s snap_b,  yaw_s = yaw_b,

    p_0 the start point (m), z_min = 0.3 m the ground clearance of the built-ins, scaled with the path
    (h lifts it so that its lowest point is at >= s z_min; h = 0 at s = 1). Since the base is the
    path time-scaled to v/s, velocities are unchanged at equal ``s v_b`` and every acceleration is
    divided by s: the peak acceleration at mean speed v is a_peak(v) / s = c v^2 / s, with
    c = a_peak(1 m/s) the path's constant (m^-1). Duration s L / v, length s L (L: the base path's).
    """

    def __init__(self, base: Trajectory, scale: float, z_min: float = 0.3):
        self.scale = scaling.check_positive(scale, "scale", "path scale factor", "(dimensionless)")
        self.base = base
        self.name = base.name
        self.duration = base.duration
        self._p0 = np.asarray(base.at(0.0).p, dtype=float)
        s = self.scale
        if s == 1.0:
            self._lift = 0.0
        else:
            tt = np.linspace(0.0, base.duration, max(int(base.duration * 200), 200))
            z = self._p0[2] + s * (base.at(tt).p[:, 2] - self._p0[2])
            self._lift = float(max(0.0, s * z_min - z.min()))

    def length(self) -> float:
        return self.scale * self.base.length()

    def waypoints(self) -> np.ndarray:
        return self._map(self.base.waypoints())

    def _map(self, p: np.ndarray) -> np.ndarray:
        out = self._p0 + self.scale * (np.asarray(p, dtype=float) - self._p0)
        out[..., 2] += self._lift
        return out

    def at(self, t):
        r = self.base.at(t)
        s = self.scale
        return RefSample(self._map(r.p), s * r.v, s * r.a, s * r.jerk, s * r.snap, r.yaw)
