"""Online last-layer adaptation of any model (issue 38 item 3): ``adapt = "rls" | "kalman"``.

A model trained in still air meets an 8.5 m/s stream it never saw; adapted online, its prediction error
there falls by at least half within 5 s of entering the stream, and the adapted DM-AC tracks better — over
its output (any model) and over its own last layer (``adapt_basis = "features"``: ridge, SN-DNN, GPT, and
the DDPM through its linear head).
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from clirun import run_in_process

from ddbench import registry
from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.errors import ConfigError, UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.eval.task import load_task
from ddbench.models.base import construct
from ddbench.models.linear_head import LinearHead
from ddbench.models.online import LastLayerAdapter, OnlineAdaptedModel
from ddbench.models.reference import RidgeModel

F8 = {"type": "figure-8", "amplitude": [1.0, 0.5], "period": 5.0, "loops": 2}
ENTRY = 4.0                    # s: the stream starts here
STREAM = {"type": "step", "times": [0.0, ENTRY], "values": [[0.0, 0.0, 0.0], [-8.5, 0.0, 0.0]]}


@pytest.fixture(scope="module")
def still_air_logs():
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", rate_hz=50.0)
    return fly(spec, PIDController(), None, [0, 1, 2]).logs


@pytest.fixture(scope="module")
def still_air_ridge(still_air_logs):
    model = RidgeModel(horizon=4)
    model.fit(SequenceDataset.from_logs(still_air_logs, horizon=4, val_fraction=0.0))
    return model


def _still_air_model(logs, name: str, linear_head: bool, horizon: int = 4):
    model = construct(registry.models.get(name), name, horizon=horizon, preset="tiny")
    model = LinearHead(model) if linear_head else model
    model.fit(SequenceDataset.from_logs(logs, horizon=horizon, val_fraction=0.0))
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


@pytest.mark.parametrize("name, linear_head, horizon",
                         [("ridge", False, 4), ("sn-dnn", True, 4), ("ddpm", True, 4)])
def test_adapting_the_models_own_last_layer_halves_the_error_within_5_s(still_air_logs, name, linear_head, horizon):
    model = _still_air_model(still_air_logs, name, linear_head, horizon)
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", wind="stream",
                      wind_spec=STREAM, rate_hz=50.0)
    plain = fly(spec, build_controller("ac", has_model=True), model, [7])
    adapted = fly(spec, build_controller("ac", has_model=True),
                  OnlineAdaptedModel(model, "rls", 1 / 50.0, 2.6, basis="features"), [7])
    assert not plain.metrics[0]["crashed"]
    e_plain, e_adapt = _pred_err(plain.logs[0], ENTRY + 5.0), _pred_err(adapted.logs[0], ENTRY + 5.0)
    assert e_adapt <= 0.5 * e_plain, (e_adapt, e_plain)
    assert adapted.metrics[0]["rmse_m"] < plain.metrics[0]["rmse_m"]
    assert not adapted.metrics[0]["crashed"]


@pytest.mark.parametrize("name, linear_head", [("ridge", False), ("sn-dnn", False), ("gpt", False),
                                               ("sn-dnn", True)])
def test_a_feature_layer_reproduces_the_first_step_it_is_linear_in(still_air_logs, name, linear_head):
    model = _still_air_model(still_air_logs, name, linear_head, horizon=2)
    ctx = SequenceDataset.from_logs(still_air_logs[:1], horizon=2, val_fraction=0.0).train.context()
    phi, W = model.feature_layer(ctx)
    assert phi.shape == (ctx.batch, W.shape[0]) and W.shape[1] == 3 and np.all(phi[:, -1] == 1.0)
    assert np.allclose(phi @ W, model.predict(ctx)[:, 0], atol=1e-4 * 25.0)     # float32 networks, |H| ≈ 25 N


def test_features_on_a_model_without_a_feature_layer_is_one_line(tmp_path):
    ddpm = construct(registry.models.get("ddpm"), "ddpm", horizon=4, preset="tiny")
    with pytest.raises(UserError, match="exposes no feature layer"):
        OnlineAdaptedModel(ddpm, "rls", 0.02, 2.6, basis="features")
    with pytest.raises(UserError, match="unknown basis"):
        OnlineAdaptedModel(RidgeModel(), "rls", 0.02, 2.6, basis="hidden")
    task = tmp_path / "t.toml"
    body = """
        name = "t"
        table = "generic"
        reference_method = "A"
        [models.ddpm]
        [methods]
        "A" = {{ controller = "ac", model = "ddpm", {method} }}
        [[matrix]]
        trajectories = ["hover"]
        """
    task.write_text(textwrap.dedent(body.format(method='adapt_basis = "features"')))
    with pytest.raises(ConfigError, match=r"methods\.A\.adapt_basis: nothing is adapted"):
        load_task(task)
    task.write_text(textwrap.dedent(body.format(method='adapt = "rls", adapt_basis = "features"')))
    r = run_in_process("eval", "matrix", str(task), "--out",
                        str(tmp_path / "o"))
    assert r.returncode == 2 and "methods.A.adapt_basis" in r.stderr and "exposes no feature layer" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_the_adapter_restarts_with_each_flight(still_air_ridge):
    wrapped = OnlineAdaptedModel(still_air_ridge, "rls", 1 / 50.0, 2.6)
    spec = FlightSpec(trajectory="f8", trajectory_spec=F8, vehicle="windtunnel-quad", wind="stream",
                      wind_spec=STREAM, rate_hz=50.0)
    a = fly(spec, build_controller("ac", has_model=True), wrapped, [3]).logs[0]
    b = fly(spec, build_controller("ac", has_model=True), wrapped, [3]).logs[0]     # the same flight again
    assert np.array_equal(a.vec("h_hat"), b.vec("h_hat"))


def test_bad_adaptation_input_is_one_line(tmp_path):
    with pytest.raises(UserError, match="unknown gain"):
        LastLayerAdapter("rls", 1, np.zeros((4, 3)), 0.02, bogus=1.0)
    r = run_in_process("fly", "--adapt", "lms")
    assert r.returncode == 2 and "--adapt" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_in_process("fly", "--adapt", "rls")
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
    r = run_in_process("eval", "matrix", str(task), "--out", str(tmp_path / "o"))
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
    r = run_in_process("eval", "matrix", str(task), "--adapt", "kalman",
                        "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    import json

    import pandas as pd

    saved = json.loads((tmp_path / "o" / "task.json").read_text())
    assert saved["methods"]["N"]["adapt"] == "kalman" and saved["methods"]["P"]["adapt"] == "none"
    rec = pd.read_parquet(tmp_path / "o" / "records.parquet")
    assert set(rec.loc[rec.method == "N", "adapt"]) == {"kalman"}
