"""Reference residual models (nominal, indi, ridge, oracle), their rows in eval prediction, and the
discrimination verdict of the reports."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from clirun import run_in_process
from sklearn.linear_model import Ridge
from synthetic import synthetic_dataset
from test_import import CF  # the shared Crazyflie log, found beside the checkout
from typer.testing import CliRunner

from ddbench.cli import app
from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.data.importers import import_to_dir
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.models.reference import IndiModel, NominalModel, OracleModel, RidgeModel
from ddbench.report.tables import tracking_table
from ddbench.report.verdict import DISCRIMINATES, DOES_NOT, NO_VERDICT, table_verdicts


@pytest.fixture(scope="module")
def pid_flight():
    """A 4 s PID flight on a short path, with the simulator's truth."""
    res = fly(FlightSpec(trajectory="line-xy", speed=0.5, hold=0.0), PIDController(), None, [3])
    return res.logs[0]


@pytest.fixture(scope="module")
def oracle_flight(pid_flight, tmp_path_factory):
    """An Oracle-AC hover: the AC law fed the simulator's true residual."""
    oracle = OracleModel(horizon=4)
    oracle.fit(SequenceDataset.from_logs([pid_flight], horizon=4, val_fraction=0.0))
    ctrl = build_controller("ac", has_model=True)
    return fly(FlightSpec(trajectory="hover", duration=4.0, hold=0.0), ctrl, oracle, [5]).logs[0]


def test_indi_is_previous_command_minus_nominal_mass_times_acceleration(pid_flight):
    ds = SequenceDataset.from_logs([pid_flight], horizon=8, val_fraction=0.0)
    m = IndiModel(horizon=8)
    m.fit(ds)
    assert m.m_bar == pid_flight.m_bar
    pred = m.predict(ds.train.context())
    rows = ds.train.step
    expect = pid_flight.vec("u_prev")[rows] - pid_flight.m_bar * pid_flight.vec("a")[rows]
    np.testing.assert_allclose(pred[:, 0], expect, rtol=0, atol=1e-5)      # float32 windows
    np.testing.assert_array_equal(pred[:, 0], pred[:, -1])                  # held over the horizon


def test_nominal_is_the_nominal_weight(pid_flight):
    ds = SequenceDataset.from_logs([pid_flight], horizon=4, val_fraction=0.0)
    m = NominalModel(horizon=4)
    m.fit(ds)
    p = m.predict(ds.train.context(slice(0, 3)))
    np.testing.assert_allclose(p[..., 2], pid_flight.m_bar * 9.81)
    np.testing.assert_array_equal(p[..., :2], 0.0)


def test_ridge_matches_scikit_learn_on_the_same_arrays():
    data = synthetic_dataset(n_flights=6, steps=200, horizon=4, context=0, seed=1)
    m = RidgeModel(horizon=4)
    rep = m.fit(data)
    assert rep.extra["alpha"] == m.alpha
    X = m.design(data.train.cond)          # standardised; u_prev = 0 (first steps) at its mean
    Y = data.norm.H(data.train.target.astype(float)).reshape(len(X), -1)
    sk = Ridge(alpha=m.alpha).fit(X, Y)
    Xv = data.val.cond.astype(float)
    want = data.norm.H_inv(sk.predict(m.design(Xv)).reshape(len(Xv), 4, 3))
    first = data.train.step == 0
    assert first.any() and np.all(X[first][:, 9:12] == 0)
    np.testing.assert_allclose(m.predict(data.val.context()), want, rtol=1e-9, atol=1e-9)
    # the chosen alpha is the cross-validated minimum
    cv = rep.extra["cv_mse"]
    assert float(min(cv, key=cv.get)) == m.alpha


def test_oracle_residual_is_the_command_minus_nominal_mass_times_true_acceleration(oracle_flight):
    lg = oracle_flight
    # the oracle's residual: paper eq. 3 with the true acceleration
    np.testing.assert_allclose(lg.vec("H_oracle"), lg.vec("u") - lg.m_bar * lg.vec("true_a"), rtol=0, atol=1e-9)
    # the simulator's force terms add up (m p̈ = f_thrust + m g_v + f_aero): the force-term residual
    # equals the realised thrust minus m̄ p̈_true within 1e-6 N in still air
    H_star = lg.vec("f_thrust") - lg.m_bar * lg.vec("true_a")
    assert np.max(np.abs(lg.vec("H_true") - H_star)) < 1e-6
    # in the loop the (same-step) oracle is given the residual at the state the controller sees
    np.testing.assert_allclose(lg.vec("h_hat"), lg.vec("H_now"), rtol=0, atol=1e-9)
    # and the AC law fed the true residual holds the hover
    assert float(np.sqrt(np.mean(np.sum((lg.vec("true_p") - lg.vec("ref_p"))[30:] ** 2, axis=1)))) < 0.02


def test_oracle_without_truth_is_refused(pid_flight):
    m = OracleModel(horizon=2)
    m.fit(SequenceDataset.from_logs([pid_flight], horizon=2, val_fraction=0.0))
    from ddbench.errors import DataError
    from ddbench.types import Context

    with pytest.raises(DataError, match="only simulated flights"):
        m.predict(Context(np.zeros((1, 12))))


