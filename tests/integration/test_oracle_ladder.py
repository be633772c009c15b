"""Tracking that measures model quality: the same-step oracle, the nominal mass, the attitude-lag
feed-forward and the model-sensitivity ladder."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from clirun import run_in_process

from ddbench import registry
from ddbench.control.lag import direction_lag
from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly, measured_attitude_lag
from ddbench.eval.ladder import ladder_rungs, sensitivity
from ddbench.eval.matrix import build_controller
from ddbench.models.reference import DelayedOracleModel, NominalModel, OracleModel
from ddbench.sim.vehicle import load_vehicle

PATH = FlightSpec(trajectory="complex-a", speed=0.4, hold=0.0)


@pytest.fixture(scope="module")
def norm_data():
    log = fly(FlightSpec(trajectory="line-xy", speed=0.5, hold=0.0), PIDController(), None, [3]).logs[0]
    return SequenceDataset.from_logs([log], horizon=8, val_fraction=0.0)


def _fly_ac(model_cls, data, spec=PATH, seeds=(0, 1), **cfg):
    m = model_cls(horizon=8, **cfg)
    m.fit(data)
    return fly(spec, build_controller("ac", has_model=True), m, list(seeds))


def test_same_step_oracle_knows_the_residual_the_delayed_one_does_not(norm_data):
    same = _fly_ac(OracleModel, norm_data)
    late = _fly_ac(DelayedOracleModel, norm_data)
    err = lambda r: max(float(np.abs(lg.vec("h_hat") - lg.vec("H_now")).max()) for lg in r.logs)  # noqa: E731
    assert err(same) <= 1e-6
    assert err(late) > 1e-2
    # H_now is the residual of the simulator's own forces at that state, with the true mass
    lg = same.logs[0]
    assert lg.m_bar == pytest.approx(load_vehicle("iris").mass)
    # and it is closer to the period's true residual than last period's value is
    assert np.mean([m["truth_rmse_n"] for m in same.metrics]) < np.mean([m["truth_rmse_n"] for m in late.metrics])


def test_both_oracles_are_listed():
    names = registry.models.names()
    assert "oracle" in names and "oracle-delayed" in names


def test_nominal_mass_is_the_vehicle_mass_and_a_mismatch_is_a_named_scenario(norm_data):
    iris = load_vehicle("iris").mass
    short = FlightSpec(trajectory="line-xy", speed=0.5, hold=0.0)
    for ctrl in ("ac", "smc", "rc", "pid", "l1"):
        lg = fly(short, build_controller(ctrl, has_model=False), None, [0]).logs[0]
        assert lg.m_bar == pytest.approx(iris), ctrl
    mm = short.model_copy(update={"scenario": "mass-mismatch"})
    res = _fly_ac(NominalModel, norm_data, spec=mm)
    lg = res.logs[0]
    assert lg.m_bar == pytest.approx(1.0)
    np.testing.assert_allclose(lg.vec("h_hat")[:, 2], 1.0 * 9.81, rtol=1e-6)   # the flight's m̄, not the fit's
    # the oracle still knows the true mass: H_now = u_last - m̄ (f/m_true + g_v)
    lg = _fly_ac(OracleModel, norm_data, spec=mm, seeds=(0,)).logs[0]
    f = lg.vec("f_thrust") + lg.vec("f_aero")
    a_true = f / iris - np.array([0.0, 0.0, 9.81])
    H = lg.vec("u") - 1.0 * a_true                     # period means: equal to H_oracle (1e-6 N)
    np.testing.assert_allclose(H, lg.vec("H_oracle"), atol=1e-6)


def test_a_given_nominal_mass_is_not_overwritten_by_fit(norm_data):
    m = NominalModel(horizon=8, m_bar=2.0)
    m.fit(norm_data)
    assert m.m_bar == 2.0


def test_attitude_lag_is_measured_not_set():
    t = np.arange(600) * 0.034
    cmd = np.stack([np.sin(0.9 * t) + 0.3 * np.sin(2.3 * t), np.cos(1.1 * t), np.full_like(t, 15.0)], axis=1)
    shift = 0.17
    real = np.stack([np.sin(0.9 * (t - shift)) + 0.3 * np.sin(2.3 * (t - shift)), np.cos(1.1 * (t - shift)),
                     np.full_like(t, 15.0)], axis=1)
    assert direction_lag(cmd, real, 0.034) == pytest.approx(shift, abs=0.01)
    tau = measured_attitude_lag("iris")
    assert 0.05 < tau < 0.4
    lg = fly(PATH, PIDController(), None, [0]).logs[0]
    assert lg.meta["lead_s"] == pytest.approx(tau)
    assert fly(PATH.model_copy(update={"lead_s": 0.0}), PIDController(), None, [0]).logs[0].meta["lead_s"] == 0.0


def _ladder_df(y_of_x, n_trials=6, seed=0):
    rng = np.random.default_rng(seed)
    xs = {"oracle": 0.05, "noise 0.1 N": 0.15, "noise 0.5 N": 0.6, "zero": 1.0}
    rows = []
    for k in range(n_trials):
        for r, x in xs.items():
            rows.append({"rung": r, "trajectory": "complex-a", "trial": k, "crashed": False,
                         "truth_rmse_n": x + rng.normal(0, 0.005), "rmse_m": y_of_x(x) + rng.normal(0, 0.0005)})
    return pd.DataFrame(rows)


def test_sensitivity_detects_monotone_and_inverted_controllers():
    good = sensitivity(_ladder_df(lambda x: 0.01 + 0.02 * x), n_boot=200)
    assert good["tau"] == pytest.approx(1.0) and good["verdict"] == "model-sensitive" and good["slope_m_per_n"] > 0
    assert good["tau_ci"][0] > 0.5
    bad = sensitivity(_ladder_df(lambda x: 0.03 - 0.02 * x), n_boot=200)
    assert bad["verdict"] == "model-insensitive" and bad["tau"] < 0


def test_ladder_rungs_reject_bad_levels():
    assert [r.label for r in ladder_rungs()][:2] == ["oracle", "noise 0.05 N"]
    with pytest.raises(UserError, match="--noise.*>= 0"):
        ladder_rungs(noise=[0.0, -0.1])
    with pytest.raises(UserError, match="at least 3 rungs"):
        ladder_rungs(noise=[], delays=[], shrink=[])


@pytest.mark.parametrize("args, want", [(["--oracle", "oracle-late"], "--oracle"),
                                        (["--noise", "0,-1"], "--noise"),
                                        (["--noise", "", "--delays", "", "--shrink", ""], "at least 3 rungs"),
                                        (["--trajectories", "complex-z"], "complex-z"),
                                        (["--speed", "nan"], "--speed"),
                                        (["--controllers", "acx"], "acx")])
def test_ladder_cli_bad_input_is_one_line(tmp_path, args, want):
    res = run_in_process("eval", "ladder", "--out", str(tmp_path / "l"),
                          "--trials", "2", *args)
    assert res.returncode == 2 and want in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "l").exists()                 # nothing written before the input is known good


def test_ladder_cli_writes_its_files(tmp_path):
    out = tmp_path / "lad"
    res = subprocess.run([sys.executable, "-m", "ddbench.cli", "eval", "ladder", "--out", str(out),
                          "--controllers", "ac", "--trajectories", "line-xy", "--trials", "2",
                          "--noise", "0,0.5", "--delays", "", "--shrink", "0", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summ = json.loads(res.stdout)["controllers"]["ac"]
    assert summ["rungs"] == ["oracle", "noise 0.5 N", "zero"]
    assert summ["rmse_m"][0] < summ["rmse_m"][-1]           # the true residual tracks better than none
    assert (out / "ladder.csv").is_file() and (out / "ladder.png").is_file()
    assert json.loads((out / "ladder.json").read_text())["provenance"]["seed"] == 0


# ---- gains from one closed-loop specification ------------------------------------------------------
def test_every_controller_regulates_the_vehicles_specified_error_dynamics():
    from ddbench.control.geometric import GeometricController
    from ddbench.control.sliding import AdaptiveController

    iris = load_vehicle("iris")
    spec = iris.position_loop
    w, z, r = spec.bandwidth[0], spec.damping[0], spec.integral_ratio
    pid = PIDController()
    pid.reset(1, iris, 0.03)
    # PID per kg: s^3 + kd s^2 + kp s + ki has the PD pair of the spec and the integral pole at -r w
    roots = np.sort_complex(np.roots([1.0, pid.kd[0], pid.kp[0], pid.ki[0]]))
    np.testing.assert_allclose(np.sort(roots.real), np.sort([-r * w, -w, -w]), atol=1e-5)
    # its integral can supply exactly the spare thrust
    assert iris.mass * pid.ki[0] * pid.i_max[0] == pytest.approx(iris.max_thrust - iris.mass * 9.81)
    geo = GeometricController()
    geo.reset(1, iris, 0.03)
    np.testing.assert_allclose([geo.kp[0], geo.kv[0]], [w * w, 2 * z * w])
    ac = AdaptiveController()
    ac.reset(1, iris, 0.03)
    lam = ac.Lambda[0] / ac.m_bar                      # m̄ ṡ = −Λ s: poles −Φ and −Λ/m̄
    np.testing.assert_allclose([ac.Phi[0] + lam, ac.Phi[0] * lam], [2 * z * w, w * w])
    # the paper preset keeps the paper's numbers
    paper = AdaptiveController("paper")
    paper.reset(1, iris, 0.03)
    assert tuple(paper.Lambda) == (2.0, 2.0, 4.0) and tuple(paper.Phi) == (1.5, 1.5, 1.2)


@pytest.mark.parametrize("vehicle", ["iris", "crazyflie"])
def test_vehicle_bandwidth_keeps_a_45_degree_margin_at_its_measured_delay(vehicle):
    from ddbench.control.spec import bandwidth_for_margin, phase_margin_deg

    spec = load_vehicle(vehicle).position_loop
    tau = measured_attitude_lag(vehicle)
    for w, z in zip(spec.bandwidth, spec.damping):
        assert phase_margin_deg(w, z, tau) >= 45.0
        assert w >= 0.95 * bandwidth_for_margin(tau, z)       # and is not needlessly soft


def test_position_loop_spec_refuses_underdamped_axes(tmp_path):
    from ddbench.errors import ConfigError

    p = tmp_path / "v.toml"
    p.write_text('extends = "iris"\nname = "soft"\n[position_loop]\ndamping = [0.7, 1.0, 1.0]\n')
    with pytest.raises((ConfigError, UserError), match="damping"):
        load_vehicle(p)
