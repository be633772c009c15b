"""What `eval matrix` writes beside the records: the prediction table, scored as one executor job per
trained model, does not depend on how many workers scored it (each flight's draws are seeded); a run
made in pieces keeps the wall time of every piece (``invocations.json``) and the training cost of its
models (``training.json``), and README's records line reports them."""

from __future__ import annotations

import json

import pandas as pd

from ddbench.eval.matrix import run_matrix
from ddbench.eval.task import load_task
from ddbench.report.readme import _records_line

TASK = """
name = "prediction-jobs"
table = "generic"
reference_method = "GP-AC"
trials = 1
seed = 2
train_seeds = 2
save_flights = 0

[training]
collect = "quick-train"
horizon = 16

[models.gp]
preset = "tiny"
[models.ridge]

[methods]
"GP-AC" = { controller = "ac", model = "gp" }
"Ridge-AC" = { controller = "ac", model = "ridge" }
"PID" = { controller = "pid" }

[prediction]
collect = "quick-train"

[[matrix]]
trajectories = ["hover"]
duration = 1.0
"""


def test_prediction_scores_equal_with_one_or_two_workers(tmp_path):
    path = tmp_path / "task.toml"
    path.write_text(TASK)
    cfg = load_task(path)
    frames = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        run_matrix(cfg, out, workers=workers)
        frames.append(pd.read_parquet(out / "prediction.parquet"))
    a, b = frames
    assert set(a["model_key"]) == {"gp", "ridge"} and set(a["train_seed"]) == {0, 1}
    assert a["train_seed_shared"].any() and not a.loc[a["model_key"] == "gp", "train_seed_shared"].any()
    pd.testing.assert_frame_equal(a, b)


def test_every_invocation_and_each_training_is_recorded(tmp_path):
    path = tmp_path / "task.toml"
    path.write_text(TASK)
    cfg = load_task(path)
    out = tmp_path / "run"
    first = run_matrix(cfg, out, workers=1)
    (out / "records" / min(p.name for p in (out / "records").iterdir())).unlink()   # a lost cell
    second = run_matrix(cfg, out, workers=1, resume=True)
    runs = json.loads((out / "invocations.json").read_text())
    assert len(runs) == 2 and all(r["end"] and r["wall_s"] > 0 and r["code"] for r in runs)
    assert [r["cell_jobs_run"] for r in runs] == [first["run"], second["run"]] and second["run"] == 1
    trn = json.loads((out / "training.json").read_text())
    assert {(t["model"], t["train_seed"]) for t in trn["trainings"]} == {("gp", 0), ("gp", 1), ("ridge", 0)}
    assert trn["training_wall_s_total"] == round(sum(t["training_wall_s"] for t in trn["trainings"]), 1) > 0
    line = _records_line(out)
    assert "made in 2 invocations on 1 workers" in line and "of single-core training" in line
