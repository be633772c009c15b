"""tables/ci-levels: the two-level interval is wider than a trial-only one exactly when the training
seeds differ, and equal (ratio ≈ 1) when they do not."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ddbench.report.ci_levels import ci_levels, render_markdown


def _records(seed_sd: float, rng) -> pd.DataFrame:
    rows = []
    for s in range(5):
        offset = rng.normal(0, seed_sd)                    # what a new training run changes
        for t in range(10):
            rows.append({"method": "DM-AC", "trajectory": "complex-a", "train_seed": s, "trial": t,
                         "train_seed_shared": False, "status": "ok", "rmse_m": 0.03 + offset + rng.normal(0, 0.001)})
            rows.append({"method": "PID", "trajectory": "complex-a", "train_seed": s, "trial": t,
                         "train_seed_shared": True, "status": "ok", "rmse_m": 0.01})
    return pd.DataFrame(rows)


def test_seed_spread_widens_the_two_level_interval_only():
    rng = np.random.default_rng(0)
    wide = ci_levels(_records(0.005, rng), ["trajectory"], n_boot=1000)
    flat = ci_levels(_records(0.0, rng), ["trajectory"], n_boot=1000)
    assert list(wide["method"]) == ["DM-AC"]               # PID's records stand for every seed: no row
    assert wide["ratio"].iloc[0] > 2.0                      # seed variance dominates: trial-only is too narrow
    assert 0.6 < flat["ratio"].iloc[0] < 1.7                # no seed variance: about the same width
    assert "| complex-a | DM-AC | 5 | 50 |" in render_markdown(wide, "t", "rmse_m", 1000, 0)


def test_single_seed_runs_have_no_rows():
    df = _records(0.005, np.random.default_rng(1))
    assert ci_levels(df[df["train_seed"] == 0], ["trajectory"], n_boot=200).empty


def test_a_column_axis_with_missing_values_keys_as_nan():
    """paper-adaptation's hover cell has no speed (NaN) beside the double-infinity cells: the column
    keys read "nan" for it (pandas 3's astype(str) kept NaN missing and the join raised)."""
    rng = np.random.default_rng(2)
    a = _records(0.005, rng).assign(speed=0.35, payload=0.4)
    b = _records(0.005, rng).assign(trajectory="hover", speed=np.nan, payload=0.4)
    df = ci_levels(pd.concat([a, b], ignore_index=True), ["trajectory", "speed", "payload"], n_boot=200)
    assert sorted(df["column"]) == ["complex-a|0.35|0.4", "hover|nan|0.4"]
