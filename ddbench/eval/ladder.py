"""The model-sensitivity ladder: does a better residual model give better tracking, for this controller?

For each controller that uses a model, the same cells (paths × trials, same seeds) are flown with the
same-step ``oracle`` degraded by known amounts (:class:`ddbench.models.reference.OracleModel`):

    rungs = oracle, noise σ ∈ {0.05, 0.1, 0.2, 0.5} N, delay 1 and 3 outer periods, shrink 0.5, zero

("zero": shrink 0, Ĥ = m̄·g·ẑ, the ``nominal`` model). Per rung: x = mean in-flight prediction RMSE
against the period's true residual (``truth_rmse_n``, N), y = mean tracking RMSE (``rmse_m``, m). Per
controller:

* Kendall τ between x and y over the rungs (scipy's τ-b), with a 95 % CI from the one statistics
  module (:func:`ddbench.metrics.stats.unit_bootstrap_ci`: expanded percentile) that resamples the
  flights, paired across rungs (every rung flies the same path and seed), ``N_BOOT`` times;
* slope = least-squares dy/dx over the rungs (m per N).

For information, τ within each kind of degradation (noise, delay, shrink: :func:`family_taus`).
A controller is *model-sensitive* iff τ ≥ ``TAU_MIN`` (0.8) and slope > 0; otherwise it is flagged
*model-insensitive*: its columns cannot rank models (``report tables`` marks it, reading
``ladder.json`` from the run folder; only its tracking columns). Outputs: ``ladder.csv`` (one row per
flight), ``ladder.json`` (per controller: rungs, τ, CI, slope, verdict; the baselines; provenance),
``ladder.md`` (:func:`ladder_markdown`) and ``ladder.png``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.io import save_figure, write_json, write_text
from ddbench.metrics.stats import kendall_tau, unit_bootstrap_ci
from ddbench.models.reference import DelayedOracleModel, OracleModel
from ddbench.provenance import provenance

#: τ below this flags a controller model-insensitive
TAU_MIN = 0.8
N_BOOT = 1000
DEFAULT_NOISE = (0.0, 0.05, 0.1, 0.2, 0.5)
DEFAULT_DELAYS = (1, 3)
DEFAULT_SHRINK = (0.5, 0.0)
ORACLES = ("oracle", "oracle-delayed")
#: the rung label of a controller flown without a model (a reference row, not a rung)
BASELINE = "(no model)"


@dataclass(frozen=True)
class Rung:
    label: str
    config: dict[str, Any]


def ladder_rungs(noise: Sequence[float] = DEFAULT_NOISE, delays: Sequence[int] = DEFAULT_DELAYS,
                 shrink: Sequence[float] = DEFAULT_SHRINK) -> list[Rung]:
    """The rungs, best first; UserError on a negative or non-finite level or an empty ladder."""
    for name, vals in (("--noise", noise), ("--delays", delays), ("--shrink", shrink)):
        bad = [v for v in vals if not (np.isfinite(v) and v >= 0)]
        if bad:
            raise UserError(f"ladder {name}: levels must be finite and >= 0 (got {bad[0]})")
    if any(not float(d).is_integer() for d in delays):
        raise UserError(f"ladder --delays: whole outer periods expected (got {list(delays)})")
    rungs = [Rung("oracle" if s == 0 else f"noise {s:g} N", {"noise_n": float(s)}) for s in noise]
    rungs += [Rung(f"delay {int(d)}", {"delay": int(d)}) for d in delays if d > 0]
    rungs += [Rung("zero" if s == 0 else f"shrink {s:g}", {"shrink": float(s)}) for s in shrink if s != 1]
    if len(rungs) < 3:
        raise UserError(f"ladder: need at least 3 rungs to rank (got {len(rungs)}: "
                        f"{', '.join(r.label for r in rungs) or 'none'})")
    return rungs


def sensitivity(df: pd.DataFrame, seed: int = 0, n_boot: int = N_BOOT) -> dict[str, Any]:
    """τ, its bootstrap CI, the slope and the verdict for one controller's flights (columns rung,
    trajectory, trial, truth_rmse_n, rmse_m)."""
    x_cell = df.pivot_table(index=["trajectory", "trial"], columns="rung", values="truth_rmse_n", sort=False)
    y_cell = df.pivot_table(index=["trajectory", "trial"], columns="rung", values="rmse_m", sort=False)
    order = list(dict.fromkeys(df["rung"]))
    X, Y = x_cell[order].to_numpy(), y_cell[order].to_numpy()          # (flights, rungs)
    x, y = np.nanmean(X, 0), np.nanmean(Y, 0)
    tau = kendall_tau(x, y)
    k = X.shape[1]
    lo, hi = unit_bootstrap_ci(np.concatenate([X, Y], axis=1),
                               lambda u: kendall_tau(np.nanmean(u[:, :k], 0), np.nanmean(u[:, k:], 0)),
                               n_boot=n_boot, rng=seed)
    slope = float(np.polyfit(x, y, 1)[0]) if np.ptp(x) > 0 else float("nan")
    sensitive = bool(np.isfinite(tau) and tau >= TAU_MIN and slope > 0)
    return {"rungs": order, "pred_rmse_n": x.tolist(), "rmse_m": y.tolist(), "tau": tau,
            "tau_within": family_taus(order, x, y),
            "tau_ci": [float(lo), float(hi)], "slope_m_per_n": slope,
            "crashed": int(df["crashed"].sum()), "flights": int(len(df)),
            "verdict": "model-sensitive" if sensitive else "model-insensitive",
            "why": (f"τ = {tau:.3f} ≥ {TAU_MIN:g} and slope {slope:.4g} m/N > 0" if sensitive else
                    f"τ = {tau:.3f}{' < ' + format(TAU_MIN, 'g') if not tau >= TAU_MIN else ''}"
                    f"{'' if slope > 0 else f', slope {slope:.4g} m/N not positive'}")}


def family_taus(rungs: Sequence[str], x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Kendall τ within each kind of degradation, the oracle rung included (information beside the
    verdict's τ over all rungs): ``noise`` (σ), ``delay`` and ``shrink`` (shrink and zero)."""
    kinds = {"noise": ("noise",), "delay": ("delay",), "shrink": ("shrink", "zero")}
    out = {}
    for kind, prefixes in kinds.items():
        idx = [i for i, r in enumerate(rungs) if r == "oracle" or r.startswith(prefixes)]
        if len(idx) >= 3:
            out[kind] = kendall_tau(np.asarray(x)[idx], np.asarray(y)[idx])
    return out


