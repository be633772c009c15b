"""Horizon study aggregation (paper §III-C, Fig. 12): reuse n predictions of one diffusion sample.

Input: one record per hover trial with columns ``n_reuse`` (predictions used per sample), ``trial``,
``rmse_m`` (RMS position error, m), ``crashed`` (bool), ``ete`` (execution time per time elapsed:
model time / time between successive model queries, dimensionless), ``model_ms`` (ms per model call).

Per n_reuse:

* ``rmse_m_mean`` over the trials that did **not** crash (a crashed flight's RMS error measures the
  crash, not the tracking), with the 95 % interval ``rmse_m_ci_lo/hi`` of the one statistics module
  (:func:`ddbench.metrics.stats.hierarchical_ci`: the two-level bootstrap over training seeds, then
  flights, when the records carry ``train_seed``; flights share a trained model, so a Student-t
  interval over flights was too narrow) and ``rmse_m_pm`` its half-width (the larger side);
* ``crash_rate`` = crashes / trials, with a 95 % Wilson interval ``crash_ci_lo/hi`` (scipy binomtest);
* ``ete_mean`` and ``model_ms_mean`` over all trials.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ddbench.analysis.figures import horizon_plot
from ddbench.errors import UserError
from ddbench.metrics.stats import hierarchical_ci
from ddbench.report.tables import read_task

#: bootstrap resamples per horizon row
N_BOOT = 4000

REQUIRED = ("n_reuse", "trial", "rmse_m", "crashed", "ete", "model_ms")


def horizon_table(records: pd.DataFrame, confidence: float = 0.95, method: str | None = None) -> pd.DataFrame:
    """One row per n_reuse (ascending); see the module docstring for the columns. ``method``: the
    study's row only (a run with reference rows flies those at reuse 1 too; without a ``method``
    column every record is the study's)."""
    if method is not None and "method" in records.columns:
        records = records[records["method"] == method]
    missing = [c for c in REQUIRED if c not in records.columns]
    if missing:
        raise UserError(f"horizon records: missing columns {', '.join(missing)} "
                        f"(need {', '.join(REQUIRED)})")
    if len(records) == 0:
        raise UserError("horizon records: no trials")
    rows = []
    for n, g in records.groupby("n_reuse", sort=True):
        crashed = g["crashed"].astype(bool).to_numpy()
        ok = g.loc[~crashed, "rmse_m"].astype(float).to_numpy()
        ok = ok[np.isfinite(ok)]
        k = len(ok)
        seeds = g.loc[~crashed, "train_seed"].to_numpy() if "train_seed" in g.columns else None
        vals = g.loc[~crashed, "rmse_m"].astype(float).to_numpy()
        h = hierarchical_ci(vals, seeds, n_boot=N_BOOT, level=confidence, rng=int(n))
        mean, lo, hi = h.mean, h.ci_low, h.ci_high
        pm = max(mean - lo, hi - mean) if np.isfinite(lo) else float("nan")
        ci = stats.binomtest(int(crashed.sum()), len(crashed)).proportion_ci(confidence, method="wilson")
        rows.append({"n_reuse": int(n), "trials": len(g), "flights_ok": k, "rmse_m_mean": mean, "rmse_m_pm": pm,
                         "rmse_m_ci_lo": lo, "rmse_m_ci_hi": hi,
                         "crash_rate": float(crashed.mean()), "crash_ci_lo": float(ci.low), "crash_ci_hi": float(ci.high),
                         "ete_mean": float(g["ete"].astype(float).mean()),
                         "model_ms_mean": float(g["model_ms"].astype(float).mean())})
    return pd.DataFrame(rows)


def run_horizon_table(run_dir: str | Path) -> tuple[pd.DataFrame, str]:
    """:func:`horizon_table` of a run folder's ``records.parquet``, for the method its ``task.json``
    names as reference (the study's row; default DM-AC), and that method."""

    run_dir = Path(run_dir)
    method = str(read_task(run_dir).get("reference_method", "DM-AC"))
    return horizon_table(pd.read_parquet(run_dir / "records.parquet"), method=method), method


def horizon_markdown(table: pd.DataFrame) -> str:
    lines = ["| n | trials | RMS error [m] (95 % CI, flights not crashed) | crash rate | ETE | model [ms] |",
             "|---|---|---|---|---|---|"]
    for r in table.itertuples():
        rm = "n/a" if not np.isfinite(r.rmse_m_mean) else (
            f"{r.rmse_m_mean:.4f}" + (f" ± {r.rmse_m_pm:.4f}" if np.isfinite(r.rmse_m_pm) else ""))
        lines.append(f"| {r.n_reuse} | {r.trials} | {rm} | {r.crash_rate:.0%} "
                     f"[{r.crash_ci_lo:.0%}, {r.crash_ci_hi:.0%}] | {r.ete_mean:.3f} | {r.model_ms_mean:.2f} |")
    return "\n".join(lines) + "\n"


def horizon_figure(table: pd.DataFrame, path: str | Path) -> Path:
    """Fig. 12: RMS error and crash rate vs n (log axis), ETE on a second axis; PNG, atomic."""

    return horizon_plot(table, path)