def test_oracle_on_an_imported_log_is_a_one_line_error(tmp_path):
    logs = tmp_path / "cf"
    import_to_dir(CF, "csv", logs, vehicle="crazyflie", mapping="crazyflie")
    r = CliRunner()
    res = r.invoke(app, ["train", "--model", "oracle", "--data", str(logs), "--out", str(tmp_path / "oracle")])
    assert res.exit_code == 0, res.output
    res = run_in_process("eval", "prediction", "--models",
                          str(tmp_path / "oracle"), "--data", str(logs), "--no-references")
    assert res.returncode == 2
    msg = res.stderr.strip()
    assert "\n" not in msg and "H_oracle" in msg and "imported" in msg and "Traceback" not in msg


def test_eval_prediction_adds_reference_rows_and_horizon_steps(pid_flight, tmp_path):
    logs = tmp_path / "logs"
    pid_flight.save(logs / "f0.parquet")
    r = CliRunner()
    assert r.invoke(app, ["train", "--model", "ridge", "--data", str(logs), "--horizon", "8",
                          "--out", str(tmp_path / "ridge")]).exit_code == 0
    res = r.invoke(app, ["eval", "prediction", "--models", str(tmp_path / "ridge"), "--data", str(logs),
                         "--samples", "2", "--json"])
    assert res.exit_code == 0, res.output
    models = json.loads(res.stdout)["models"]
    assert {"reference:nominal", "reference:indi", "reference:ridge"} <= set(models)
    for row in models.values():
        assert {"rmse_h1", "rmse_h4", "rmse_h8", "es_h4", "cov90_h8"} <= set(row) and "rmse_h16" not in row
        assert row["rmse_h1"] == pytest.approx(row["pred_rmse_n"])
    # persistence (indi) knows the drag of the last period; no model knows none of it
    assert models["reference:nominal"]["pred_rmse_n"] > models["reference:indi"]["pred_rmse_n"]
    res = r.invoke(app, ["eval", "prediction", "--models", str(tmp_path / "ridge"), "--data", str(logs),
                         "--samples", "2", "--json", "--no-references"])
    assert list(json.loads(res.stdout)["models"]) == [str(tmp_path / "ridge")]


# ---- the verdict on hand-made records ------------------------------------------------------------
def _records(means: dict[str, tuple[str, float]], trials: int = 10, noise: float = 0.002, seed: int = 0,
             train_seeds: int = 5):
    """Records of hand-set method means; learned methods vary by training seed, the rest do not."""
    rng = np.random.default_rng(seed)
    shared = rng.normal(0, noise, trials)                   # trial effect common to every method
    rows = []
    for method, (model, mu) in means.items():
        for s in range(train_seeds):
            offset = rng.normal(0, noise / 4) if model not in ("", "nominal", "indi", "ridge", "oracle") else 0.0
            for t in range(trials):
                rows.append({"method": method, "model": model, "controller": "pid" if not model else "ac",
                             "trajectory": "complex-a", "payload": 0.0,
                             "speed": 0.4, "wind": "none", "trial": t, "train_seed": s, "status": "ok",
                             "crashed": False, "rmse_m": mu + offset + shared[t] + rng.normal(0, noise / 4)})
    return pd.DataFrame(rows)


#: the oracle best, PID the best non-learning row, the learned rows between
GOOD = {"Nominal-AC": ("nominal", 0.090), "PID": ("", 0.050), "Oracle-AC": ("oracle", 0.020),
        "INDI-AC": ("indi", 0.060), "Ridge-AC": ("ridge", 0.040), "DM-AC": ("ddpm", 0.030)}


def test_verdict_discriminates_when_the_oracle_is_best_and_its_gap_exceeds_the_ci():
    (v,) = table_verdicts(tracking_table(_records(GOOD)))
    assert v.verdict == DISCRIMINATES, v.reason
    assert v.nominal == "PID" and v.headroom == pytest.approx(0.030, abs=0.003) and not v.flagged
    assert v.best_learned == "DM-AC" and v.p_vs_indi < 0.05 and v.p_vs_ridge < 0.05
    assert v.positions["Nominal-AC"] == 0 and v.positions["Oracle-AC"] == pytest.approx(1)


def test_verdict_does_not_discriminate_when_a_controller_without_a_model_beats_the_oracle():
    """Today's failure: PID tracks better than the oracle-fed AC, so the column cannot measure models."""
    (v,) = table_verdicts(tracking_table(_records({**GOOD, "PID": ("", 0.010)})))
    assert v.verdict == DOES_NOT and "not the best entry" in v.reason and "PID" in v.reason


def test_verdict_flags_a_learned_model_that_beats_the_oracle():
    (v,) = table_verdicts(tracking_table(_records({**GOOD, "DM-AC": ("ddpm", 0.012)})))
    assert v.verdict == DOES_NOT and v.flagged and "FLAGGED" in v.reason and "DM-AC" in v.reason


def test_verdict_skips_columns_of_controllers_the_ladder_flagged():
    (v,) = table_verdicts(tracking_table(_records(GOOD)), {"ac"})
    assert v.verdict == DOES_NOT and "model-insensitive" in v.reason


def test_verdict_small_gap_and_missing_bounds():
    df = _records({"Nominal-AC": ("nominal", 0.031), "Oracle-AC": ("oracle", 0.030), "INDI-AC": ("indi", 0.06),
                   "Ridge-AC": ("ridge", 0.05), "DM-AC": ("ddpm", 0.0305)}, noise=0.004)
    (v,) = table_verdicts(tracking_table(df))
    assert v.verdict == DOES_NOT and "does not exceed" in v.reason
    (v,) = table_verdicts(tracking_table(df[df["method"] != "Oracle-AC"]))
    assert v.verdict == NO_VERDICT and "oracle" in v.reason
