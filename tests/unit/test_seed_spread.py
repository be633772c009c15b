"""tables/seed-spread: how far retraining moves a learned row, and whether the in-flight prediction
error moves with it (the GP-AC seeds of the ablations spread 6.5× in one cell)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ddbench.report.ci_levels import ci_levels
from ddbench.report.ci_levels import render_markdown as ci_markdown
from ddbench.report.seed_spread import render_markdown, seed_spread


def _records(rng, pred_drives_tracking: bool) -> pd.DataFrame:
    rows = []
    for cell, base in (("complex-a", 0.03), ("complex-b", 0.3)):       # an easy and a hard cell
        for s in range(5):
            # the hard cell predicts better in absolute terms: only a per-cell comparison ranks the seeds
            pred = (0.15 * (1 + s) if pred_drives_tracking else 0.15) * (0.3 if base > 0.1 else 1.0)
            offset = 0.01 * s if pred_drives_tracking else 0.0
            for t in range(4):
                common = {"trajectory": cell, "train_seed": s, "trial": t, "status": "ok"}
                rows.append({**common, "method": "GP-AC", "train_seed_shared": False,
                             "rmse_m": base + offset + rng.normal(0, 1e-4), "pred_rmse_n": pred + rng.normal(0, 1e-3)})
                rows.append({**common, "method": "PID", "train_seed_shared": True, "rmse_m": 0.01,
                             "pred_rmse_n": np.nan})
                if s == 0:                                                 # one seed only: no row
                    rows.append({**common, "method": "DNN-AC", "train_seed_shared": False, "rmse_m": 0.02,
                                 "pred_rmse_n": 0.1})
    return pd.DataFrame(rows)


def test_a_seed_that_predicts_worse_in_flight_and_tracks_worse_is_ranked_together():
    df = seed_spread(_records(np.random.default_rng(0), True), ["trajectory"])
    assert list(df["method"]) == ["GP-AC"]       # PID stands for every seed; DNN-AC has one seed
    r = df.iloc[0]
    assert r.n_seeds == 5 and r.n_cells == 2 and r.n_pairs == 10
    assert r.cell == "trajectory=complex-a" and abs(r.spread - 0.07 / 0.03) < 0.02      # the easy cell moves most
    assert abs(r.track_lo - 0.03) < 1e-3 and abs(r.pred_hi - 0.75) < 0.01
    assert r.rho > 0.9                           # within-cell ranks agree although the cells differ 10×


def test_no_association_when_retraining_moves_nothing():
    r = seed_spread(_records(np.random.default_rng(1), False), ["trajectory"]).iloc[0]
    assert r.spread < 1.02 and abs(r.rho) < 0.8


def test_markdown_rows_keep_their_cells_when_a_key_joins_several_axes():
    """A cell key "double-infinity|motors-80" inside a markdown table would split the row."""
    rec = _records(np.random.default_rng(2), True).assign(scenario="motors-80")
    rec.loc[rec["trajectory"] == "complex-b", "scenario"] = "nominal"
    for text in (render_markdown(seed_spread(rec, ["trajectory", "scenario"]), "t"),
                 ci_markdown(ci_levels(rec, ["trajectory", "scenario"], n_boot=100), "t", "rmse_m", 100, 0)):
        table = [line for line in text.splitlines() if line.startswith("|")]
        assert len(table) >= 3 and len({line.count("|") for line in table}) == 1, text
    assert "complex-a · motors-80" in text and "trajectory=complex-a, scenario=motors-80" in render_markdown(
        seed_spread(rec, ["trajectory", "scenario"]), "t")


def test_seeds_are_compared_on_the_trials_every_seed_completed():
    """paper-adaptation's 0.8 kg cell: the same trial (vehicle draw) ends at ~0.4 m for one seed and
    crashes for another; averaging each seed's completed flights would read that as a 10× seed effect."""
    rows = []
    for s in range(3):
        for t in range(4):
            bad = t == 3                                  # a trial every seed flies badly
            crashed = bad and s > 0                       # … which seeds 1 and 2 crash, seed 0 survives
            rows.append({"method": "DM-AC", "trajectory": "double-infinity", "train_seed": s, "trial": t,
                         "train_seed_shared": False, "status": "crashed" if crashed else "ok",
                         "rmse_m": 0.4 if bad else 0.04 + 0.001 * s, "pred_rmse_n": 0.8 if bad else 0.2,
                         "feasible": True})
    r = seed_spread(pd.DataFrame(rows), ["trajectory"]).iloc[0]
    assert r.n_trials == 3 and r.spread < 1.1           # trial 3 left out for every seed
    rec = pd.DataFrame(rows)
    rec.loc[rec["trial"] == 0, "feasible"] = False        # an infeasible draw is not a completed trial
    assert seed_spread(rec, ["trajectory"]).iloc[0].n_trials == 2
