"""The public open-loop entry (QuadSim.set_state + QuadSim.step_rotors) against analytic motion."""

from __future__ import annotations

import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.errors import UserError
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle


def _no_drag(**upd):
    return load_vehicle().model_copy(update={"body_drag": (0.0, 0.0, 0.0), "ground_effect": False, **upd})


def test_free_fall_with_zero_rotor_thrust():
    v = _no_drag()
    sim = QuadSim(v, 2, scenario="ideal", wind="none")
    z0 = np.array([20.0, 35.0])
    sim.set_state(p=np.stack([np.zeros(2), np.zeros(2), z0], 1), v=np.zeros(3), rotor_omega=np.zeros(4))
    ts, zs = [], []
    for _ in range(9):                           # 9 periods = 0.3 s
        sim.step_rotors(thrusts=np.zeros(4))
        ts.append(sim.t)
        zs.append(sim.truth().p[:, 2].copy())
    t = np.array(ts)
    assert t[-1] == pytest.approx(0.3, abs=sim.dt)
    exact = z0[None] - 0.5 * GRAVITY * t[:, None] ** 2
    assert np.max(np.abs(np.array(zs) - exact)) < 1e-3
    np.testing.assert_allclose(sim.truth().v[:, 2], -GRAVITY * t[-1], rtol=1e-6)


def test_hover_from_per_rotor_thrust_mg_over_4():
    v = load_vehicle()
    sim = QuadSim(v, 1, scenario="ideal", wind="none")
    p0 = np.array([1.0, -2.0, 30.0])
    q0 = np.array([np.cos(0.35), 0.0, 0.0, np.sin(0.35)])      # yawed 40 deg: yaw does not matter
    sim.set_state(p=p0, v=np.zeros(3), q=q0, omega=np.zeros(3), rotor_omega=np.full(4, v.hover_omega))
    worst = 0.0
    for _ in range(30):                          # 1 s
        sim.step_rotors(thrusts=np.full(4, v.mass * GRAVITY / 4))
        worst = max(worst, float(np.max(np.abs(sim.truth().p[0] - p0))))
    assert sim.t == pytest.approx(1.0, abs=sim.dt)
    assert worst < 1e-3
    np.testing.assert_allclose(sim.truth().q[0], q0, atol=1e-6)


def test_rotor_speeds_and_full_state_are_honoured():
    v = _no_drag(rotor_drag=0.0, rolling_moment=0.0, thrust_loss_speed=1e12)   # no airspeed effects
    sim = QuadSim(v, 1, scenario="ideal", wind="none")
    sim.set_state(p=(0, 0, 40.0), v=(1.0, -0.5, 2.0), omega=(0.0, 0.0, 0.0), rotor_omega=np.full(4, v.hover_omega))
    sim.step_rotors(speeds=np.full(4, v.hover_omega))
    # weight carried exactly: a ballistic-free straight line at the initial velocity
    np.testing.assert_allclose(sim.truth().p[0], np.array([0, 0, 40.0]) + np.array([1.0, -0.5, 2.0]) * sim.t,
                               atol=1e-6)
    with pytest.raises(UserError, match="exactly one"):
        sim.step_rotors()
    with pytest.raises(UserError, match="shape"):
        sim.step_rotors(speeds=np.ones(3))
    with pytest.raises(UserError, match="before the first step"):
        sim.set_state(p=(0, 0, 1.0))
