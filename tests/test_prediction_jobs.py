"""`eval matrix` scores every trained model's predictions as one executor job per model: the
prediction table does not depend on how many workers scored it (each flight's draws are seeded)."""

from __future__ import annotations

import pandas as pd

from ddbench.eval.matrix import run_matrix
from ddbench.eval.task import load_task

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
