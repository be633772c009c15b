"""``ddbench data show``: what is in a directory of flight logs (simulated, collected or imported).

Statistics are over every row of every flight: H (N, world, paper eq. 3: H = u - m_bar·p̈) mean, std,
min, max per axis; durations in s; the sample rate of a flight is 1 / median(Δt) in Hz.
Plots (optional): the 3-D paths p (m) and H over time, a few flights overlaid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ddbench.data.flightlog import AXES, FlightLog, list_logs
from ddbench.errors import DataError
from ddbench.io import save_figure

#: at most this many flights are drawn in each plot (the first ones, in directory order)
MAX_PLOTTED = 8


def _stats(x: np.ndarray) -> dict[str, dict[str, float]]:
    """Per-axis mean / std / min / max of a (N, 3) array."""
    return {ax: {"mean": float(x[:, i].mean()), "std": float(x[:, i].std()),
                 "min": float(x[:, i].min()), "max": float(x[:, i].max())} for i, ax in enumerate(AXES)}


def flight_row(log: FlightLog) -> dict[str, Any]:
    t = log.t
    p, v, H = log.vec("p"), log.vec("v"), log.vec("H")
    dt = np.diff(t)
    return {
        "name": str(log.meta.get("name", "")), "source": str(log.meta.get("source", "simulated")),
        "vehicle": str(log.meta.get("vehicle") or ""), "trajectory": str(log.meta.get("trajectory", "")),
        "rows": len(log), "duration_s": float(t[-1] - t[0]),
        "rate_hz": float(1.0 / np.median(dt)) if len(dt) else float("nan"),
        "m_bar": log.m_bar, "z_min": float(p[:, 2].min()), "z_max": float(p[:, 2].max()),
        "speed_max": float(np.linalg.norm(v, axis=1).max()),
        "H_mean": H.mean(0).tolist(), "faults": int(np.asarray(log.df["fault"]).astype(bool).sum()),
    }


def summarise(logs: list[FlightLog]) -> dict[str, Any]:
    """Totals, per-axis H statistics over all rows, and one row per flight (see :func:`flight_row`)."""
    logs = list(logs)
    if not logs:
        raise DataError("data show: no flight logs to summarise")
    rows = [flight_row(log) for log in logs]
    H = np.concatenate([log.vec("H") for log in logs])
    rates = sorted({round(r["rate_hz"], 3) for r in rows})
    return {
        "flights": len(logs), "rows": int(sum(r["rows"] for r in rows)),
        "total_duration_s": float(sum(r["duration_s"] for r in rows)),
        "rates_hz": rates, "vehicles": sorted({r["vehicle"] for r in rows if r["vehicle"]}),
        "H": _stats(H), "per_flight": rows,
    }


def show(directory: str | Path, out_png_dir: Path | None = None) -> dict[str, Any]:
    """Summarise every flight log under ``directory``; with ``out_png_dir``, also write
    ``paths_3d.png`` and ``H_time.png`` there (atomically) and list them under ``"plots"``."""
    files = list_logs(directory)
    logs = [FlightLog.load(f) for f in files]
    out = summarise(logs)
    for row, f in zip(out["per_flight"], files):
        row["file"] = str(f)
        row["name"] = row["name"] or f.stem
    out["directory"] = str(directory)
    out["plots"] = plot(logs, Path(out_png_dir)) if out_png_dir is not None else []
    return out


def plot(logs: list[FlightLog], out_dir: Path) -> list[str]:
    out_dir.mkdir(parents=True, exist_ok=True)
    shown = logs[:MAX_PLOTTED]
    names = [str(log.meta.get("name", i)) for i, log in enumerate(shown)]
    more = f" (first {MAX_PLOTTED} of {len(logs)})" if len(logs) > MAX_PLOTTED else ""
    paths = []

    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for log, name in zip(shown, names):
        p = log.vec("p")
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1, label=name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z (up) [m]")
    ax.set_title("flight paths" + more)
    ax.legend(fontsize=7)
    paths.append(_save(fig, out_dir / "paths_3d.png"))

    fig = Figure(figsize=(7, 6))
    axs = fig.subplots(3, 1, sharex=True)
    for log, name in zip(shown, names):
        H = log.vec("H")
        for i, a in enumerate(axs):
            a.plot(log.t, H[:, i], lw=0.8, label=name if i == 0 else None)
    for i, a in enumerate(axs):
        a.set_ylabel(f"H_{AXES[i]} [N]")
        a.grid(alpha=0.3)
    axs[-1].set_xlabel("t [s]")
    axs[0].set_title("residual H = u - m_bar a" + more)
    axs[0].legend(fontsize=7)
    paths.append(_save(fig, out_dir / "H_time.png"))
    return paths


def _save(fig, path: Path) -> str:
    save_figure(fig, path, dpi=100, bbox_inches="tight")
    return str(path)


def format_summary(s: dict[str, Any]) -> str:
    """Plain-text rendering of :func:`summarise` / :func:`show` output for the terminal."""
    lines = [(f"{s['flights']} flights, {s['rows']} rows, {s['total_duration_s']:.1f} s in total; "
              f"rates {', '.join(f'{r:g}' for r in s['rates_hz'])} Hz")]
    lines.append("H [N]   " + "  ".join(f"{k:>8}" for k in ("mean", "std", "min", "max")))
    for ax in AXES:
        st = s["H"][ax]
        lines.append(f"  {ax}     " + "  ".join(f"{st[k]:8.3f}" for k in ("mean", "std", "min", "max")))
    lines.append(f"{'flight':<28} {'rows':>6} {'dur s':>7} {'Hz':>6} {'m_bar':>6} {'z range m':>14}")
    for r in s["per_flight"]:
        lines.append(f"{r['name'][:28]:<28} {r['rows']:>6} {r['duration_s']:>7.1f} {r['rate_hz']:>6.1f} "
                     f"{r['m_bar']:>6.3f} {r['z_min']:>6.2f}..{r['z_max']:<6.2f}")
    lines += [f"plot: {p}" for p in s.get("plots", [])]
    return "\n".join(lines)
