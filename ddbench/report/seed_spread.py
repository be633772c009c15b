"""How far retraining moves a learned row, and whether its in-flight prediction error moves with it.

For every learned-model row (``train_seed_shared`` false) flown with ≥ 2 training seeds, each cell's
flights are compared seed against seed on the same trials: the trials (a trial is the same drawn vehicle
and noise for every seed) that every seed of the row completed — feasible, not crashed, not failed —
are averaged per seed (trial mean). Otherwise a trial that one seed survives at 0.4 m and another
crashes (and so drops out of its mean) would read as a difference between the seeds. Both errors are
averaged: the tracking error ``rmse_m`` (m) and the
in-flight prediction error ``pred_rmse_n`` = sqrt(mean_t ‖Ĥ_t − H_t‖²) (N, the residual the controller
was fed against the one it met). Per method:

* ``cell``: the cell (``axis=value, …``) where retraining moves tracking most (``n_trials``: the
  trials every seed completed there), ``spread`` = its highest seed mean over
  its lowest; ``track_lo`` / ``track_hi`` those two seed means (m), ``pred_lo`` / ``pred_hi`` the
  in-flight prediction errors of the same two seeds (N);
* ``rho``: Spearman's rank correlation, over (seed, cell) pairs, of the two errors taken relative to
  their cell's median over seeds (log ratio), so that hard and easy cells do not make the correlation.
  ρ near 1 says a seed that tracks worse also predicts worse in flight; it is an association over
  seeds, not a cause.

Written by ``report tables`` as ``tables/seed-spread.{md,json}`` for runs with such a row.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from ddbench.io import write_json, write_text
from ddbench.metrics.stats import infeasible_mask, seed_shared_mask

COLUMNS = ("method", "n_seeds", "n_cells", "cell", "n_trials", "spread", "track_lo", "track_hi", "pred_lo",
           "pred_hi", "rho", "n_pairs")


def seed_spread(records: pd.DataFrame, columns: Sequence[str]) -> pd.DataFrame:
    """One row per learned method with ≥ 2 training seeds in some cell (see the module docstring)."""
    need = {"train_seed", "rmse_m", "pred_rmse_n", "status", "method"}
    if records.empty or not need <= set(records.columns):
        return pd.DataFrame(columns=COLUMNS)
    df = records[~seed_shared_mask(records) & records["train_seed"].notna()].copy()
    df["_track"] = pd.to_numeric(df["rmse_m"], errors="coerce")
    df["_pred"] = pd.to_numeric(df["pred_rmse_n"], errors="coerce")
    df["_done"] = ((df["status"].astype(str) == "ok") & ~infeasible_mask(df) & np.isfinite(df["_track"])
                   & np.isfinite(df["_pred"]))
    if not df["_done"].any():
        return pd.DataFrame(columns=COLUMNS)
    df["_col"] = [", ".join(f"{c}={v}" for c, v in zip(columns, t))          # the cell, as the table names it
                  for t in zip(*(df[c].tolist() for c in columns))] if columns else "all"
    # the trials every seed of the row completed in the cell (a trial missing for a seed counts as not done)
    n_seeds = df.groupby(["method", "_col"])["train_seed"].transform("nunique")
    done = df[df["_done"]]
    k = done.groupby(["method", "_col", "trial"])["train_seed"].transform("nunique")
    df = done[k.to_numpy() == n_seeds.loc[done.index].to_numpy()].copy()
    if df.empty:
        return pd.DataFrame(columns=COLUMNS)
    grouped = df.groupby(["method", "_col", "train_seed"])
    means = grouped[["_track", "_pred"]].mean().join(grouped["trial"].nunique().rename("_trials")).reset_index()
    rows = []
    for method, g in means.groupby("method", sort=True):
        cells = [c for _, c in g.groupby("_col") if len(c) >= 2]
        if not cells:
            continue
        rel = pd.concat([np.log(c[["_track", "_pred"]] / c[["_track", "_pred"]].median()) for c in cells])
        pooled = pd.concat(cells)
        rho = (float(spearmanr(rel["_track"], rel["_pred"]).statistic)
               if len(rel) >= 3 and rel["_track"].nunique() > 1 and rel["_pred"].nunique() > 1 else np.nan)
        widest = max(cells, key=lambda c: c["_track"].max() / c["_track"].min())
        lo, hi = widest.loc[widest["_track"].idxmin()], widest.loc[widest["_track"].idxmax()]
        rows.append({"method": method, "n_seeds": int(pooled["train_seed"].nunique()), "n_cells": len(cells),
                     "cell": str(widest["_col"].iloc[0]), "n_trials": int(widest["_trials"].iloc[0]),
                     "spread": float(hi["_track"] / lo["_track"]),
                     "track_lo": float(lo["_track"]), "track_hi": float(hi["_track"]),
                     "pred_lo": float(lo["_pred"]), "pred_hi": float(hi["_pred"]), "rho": rho, "n_pairs": len(rel)})
    return pd.DataFrame(rows, columns=COLUMNS)


def render_markdown(df: pd.DataFrame, name: str) -> str:
    lines = [f"**{name}: how far retraining moves each learned row (seed means of each cell)**", ""]
    if df.empty:
        return "\n".join(lines + [("- no learned-model row with two or more training seeds and an in-flight "
                                   "prediction error"), ""])
    lines += [("| method | seeds | cells | widest cell | trials | spread | tracking (m), best–worst seed | "
               "in-flight prediction (N), same seeds | ρ(tracking, prediction) | pairs |"),
              "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in df.itertuples(index=False):
        rho = "—" if not np.isfinite(r.rho) else f"{r.rho:.2f}"
        lines.append(f"| {r.method} | {r.n_seeds} | {r.n_cells} | {r.cell} | {r.n_trials} | {r.spread:.2f}× | "
                     f"{r.track_lo:.4f}–{r.track_hi:.4f} | {r.pred_lo:.3f}–{r.pred_hi:.3f} | {rho} | {r.n_pairs} |")
    lines += ["", ("- Seeds are compared on the trials every seed completed (same vehicle draw and noise; feasible, "
                   "not crashed). Spread: the worst over the best seed mean of tracking in the cell where "
                   "retraining moves it most. ρ: Spearman over every (seed, cell) pair of both errors relative "
                   "to their cell's median over seeds — an association across retrainings, not a cause "
                   "(ddbench/report/seed_spread.py)."),
              ""]
    return "\n".join(lines)


def write_seed_spread(run_dir: str | Path, records: pd.DataFrame, columns: Sequence[str],
                      name: str) -> dict[str, Path] | None:
    """``tables/seed-spread.md`` / ``.json`` (atomic) when the run has a learned row with ≥ 2 seeds."""

    df = seed_spread(records, columns)
    if df.empty:
        return None
    run_dir = Path(run_dir)
    return {"seed-spread.md": write_text(run_dir / "tables" / "seed-spread.md", render_markdown(df, name)),
            "seed-spread.json": write_json(run_dir / "tables" / "seed-spread.json",
                                           {"rows": df.replace({np.nan: None}).to_dict(orient="records")})}
