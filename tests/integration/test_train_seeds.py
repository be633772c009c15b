"""Replicated protocol: a task's train_seeds train every seed-dependent model once per seed, the
records carry train_seed, deterministic methods stand for every seed, and the tables resample seeds."""

from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd
import pytest

from ddbench.data.collect import CollectSpec, collect
from ddbench.eval.matrix import run_matrix
from ddbench.eval.task import TaskConfig, load_task
from ddbench.report.tables import build_tables

TASK = """
name = "seeds"
table = "generic"
reference_method = "DNN-AC"
trials = 2
seed = 1
train_seeds = [0, 7]
save_flights = 0
[training]
dataset = "DATA"
horizon = 4
[models.sn-dnn]
preset = "tiny"
config = { steps = 150 }
[models.ridge]
[methods]
"PID" = { controller = "pid" }
"DNN-AC" = { controller = "ac", model = "sn-dnn" }
"Ridge-AC" = { controller = "ac", model = "ridge" }
[[matrix]]
trajectories = ["hover"]
duration = 2.0
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seeds")
    # two short PID flights: a residual with the weight in it, so that the AC law can hover on it
    collect(CollectSpec(trajectories=["line-xy", "circle-xy"], speeds=[0.8], hold=0.0), tmp / "data")
    task = tmp / "task.toml"
    task.write_text(textwrap.dedent(TASK).replace("DATA", str(tmp / "data")))
    out = tmp / "run"
    run_matrix(load_task(task), out, workers=1, cache=tmp / "cache")
    return out, pd.read_parquet(out / "records.parquet")


def test_learned_model_trained_and_flown_once_per_seed(run):
    _, df = run
    dnn = df[df.method == "DNN-AC"]
    assert sorted(dnn.train_seed.unique()) == [0, 7] and dnn.cell_id.nunique() == 2
    assert not dnn.train_seed_shared.any()
    a, b = (dnn[dnn.train_seed == s].sort_values("trial").rmse_m.to_numpy() for s in (0, 7))
    assert not np.allclose(a, b)                  # two trainings, two models
    # the same trial seeds under every training seed: trials pair across seeds
    assert (dnn[dnn.train_seed == 0].sort_values("trial").seed.to_numpy()
            == dnn[dnn.train_seed == 7].sort_values("trial").seed.to_numpy()).all()


def test_deterministic_methods_fly_once_and_stand_for_every_seed(run):
    _, df = run
    for m in ("PID", "Ridge-AC"):
        g = df[df.method == m]
        assert g.cell_id.nunique() == 1 and g.train_seed_shared.all()
        assert sorted(g.train_seed.unique()) == [0, 7]
        assert (g[g.train_seed == 0].sort_values("trial").rmse_m.to_numpy()
                == g[g.train_seed == 7].sort_values("trial").rmse_m.to_numpy()).all()


def test_tables_report_two_seeds_and_holm(run):
    out, _ = run
    (track, *_rest) = build_tables(out)
    # a seed-dependent row resamples its two seeds; a row flown once is over the trials of one copy
    dnn = track.cells[("DNN-AC", track.columns[0].key)]
    assert dnn.n_seeds == 2 and dnn.n == 4 and not dnn.shared and track.seeded
    pid = track.cells[("PID", track.columns[0].key)]
    assert pid.shared and pid.n == 2 and pid.n_seeds == 1 and pid.total == 2
    assert any("Holm" in n for n in track.footnotes) and any("two-level" in n for n in track.footnotes)


def test_train_seeds_count_and_empty_list():
    base = {"name": "x", "methods": {"PID": {"controller": "pid"}}, "matrix": [{"trajectories": ["hover"]}]}
    assert TaskConfig(**base, train_seeds=3).train_seeds == [0, 1, 2]
    with pytest.raises(ValueError):
        TaskConfig(**base, train_seeds=[])
    with pytest.raises(ValueError):
        TaskConfig(**base, train_seeds=[1, 1])