def _fit_norm_data():
    """A short PID flight's windows: the oracle reads only m̄ and the normaliser from them."""

    log = fly(FlightSpec(trajectory="line-xy", speed=0.5, hold=0.0), PIDController(), None, [0]).logs[0]
    return SequenceDataset.from_logs([log], horizon=16, val_fraction=0.0)


def fly_ladder(controllers: Sequence[str], trajectories: Sequence[str], rungs: Sequence[Rung], *,
               speed: float = 0.4, trials: int = 5, seed: int = 0, oracle: str = "oracle",
               lead_s: float | str = "measured", scenario: str = "nominal", baselines: Sequence[str] = (),
               progress: Callable[[str], None] = lambda s: None) -> pd.DataFrame:
    """One row per flight: controller, rung, trajectory, trial, seed and the flight's metrics.
    ``baselines``: controllers without a model (PID, L1) flown on the same cells, rung ``BASELINE``."""

    if oracle not in ORACLES:
        raise UserError(f"ladder --oracle: expected one of {', '.join(ORACLES)} (got {oracle!r})")
    if trials < 2:
        raise UserError(f"ladder --trials: need >= 2 trials for a bootstrap CI (got {trials})")
    cls = OracleModel if oracle == "oracle" else DelayedOracleModel
    data = _fit_norm_data()
    seeds = [seed + k for k in range(trials)]
    rows = []
    plan = [(c, r) for c in controllers for r in rungs] + [(b, None) for b in baselines]
    for ctrl, rung in plan:
        for traj in trajectories:
            spec = FlightSpec(trajectory=traj, speed=speed, lead_s=lead_s, scenario=scenario)
            model = None
            if rung is not None:
                model = cls(horizon=16, **rung.config)
                model.fit(data)
            res = fly(spec, build_controller(ctrl, has_model=model is not None), model, seeds)
            label, cfg = (rung.label, rung.config) if rung is not None else (BASELINE, {})
            for k, m in enumerate(res.metrics):
                rows.append({"controller": ctrl, "rung": label, "trajectory": traj, "trial": k, "seed": seeds[k],
                             "oracle": oracle, "noise_n": cfg.get("noise_n", 0.0), "delay": cfg.get("delay", 0),
                             "shrink": cfg.get("shrink", 1.0), "lead_s": res.logs[k].meta["lead_s"], **m})
            progress(f"{ctrl} {traj} {label}: rmse {np.mean([m['rmse_m'] for m in res.metrics]):.4f} m")
    return pd.DataFrame(rows)


def summarise(df: pd.DataFrame, seed: int = 0) -> dict[str, dict[str, Any]]:
    """:func:`sensitivity` per controller that flew the rungs."""
    rungs = df[df["rung"] != BASELINE]
    return {c: sensitivity(g, seed) for c, g in rungs.groupby("controller", sort=False)}


