"""Trial feasibility (ddbench.sim.feasibility): max thrust/weight from the simulator's own draws."""

from __future__ import annotations

import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.control.geometric import GeometricController
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.sim.feasibility import FEASIBLE_TW, max_thrust_to_weight, thrust_scales, trial_feasibility
from ddbench.sim.scenario import load_scenario
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle

IRIS = load_vehicle("iris")


def test_hand_made_trials_flagged_from_thrust_to_weight():
    T = IRIS.max_thrust
    # healthy motors lift 0.8 kg (T/W 1.23); 80 % motors do not (0.98); 80 % lift 0.4 kg (1.19)
    tw = max_thrust_to_weight(IRIS, np.array([1.0, 0.8, 0.8]), np.array([0.8, 0.8, 0.4]))
    np.testing.assert_allclose(tw, [T / (2.345 * GRAVITY), 0.8 * T / (2.345 * GRAVITY), 0.8 * T / (1.945 * GRAVITY)])
    assert list(tw >= FEASIBLE_TW) == [True, False, True]
    # a 1 kg pick-up at t = 5 s: the worst instant is after it, whenever the flight outlasts it
    assert max_thrust_to_weight(IRIS, 1.0, 0.0, [(5.0, 1.0)], duration=10.0) == pytest.approx(T / (2.545 * GRAVITY))
    assert max_thrust_to_weight(IRIS, 1.0, 0.0, [(5.0, 1.0)], duration=4.0) == pytest.approx(T / (1.545 * GRAVITY))
    # battery sag 1 %/s over 20 s leaves 80 % thrust at the end (floor 0.7 not reached)
    assert max_thrust_to_weight(IRIS, 1.0, 0.8, duration=20.0, sag_per_s=0.01) == pytest.approx(
        0.8 * T / (2.345 * GRAVITY))


def test_scenario_draws_are_the_simulators_and_infeasible_trials_cannot_hold_hover():
    seeds = list(range(200, 212))
    spec = FlightSpec(trajectory="hover", duration=3.0, hold=0.0, payload=0.8, scenario="multimodal")
    feas = trial_feasibility(spec, seeds)
    sim = QuadSim(IRIS, len(seeds), scenario="multimodal", seeds=seeds, payload_kg=0.8)
    np.testing.assert_array_equal([f["motor_efficiency"] for f in feas], sim.motor_efficiency)
    np.testing.assert_array_equal([f["density_scale"] for f in feas], sim.density_scale)
    bad = np.array([not f["feasible"] for f in feas])
    assert bad.any() and not bad.all()                      # a 50/50 mixture: both kinds in 12 draws
    assert np.all(np.array([f["motor_efficiency"] for f in feas])[bad] == 0.8)
    tw = np.array([f["max_tw"] for f in feas])
    assert np.all((tw[bad] > 0.95) & (tw[bad] < 1.0))       # the 0.98-0.997 of VALIDITY §3
    # flown by a controller that knows the total mass: the flagged trials hit the ground, the others
    # hold the hover point within 2 cm
    res = fly(spec, GeometricController("paper", mass=IRIS.mass + 0.8), None, seeds)   # L1Quad's stiff gains
    crashed = np.array([m["crashed"] for m in res.metrics])
    err = np.array([np.abs(lg.vec("true_p")[:, 2] - lg.vec("ref_p")[:, 2]).max() for lg in res.logs])
    assert np.array_equal(crashed, bad)
    assert np.all(err[~bad] < 0.02)


def test_feasible_multimodal_variant_keeps_two_modes_and_thrust_margin_at_0p8_kg():
    seeds = list(range(1000, 1400))
    tw = np.array([f["max_tw"] for f in trial_feasibility(
        FlightSpec(trajectory="double-infinity", speed=0.35, payload=0.8, scenario="multimodal-feasible"), seeds)])
    assert tw.min() >= 1.1
    eta, _ = thrust_scales("multimodal-feasible", seeds)
    assert set(eta) == {1.0, 0.94} and 0.4 < np.mean(eta == 1.0) < 0.6
    # the stress cell is unchanged
    mm = load_scenario("multimodal")
    assert (mm.motor_health.efficiency, mm.motor_health.weights, mm.air_density_sigma) == ([1.0, 0.8], [0.5, 0.5], 0.01)


def test_feasible_multimodal_variant_still_gives_a_multimodal_residual():
    import diptest

    from ddbench.control.pid import PIDController
    from ddbench.types import RefSample

    sim = QuadSim(IRIS, 30, scenario="multimodal-feasible", seeds=range(100, 130))
    ref = RefSample(np.array([0.0, 0.0, 0.8]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    pid = PIDController()
    pid.reset(sim.batch, sim.vehicle, sim.dt_outer)
    hz = []
    for _ in range(90):                                       # 3 s of PID hover
        u = pid.command(sim.t, sim.observe(), ref, None)
        sim.step_force(u, 0.0)
        hz.append(u[:, 2] - IRIS.mass * sim.observe().a[:, 2])
    _, pval = diptest.diptest(np.mean(hz[-15:], axis=0))      # per flight, the last 0.5 s
    assert pval < 0.05


def test_matrix_records_carry_the_trials_feasibility(tmp_path):
    import pandas as pd

    from ddbench.eval.matrix import run_matrix

    task = tmp_path / "t.toml"
    task.write_text('name = "feas"\ntable = "generic"\nreference_method = "PID"\ntrials = 6\nseed = 1\n'
                    'save_flights = 0\n[methods]\n"PID" = { controller = "pid" }\n[[matrix]]\n'
                    'trajectories = ["hover"]\nduration = 1.0\npayloads = [0.8]\nscenarios = ["multimodal"]\n')
    run_matrix(task, tmp_path / "run", workers=1, cache=tmp_path / "cache")
    df = pd.read_parquet(tmp_path / "run" / "records.parquet").sort_values("trial")
    assert len(df) == 6
    want = trial_feasibility(FlightSpec(trajectory="hover", duration=1.0, payload=0.8, scenario="multimodal"),
                             df["seed"].tolist())
    np.testing.assert_allclose(df["max_tw"], [w["max_tw"] for w in want])
    assert df["feasible"].tolist() == [w["feasible"] for w in want]
