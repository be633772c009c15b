"""Pictures of the built-in trajectories for docs/trajectories.md (matplotlib, Agg).

    .venv/bin/python -m ddbench.trajectories.figures docs/img
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ddbench.io import save_figure
from ddbench.trajectories.library import complex_names, get_trajectory, sample
from ddbench.trajectories.primitives import PLANES, SHAPES


def _plot3d(ax, traj, title: str) -> None:
    _, ref = sample(traj, 50.0)
    speed = np.linalg.norm(ref.v, axis=1)
    p = ref.p
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=speed, cmap="viridis", s=2)
    wp = traj.waypoints()
    ax.scatter(wp[:, 0], wp[:, 1], wp[:, 2], c="red", s=10, marker="o", label="waypoints")
    ax.scatter(*p[0], c="black", s=30, marker="^", label="start")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=9)
    lo, hi = p.min(axis=0), p.max(axis=0)
    c, r = (lo + hi) / 2, max(0.5, float(np.max(hi - lo)) / 2)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(0.0, c[2] - r), c[2] + r)
    return sc


def _plot2d(ax, traj, plane: str, title: str) -> None:
    _, ref = sample(traj, 50.0)
    a, b = {"xy": (0, 1), "yz": (1, 2), "xz": (0, 2)}[plane]
    sc = ax.scatter(ref.p[:, a], ref.p[:, b], c=np.linalg.norm(ref.v, axis=1), cmap="viridis", s=2)
    wp = traj.waypoints()
    ax.plot(wp[:, a], wp[:, b], "r.", ms=5)
    ax.plot(ref.p[0, a], ref.p[0, b], "k^", ms=6)
    ax.set_xlabel(f"{'xyz'[a]} (m)")
    ax.set_ylabel(f"{'xyz'[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    return sc


def _save(fig, path: Path) -> None:
    save_figure(fig, path, dpi=80)       # the file's mode follows the umask, as every file ddbench writes


def render(outdir: str | Path, speed: float = 0.4) -> list[Path]:
    """Write primitives.png, complex-a.png .. complex-d.png and double-infinity.png; return paths."""

    out = Path(outdir)
    paths = []
    fig = Figure(figsize=(11, 15))
    for i, shape in enumerate(SHAPES):
        for j, plane in enumerate(PLANES):
            ax = fig.add_subplot(len(SHAPES), len(PLANES), i * len(PLANES) + j + 1)
            tr = get_trajectory(f"{shape}-{plane}", speed=speed)
            sc = _plot2d(ax, tr, plane, f"{tr.name}: {tr.length():.1f} m, {tr.duration:.1f} s")
    fig.suptitle(f"Primitives at mean speed {speed} m/s (colour = speed; red = waypoints)")
    fig.tight_layout()
    fig.colorbar(sc, ax=fig.axes, shrink=0.3, label="speed (m/s)")
    paths.append(out / "primitives.png")
    _save(fig, paths[-1])
    for name in complex_names() + ["double-infinity"]:
        tr = get_trajectory(name, speed=speed)
        fig = Figure(figsize=(6, 5))
        ax = fig.add_subplot(111, projection="3d")
        sc = _plot3d(ax, tr, f"{name}: {tr.length():.1f} m, {tr.duration:.1f} s at {speed} m/s mean")
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="speed (m/s)")
        fig.tight_layout()
        paths.append(out / f"{name}.png")
        _save(fig, paths[-1])
    return paths


if __name__ == "__main__":
    for p in render(sys.argv[1] if len(sys.argv) > 1 else "docs/img"):
        print(p)
