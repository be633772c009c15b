"""Figures of a run directory (PNG, matplotlib Agg, written atomically).

* ``bars-<table>.png``: per-column bar chart of each table (mean with 95 % bootstrap CI error bars),
  one panel per metric (e.g. Table I: prediction RMSE in N and tracking RMSE in m).
* ``flight-<name>.png``: reference vs flown path (x–y plane and z over time) and the position error
  e(t) = ‖p(t) − p_ref(t)‖ (m) of one flight log from ``run_dir/flights/``.
* ``error-<trajectory>.png``: e(t) of every logged flight of that trajectory, one line per method.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ddbench.data.flightlog import FlightLog
from ddbench.errors import DataError
from ddbench.eval.matrix import flight_replicate
from ddbench.io import save_figure
from ddbench.metrics.errors import rms
from ddbench.report.tables import METRIC_NAMES, TableData, build_tables


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("_") or "figure"


def bar_chart(table: TableData, path: str | Path) -> Path:
    """Bars = rows (methods) per column, error bars = [ci_low, ci_high]; one panel per metric."""
    panels: dict[tuple[str, str], list] = defaultdict(list)
    for c in table.columns:
        panels[(c.metric, c.unit)].append(c)
    fig = Figure(figsize=(max(5.0, 1.3 * len(table.columns) + 2.0), 3.6 * len(panels)),
                 layout="constrained")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    width = 0.8 / max(1, len(table.rows))
    for ax, ((metric, unit), cols) in zip(axes, panels.items()):
        x = np.arange(len(cols))
        for i, r in enumerate(table.rows):
            cells = [table.cells.get((r, c.key)) for c in cols]
            mean = np.array([c.mean if c else np.nan for c in cells], dtype=float)
            lo = np.array([c.ci_low if c else np.nan for c in cells], dtype=float)
            hi = np.array([c.ci_high if c else np.nan for c in cells], dtype=float)
            err = np.nan_to_num(np.vstack([mean - lo, hi - mean]), nan=0.0).clip(min=0.0)
            ax.bar(x + (i - (len(table.rows) - 1) / 2) * width, np.nan_to_num(mean), width,
                   yerr=err, capsize=2, label=r,
                   hatch="//" if r == table.reference else None)
        groups = {c.group for c in cols}
        shared = groups.pop() if len(groups) == 1 else ""
        ax.set_xticks(x, [c.label if shared or not c.group else f"{c.group}\n{c.label}"
                          for c in cols], fontsize=8)
        name = METRIC_NAMES.get(metric, (metric, ""))[0]
        ax.set_ylabel(f"{name} ({unit})" if unit else name)
        if shared:
            ax.set_title(shared, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(table.title, fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", fontsize=8, ncols=min(len(labels), 6))
    return save_figure(fig, path)


def position_error(log: FlightLog) -> np.ndarray:
    """e(t) = ‖p(t) − p_ref(t)‖₂ in m, one value per log row."""
    return np.linalg.norm(log.vec("p") - log.vec("ref_p"), axis=1)


def _label(log: FlightLog, fallback: str) -> str:
    m = log.meta
    name = m.get("method") or m.get("controller") or fallback
    return f"{name} #{m['trial']}" if "trial" in m else str(name)


def tracking_plot(log: FlightLog, path: str | Path, title: str = "") -> Path:
    """Reference vs flown: x–y path, z(t), and the position error e(t) (m)."""
    t, p, ref = log.t, log.vec("p"), log.vec("ref_p")
    e = position_error(log)
    fig = Figure(figsize=(12, 3.8), layout="constrained")
    ax_xy, ax_z, ax_e = fig.subplots(1, 3)
    ax_xy.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax_xy.plot(p[:, 0], p[:, 1], lw=1.2, label="flown")
    ax_xy.set(xlabel="x (m)", ylabel="y (m)", aspect="equal", title="x–y")
    ax_xy.legend(fontsize=8)
    ax_z.plot(t, ref[:, 2], "k--", lw=1, label="reference")
    ax_z.plot(t, p[:, 2], lw=1.2, label="flown")
    ax_z.set(xlabel="t (s)", ylabel="z (m)", title="altitude")
    ax_e.plot(t, e, lw=1.2)
    ax_e.set_ylim(bottom=0.0, top=max(1e-3, 1.1 * float(np.max(e))))
    ax_e.set(xlabel="t (s)", ylabel="‖p − p_ref‖ (m)",
             title=f"position error, RMS {rms(e):.3f} m")
    for ax in (ax_xy, ax_z, ax_e):
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def error_overlay(logs: list[tuple[str, FlightLog]], path: str | Path, title: str = "") -> Path:
    """e(t) of several flights on one axis (label = method and trial)."""
    fig = Figure(figsize=(7, 3.8), layout="constrained")
    ax = fig.subplots()
    top = 1e-3
    for label, log in logs:
        e = position_error(log)
        top = max(top, 1.1 * float(np.nanmax(e)))
        ax.plot(log.t, e, lw=1, label=f"{label} (RMS {rms(e):.3f} m)")
    ax.set(xlabel="t (s)", ylabel="‖p − p_ref‖ (m)", title=title)
    ax.set_ylim(bottom=0.0, top=top)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def _replicate_order(f: Path) -> tuple:
    """Sort key of a saved flight: every method's and cell's first replicate (training seed 0, trial 0)
    before any second one, so that a capped set of flight plots covers the methods instead of one
    method's seeds."""

    return (*flight_replicate(f.stem), f.stem)


def make_figures(run_dir: str | Path, out_dir: str | Path | None = None,
                 max_flights: int = 40, tables: Sequence[TableData] | None = None) -> list[Path]:
    """Write the figures of ``run_dir`` into ``out_dir`` (default ``run_dir/figures``).

    Bar charts need ``records.parquet``; tracking and error plots need ``run_dir/flights/*.parquet``
    (at most ``max_flights`` per-flight plots, first replicates first: :func:`_replicate_order`).
    ``tables``: the run's :func:`~ddbench.report.tables.build_tables`, when the caller has them.
    Raises DataError when there is nothing to plot.
    """
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / "figures"
    written: list[Path] = []
    if (run_dir / "records.parquet").is_file():
        for t in build_tables(run_dir) if tables is None else tables:
            written.append(bar_chart(t, out / f"bars-{_safe(t.name)}.png"))
    flight_dir = run_dir / "flights"
    files = sorted(f for f in flight_dir.rglob("*.parquet") if not f.name.startswith(".")) \
        if flight_dir.is_dir() else []
    by_traj: dict[str, list[tuple[str, FlightLog]]] = defaultdict(list)
    plotted = set(sorted(files, key=_replicate_order)[:max_flights])
    for f in files:
        log = FlightLog.load(f)
        label = _label(log, f.stem)
        if f in plotted:
            written.append(tracking_plot(log, out / f"flight-{_safe(f.stem)}.png",
                                         title=f"{f.stem}: {label}"))
        by_traj[str(log.meta.get("trajectory", "all"))].append((label, log))
    for traj, logs in sorted(by_traj.items()):
        written.append(error_overlay(logs, out / f"error-{_safe(traj)}.png",
                                     title=f"position error, trajectory {traj}"))
    if not written:
        raise DataError(f"{run_dir}: nothing to plot (no records.parquet and no flights/*.parquet)")
    return written
