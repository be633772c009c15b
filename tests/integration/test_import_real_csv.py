"""A real-log style CSV (vectors as "[a, b, c]" strings, no acceleration column, a mass given on the
command line, no vehicle file) made from a simulated flight, so the truth is known; imported, then
trained on. Also: the derived-acceleration smoother on its own, the residual alignment option and
the validation split of a few flights."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from ddbench import GRAVITY
from ddbench.cli import main
from ddbench.data.dataset import SequenceDataset
from ddbench.data.features import FeatureSpec
from ddbench.data.flightlog import load_logs
from ddbench.data.importers import import_log
from ddbench.data.importers.derive import acceleration_from_velocity
from ddbench.errors import DataError, UserError

MAPPING = """
description = "test: vectors in strings, no acceleration column"
frame = "enu"
[time]
column = "time_ms"
unit = "ms"
[position]
columns = ["pos[0]", "pos[1]", "pos[2]"]
[velocity]
columns = ["vel[0]", "vel[1]", "vel[2]"]
[attitude]
kind = "quaternion"
columns = ["quat[0]", "quat[1]", "quat[2]", "quat[3]"]
[angular_rate]
columns = ["gyro[0]", "gyro[1]", "gyro[2]"]
[thrust]
kind = "newtons"
columns = ["rotor_thrust[0]", "rotor_thrust[1]", "rotor_thrust[2]", "rotor_thrust[3]"]
[motor]
columns = ["rotor_thrust[0]", "rotor_thrust[1]", "rotor_thrust[2]", "rotor_thrust[3]"]
"""

V_NOISE = 0.01      # m/s, added to the true velocity in the CSV


def _cli(capsys, *args):
    """(exit code, stdout, stderr) of ``ddbench ARGS`` in this process (main returns on success)."""
    code = 0
    try:
        main(list(args))
    except SystemExit as ex:
        code = ex.code or 0
    out = capsys.readouterr()
    return code, out.out, out.err


def _vec(a: np.ndarray) -> list[str]:
    return ["[" + ", ".join(f"{x:.9g}" for x in row) + "]" for row in a]


@pytest.fixture(scope="module")
def sim_csv(tmp_path_factory):
    """One 30 Hz PID flight of the simulator written as a vector-string CSV; returns (dir, truth)."""
    from ddbench.eval.closed_loop import FlightSpec, fly
    from ddbench.eval.matrix import build_controller

    d = tmp_path_factory.mktemp("realcsv")
    res = fly(FlightSpec(trajectory="circle-xy", speed=1.0, scenario="ideal"), build_controller("pid", "paper"), None, [3])
    log = res.logs[0]
    rng = np.random.default_rng(0)
    p, v, q, om, u = (log.vec("true_p"), log.vec("true_v"), log.q, log.vec("omega"), log.vec("u"))
    T = np.linalg.norm(u, axis=1)
    # the simulator's outer ticks fall on its 2 ms physics steps (34, 66, 100 ms …); stamp the rows on
    # the exact 30 Hz grid so that grid row k is source row k
    df = pd.DataFrame({"time_ms": np.round(np.arange(len(log)) * 1000.0 / 30.0, 3), "pos": _vec(p),
                       "vel": _vec(v + V_NOISE * rng.standard_normal(v.shape)), "quat": _vec(q),
                       "gyro": _vec(om), "rotor_thrust": _vec(np.repeat(T[:, None] / 4, 4, axis=1)),
                       "note": "x"})
    df.to_csv(d / "flight.csv", index=False)
    (d / "map.toml").write_text(MAPPING)
    mass = float(log.df["mass"].iloc[0])
    return d, log, mass


def test_vector_csv_without_acceleration_imports_with_given_mass(sim_csv, capsys, tmp_path):
    d, truth, mass = sim_csv
    code, _, err = _cli(capsys, "data", "import", str(d / "flight.csv"), "--format", "csv", "--mapping",
                        str(d / "map.toml"), "--mass", str(mass), "--rate", "30", "--out", str(tmp_path / "logs"),
                        "--json")   # --rate: the grid is the exact 30 Hz one (inferred, ms stamps give 30.0003 Hz)
    assert code == 0, err
    (log,) = load_logs(tmp_path / "logs")
    assert log.meta["mass"] == mass and log.m_bar == mass and log.meta["mass_source"] == "--mass"
    assert log.meta["vehicle"] is None and "derived from velocity" in log.meta["a_source"]
    n = min(len(log), len(truth))
    np.testing.assert_allclose(log.vec("p")[:n], truth.vec("true_p")[:n], atol=1e-6)
    # the smoother's a_t against the period-mean truth: compare at mid-periods (truth row k is the
    # mean over (t_{k-1}, t_k]) and away from the two ends
    a_hat = log.vec("a")[:n]
    a_mid = 0.5 * (a_hat[:-1] + a_hat[1:])
    err = a_mid[5:-5] - truth.vec("true_a")[1:n][5:-5]
    a_rms = float(np.sqrt(np.mean(err**2)))
    assert a_rms < 0.15, a_rms                  # m/s² (measured 0.094), 30 Hz velocity with 0.01 m/s noise
    # H_t = u_t - m a_{t+1}: against the same H made from the true acceleration
    H_true = truth.vec("u")[:n - 1] - mass * truth.vec("true_a")[1:n]
    h_err = log.vec("H")[:n - 1][5:-5] - H_true[5:-5]
    assert np.sqrt(np.mean(h_err**2)) < 0.2 * mass, np.sqrt(np.mean(h_err**2))
    assert abs(log.vec("H")[:, 2].mean() - mass * GRAVITY) < 0.05 * mass * GRAVITY


def test_trained_on_the_imported_flight_with_v_q_motor_all_of_it_in_training(sim_csv, capsys, tmp_path):
    d, _, mass = sim_csv
    logs = import_log(d / "flight.csv", "csv", mapping=d / "map.toml", mass=mass)
    np.testing.assert_allclose(logs[0].df[[f"motor_{i}" for i in range(4)]].sum(axis=1),
                               np.linalg.norm(logs[0].vec("u"), axis=1), rtol=1e-9)
    logs[0].save(tmp_path / "logs" / "flight.parquet")
    code, out, err = _cli(capsys, "train", "--model", "sn-dnn", "--data", str(tmp_path / "logs"), "--out",
                          str(tmp_path / "nn"), "--horizon", "4", "--set", "steps=300", "--features", "v,q,motor",
                          "--json")
    assert code == 0, err
    res = json.loads(out)
    meta = json.loads((tmp_path / "nn" / "model.json").read_text())
    assert meta["features"] == {"names": ["v", "q", "motor"], "history": 0} and meta["cond_dim"] == 11
    prov = meta["provenance"]
    assert prov["dataset"]["val_split"] == "by-time" and prov["dataset"]["requested"] == "auto"
    assert prov["dataset"]["train_windows"] > 0 and prov["dataset"]["val_windows"] > 0
    # scored by `eval prediction` on its own features; a closed-loop flight refuses it in one line
    code, out, err = _cli(capsys, "eval", "prediction", "--models", str(tmp_path / "nn"), "--data",
                          str(tmp_path / "logs"), "--samples", "2", "--json")
    assert code == 0, err
    assert np.isfinite(json.loads(out)["models"][str(tmp_path / "nn")]["pred_rmse_n"])
    code, _, err = _cli(capsys, "fly", "--controller", "ac", "--model", "sn-dnn", "--checkpoint", str(tmp_path / "nn"),
                        "--duration", "1")
    assert code == 2 and "features" in err and len(err.strip().splitlines()) == 1, err
    # the held-out end of the flight: the network beats predicting the training mean there
    ds = SequenceDataset.from_logs(logs, horizon=4, context=20, features=FeatureSpec(("v", "q", "motor")))
    # (val_rmse_n is the norm over the three axes, as eval prediction's pred_rmse_n: the same here)
    base = np.sqrt(np.mean(np.sum((ds.val.target[:, 0] - ds.train.target[:, 0].mean(0)) ** 2, axis=1)))
    assert res["val_rmse_n"] < base, (res["val_rmse_n"], base)


def test_smoother_recovers_known_acceleration_from_noisy_velocity():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 10.0, 0.01) + rng.uniform(-1e-3, 1e-3, 1000)       # ≈ 100 Hz, jittered
    w = 2 * np.pi * 1.0
    a = 2.0 * np.stack([np.sin(w * t), np.cos(w * t), 0 * t], 1)        # 2 m/s², 1 Hz
    v = 2.0 / w * np.stack([-np.cos(w * t), np.sin(w * t), 0 * t], 1)
    vn = v + 0.05 * rng.standard_normal(v.shape)
    a_hat = acceleration_from_velocity(t, vn)                           # documented defaults
    rms = np.sqrt(np.mean((a_hat - a)[50:-50] ** 2, axis=0))
    assert np.all(rms < 0.25), rms
    fd = np.sqrt(np.mean((np.gradient(vn[:, 0], t) - a[:, 0]) ** 2))
    assert fd > 10 * rms.max()                                          # finite differences: noise × √2/dt
    with pytest.raises(DataError, match="velocity_std"):
        acceleration_from_velocity(t, vn, velocity_std=0.0)


def test_alignment_option_and_mass_rules(sim_csv, tmp_path):
    d, _, mass = sim_csv
    (nxt,) = import_log(d / "flight.csv", "csv", mapping=d / "map.toml", m_bar=mass)
    (same,) = import_log(d / "flight.csv", "csv", mapping=d / "map.toml", m_bar=mass, align="same")
    u, a = nxt.vec("u"), nxt.vec("a")
    np.testing.assert_allclose(nxt.vec("H")[:-1], u[:-1] - mass * a[1:])
    np.testing.assert_allclose(same.vec("H"), u - mass * a)
    assert same.meta["align"] == "same" and nxt.meta["align"] == "next"
    # --m-bar alone: the log's mass is that m_bar, not some vehicle's
    assert nxt.meta["mass"] == mass and nxt.meta["mass_source"].startswith("--m-bar")
    # the mapping's own mass and align
    (d / "map2.toml").write_text(f'mass = {mass}\nalign = "same"\n' + MAPPING)
    (m2,) = import_log(d / "flight.csv", "csv", mapping=d / "map2.toml")
    assert m2.meta["mass"] == mass and m2.meta["align"] == "same" and m2.meta["mass_source"].startswith("mapping")
    with pytest.raises(UserError, match="no vehicle mass"):
        import_log(d / "flight.csv", "csv", mapping=d / "map.toml")
    with pytest.raises(UserError, match="--align"):
        import_log(d / "flight.csv", "csv", mapping=d / "map.toml", mass=mass, align="previous")


def test_bad_vector_cells_name_the_column_and_row(tmp_path, sim_csv):
    d, _, mass = sim_csv
    df = pd.read_csv(d / "flight.csv")
    df.loc[7, "vel"] = "[1.0, 2.0]"
    df.to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataError, match=r"'vel'.*row 7.*2 elements"):
        import_log(tmp_path / "bad.csv", "csv", mapping=d / "map.toml", mass=mass)


def test_val_split_never_drops_a_whole_flight_below_five(tmp_path):
    from synthetic import synthetic_logs

    logs = synthetic_logs(n_flights=3, steps=100, seed=2)
    ds = SequenceDataset.from_logs(logs, horizon=8, context=4)             # auto
    assert ds.split["val_split"] == "by-time"
    assert set(ds.train.flight.tolist()) == {0, 1, 2} and set(ds.val.flight.tolist()) == {0, 1, 2}
    for f in range(3):               # train windows end before the cut, validation ones start after it
        tr_end = (ds.train.step[ds.train.flight == f] + 8).max()
        assert tr_end <= ds.val.step[ds.val.flight == f].min() == 80
    by_flight = SequenceDataset.from_logs(logs, horizon=8, context=4, val_split="by-flight", val_fraction=0.34)
    assert len(set(by_flight.train.flight.tolist())) == 2
    many = SequenceDataset.from_logs(synthetic_logs(n_flights=5, steps=60, seed=2), horizon=8, context=4)
    assert many.split["val_split"] == "by-flight"
    frac = SequenceDataset.from_logs(logs, horizon=8, context=4, val_split="fraction", val_fraction=0.25)
    assert len(frac.val) == round(0.25 * 3 * (100 - 8 + 1))
    with pytest.raises(UserError, match="val_split"):
        SequenceDataset.from_logs(logs, horizon=8, val_split="by-moon")
