"""`ddbench reproduce --budget smoke`: the whole reproduction pipeline runs end to end (CI smoke test).

The paper budget (`make reproduce`, hours) writes the committed `results/`; this checks that the
command exists, prints its plan, and that every kind of file it publishes is produced and well-formed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pandas as pd
import pytest


@pytest.mark.heavy   # minutes: scheduled first under pytest -n 2 (tests/conftest.py)
def test_reproduce_tiny_writes_every_result_file(tmp_path):
    out = tmp_path / "results"
    env = {**os.environ, "DDBENCH_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "reproduce", "--budget", "smoke", "--out", str(out),
                        "--json"], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    stages = {"data", "training", "calibration", "ladder", "ladder-lead-measured", "ladder-lead-0", "paper-sim",
              "paper-adaptation", "hover-horizon", "linear-head", "ablations", "gp-stability", "hidden-state", "agile",
              "wind-tunnel", "tune", "tuned-gains", "multimodality", "toy", "toy-ddpm-only", "comparison"}
    assert res["budget"] == "smoke" and res["complete"] is True and set(res["stages"]) == stages
    # the plan, with an estimate per stage, comes before the first stage runs
    plan_at, first_at = r.stderr.index("plan: budget smoke"), r.stderr.index("[1/")
    assert plan_at < first_at and all(f"  {s} " in r.stderr[plan_at:first_at] for s in stages - {"data"})
    record = json.loads((out / "reproduce.json").read_text())
    assert {"git_revision", "versions", "machine", "config"} <= set(record) and record["budget"] == "smoke"
    assert all(v["wall_s"] >= 0 for v in record["stages"].values())
    assert all(v["estimate_s"] > 0 for k, v in record["stages"].items() if k not in ("data", "training"))
    assert record["claims"] == {"checked": False}        # not the repository's results/: README untouched
    calib = json.loads((out / "wind-tunnel" / "calibration.json").read_text())
    assert calib["checks"] and (out / "wind-tunnel" / "calibration.png").is_file()
    for lad in ("paper-sim", "ladder/lead-measured", "ladder/lead-0"):   # the ladders, and the lead ablation
        ladder = json.loads((out / lad / "ladder.json").read_text())
        assert ladder["controllers"]["ac"]["verdict"] in ("model-sensitive", "model-insensitive")
    # paper-sim's tables read its ladder: a model-insensitive AC ranks no model in a tracking column
    flagged = "flagged model-insensitive by the ladder" in (out / "paper-sim" / "tables" / "verdict.md").read_text()
    sens = json.loads((out / "paper-sim" / "ladder.json").read_text())["controllers"]["ac"]["verdict"]
    assert flagged == (sens == "model-insensitive")
    for task, table in (("paper-sim", "table-I"), ("paper-adaptation", "table-II")):
        d = out / task
        for ext in ("md", "tex", "csv"):
            assert (d / "tables" / f"{table}.{ext}").stat().st_size > 0
        rec = pd.read_parquet(d / "records.parquet")
        assert len(rec) and rec["status"].isin(["ok", "crashed"]).all()  # no failed trials
        assert (rec["rmse_m"].notna() | rec["crashed"]).all()  # a crash has no RMSE, it counts in the crash rate
        assert (d / "provenance.json").is_file() and list((d / "figures").glob("*.png"))
    assert "DM-AC" in (out / "paper-sim" / "tables" / "table-I.md").read_text()
    for task in ("paper-sim", "paper-adaptation", "hover-horizon"):      # one HTML report per task
        assert "<table" in (out / task / "report.html").read_text()
    assert (out / "hover-horizon" / "horizon.md").is_file() and (out / "hover-horizon" / "horizon.png").is_file()
    for scen in ("multimodal", "nominal"):
        assert json.loads((out / "multimodality" / scen / "multimodality.json").read_text())
        assert len(list((out / "multimodality" / scen).glob("density-seg*.png"))) == 2   # Figs. 4/10/11
    assert list((out / "multimodality" / "multimodal").glob("tsne-seg*.png"))            # Fig. 5
    assert list((out / "toy").iterdir())
    comparison = (out / "COMPARISON.md").read_text()  # ours beside the paper's published figures
    assert "Table I" in comparison and "Table II" in comparison and "Table III" in comparison
    # our own outputs carry the protocol: learned models trained on >= 2 seeds, intervals over seeds,
    # a discrimination verdict per table column
    rec = pd.read_parquet(out / "paper-sim" / "records.parquet")
    assert rec.loc[rec["method"] == "DM-AC", "train_seed"].nunique() >= 2
    assert "training seeds" in (out / "paper-sim" / "tables" / "table-I.md").read_text()
    verdicts = json.loads((out / "paper-sim" / "tables" / "verdict.json").read_text())
    assert verdicts and all(v["verdict"] for vs in verdicts.values() for v in vs)
    assert (out / "toy-ddpm-only" / "toy.md").is_file()
    # this benchmark's own tasks, each with its reference rows and training seeds; the in-flight
    # estimate variant of the ablations flies on the same trained models as DM-AC
    for task in ("linear-head", "ablations", "gp-stability", "hidden-state", "agile", "tuned-gains"):
        rec = pd.read_parquet(out / task / "records.parquet")
        assert len(rec) and rec["status"].isin(["ok", "crashed"]).all(), task
        assert (out / task / "tables").is_dir() and (out / task / "provenance.json").is_file()
    abl = pd.read_parquet(out / "ablations" / "records.parquet")
    assert {"DM-AC", "DM-AC ddim", "Oracle-AC"} <= set(abl["method"])
    assert set(abl.loc[abl["method"] == "DM-AC ddim", "estimate"]) == {"sampler=ddim"}
    tuned = pd.read_parquet(out / "tuned-gains" / "records.parquet")
    assert {"PID", "PID tuned", "DM-AC", "DM-AC tuned"} <= set(tuned["method"])
    assert {"Nominal-AC", "Ridge-AC", "Oracle-AC"} <= set(tuned["method"])     # its verdict's references
    for m, ts in [(m, ts) for m in ("PID", "DM_AC") for ts in (0, 1)]:    # one study per method and seed
        saved = json.loads((out / "tuned-gains" / "tune" / m / f"seed-{ts}" / "tuned_gains.json").read_text())
        assert saved["gains"] and saved["train_seed"] == ts
    for m in ("PID tuned", "DM-AC tuned"):                 # each seed flown with its own study's gains
        assert set(tuned.loc[tuned["method"] == m, "train_seed"]) == {0, 1}
        assert not tuned.loc[tuned["method"] == m, "train_seed_shared"].any()
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "report", "compare", str(tmp_path / "nothing")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    commands = (out / "COMMANDS.md").read_text()
    assert "ddbench reproduce --budget smoke" in commands and "ddbench eval matrix paper-sim " in commands

    # resume: a rerun skips every stage whose outputs match its config; a stage whose output was lost
    # (here linear-head's tracking table) runs again, alone — its matrix resumes with every cell done —
    # writes the same table, and the stage wall times are carried over
    table_i = (out / "paper-sim" / "tables" / "table-I.md").read_bytes()
    lost = out / "linear-head" / "tables" / "tracking.md"
    lost_text = lost.read_bytes()
    lost.unlink()
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "reproduce", "--budget", "smoke", "--out", str(out),
                        "--json"], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    res2 = json.loads(r.stdout)
    # nothing was trained again: the data and training walls are the first run's, like every skipped stage's
    assert set(res2["skipped"]) == stages - {"linear-head", "comparison"} and res2["complete"] is True
    assert res2["stages"]["training"]["wall_s"] == res["stages"]["training"]["wall_s"] > 0
    assert "linear-head" in r.stderr[:r.stderr.index("[1/")] and "  paper-sim" in r.stderr     # the plan says which
    assert [ln for ln in r.stderr.splitlines() if ln.strip().startswith("paper-sim ")][0].split()[-1] == "done"
    assert lost.read_bytes() == lost_text and (out / "paper-sim" / "tables" / "table-I.md").read_bytes() == table_i
    for k in ("paper-sim", "paper-adaptation", "multimodality"):
        assert res2["stages"][k]["wall_s"] == res["stages"][k]["wall_s"]
