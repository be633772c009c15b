"""Import-side frictions of issue 37 (item 3) and item 4: ``--target-column``, thrust-model
identification (``data identify`` / ``import --thrust-model``), an explicit and recorded ``--smoother``,
the rate inferred from the timestamps, per-axis prediction RMSE, distinct model labels for references
and checkpoints, and ``train --model indi`` with any feature list."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ddbench import GRAVITY
from ddbench.cli import main
from ddbench.data.flightlog import FlightLog, load_logs
from ddbench.data.importers import import_log

DATA = Path("/work/shared/data")
CF = DATA / "crazyflie-flight.csv"
ULG = DATA / "px4-sitl-flight.ulg"

pytestmark = pytest.mark.skipif(not CF.is_file(), reason="shared/data logs not present")


def _cli(capsys, *args):
    """(exit code, stdout, stderr) of ``ddbench ARGS`` in this process."""
    code = 0
    try:
        main(list(args))
    except SystemExit as ex:
        code = ex.code or 0
    out = capsys.readouterr()
    return code, out.out, out.err


def _one_line_exit2(res, *needles):
    code, _, err = res
    msg = err.strip()
    assert code == 2, (code, err)
    assert "\n" not in msg and "Traceback" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


CF_ARGS = ("--format", "csv", "--mapping", "crazyflie", "--vehicle", "crazyflie")


# ---- 4. rate inferred from the timestamps ----------------------------------------------------------
def test_rate_defaults_to_the_logs_median_dt_and_an_explicit_rate_wins(capsys, tmp_path):
    dt = np.median(np.diff(pd.read_csv(CF)["timestamp"].to_numpy())) * 1e-3
    code, out, err = _cli(capsys, "data", "import", str(CF), *CF_ARGS, "--out", str(tmp_path / "a"), "--json")
    assert code == 0, err
    (log,) = load_logs(tmp_path / "a")
    assert log.meta["rate_hz"] == pytest.approx(1 / dt) and log.meta["rate_hz"] == pytest.approx(101.27, abs=0.01)
    assert log.meta["rate_source"].startswith("inferred") and "median dt" in log.meta["rate_source"]
    np.testing.assert_allclose(np.diff(log.t), dt, rtol=1e-9)
    assert json.loads(out)["flights"][0]["rate_source"].startswith("inferred")
    code, _, err = _cli(capsys, "data", "import", str(CF), *CF_ARGS, "--rate", "30", "--out", str(tmp_path / "b"))
    assert code == 0, err
    (log30,) = load_logs(tmp_path / "b")
    assert log30.meta["rate_hz"] == 30.0 and log30.meta["rate_source"] == "--rate"
    np.testing.assert_allclose(np.diff(log30.t), 1 / 30)
    _one_line_exit2(_cli(capsys, "data", "import", str(CF), *CF_ARGS, "--rate", "-5", "--out", str(tmp_path / "c")),
                    "--rate")
    # ULog: the local-position stream's rate (10.4 Hz in the SITL log)
    (px,) = import_log(ULG, "ulog", rate_hz=None)
    assert px.meta["rate_hz"] == pytest.approx(1 / 0.096, rel=1e-3)
    assert "vehicle_local_position" in px.meta["rate_source"]


# ---- 3. smoother explicit and recorded -------------------------------------------------------------
def test_smoother_is_chosen_listed_and_recorded(capsys, tmp_path):
    from ddbench.cli import SMOOTHER_HELP
    from ddbench.data.importers.derive import SMOOTHERS

    assert all(name in SMOOTHER_HELP for name in SMOOTHERS)      # --help lists every one
    (default,) = import_log(CF, "csv", vehicle="crazyflie", mapping="crazyflie")
    assert default.meta["smoother"] == "logged" and default.meta["smoother_source"] == "default"   # unchanged
    a_logged = default.vec("a")
    for name in ("kalman-rts", "savgol", "gradient"):
        code, _, err = _cli(capsys, "data", "import", str(CF), *CF_ARGS, "--rate", "30", "--smoother", name,
                            "--out", str(tmp_path / name))
        assert code == 0, err
        (log,) = load_logs(tmp_path / name)
        assert log.meta["smoother"] == name and log.meta["smoother_source"] == "--smoother"
        assert log.meta["a_source"].startswith("derived from velocity")
        # every smoother's p̈ tracks the Crazyflie's own estimate (to a fraction of a m/s²)
        rms = np.sqrt(np.mean((log.vec("a") - a_logged) ** 2, axis=0))
        assert (rms < 0.4).all(), (name, rms)
    assert load_logs(tmp_path / "savgol")[0].meta["smoother_params"]["window_samples"] % 2 == 1
    _one_line_exit2(_cli(capsys, "data", "import", str(CF), *CF_ARGS, "--smoother", "fancy",
                         "--out", str(tmp_path / "x")), "--smoother", "fancy", "kalman-rts", "savgol")
    assert not (tmp_path / "x").exists()
    # a mapping without acceleration columns cannot use "logged": one line naming the mapping
    mp = (Path(__file__).resolve().parents[2] / "ddbench/data/mappings/crazyflie.toml").read_text()
    start = mp.index("[acceleration]")
    (tmp_path / "noacc.toml").write_text(mp[:start] + mp[mp.index("[attitude]"):])
    _one_line_exit2(_cli(capsys, "data", "import", str(CF), "--format", "csv", "--mapping",
                         str(tmp_path / "noacc.toml"), "--vehicle", "crazyflie", "--smoother", "logged",
                         "--out", str(tmp_path / "y")), "noacc.toml", "kalman-rts")
    (d,) = import_log(CF, "csv", vehicle="crazyflie", mapping=tmp_path / "noacc.toml")
    assert d.meta["smoother"] == "kalman-rts" and d.meta["smoother_source"] == "default"   # today's default
    (px,) = import_log(ULG, "ulog", smoother="gradient")
    assert px.meta["smoother"] == "gradient" and px.meta["a_source"].startswith("derived")


# ---- 1. --target-column ----------------------------------------------------------------------------
def test_target_column_replaces_the_derived_residual(capsys, tmp_path):
    df = pd.read_csv(CF)
    f = np.array([0.01, -0.02, 0.03])                              # N, a constant external force
    df["load.x"], df["load.y"], df["load.z"] = f
    df["fa"] = "[0.01, -0.02, 0.03]"                               # the same as vector strings
    csv = tmp_path / "forces.csv"
    df.to_csv(csv, index=False)
    (derived,) = import_log(csv, "csv", vehicle="crazyflie", mapping="crazyflie", rate_hz=None)
    code, _, err = _cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column", "load",
                        "--out", str(tmp_path / "ext"))
    assert code == 0, err
    assert "logged target vs derived" in _cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column",
                                              "fa", "--out", str(tmp_path / "vs"))[1]
    (ext,) = load_logs(tmp_path / "ext")
    m_bar = ext.m_bar
    np.testing.assert_allclose(ext.vec("H"), np.tile([-0.01, 0.02, m_bar * GRAVITY - 0.03], (len(ext), 1)),
                               atol=1e-12)
    np.testing.assert_allclose(ext.vec("H_derived"), derived.vec("H"))     # the derived residual is kept
    assert ext.meta["target_columns"] == ["load.x", "load.y", "load.z"] and ext.meta["target_kind"] == "external"
    assert ext.meta["H_source"].startswith("logged column 'load'")
    diff = ext.vec("H") - derived.vec("H")
    assert ext.meta["target_vs_derived_rmse_n"]["z"] == pytest.approx(np.sqrt(np.mean(diff[:, 2] ** 2)))
    (vs,) = load_logs(tmp_path / "vs")
    np.testing.assert_allclose(vs.vec("H"), ext.vec("H"))
    (res,) = import_log(csv, "csv", vehicle="crazyflie", mapping="crazyflie", target_column="load.x,load.y,load.z",
                        target_kind="residual")
    np.testing.assert_allclose(res.vec("H"), np.tile(f, (len(res), 1)))
    # a column that is not there: one line naming the file and the column, exit 2, no folder left
    _one_line_exit2(_cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column", "thrust_meas",
                         "--out", str(tmp_path / "bad")), str(csv), "thrust_meas", "not found")
    assert not (tmp_path / "bad").exists()
    _one_line_exit2(_cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column", "load.x,nope,load.z",
                         "--out", str(tmp_path / "bad")), str(csv), "nope")
    _one_line_exit2(_cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column", "load.x",
                         "--out", str(tmp_path / "bad")), "load.x", "x, y, z")
    _one_line_exit2(_cli(capsys, "data", "import", str(csv), *CF_ARGS, "--target-column", "fa",
                         "--target-kind", "drag", "--out", str(tmp_path / "bad")), "--target-kind", "external")
    _one_line_exit2(_cli(capsys, "data", "import", str(ULG), "--format", "ulog", "--target-column", "fa",
                         "--out", str(tmp_path / "bad")), "--target-column", "csv/parquet")


# ---- 2. thrust-model identification ----------------------------------------------------------------
def test_identify_recovers_a_known_thrust_polynomial_by_least_squares(tmp_path):
    """Synthetic data from T = Σ f(σ_i), f = 0.3 σ² + 0.1 σ + 0.01: the fit recovers f, RMSE ≈ noise."""
    from ddbench.data.importers.thrust_id import identify

    rng = np.random.default_rng(0)
    n, m = 400, 0.05
    s = np.clip(0.5 + 0.15 * rng.standard_normal((n, 4)), 0.05, 1)
    coeffs = np.array([0.3, 0.1, 0.01])
    T = np.polyval(coeffs, s).sum(axis=1)
    noise = 0.002 * rng.standard_normal(n)
    # level attitude: b3 = z, so m (a_z + g) = T + noise
    a = np.zeros((n, 3))
    a[:, 2] = (T + noise) / m - GRAVITY
    z = np.zeros((n, 3))
    arr = dict(p=z, v=z, a=a, omega=z, u=np.c_[z[:, :2], T], u_prev=z, H=z, ref_p=z, ref_v=z, ref_a=z,
               q=np.tile([1.0, 0, 0, 0], (n, 1)), **{f"motor_{i}": s[:, i] for i in range(4)})
    log = FlightLog.from_arrays(np.arange(n) / 100, meta={"mass": m, "m_bar": m, "name": "syn"}, **arr)
    fit = identify([log], "poly", 2)
    np.testing.assert_allclose(fit.coeffs, coeffs, rtol=0.05, atol=2e-3)
    assert fit.fit["rmse_n"] == pytest.approx(0.002, rel=0.15) and fit.fit["r2"] > 0.99
    assert fit.fit["imported_thrust"]["rmse_n"] == pytest.approx(0.002, rel=0.15)   # u holds the true T
    kf = identify([log], "kf")
    assert kf.coeffs[1:] == [0.0, 0.0] and kf.fit["rmse_n"] > fit.fit["rmse_n"]
    path = fit.save(tmp_path / "t.json")
    from ddbench.data.importers.thrust_id import ThrustModel

    back = ThrustModel.load(path)
    np.testing.assert_allclose(back.thrust(s), fit.thrust(s))


def test_data_identify_on_real_logs_reports_fit_error_and_import_uses_it(capsys, tmp_path):
    model = tmp_path / "cf-thrust.json"
    code, out, err = _cli(capsys, "data", "identify", str(CF), *CF_ARGS, "--out", str(model), "--json")
    assert code == 0, err
    r = json.loads(out)
    assert r["form"] == "poly" and len(r["coeffs"]) == 3 and r["motors"] == 4
    assert 0 < r["fit"]["rmse_n"] < 0.02 and np.isfinite(r["fit"]["r2"])       # N, a 40 g vehicle
    # least squares beats (or ties) the public polynomial the mapping uses on the same samples
    assert r["fit"]["rmse_n"] <= r["fit"]["imported_thrust"]["rmse_n"] + 1e-12
    code, out, _ = _cli(capsys, "data", "identify", str(CF), *CF_ARGS)
    assert code == 0 and "RMSE" in out and "R²" in out
    code, _, err = _cli(capsys, "data", "import", str(CF), *CF_ARGS, "--thrust-model", str(model),
                        "--out", str(tmp_path / "imp"))
    assert code == 0, err
    (log,) = load_logs(tmp_path / "imp")
    assert log.meta["thrust_source"].startswith("identified thrust model")
    assert log.meta["thrust_model"]["file"] == str(model) and log.meta["thrust_model"]["fit"]["rmse_n"] == r["fit"]["rmse_n"]
    from ddbench.data.importers.thrust_id import measured_thrust, used_thrust

    y = measured_thrust(log, log.meta["mass"])
    assert np.sqrt(np.mean((used_thrust(log) - y) ** 2)) < r["fit"]["imported_thrust"]["rmse_n"]
    # the PX4 SITL log: actuator_motors, away from the ground
    code, out, err = _cli(capsys, "data", "identify", str(ULG), "--format", "ulog", "--min-height", "0.5", "--json")
    assert code == 0, err
    assert json.loads(out)["fit"]["r2"] > 0.95
    # bad input: one line, exit 2
    _one_line_exit2(_cli(capsys, "data", "identify", str(CF), *CF_ARGS, "--fit", "cubic"), "--fit", "poly", "kf")
    _one_line_exit2(_cli(capsys, "data", "identify", str(CF), *CF_ARGS, "--degree", "9"), "--degree")
    _one_line_exit2(_cli(capsys, "data", "identify", str(CF)), str(CF), "--format")
    (tmp_path / "bad.json").write_text('{"kind": "ddbench-thrust-model", "form": "poly", "coeffs": [], "motors": 4}')
    _one_line_exit2(_cli(capsys, "data", "import", str(CF), *CF_ARGS, "--thrust-model", str(tmp_path / "bad.json"),
                         "--out", str(tmp_path / "o")), "bad.json", "coeffs")


# ---- 5 and 6. per-axis prediction RMSE; distinct labels -------------------------------------------
def test_prediction_rmse_per_axis_and_distinct_labels(capsys, tmp_path):
    from ddbench.eval.prediction import evaluate_model, model_labels
    from ddbench.models.reference import NominalModel
    from ddbench.testing.synthetic import synthetic_logs

    logs = synthetic_logs(n_flights=3, steps=120, seed=0)
    for i, lg in enumerate(logs[:2]):
        lg.save(tmp_path / "train" / f"f{i}.parquet")
    logs[2].save(tmp_path / "test" / "f.parquet")
    from ddbench.data.dataset import SequenceDataset

    nom = NominalModel(horizon=4)
    nom.fit(SequenceDataset.from_logs(logs[:2], horizon=4, val_fraction=0.0))
    (row,) = evaluate_model(nom, logs[2:], n_samples=2)
    axes = np.array([row[f"pred_rmse_{a}"] for a in "xyz"])
    assert row["pred_rmse_n"] == pytest.approx(np.sqrt(np.sum(axes ** 2)))    # the 3-D norm, unchanged
    H = logs[2].vec("H")[20:len(logs[2]) - 3]                                    # the scored rows' H_t
    expect = np.sqrt(np.mean((np.array([0, 0, logs[2].m_bar * GRAVITY]) - H) ** 2, axis=0))
    np.testing.assert_allclose(axes, expect, rtol=1e-5)

    for d in ("a", "b"):                                   # a ridge checkpoint, twice, same folder name
        code, _, err = _cli(capsys, "train", "--model", "ridge", "--data", str(tmp_path / "train"), "--horizon", "4",
                            "--out", str(tmp_path / d / "ridge"))
        assert code == 0, err
    csv = tmp_path / "pred.csv"
    code, out, err = _cli(capsys, "eval", "prediction", "--models", str(tmp_path / "a" / "ridge"),
                          str(tmp_path / "b" / "ridge"), "--data", str(tmp_path / "test"), "--samples", "2",
                          "--out", str(csv))
    assert code == 0, err
    assert "RMSE x/y/z" in out.splitlines()[0]
    df = pd.read_csv(csv)
    assert {"pred_rmse_n", "pred_rmse_x", "pred_rmse_y", "pred_rmse_z"} <= set(df.columns)
    labels = df.drop_duplicates("checkpoint").set_index("checkpoint")
    assert set(labels["model"]) == {"ckpt:a/ridge", "ckpt:b/ridge", "nominal", "indi", "ridge"}
    assert labels["model"].is_unique
    assert (labels.loc[labels["kind"] == "reference", "model"] == labels.loc[labels["kind"] == "reference",
                                                                             "model_name"]).all()
    assert set(labels.loc[labels["kind"] == "checkpoint", "model_name"]) == {"ridge"}
    assert model_labels(["runs/x/ddpm", "reference:ridge"]) == {"runs/x/ddpm": "ckpt:ddpm", "reference:ridge": "ridge"}


# ---- 7 (item 4). train --model indi with any feature list ---------------------------------------------
def test_train_indi_with_any_feature_list_works_or_names_the_valid_features(capsys, tmp_path):
    (log,) = import_log(CF, "csv", vehicle="crazyflie", mapping="crazyflie")
    log.save(tmp_path / "cf" / "f.parquet")
    res = _cli(capsys, "train", "--model", "indi", "--features", "v,q,motor", "--data", str(tmp_path / "cf"),
               "--out", str(tmp_path / "i1"))
    _one_line_exit2(res, "--features v,q,motor", "indi", "a", "u_prev", "valid features: p, v, a, u_prev, q, omega, motor")
    assert not (tmp_path / "i1").exists()
    code, out, err = _cli(capsys, "train", "--model", "indi", "--data", str(tmp_path / "cf"), "--json",
                          "--out", str(tmp_path / "i2"))
    assert code == 0, err
    base = json.loads(out)["val_rmse_n"]
    # the same two features in another order, with others and a history: the same predictions
    code, out, err = _cli(capsys, "train", "--model", "indi", "--features", "q,u_prev,motor,a", "--history", "2",
                          "--data", str(tmp_path / "cf"), "--json", "--out", str(tmp_path / "i3"))
    assert code == 0, err
    assert json.loads(out)["val_rmse_n"] == pytest.approx(base, rel=1e-6)
    _one_line_exit2(_cli(capsys, "train", "--model", "indi", "--features", "v,bogus", "--data", str(tmp_path / "cf"),
                         "--out", str(tmp_path / "i4")), "bogus", "p, v, a, u_prev")
