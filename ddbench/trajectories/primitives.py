"""Primitive (training) shapes and the double-infinity adaptation path, as waypoints.

Each primitive is a planar shape drawn in local coordinates (u, w) in m with the start at (0, 0),
then placed in a plane through the hover point h = (0, 0, 0.8):

    xy: (x, y, z) = (u, w, h_z)      yz: (0, u, h_z + w)      xz: (u, 0, h_z + w)

In the vertical planes every shape keeps w >= -0.3 m, so z stays well above 0.3 m. All shapes are
fitted with the same min-snap generator; the circle, spiral and sine are sampled into waypoints.
"""

from __future__ import annotations

import numpy as np

from ddbench.trajectories.trajectory import HOVER_POINT

SHAPES = ("line", "square", "kite", "circle", "sine", "spiral")
PLANES = ("xy", "yz", "xz")


def _line() -> np.ndarray:
    # Out along a diagonal and back; by time symmetry the turn at the far end is at rest.
    return np.array([[0.0, 0.0], [1.5, 1.0], [0.0, 0.0]])


def _square(side: float = 1.2) -> np.ndarray:
    # Corners and edge midpoints, counter-clockwise, closed.
    s, h = side, side / 2
    return np.array([[0, 0], [h, 0], [s, 0], [s, h], [s, s], [h, s], [0, s], [0, h], [0, 0]], float)


def _kite() -> np.ndarray:
    # Tail at the start, wide shoulders, short top: a convex kite quadrilateral, closed.
    return np.array([[0.0, 0.0], [0.6, 0.9], [0.0, 1.5], [-0.6, 0.9], [0.0, 0.0]])


def _circle(radius: float = 0.75, n: int = 16) -> np.ndarray:
    # One loop, start at the bottom; centre (0, r).
    th = -np.pi / 2 + np.linspace(0.0, 2 * np.pi, n + 1)
    return np.column_stack([radius * np.cos(th), radius + radius * np.sin(th)])


def _sine(length: float = 2.0, amplitude: float = 0.3, periods: int = 2, per_period: int = 8) -> np.ndarray:
    n = periods * per_period
    u = np.linspace(0.0, length, n + 1)
    return np.column_stack([u, amplitude * np.sin(2 * np.pi * periods * u / length)])


def _spiral(r_out: float = 0.7, r_in: float = 0.3, turns: float = 2.0, per_turn: int = 10) -> np.ndarray:
    # Archimedean spiral inwards, centre (0, r_out), start at the bottom of the outer turn.
    n = round(turns * per_turn)
    s = np.linspace(0.0, 1.0, n + 1)
    th = -np.pi / 2 + 2 * np.pi * turns * s
    r = r_out + (r_in - r_out) * s
    return np.column_stack([r * np.cos(th), r_out + r * np.sin(th)])


_SHAPE_FUNCS = {"line": _line, "square": _square, "kite": _kite, "circle": _circle,
                "sine": _sine, "spiral": _spiral}


def to_plane(uw: np.ndarray, plane: str, origin=HOVER_POINT) -> np.ndarray:
    """Place local (u, w) points (N, 2) in ``plane`` through ``origin``: (N, 3) world points, m."""
    o = np.asarray(origin, dtype=float)
    out = np.tile(o, (len(uw), 1))
    axes = {"xy": (0, 1), "yz": (1, 2), "xz": (0, 2)}[plane]
    out[:, axes[0]] += uw[:, 0]
    out[:, axes[1]] += uw[:, 1]
    return out


def primitive_waypoints(shape: str, plane: str) -> np.ndarray:
    """Waypoints (W, 3) of primitive ``shape`` in ``plane``, starting at the hover point."""
    return to_plane(_SHAPE_FUNCS[shape](), plane)


def double_infinity_waypoints(a: float = 1.0, b: float = 0.5, per_loop: int = 12) -> np.ndarray:
    """Two figure-8s (lemniscate of Gerono) through the hover point at constant height:
    first along x:  (x, y) = (a sin th, b sin th cos th), th in [0, 2 pi];
    then along y:   (x, y) = (b sin th cos th, a sin th).          a, b in m."""
    th = np.linspace(0.0, 2 * np.pi, per_loop + 1)
    lx = np.column_stack([a * np.sin(th), b * np.sin(th) * np.cos(th)])
    ly = np.column_stack([b * np.sin(th) * np.cos(th), a * np.sin(th)])
    uw = np.vstack([lx, ly[1:]])
    uw[np.abs(uw) < 1e-12] = 0.0
    return to_plane(uw, "xy")