def baseline_summary(df: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Mean tracking RMSE (m) and crash count of each controller flown without a model."""
    base = df[df["rung"] == BASELINE]
    return {c: {"rmse_m": float(g["rmse_m"].mean()), "crashed": int(g["crashed"].sum()), "flights": int(len(g))}
            for c, g in base.groupby("controller", sort=False)}


def ladder_markdown(summary: dict[str, dict[str, Any]], baselines: dict[str, dict[str, float]]) -> str:
    """The verdict per controller, then each rung's prediction and tracking RMSE (``ladder.md``)."""
    lines = ["| controller | τ | 95% CI | slope (m/N) | τ within noise / delay / shrink | verdict |",
             "|---|---:|---|---:|---|---|"]
    for c, r in summary.items():
        within = " / ".join(f"{r['tau_within'].get(k, float('nan')):.2f}" for k in ("noise", "delay", "shrink"))
        lines.append(f"| {c} | {r['tau']:.3f} | [{r['tau_ci'][0]:.2f}, {r['tau_ci'][1]:.2f}] | "
                     f"{r['slope_m_per_n']:.4g} | {within} | {r['verdict']}: {r['why']} |")
    lines += [f"| {b} (no model) | | | | | tracking {r['rmse_m']:.4f} m, {r['crashed']} crashed |"
              for b, r in baselines.items()]
    ctrls = list(summary)
    if ctrls:
        lines += ["", "| rung | " + " | ".join(f"{c}: prediction (N) | {c}: tracking (m)" for c in ctrls) + " |",
                  "|---|" + "---:|---:|" * len(ctrls)]
        for i, rung in enumerate(summary[ctrls[0]]["rungs"]):
            lines.append(f"| {rung} | " + " | ".join(f"{summary[c]['pred_rmse_n'][i]:.3f} | {summary[c]['rmse_m'][i]:.4f}"
                                                    for c in ctrls) + " |")
    return "\n".join(lines) + "\n"


def ladder_figure(summary: dict[str, dict[str, Any]], path: Path) -> None:
    """Tracking RMSE against prediction RMSE per rung, one line per controller (PNG, atomic)."""

    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.subplots()
    for ctrl, s in summary.items():
        ax.plot(s["pred_rmse_n"], s["rmse_m"], "o-", label=f"{ctrl}: τ = {s['tau']:.2f} ({s['verdict']})")
        for x, y, r in zip(s["pred_rmse_n"], s["rmse_m"], s["rungs"]):
            ax.annotate(r, (x, y), fontsize=6, xytext=(3, 2), textcoords="offset points")
    ax.set_xlabel("in-flight prediction RMSE vs true residual (N)")
    ax.set_ylabel("tracking RMSE (m)")
    ax.set_title("Model-sensitivity ladder (degraded same-step oracle)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def run_ladder(out: Path, controllers: Sequence[str], trajectories: Sequence[str], rungs: Sequence[Rung], *,
               speed: float = 0.4, trials: int = 5, seed: int = 0, oracle: str = "oracle",
               lead_s: float | str = "measured", scenario: str = "nominal", baselines: Sequence[str] = (),
               progress: Callable[[str], None] = lambda s: None) -> tuple[dict, dict, str]:
    """:func:`fly_ladder`, then ``OUT/ladder.csv``, ``ladder.json`` (with provenance), ``ladder.png`` and
    ``ladder.md``; returns (per-controller summaries, baselines, the Markdown)."""
    out = Path(out)
    df = fly_ladder(controllers, trajectories, rungs, speed=speed, trials=trials, seed=seed, oracle=oracle,
                    lead_s=lead_s, scenario=scenario, baselines=baselines, progress=progress)
    summ, refs = summarise(df, seed), baseline_summary(df)
    config = {"controllers": list(controllers), "trajectories": list(trajectories), "speed": speed, "trials": trials,
              "oracle": oracle, "rungs": [{"label": r.label, **r.config} for r in rungs], "lead": lead_s,
              "scenario": scenario, "baselines": list(baselines)}
    write_text(out / "ladder.csv", df.to_csv(index=False))
    write_json(out / "ladder.json", {"controllers": summ, "baselines": refs, "provenance": provenance(config, seed)})
    ladder_figure(summ, out / "ladder.png")
    text = ladder_markdown(summ, refs)
    write_text(out / "ladder.md", text)
    return summ, refs, text


def load_ladder(run_dir: Path) -> dict[str, dict[str, Any]] | None:
    """``ladder.json``'s per-controller summaries of a run folder, or None when it has none."""

    p = Path(run_dir) / "ladder.json"
    return json.loads(p.read_text())["controllers"] if p.is_file() else None


def insensitive_controllers(run_dir: Path) -> set[str]:
    """Controllers a run's ladder flagged model-insensitive (empty without a ladder)."""
    lad = load_ladder(run_dir) or {}
    return {c for c, s in lad.items() if s.get("verdict") == "model-insensitive"}
