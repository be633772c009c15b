"""The simulator's step is planned at construction (ddbench/sim/plan.py): what runs is recorded (on the
simulator and in every flight log), a forced or lost C pipeline says why, and custom stages are told
their path and still run at every physics step."""

from __future__ import annotations

import os
import shutil
import warnings

import numpy as np
import pytest

from ddbench.sim.motors import MotorStage
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import Stage
from ddbench.sim.vehicle import load_vehicle

VEH = load_vehicle("iris")
HOVER = np.array([[0.0, 0.0, VEH.mass * 9.81]])
needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                              reason="no C compiler: every plan is the numpy one (its reason tested below)")


class Probe(Stage):
    """A custom stage: counts its calls and remembers the path it was told."""

    name = "probe"

    def __init__(self):
        self.calls, self.told = 0, []

    def planned(self, path):
        super().planned(path)
        self.told.append(path)

    def __call__(self, st):
        self.calls += 1


@needs_cc
def test_the_implementation_is_recorded_on_the_simulator_and_in_the_flight_log(tmp_path):
    from ddbench.control.pid import PIDController
    from ddbench.data.flightlog import FlightLog
    from ddbench.eval.closed_loop import FlightSpec, fly

    sim = QuadSim(VEH, 2, wind="dryden-light")
    imp = sim.implementation
    assert (imp["rotor"], imp["aero"], imp["period"]) == ("c", "linear", "c")
    assert imp["rotor_reason"] is None and imp["period_reason"] is None
    assert imp["stages"] == {"wind": "period-sequence", "thrust_scale": "period-sequence",
                             "command_delay": "period-sequence", "inner_loop": "c", "motors": "c", "aero": "c",
                             "impulses": "python-step"}
    res = fly(FlightSpec(trajectory="hover", duration=0.3, hold=0.0, scenario="heavy-tailed"), PIDController(), None,
              [0])
    rec = res.extra["sim"]
    assert rec["period"] == "python" and "impulses" in rec["period_reason"] and rec["rotor"] == "c"
    path = res.logs[0].save(tmp_path / "f.parquet")
    assert FlightLog.load(path).meta["sim"] == rec                  # written into the flight's provenance


def test_forced_numpy_stages_say_so_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")                              # asked for: recorded, not warned
        sim = QuadSim(VEH, 1, native_rotor=False)
    imp = sim.implementation
    assert imp["rotor"] == "numpy" and imp["rotor_reason"] == "native_rotor=False"
    assert imp["period"] == "python" and "numpy" in imp["period_reason"]
    assert set(imp["stages"].values()) == {"python-step"}
    assert sim.stage("motors").path == "python-step"
    sim.step_force(HOVER)
    assert np.isfinite(sim.truth().p).all()
    sim = QuadSim(VEH, 1, native_period=False)
    assert sim.implementation["period_reason"] == "native_period=False"


@needs_cc
def test_a_custom_stage_is_told_its_path_and_runs_every_physics_step():
    sim = QuadSim(VEH, 1)
    probe = Probe()
    sim.insert_stage("wind", probe)                                 # ahead of the rotor pipeline
    imp = sim.implementation
    assert probe.told == ["python-step"] and imp["stages"]["probe"] == "python-step"
    assert imp["rotor"] == "c"                                      # the C pipeline still runs per step
    assert imp["period"] == "python" and "'probe'" in imp["period_reason"]
    assert sim.stage("wind").path == "python-step"                  # no period: called every step, too
    sim.step_force(HOVER)
    assert probe.calls == 17                                        # every physics step of the 1/30 s period
    sim.replace_stage("probe", None)
    assert sim.implementation["period"] == "c" and sim.stage("wind").path == "period-sequence"


@needs_cc
def test_a_replaced_rotor_stage_warns_once_with_its_reason_and_back_restores_c():
    sim = QuadSim(VEH, 1)

    class LoudMotors(MotorStage):
        pass

    with pytest.warns(RuntimeWarning, match="stage 'motors' is LoudMotors"):
        sim.replace_stage("motors", LoudMotors(VEH, sim.dt))
    imp = sim.implementation
    assert imp["rotor"] == "numpy" and "LoudMotors" in imp["rotor_reason"]
    assert imp["stages"]["motors"] == imp["stages"]["inner_loop"] == "python-step"
    sim.step_force(HOVER)
    sim.replace_stage("motors", MotorStage(VEH, sim.dt))
    assert sim.implementation["rotor"] == "c" and sim.stage("inner_loop").path == "c"


@needs_cc
def test_a_crashed_trial_or_payload_event_runs_its_period_step_by_step_and_is_counted():
    sim = QuadSim(VEH, 2, payload_events=[(0.05, 0.2)])
    for k in range(43):                                              # trial 1 falls and crashes
        sim.step_force(np.array([[0.0, 0.0, sim.mass[0] * 9.81], [0.0, 0.0, 0.0]]))
        sim.check_crash(np.array([0.0, 0.0, 0.8]))
        if k == 2:
            assert sim.implementation["period_fallbacks"] == {"a payload event": 1}
    assert sim.crashed.tolist() == [False, True]
    assert sim.implementation["period_fallbacks"]["a crashed trial"] > 0
