"""rliable-style aggregates over a task's cells (ddbench.report.aggregates) on synthetic records with a
known ordering, and the files `report tables` writes for them (one block per training set)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from ddbench.report.aggregates import aggregate_block, flight_scores
from ddbench.report.run_tables import make_tables

CELLS = [("double_infinity", 0.4, 0.35, "none"), ("double_infinity", 0.8, 0.5, "none"),
         ("hover", 0.4, np.nan, "fan")]
SCALE = [0.05, 0.12, 0.03]          # cells of very different error scale: pooling needs the normalisation
N_BOOT = 250


def records(methods: dict[str, float], *, seeds=(0, 1), trials=6, crash: dict[str, float] | None = None,
            label: dict[str, str] | None = None, seed=0) -> pd.DataFrame:
    """Records of ``methods`` (name -> error factor of the cell scale); PID is flown once for every
    seed (shared) as in the matrix; ``crash``: method -> share of its trials crashed; each trained
    seed of a method gets its own offset (the seed level)."""
    rng = np.random.default_rng(seed)
    rows = []
    for (traj, pay, spd, wind), sc in zip(CELLS, SCALE):
        noise = rng.normal(0, 0.05 * sc, trials)          # per-trial disturbance shared by every method
        for m, f in methods.items():
            shared = m == "PID"
            for s in seeds:
                off = 0.0 if shared else rng.normal(0, 0.03 * sc)
                for k in range(trials):
                    crashed = (crash or {}).get(m, 0.0) * trials > k
                    rows.append({"method": m, "trajectory": traj, "payload": pay, "speed": spd, "wind": wind,
                                 "scenario": "multimodal-feasible", "trial": k, "train_seed": s,
                                 "train_seed_shared": shared, "model": "" if shared else "x",
                                 "rmse_m": np.nan if crashed else f * sc + off + noise[k],
                                 "crashed": crashed, "status": "crashed" if crashed else "ok", "feasible": True,
                                 "training_set": (label or {}).get(m, "")})
    return pd.DataFrame(rows)


def by_method(agg):
    return {m.method: m for m in agg.methods}


def test_iqm_and_improvement_follow_a_known_ordering():
    # "Best" has half the reference's error in every cell, "Copy" is the reference's records exactly
    rec = records({"PID": 1.0, "Ref": 0.8, "Best": 0.4})
    rec = pd.concat([rec, rec[rec.method == "Ref"].assign(method="Copy")], ignore_index=True)
    agg = aggregate_block(rec, "Ref", n_boot=N_BOOT)
    m = by_method(agg)
    assert len(agg.cells) == 3 and not agg.dropped
    # normalised by PID's mean in each cell: PID ≈ 1, Ref ≈ 0.8, Best ≈ 0.4 despite the 4x scale spread
    assert m["PID"].iqm == pytest.approx(1.0, abs=0.03)
    assert m["Ref"].iqm == pytest.approx(0.8, abs=0.05) and m["Best"].iqm == pytest.approx(0.4, abs=0.05)
    assert m["Best"].iqm_ci[1] < m["Ref"].iqm_ci[0] < m["Ref"].iqm_ci[1] < m["PID"].iqm_ci[0]
    # dominating in every cell: P(better) = 1 and its CI stays near 1; an identical copy: exactly 0.5
    assert m["Best"].poi == pytest.approx(1.0) and m["Best"].poi_ci[0] > 0.95
    assert m["Copy"].poi == pytest.approx(0.5) and m["Copy"].poi_ci[0] < 0.5 < m["Copy"].poi_ci[1]
    assert m["PID"].poi < 0.05 and np.isnan(m["Ref"].poi)


def test_seed_level_widens_the_iqm_interval():
    # the same trial noise, a large spread between training seeds: resampling seeds (two-level) must
    # give a wider interval than if the five seeds' flights were one pool of independent runs
    rec = records({"PID": 1.0, "Ref": 0.8}, seeds=(0, 1, 2, 3, 4), seed=4)
    rec.loc[rec.method == "Ref", "rmse_m"] += rec.loc[rec.method == "Ref", "train_seed"] * 0.004
    two = by_method(aggregate_block(rec, "PID", n_boot=N_BOOT))["Ref"]
    flat = rec.assign(train_seed=0, trial=rec["trial"] + 100 * rec["train_seed"])
    one = by_method(aggregate_block(flat, "PID", n_boot=N_BOOT))["Ref"]
    assert two.iqm == pytest.approx(one.iqm)
    assert (two.iqm_ci[1] - two.iqm_ci[0]) > 1.5 * (one.iqm_ci[1] - one.iqm_ci[0])


def test_crashes_rank_last_and_a_cell_without_yardstick_is_left_out():
    rec = records({"PID": 1.0, "Ref": 0.8, "Shaky": 0.3}, crash={"Shaky": 0.5})
    m = by_method(aggregate_block(rec, "Ref", n_boot=N_BOOT))
    # half the flights crashed (+inf): the IQM cannot trim them away, and the low error of the rest
    # does not make it look better than Ref
    assert m["Shaky"].n_crashed == m["Shaky"].n_flights // 2 and np.isinf(m["Shaky"].iqm)
    assert 0.4 < m["Shaky"].poi < 0.6            # wins its completed half, loses the crashed half
    agg = aggregate_block(rec, "Ref", n_boot=N_BOOT)
    prof = agg.profile[agg.profile.method == "Shaky"]
    assert prof.fraction.max() == pytest.approx(0.5)          # never above its completion rate
    # PID crashed in every trial of the hover cell: no yardstick there, the cell is dropped and named
    rec2 = records({"PID": 1.0, "Ref": 0.8})
    hover = rec2.method.eq("PID") & rec2.trajectory.eq("hover")
    rec2.loc[hover, ["crashed", "status"]] = [True, "crashed"]
    _, kept, dropped = flight_scores(rec2)
    assert len(kept) == 2 and len(dropped) == 1 and dropped[0].startswith("hover")


def write_run(tmp_path, rec, task):
    rec.to_parquet(tmp_path / "records.parquet")
    (tmp_path / "task.json").write_text(json.dumps(task))
    return tmp_path


def test_report_tables_writes_aggregates_and_profiles_per_training_set(tmp_path):
    methods = {"PID": 1.0, "Nominal-AC": 1.3, "DM-AC": 0.8, "DM-AC in-dist": 0.5}
    rec = records(methods, label={"DM-AC": "shifted", "DM-AC in-dist": "in-dist"})
    task = {"name": "demo", "table": "II", "reference_method": "DM-AC",
            "training": {"collect": "paper-train", "label": "shifted"},
            "training_sets": {"indist": {"collect": "paper-adaptation-indist", "label": "in-dist",
                                         "reference_method": "DM-AC in-dist"}}}
    out = make_tables(write_run(tmp_path, rec, task), "md", n_boot=N_BOOT)
    # two Table II blocks: the nominal-trained one keeps the paper's name, the other is suffixed;
    # each holds its own learned row beside the rows that learn nothing from data
    rows = {name: [ln.split("|")[1].strip() for ln in out[name].splitlines()[4:] if ln.startswith("| ")]
            for name in ("table-II", "table-II-in-dist")}
    assert rows["table-II"] == ["Nominal-AC", "PID", "DM-AC"]
    assert rows["table-II-in-dist"] == ["Nominal-AC", "PID", "DM-AC in-dist"]
    assert "shifted training" in out["table-II"] and "in-dist training" in out["table-II-in-dist"]
    assert out["verdict"].count("Can this task tell models apart?") == 2         # one verdict per block
    agg = json.loads((tmp_path / "tables" / "aggregates.json").read_text())
    assert [b["label"] for b in agg["blocks"]] == ["shifted", "in-dist"]
    for b, (ref, other) in zip(agg["blocks"], (("DM-AC", "DM-AC in-dist"), ("DM-AC in-dist", "DM-AC"))):
        assert b["reference"] == ref and b["yardstick"] == "PID"
        names = {m["method"]: m for m in b["methods"]}
        assert other not in names and names["PID"]["poi_vs_reference"] < 0.1
    md = (tmp_path / "tables" / "aggregates.md").read_text()
    assert "P(better than DM-AC in-dist)" in md and "PID flights in the same cell" in md
    for f in ("profile-shifted.png", "profile-in-dist.png"):
        assert (tmp_path / "figures" / f).stat().st_size > 5000
    assert out["aggregates"] == md


def test_run_without_training_sets_has_one_block_and_a_profile(tmp_path):
    rec = records({"PID": 1.0, "DM-AC": 0.8}).drop(columns=["training_set"])
    out = make_tables(write_run(tmp_path, rec, {"name": "demo", "table": "generic", "reference_method": "DM-AC"}),
                      "md", n_boot=N_BOOT)
    agg = json.loads((tmp_path / "tables" / "aggregates.json").read_text())
    assert len(agg["blocks"]) == 1 and agg["blocks"][0]["label"] == ""
    assert (tmp_path / "figures" / "profile-tracking.png").is_file() and "tracking" in out


def test_compare_includes_the_aggregates_section(tmp_path):
    from ddbench.report.compare import aggregates_section

    assert "No aggregates" in aggregates_section(tmp_path)[0]
    (tmp_path / "tables").mkdir()
    (tmp_path / "tables" / "aggregates.md").write_text("**Aggregates over the cells of x**\n")
    assert aggregates_section(tmp_path)[0].startswith("**Aggregates")


def test_compare_maps_the_feasible_cells_to_the_paper_columns_not_the_stress_cell():
    from ddbench.report.compare import _paper_method, _table2_column

    def row(g, c):
        return pd.Series({"group": g, "column": c})

    assert _table2_column(row("Payload = 0.8 kg, multimodal-feasible", "v = 0.35 m/s")) == "0.8 kg, 0.35 m/s"
    assert _table2_column(row("Payload = 0.4 kg", "v = 0.5 m/s")) == "0.4 kg, 0.5 m/s"
    assert _table2_column(row("Payload = 0.8 kg, multimodal", "v = 0.35 m/s")) is None
    assert _paper_method("DM-AC in-dist", ["L1", "DM-AC"]) == "DM-AC" and _paper_method("PID", ["DM-AC"]) == "PID"


def test_cells_that_differ_only_in_vehicle_stay_two_columns_and_two_cells(tmp_path):
    """Records written before every record named its vehicle carry ``vehicle`` only when it is not the Iris (ablations' iris-fast-motors block
    beside the Iris one): the tables and the aggregates keep the two cells apart, the Iris one named."""
    base = records({"PID": 1.0, "DM-AC": 0.8}, trials=4).drop(columns=["training_set"])
    base = base[base.trajectory == "hover"]
    fast = base.assign(vehicle="iris-fast-motors", rmse_m=base.rmse_m * 0.5)
    rec = pd.concat([base.assign(vehicle=None), fast], ignore_index=True)
    out = make_tables(write_run(tmp_path, rec, {"name": "demo", "table": "generic", "reference_method": "DM-AC"}),
                      "md", n_boot=N_BOOT)
    header = out["tracking"].splitlines()[2]
    assert "vehicle iris" in header and "vehicle iris-fast-motors" in header
    agg = json.loads((tmp_path / "tables" / "aggregates.json").read_text())
    assert len(agg["blocks"][0]["cells"]) == 2


def test_seeds_are_drawn_once_for_all_cells_so_a_shared_seed_effect_is_covered():
    """One trained model per seed flies every cell, so a seed's effect is common to the cells. The
    pooled IQM's interval must resample seeds jointly across cells: over 200 synthetic blocks (12
    cells, 6 seeds, 4 trials; seed effect σ = 1 shared by all cells, trial noise σ = 0.5, true IQM 0)
    it covers ≈ 0.9 (a bootstrap over 6 clusters under-covers a little); drawing seeds per cell
    averages the shared effect away and covers less than 0.6."""
    from scipy import stats

    from ddbench.report.aggregates import Runs, _resample_cells

    rng = np.random.default_rng(1)
    seeds = np.repeat(np.arange(6), 4)
    joint = per_cell = 0
    for _ in range(200):
        eff = rng.normal(0, 1.0, 6)[seeds]
        cols = {str(c): Runs(eff + rng.normal(0, 0.5, seeds.size), seeds) for c in range(12)}
        for name, boot in (("joint", list(_resample_cells(cols, 400, rng).values())),
                           ("cell", [_resample_cells({c: r}, 400, rng)[c] for c, r in cols.items()])):
            lo, hi = np.quantile(stats.trim_mean(np.concatenate(boot, axis=1), 0.25, axis=1), [0.025, 0.975])
            if name == "joint":
                joint += lo <= 0 <= hi
            else:
                per_cell += lo <= 0 <= hi
    assert joint / 200 >= 0.8 and per_cell / 200 < 0.6


def test_a_cell_missing_a_seed_still_resamples_from_its_own_seeds():
    from ddbench.report.aggregates import Runs, _resample_cells

    full = Runs(np.array([0.0, 0.0, 1.0, 1.0, 2.0, 2.0]), np.array([0, 0, 1, 1, 2, 2]))
    part = Runs(np.array([10.0, 10.0, 12.0, 12.0]), np.array([0, 0, 2, 2]))       # seed 1's model failed here
    out = _resample_cells({"a": full, "b": part}, 300, np.random.default_rng(0))
    assert out["a"].shape == (300, 6) and out["b"].shape == (300, 4)
    assert set(np.unique(out["b"])) <= {10.0, 12.0}
    # where "b" has the drawn seed it uses the same draw as "a": seed 0 in a's slot 0 -> 10 in b's slot 0
    same = out["a"][:, 0] == 0.0
    assert np.all(out["b"][same, 0] == 10.0)
