"""Closed loop with the PID data-collection controller: hover accuracy and scenario multimodality."""

import diptest
import numpy as np
import pytest

from ddbench import registry
from ddbench.control.attitude import force_to_attitude
from ddbench.control.pid import PIDController
from ddbench.errors import UserError
from ddbench.sim.scenario import load_scenario
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle
from ddbench.types import RefSample

P_HOVER = np.array([0.0, 0.0, 0.8])
HOVER_REF = RefSample(P_HOVER, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)


def fly_hover(sim, seconds):
    """Fly PID hover; return the true positions (n, B, 3) and residuals H = u - m_bar a_est (n, B, 3)."""
    pid = PIDController()
    pid.reset(sim.batch, sim.vehicle, sim.dt_outer)
    ps, Hs = [], []
    for _ in range(round(seconds * sim.outer_hz)):
        est = sim.observe()
        u = pid.command(sim.t, est, HOVER_REF, None)
        sim.step_force(u, 0.0)
        ps.append(sim.truth().p)
        Hs.append(u - sim.vehicle.mass * sim.observe().a)
    return np.array(ps), np.array(Hs)


def test_pid_hover_with_sensor_noise_rms_below_2cm():
    sim = QuadSim(load_vehicle(), 1, scenario="nominal", seeds=[7])
    p, _ = fly_hover(sim, 30.0)
    held = p[round(5.0 * sim.outer_hz):, 0]                # after the climb from the ground to 0.8 m
    rms = np.sqrt(np.mean(np.sum((held - P_HOVER) ** 2, axis=-1)))
    assert rms < 0.02
    assert not sim.crashed.any()


@pytest.mark.parametrize("scenario, multimodal", [("multimodal", True), ("nominal", False)])
def test_multimodal_scenario_gives_multimodal_residual(scenario, multimodal):
    sim = QuadSim(load_vehicle(), 30, scenario=scenario, seeds=range(100, 130))
    _, H = fly_hover(sim, 3.0)
    hz = H[-15:, :, 2].mean(axis=0)            # mean vertical residual over the last 0.5 s, per flight
    _, pval = diptest.diptest(hz)
    assert (pval < 0.05) == multimodal


def test_force_to_attitude_limits_and_degenerate_inputs():
    T, q = force_to_attitude(np.array([[0, 0, 10.0], [10.0, 0, 0.0], [0, 0, -5.0], [0, 0, 0.0]]),
                             np.zeros(4), max_thrust=28.0)
    np.testing.assert_allclose(q[0], [1, 0, 0, 0], atol=1e-12)
    tilt1 = 2 * np.arccos(q[1, 0])
    assert tilt1 == pytest.approx(np.radians(35.0))
    assert T[0] == pytest.approx(10.0) and T[2] == 0.0 and T[3] == 0.0
    assert np.all(np.isfinite(q)) and np.allclose(np.linalg.norm(q, axis=1), 1)
    with pytest.raises(UserError):
        force_to_attitude(np.zeros((2, 2)), 0.0, 28.0)


def test_bad_scenario_file_names_file_and_field(tmp_path):
    from ddbench.errors import ConfigError

    p = tmp_path / "bad.toml"
    p.write_text("[noise]\nposition = 0.01\nlidar = 0.1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: noise\.lidar: unknown key"):
        load_scenario(str(p))
    p.write_text("[motor_health]\nefficiency = [1.0, 0.8]\nweights = [1.0]\n")
    with pytest.raises(ConfigError, match="same length"):
        load_scenario(str(p))


def test_scenarios_ship_and_errors():
    for n in ("nominal", "multimodal", "windy", "heavy-tailed", "ideal"):
        assert n in registry.scenarios.names()
        load_scenario(n)
    assert load_scenario("nominal").motor_health.efficiency == [1.0]
    with pytest.raises(UserError, match="known scenarios"):
        load_scenario("stormy")
    for name in ("windy", "heavy-tailed"):   # every scenario flies a short PID hover without crashing
        sim = QuadSim(load_vehicle(), 2, scenario=name, seeds=[1, 2])
        fly_hover(sim, 2.0)
        assert not sim.crashed.any()


def test_kalman_acceleration_tracks_truth_and_beats_differencing():
    v = load_vehicle().model_copy(update={"ground_effect": False})
    sim = QuadSim(v, 1, scenario="nominal", wind="none", seeds=[3])
    T = np.array([1.1 * v.hover_thrust])
    err_kf, err_diff, v_prev = [], [], sim.observe().v
    for k in range(60):
        sim.step(T, np.array([[1.0, 0, 0, 0]]))
        est, tru = sim.observe(), sim.truth()
        if k >= 30:
            err_kf.append(est.a[0, 2] - tru.a[0, 2])
            err_diff.append((est.v[0, 2] - v_prev[0, 2]) / sim.dt_outer - tru.a[0, 2])
        v_prev = est.v
    rms_kf, rms_diff = np.sqrt(np.mean(np.square(err_kf))), np.sqrt(np.mean(np.square(err_diff)))
    assert rms_kf < 0.2 and rms_kf < 0.5 * rms_diff
