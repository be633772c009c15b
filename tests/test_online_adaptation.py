"""Online last-layer adaptation of any model (issue 38 item 3): ``adapt = "rls" | "kalman"``.

A ridge model trained in still air meets an 8.5 m/s stream it never saw; adapted online, its prediction
error there falls by at least half within 5 s of entering the stream, and the adapted DM-AC tracks better.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.models.online import LastLayerAdapter, OnlineAdaptedModel
from ddbench.models.reference import RidgeModel

F8 = {"type": "figure-8", "amplitude": [1.0, 0.5], "period": 5.0, "loops": 2}
ENTRY = 4.0                    # s: the stream starts here
STREAM = {"type": "step", "times": [0.0, ENTRY], "values": [[0.0, 0.0, 0.0], [-8.5, 0.0, 0.0]]}


@pytest.fixture(scope="module")
def still_air_ridge():
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", rate_hz=50.0)
    logs = fly(spec, PIDController(), None, [0, 1, 2]).logs
    model = RidgeModel(horizon=4)
    model.fit(SequenceDataset.from_logs(logs, horizon=4, val_fraction=0.0))
    return model


def _pred_err(log, t0):
    keep = log.t >= t0
    return float(np.mean(np.linalg.norm(log.vec("h_hat")[keep] - log.vec("H")[keep], axis=1)))


@pytest.mark.parametrize("kind", ["rls", "kalman"])
def test_adaptation_halves_the_error_within_5_s_of_entering_an_unseen_stream(still_air_ridge, kind):
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", wind="stream",
                      wind_spec=STREAM, rate_hz=50.0)
    plain = fly(spec, build_controller("ac", has_model=True), still_air_ridge, [7])
    adapted = fly(spec, build_controller("ac", has_model=True),
                  OnlineAdaptedModel(still_air_ridge, kind, 1 / 50.0, 2.6), [7])
    e_plain, e_adapt = _pred_err(plain.logs[0], ENTRY + 5.0), _pred_err(adapted.logs[0], ENTRY + 5.0)
    assert e_adapt <= 0.5 * e_plain, (e_adapt, e_plain)
    assert adapted.metrics[0]["rmse_m"] < plain.metrics[0]["rmse_m"]
    assert not adapted.metrics[0]["crashed"]


def test_the_adapter_restarts_with_each_flight(still_air_ridge):
    wrapped = OnlineAdaptedModel(still_air_ridge, "rls", 1 / 50.0, 2.6)
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", wind="stream",
                      wind_spec=STREAM, rate_hz=50.0)
    a = fly(spec, build_controller("ac", has_model=True), wrapped, [3]).logs[0]
    b = fly(spec, build_controller("ac", has_model=True), wrapped, [3]).logs[0]     # the same flight again
    assert np.array_equal(a.vec("h_hat"), b.vec("h_hat"))


def test_bad_adaptation_input_is_one_line(tmp_path):
    with pytest.raises(UserError, match="unknown gain"):
        LastLayerAdapter("rls", 1, 25.0, 0.02, bogus=1.0)
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "fly", "--adapt", "lms"], capture_output=True, text=True)
    assert r.returncode == 2 and "--adapt" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "fly", "--adapt", "rls"], capture_output=True, text=True)
    assert r.returncode == 2 and "needs a model" in r.stderr
    task = tmp_path / "t.toml"
    task.write_text(textwrap.dedent("""
        name = "t"
        table = "generic"
        reference_method = "A"
        [methods]
        "A" = { controller = "ac", adapt = "rls" }
        [[matrix]]
        trajectories = ["hover"]
        """))
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "methods.A.adapt" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_eval_matrix_adapt_overrides_every_model_method(tmp_path):
    task = tmp_path / "t.toml"
    task.write_text(textwrap.dedent("""
        name = "adapt-override"
        table = "generic"
        reference_method = "N"
        trials = 1
        save_flights = 0
        [training]
        collect = "quick-train"
        [models.nominal]
        [methods]
        "N" = { controller = "ac", model = "nominal" }
        "P" = { controller = "pid" }
        [[matrix]]
        trajectories = ["hover"]
        duration = 3.0
        """))
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--adapt", "kalman",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import json

    import pandas as pd

    saved = json.loads((tmp_path / "o" / "task.json").read_text())
    assert saved["methods"]["N"]["adapt"] == "kalman" and saved["methods"]["P"]["adapt"] == "none"
    rec = pd.read_parquet(tmp_path / "o" / "records.parquet")
    assert set(rec.loc[rec.method == "N", "adapt"]) == {"kalman"}
