"""A whole outer period inside MuJoCo (the rotor pipeline as its control callback) gives the same
flight, bit for bit, as one Python iteration per physics step — and is only used when nothing else
acts between the physics steps."""

from __future__ import annotations

import os
import shutil

import mujoco
import numpy as np
import pytest

from ddbench.sim import native_rotor
from ddbench.sim.disturbance import CommandDelayStage
from ddbench.sim.scenario import load_scenario
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import StepState
from ddbench.sim.vehicle import load_vehicle

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: every period runs step by step (tested everywhere else)")

VEH = load_vehicle("iris")


def _delayed_sagging():
    """Nominal noise plus a 3-step command delay and battery sag: every per-step input varies."""
    return load_scenario("nominal").model_copy(update={"control_delay_steps": 3, "battery_sag_per_s": 0.01})


def _fly(native_period: bool, scenario, wind, B=3, periods=60, payload_events=()):
    sim = QuadSim(VEH, B, scenario=scenario, wind=wind, seeds=list(range(B)), native_period=native_period,
                  payload_kg=np.linspace(0.0, 0.4, B), payload_events=payload_events)
    rng = np.random.default_rng(1)
    out = []
    p0 = sim.truth().p.copy()
    for k in range(periods):
        tr = sim.truth()                                             # a PD hover about p0, plus noise
        acc = 4.0 * (p0 - tr.p) - 3.0 * tr.v + [0.0, 0.0, 9.81]
        u = sim.mass[:, None] * acc / np.array([1.0, 1.0, 0.8])[None] + rng.normal(0, 0.5, (B, 3))
        sim.step_force(u, 0.2 * np.sin(k / 10))
        tr, est = sim.truth(), sim.observe()
        out.append(np.concatenate([tr.p, tr.v, tr.q, tr.omega, tr.a, est.p, est.a, sim.f_aero, sim.f_thrust,
                                   sim.rotor_omega], axis=1))
    return sim, np.array(out)


@pytest.mark.parametrize("scenario,wind", [("nominal", "dryden-light"), ("multimodal", None),
                                           (_delayed_sagging(), "dryden-light")])
def test_native_period_equals_step_by_step(scenario, wind, monkeypatch):
    calls = []
    period = native_rotor.NativeRotor.period
    monkeypatch.setattr(native_rotor.NativeRotor, "period", lambda self, *a: calls.append(1) or period(self, *a))
    sim, a = _fly(True, scenario, wind)
    assert not sim.crashed.any()
    assert sim.period_backend == "native" and len(calls) == 60          # every period ran inside MuJoCo
    _, b = _fly(False, scenario, wind)
    assert np.array_equal(a, b)                           # the same arithmetic in the same order
    assert mujoco.get_mjcb_control() is None              # the callback is installed only inside a call


def test_position_dependent_wind_and_payload_events_run_step_by_step(monkeypatch):
    fan = {"type": "fan", "origin": [-1.0, 0.0, 0.8], "direction": [1.0, 0.0, 0.0], "speed": 4.0}
    calls = []
    period = native_rotor.NativeRotor.period
    monkeypatch.setattr(native_rotor.NativeRotor, "period", lambda self, *a: calls.append(1) or period(self, *a))
    _, a = _fly(True, "nominal", fan, periods=20)
    assert not calls                                     # the fan's wind depends on where the vehicle is
    _, b = _fly(False, "nominal", fan, periods=20)
    assert np.array_equal(a, b)
    ev = [(0.25, 0.3)]                                   # a payload drop inside the 8th period
    _, a = _fly(True, "nominal", None, periods=20, payload_events=ev)
    assert len(calls) == 19                              # all but the period with the event
    _, b = _fly(False, "nominal", None, periods=20, payload_events=ev)
    assert np.array_equal(a, b)


def test_a_crashed_trial_is_frozen_in_both_paths():
    def run(native):
        sim = QuadSim(VEH, 2, seeds=[0, 1], native_period=native)
        for _ in range(40):
            sim.step_force(np.array([[0.0, 0.0, VEH.mass * 9.81], [0.0, 0.0, 0.0]]))   # trial 1 falls
            sim.check_crash(np.zeros(3) + [0, 0, 0.8])
        return sim.crashed.copy(), sim.truth().p
    (ca, pa), (cb, pb) = run(True), run(False)
    assert ca.tolist() == cb.tolist() == [False, True]
    assert np.array_equal(pa, pb)


def test_command_delay_sequence_equals_its_calls():
    B, rng = 2, np.random.default_rng(0)
    for steps in (0, 1, 3, 20):
        a = CommandDelayStage(steps, rng.normal(size=B), rng.normal(size=(B, 4)))
        b = CommandDelayStage(steps, a.T[0].copy(), a.Q[0].copy())
        sa, sb = StepState(B, 4, 0.002), StepState(B, 4, 0.002)
        for period in range(4):
            T, Q = rng.normal(size=B), rng.normal(size=(B, 4))
            a.hold(T, Q)
            b.hold(T, Q)
            nsub = 16 + period % 2
            got_T, got_Q = a.sequence(nsub, sa)
            want = []
            for _ in range(nsub):
                b(sb)
                want.append((sb.cmd_thrust.copy(), sb.cmd_q.copy()))
            want_T, want_Q = np.stack([w[0] for w in want]), np.stack([w[1] for w in want])
            assert np.array_equal(np.broadcast_to(got_T, want_T.shape), want_T)
            assert np.array_equal(np.broadcast_to(got_Q, want_Q.shape), want_Q)
            assert np.array_equal(sa.cmd_thrust, sb.cmd_thrust) and np.array_equal(sa.cmd_q, sb.cmd_q)


def test_bench_sim_reports_the_three_paths():
    from ddbench.benchmarks.suite import sim_bench

    out = sim_bench(seconds=0.2)
    assert out["period_backend"] == "native" and out["rotor_backend"] == "native"
    for tag in ("", "_stepwise", "_numpy"):
        assert out[f"physics_steps_per_s_b1{tag}"] > 0 and out[f"trial_steps_per_s_b10{tag}"] > 0
    assert out["period_vs_stepwise_b10"] > 0
