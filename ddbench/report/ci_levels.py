"""How much the training seeds widen a cell's interval: the two-level CI against a trial-only one.

For every learned-model row (``train_seed_shared`` false) of every table column, the same completed
flights are summarised twice:

* **seeds, then trials** — :func:`ddbench.metrics.stats.hierarchical_ci` with the training seed as
  the upper level (what the tables print);
* **trial-only** — the same flights pooled as if they came from one trained model, so the bootstrap
  resamples flights only (the first wave's interval, which ignores that a new training run gives a
  new model).

``ratio`` = two-level width / trial-only width. A ratio well above 1 says the training seed is the
larger source of variation, and a trial-only interval would overstate how sure a comparison is.
Written by ``report tables`` as ``tables/ci-levels.{md,json}`` for runs with ≥ 2 training seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ddbench.io import write_json, write_text
from ddbench.metrics.stats import cell_rng, column_keys, hierarchical_ci, markdown_key, seed_shared_mask

COLUMNS = ("column", "method", "n_seeds", "n_flights", "mean", "width_seeds", "width_trials", "ratio")


def ci_levels(records: pd.DataFrame, columns: Sequence[str], *, metric: str = "rmse_m", n_boot: int = 2000,
              level: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """One row per (table column, learned method): CI width with seeds as a level and trial-only."""
    if "train_seed" not in records.columns or records.empty:
        return pd.DataFrame(columns=COLUMNS)
    df = records[~seed_shared_mask(records) & (records["status"].astype(str) == "ok")].copy()
    df["_v"] = pd.to_numeric(df[metric], errors="coerce")
    df = df[np.isfinite(df["_v"])]
    if df.empty:
        return pd.DataFrame(columns=COLUMNS)
    df["_col"] = column_keys(df, columns)
    rows = []
    for (col, method), g in df.sort_values(["_col", "method", "train_seed", "trial"]).groupby(["_col", "method"]):
        if g["train_seed"].nunique() < 2:
            continue
        two = hierarchical_ci(g["_v"], g["train_seed"], n_boot=n_boot, level=level, rng=cell_rng(seed, method, col))
        one = hierarchical_ci(g["_v"], None, n_boot=n_boot, level=level, rng=cell_rng(seed, method, col, "trials"))
        w2, w1 = two.ci_high - two.ci_low, one.ci_high - one.ci_low
        rows.append({"column": col, "method": method, "n_seeds": two.n_seeds, "n_flights": two.n_trials,
                     "mean": two.mean, "width_seeds": w2, "width_trials": w1,
                     "ratio": w2 / w1 if w1 > 0 else np.nan})
    return pd.DataFrame(rows, columns=COLUMNS)


def render_markdown(df: pd.DataFrame, name: str, metric: str, n_boot: int, seed: int) -> str:
    lines = [f"**{name}: 95% CI width with training seeds as a level vs trial-only ({metric})**", ""]
    if df.empty:
        return "\n".join(lines + ["- no learned-model row with two or more training seeds", ""])
    lines += ["| column | method | seeds | flights | mean | width, seeds then trials | width, trial-only | ratio |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in df.itertuples(index=False):
        lines.append(f"| {markdown_key(r.column)} | {r.method} | {r.n_seeds} | {r.n_flights} | {r.mean:.4f} | "
                     f"{r.width_seeds:.4f} | {r.width_trials:.4f} | {r.ratio:.2f} |")
    lines += ["", (f"- Both: expanded-percentile bootstrap of the mean, {n_boot} resamples, seed {seed}, over the "
                   "completed flights of each learned-model row. Trial-only pools every seed's flights as one "
                   "model's (ddbench/report/ci_levels.py)."),
              f"- Median ratio over the rows: {float(np.nanmedian(df['ratio'])):.2f}.", ""]
    return "\n".join(lines)


def write_ci_levels(run_dir: str | Path, records: pd.DataFrame, columns: Sequence[str], name: str, *,
                    metric: str = "rmse_m", n_boot: int = 2000, seed: int = 0) -> dict[str, Path] | None:
    """``tables/ci-levels.md`` / ``.json`` (atomic) when the run has a learned row with ≥ 2 seeds."""

    df = ci_levels(records, columns, metric=metric, n_boot=n_boot, seed=seed)
    if df.empty:
        return None
    run_dir = Path(run_dir)
    return {"ci-levels.md": write_text(run_dir / "tables" / "ci-levels.md",
                                       render_markdown(df, name, metric, n_boot, seed)),
            "ci-levels.json": write_json(run_dir / "tables" / "ci-levels.json",
                                         {"metric": metric, "n_boot": n_boot, "seed": seed,
                                          "rows": df.to_dict(orient="records")})}
