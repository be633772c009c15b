"""Issue 39: cache keys are content hashes (training flights' digest, config, code) — a cache copied to
another path is reused: nothing is collected or trained again, and the records are the same."""

from __future__ import annotations

import shutil
import textwrap

import pandas as pd

TASK = """
name = "portable"
trials = 1
seed = 2
save_flights = 0
[training]
collect = "spec.toml"
horizon = 4
[models.ridge]
[methods]
"Ridge-AC" = { controller = "ac", model = "ridge" }
[[matrix]]
trajectories = ["hover"]
duration = 1.0
"""


def test_a_copied_cache_is_reused_without_retraining(tmp_path, monkeypatch):
    from ddbench import train
    from ddbench.eval.matrix import run_matrix

    (tmp_path / "spec.toml").write_text('trajectories = ["line-xy"]\nspeeds = [0.8]\nhold = 0.0\n')
    task = tmp_path / "task.toml"
    task.write_text(textwrap.dedent(TASK))
    first: list[str] = []
    run_matrix(str(task), tmp_path / "a", workers=1, cache=tmp_path / "cache-a", log=first.append)
    assert any(m.startswith("collected") for m in first) and any(m.startswith("trained") for m in first), first

    shutil.copytree(tmp_path / "cache-a", tmp_path / "elsewhere" / "cache-b")
    shutil.rmtree(tmp_path / "cache-a")                  # nothing may point back at the old location

    def no_training(*a, **k):
        raise AssertionError("retrained a model whose cache entry was copied")

    monkeypatch.setattr(train, "train_model", no_training)
    second: list[str] = []
    run_matrix(str(task), tmp_path / "b", workers=1, cache=tmp_path / "elsewhere" / "cache-b", log=second.append)
    assert not [m for m in second if m.startswith(("collected", "trained"))], second
    cols = ["cell_id", "trial", "seed", "rmse_m", "config_hash"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "a" / "records.parquet")[cols],
                                  pd.read_parquet(tmp_path / "b" / "records.parquet")[cols])
