"""One-flight plot for ``ddbench fly``: reference vs flown path, position error over time, and the
residual H with the model's Ĥ when there is one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ddbench.data.flightlog import FlightLog
from ddbench.io import save_figure


def flight_plot(log: FlightLog, path: str | Path) -> Path:
    path = Path(path)
    t = log.t
    p = log.vec("true_p") if log.has("true_p") else log.vec("p")
    ref = log.vec("ref_p")
    fig = Figure(figsize=(14, 4))
    axes = fig.subplots(1, 3)
    ax = axes[0]
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(p[:, 0], p[:, 1], lw=1.2, label="flown")
    ax.set_xlabel("x (m)"); ax.set_ylabel("y (m)"); ax.set_aspect("equal", "datalim"); ax.legend(); ax.set_title("path (top view)")
    ax = axes[1]
    e = p - ref
    for i, a in enumerate("xyz"):
        ax.plot(t, e[:, i], lw=1, label=f"e_{a}")
    ax.plot(t, np.linalg.norm(e, axis=1), "k", lw=1.2, label="|e|")
    ax.set_xlabel("t (s)"); ax.set_ylabel("error (m)"); ax.legend(); ax.set_title("tracking error")
    ax = axes[2]
    H = log.vec("H")
    for i, a in enumerate("xyz"):
        ax.plot(t, H[:, i], lw=0.8, color=f"C{i}", label=f"H_{a}")
    if log.has("h_hat") and np.isfinite(log.vec("h_hat")).any():
        hh = log.vec("h_hat")
        for i, a in enumerate("xyz"):
            ax.plot(t, hh[:, i], "--", lw=0.8, color=f"C{i}", label=f"Ĥ_{a}")
    ax.set_xlabel("t (s)"); ax.set_ylabel("N"); ax.legend(fontsize=7, ncol=2); ax.set_title("residual H")
    meta = log.meta
    fig.suptitle(f"{meta.get('controller', '')} {meta.get('model', '')} — {meta.get('trajectory', '')}, "
                 f"payload {meta.get('payload', 0)} kg, wind {meta.get('wind', '')}, seed {meta.get('seed', '')}")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return path
