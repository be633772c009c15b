"""The native rotor pipeline (inner loop + motors + aero in C) equals the numpy stages, and the
simulator falls back to them when a stage is replaced, on request, or without a compiler."""

from __future__ import annotations

import copy
import os
import shutil

import numpy as np
import pytest

from ddbench.accel.build import executable_isas
from ddbench.errors import UserError
from ddbench.sim import native_rotor
from ddbench.sim.aero import AeroStage
from ddbench.sim.bem import BEMStage
from ddbench.sim.inner_loop import InnerLoopStage
from ddbench.sim.motors import MotorStage
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import load_vehicle

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: the simulator uses the numpy stages (tested everywhere else)")

VEH = load_vehicle("iris")


def _random_state(B: int, rng: np.random.Generator) -> StepState:
    st = StepState(B, VEH.n_rotors, 0.002)
    q = rng.normal(size=(B, 4))
    st.q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = st.q.T
    st.R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    st.p = rng.normal(size=(B, 3)) * 0.3 + [0, 0, 0.2]          # some rotors in ground effect
    st.v, st.omega, st.wind = rng.normal(size=(B, 3)) * 3, rng.normal(size=(B, 3)), rng.normal(size=(B, 3)) * 4
    cq = rng.normal(size=(B, 4))
    st.cmd_q = cq / np.linalg.norm(cq, axis=1, keepdims=True)
    st.cmd_thrust = rng.uniform(0, 30, B)
    st.rotor_omega = rng.uniform(300, 900, (B, VEH.n_rotors))
    st.thrust_scale = rng.uniform(0.8, 1.0, (B, 1))
    return st


def _numpy_step(stages, st):
    for s in stages:
        s(st)


@pytest.mark.parametrize("vehicle", ["iris", "iris-bem"])
def test_one_step_equals_the_numpy_stages(vehicle):
    """Random states (some rotors in ground effect, some descending into the vortex ring, per-rotor
    thrust scales): three C steps (a BEM cold start, then warm-started inflow) equal the numpy stages."""
    veh = load_vehicle(vehicle)
    rng = np.random.default_rng(0)
    B = 7
    a = _random_state(B, rng)
    b = _random_state(B, np.random.default_rng(0))          # the same state, for the C path
    a.thrust_scale = b.thrust_scale = rng.uniform(0.6, 1.0, (B, veh.n_rotors))

    def stages():
        aero = BEMStage(veh, [np.random.default_rng(i) for i in range(B)]) if veh.aero == "bem" else AeroStage(veh)
        return [InnerLoopStage(veh, 0.002), MotorStage(veh, 0.002), aero]

    py, cc = stages(), stages()
    for s in py:
        s.reset(a, None)
    for s in cc:
        s.reset(b, None)
    py[0].integ = rng.normal(size=(B, 3)) * 0.01
    cc[0].integ = py[0].integ.copy()
    rotor = native_rotor.NativeRotor(native_rotor.load_library(), *cc, b)
    for k in range(3):                                  # three steps: integrator, motor and inflow states carry over
        a.t = b.t = k * 0.002
        _numpy_step(py, a)
        rotor(b)
    tol = 1e-12 if veh.aero == "linear" else 1e-11      # BEM: numpy's matrix products sum in another order
    for name in ("omega_cmd", "rotor_omega", "force_thrust", "force_aero", "torque"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.allclose(x, y, rtol=tol, atol=tol), name
    assert np.allclose(py[0].integ, cc[0].integ, rtol=1e-12, atol=1e-15)
    assert np.allclose(a.extra["rotor_thrust"], b.extra["rotor_thrust"], rtol=tol)
    if veh.aero == "bem":
        assert np.allclose(a.extra["rotor_torque"], b.extra["rotor_torque"], rtol=tol)
        assert np.allclose(py[2].v, cc[2].v, rtol=tol)            # the inflow state the next step starts from


@pytest.mark.parametrize("scenario,wind", [("nominal", "dryden-light"), ("multimodal", None)])
def test_flights_equal_the_numpy_stages(scenario, wind):
    def fly(native):
        sim = QuadSim(VEH, 3, scenario=scenario, wind=wind, seeds=[0, 1, 2], native_rotor=native)
        assert sim.rotor_backend == ("native" if native else "numpy")
        rng = np.random.default_rng(1)
        out = []
        for k in range(60):                               # 2 s of random commands
            u = np.tile([0.0, 0.0, VEH.mass * 9.81], (3, 1)) + rng.normal(0, 1.0, (3, 3))
            sim.step_force(u, 0.2 * np.sin(k / 10))
            tr = sim.truth()
            out.append(np.concatenate([tr.p, tr.q, sim.f_aero, sim.f_thrust], axis=1))
        return np.array(out)

    a, b = fly(True), fly(False)
    assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max())


def test_replacing_a_rotor_stage_switches_to_numpy_and_back():
    sim = QuadSim(VEH, 1)
    assert sim.rotor_backend == "native"

    class LoudMotors(MotorStage):
        pass

    sim.replace_stage("motors", LoudMotors(VEH, sim.dt))
    assert sim.rotor_backend == "numpy"                   # a subclass is not the built-in stage
    sim.step_force(np.array([[0.0, 0.0, VEH.mass * 9.81]]))
    sim.replace_stage("motors", MotorStage(VEH, sim.dt))
    assert sim.rotor_backend == "native"

    class Probe(Stage):
        name = "probe"

        def __call__(self, st):
            pass

    sim.insert_stage("aero", Probe())                     # between motors and aero: not fusable
    assert sim.rotor_backend == "numpy"


def test_native_rotor_falls_back_without_a_compiler(tmp_path, monkeypatch):
    monkeypatch.setattr(native_rotor, "_LIB", copy.copy(native_rotor._LIB))   # a fresh attempt, undone after the test
    native_rotor._LIB.reset()
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("DDBENCH_NATIVE_CACHE", str(tmp_path / "cache"))
    sim = QuadSim(VEH, 1)
    assert sim.rotor_backend == "numpy" and "no C compiler" in native_rotor.why_not()
    sim.step_force(np.array([[0.0, 0.0, VEH.mass * 9.81]]))
    assert np.all(np.isfinite(sim.truth().p))


@pytest.mark.parametrize("isa", [b for b in executable_isas() if b != "native"])
def test_every_isa_build_of_the_rotor_pipeline_flies_the_native_flight(isa):
    """Each instruction-set build this CPU can execute (x86-64-v3, x86-64-v2, …) of rotor.c flies the
    native build's flight (it is compiled with -ffp-contract=off: no build fuses what another rounds),
    and the build is chosen at construction and recorded."""
    def fly(build):
        sim = QuadSim(VEH, 3, scenario="nominal", wind="dryden-light", seeds=[0, 1, 2], rotor_isa=build)
        assert sim.rotor_backend == "native" and sim.implementation["rotor_isa"] == build
        rng = np.random.default_rng(1)
        out = []
        for k in range(60):
            u = np.tile([0.0, 0.0, VEH.mass * 9.81], (3, 1)) + rng.normal(0, 1.0, (3, 3))
            sim.step_force(u, 0.2 * np.sin(k / 10))
            tr = sim.truth()
            out.append(np.concatenate([tr.p, tr.q, sim.f_aero, sim.f_thrust], axis=1))
        return np.array(out)

    a, b = fly("native"), fly(isa)
    assert np.abs(a - b).max() <= 1e-12 * max(1.0, np.abs(a).max())


def test_an_unknown_rotor_isa_is_a_user_error():
    with pytest.raises(UserError, match="rotor_isa must be one of"):
        QuadSim(VEH, 1, rotor_isa="avx9000")
