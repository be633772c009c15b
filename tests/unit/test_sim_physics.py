"""Open-loop physics, mixer signs, momentum bookkeeping, aerodynamics and crash handling."""

import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.control.attitude import force_to_attitude
from ddbench.errors import UserError
from ddbench.sim.aero import AeroStage, ground_effect_ratio
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import load_vehicle

LEVEL = np.array([[1.0, 0, 0, 0]])


class FixedRotors(Stage):
    """Replaces the inner loop: hold the rotor speeds (rad/s) fixed."""

    name = "inner_loop"

    def __init__(self, omega):
        self.omega = np.asarray(omega, float)

    def __call__(self, st: StepState) -> None:
        st.omega_cmd[:] = self.omega
        st.rotor_omega[:] = self.omega


def clean_vehicle(**upd):
    base = {"ground_effect": False, "body_drag": (0.0, 0.0, 0.0), "thrust_loss_speed": 1e12,
            "rotor_drag": 0.0, "rolling_moment": 0.0}
    return load_vehicle().model_copy(update={**base, **upd})


def test_open_loop_hover_holds_height_for_5_s():
    v = load_vehicle().model_copy(update={"ground_effect": False})
    sim = QuadSim(v, 1, scenario="ideal", wind="none")
    zs = []
    for _ in range(150):
        sim.step(np.array([v.hover_thrust]), LEVEL)
        zs.append(sim.truth().p[0, 2])
    assert sim.t == pytest.approx(5.0, abs=sim.dt)
    assert np.max(np.abs(np.array(zs) - 0.8)) < 1e-3
    np.testing.assert_allclose(sim.rotor_omega, v.hover_omega, rtol=1e-6)


def test_free_fall_and_constant_thrust_match_analytic():
    v = clean_vehicle()
    for T_total in (0.0, 1.2 * v.hover_thrust):
        sim = QuadSim(v, 1, scenario="ideal", wind="none", p0=(0, 0, 50.0))
        w = np.sqrt(T_total / (4 * v.k_f))
        sim.replace_stage("inner_loop", FixedRotors(np.full(4, w)))
        sim.replace_stage("motors", None)
        for _ in range(30):
            sim.step(np.zeros(1), LEVEL)
        t = sim.t
        a = T_total / v.mass - GRAVITY
        z_exact = 50.0 + 0.5 * a * t * t
        assert abs(sim.truth().p[0, 2] - z_exact) <= 1e-6 * abs(z_exact - 50.0)
        assert sim.truth().v[0, 2] == pytest.approx(a * t, rel=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_mixer_signs_turn_body_the_right_way(axis):
    v = clean_vehicle()
    M = np.zeros(3)
    M[axis] = 0.05  # N m, positive about +x (roll), +y (pitch), +z (yaw) in FLU
    Ti = v.allocation_pinv @ np.concatenate([[v.hover_thrust], M])
    sim = QuadSim(v, 1, scenario="ideal", wind="none")
    sim.replace_stage("inner_loop", FixedRotors(np.sqrt(Ti / v.k_f)))
    sim.replace_stage("motors", None)
    sim.step(np.zeros(1), LEVEL)
    om = sim.truth().omega[0]
    expected = M[axis] / v.inertia[axis] * sim.t
    assert om[axis] == pytest.approx(expected, rel=1e-3)
    assert np.all(np.abs(np.delete(om, axis)) < 1e-6 * abs(om[axis]))


def test_inner_loop_tracks_attitude_command():
    v = load_vehicle()
    sim = QuadSim(v, 1, scenario="ideal", wind="none")
    T, q = force_to_attitude(np.array([[v.hover_thrust * np.tan(0.15), 0, v.hover_thrust]]), 0.3, v.max_thrust)
    for _ in range(90):   # 3 s: PX4's yaw loop is slow (att P 2.8/s)
        sim.step(T, q)
    qt = sim.truth().q[0]
    assert abs(np.dot(qt, q[0])) > np.cos(np.radians(1.0) / 2)   # within 1 degree


def test_momentum_identity_holds_every_period():
    v = load_vehicle()
    sim = QuadSim(v, 3, scenario="heavy-tailed", wind="dryden-moderate", payload_kg=[0.0, 0.4, 0.8],
                  seeds=[1, 2, 3], payload_events=[(0.5, 0.1)])
    g_v = np.array([0, 0, -GRAVITY])
    checked = 0
    for k in range(30):
        u = (sim.mass * GRAVITY)[:, None] * np.array([0.05, -0.03, 1.0])
        sim.step_force(u, 0.0)
        if sim.mass_changed:
            continue
        lhs = sim.mass[:, None] * sim.truth().a
        rhs = sim.mass[:, None] * g_v + sim.f_thrust + sim.f_aero
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9 * np.abs(sim.f_thrust).max())
        checked += 1
    assert checked >= 28
    assert np.allclose(sim.mass, v.mass + np.array([0.0, 0.4, 0.8]) + 0.1)


def test_outer_ticks_follow_time_accumulator():
    sim = QuadSim(load_vehicle(), 1, scenario="ideal")
    counts = []
    for k in range(1, 31):
        n0 = sim._n_phys
        sim.step(np.array([sim.vehicle.hover_thrust]), LEVEL)
        counts.append(sim._n_phys - n0)
        assert abs(sim.t - k / 30) < sim.dt
    assert set(counts) == {16, 17} and sum(counts) == 500


def test_constant_wind_lateral_force_matches_rotor_drag_formula():
    v = load_vehicle().model_copy(update={"ground_effect": False})
    sim = QuadSim(v, 1, scenario="ideal", wind="constant-5")
    sim.step(np.array([v.hover_thrust]), LEVEL)
    hand = 4 * v.hover_omega * v.rotor_drag * 5.0 + v.body_drag[0] * 5.0**2   # 2.82 N + body drag
    assert 4 * v.hover_omega * v.rotor_drag * 5.0 == pytest.approx(2.82, abs=0.01)
    assert sim.f_aero[0, 0] == pytest.approx(hand, rel=0.02)


def test_ground_effect_ratio_matches_cheeseman_bennett():
    R = 0.128
    assert ground_effect_ratio(R, R) == pytest.approx(1 / (1 - 1 / 16))       # +6.7 %
    assert ground_effect_ratio(2 * R, R) == pytest.approx(1 / (1 - 1 / 64))   # +1.6 %
    assert ground_effect_ratio(0.0, R) == pytest.approx(4 / 3)                # clamped, finite
    v = load_vehicle()
    aero = AeroStage(v)
    st = StepState(1, 4, 0.002)
    st.rotor_omega[:] = v.hover_omega
    base = v.k_f * v.hover_omega**2
    for h in (R, 2 * R):
        st.p[:] = [0, 0, h - v.rotors[0].position[2]]   # rotor hubs at height h
        aero(st)
        np.testing.assert_allclose(st.extra["rotor_thrust"] / base, ground_effect_ratio(h, R), rtol=1e-12)


def test_thrust_loss_in_climb():
    v = load_vehicle()
    aero = AeroStage(v)
    st = StepState(1, 4, 0.002)
    st.p[:] = [0, 0, 100.0]
    st.rotor_omega[:] = v.hover_omega
    st.v[:] = [0, 0, 2.5]
    aero(st)
    np.testing.assert_allclose(st.extra["rotor_thrust"] / (v.k_f * v.hover_omega**2), 0.9, rtol=1e-3)


def test_crashed_trial_freezes_while_others_fly():
    v = load_vehicle()
    sim = QuadSim(v, 2, scenario="ideal", p0=(0, 0, 0.3))
    for _ in range(30):
        sim.step(np.array([0.0, v.hover_thrust]), np.repeat(LEVEL, 2, axis=0))
    assert sim.crashed.tolist() == [True, False]
    assert 0.2 < sim.crash_time[0] < 0.4 and np.isnan(sim.crash_time[1])
    p_frozen = sim.truth().p[0].copy()
    sim.step(np.array([0.0, v.hover_thrust]), np.repeat(LEVEL, 2, axis=0))
    np.testing.assert_array_equal(sim.truth().p[0], p_frozen)
    assert sim.truth().p[1, 2] > 0.29
    far = sim.check_crash(np.array([[0, 0, 0.3], [5.0, 0, 0.3]]))
    assert far.tolist() == [True, True] and sim.crash_time[1] == pytest.approx(sim.t)
    with pytest.raises(UserError, match=r"ref_p must have shape \(3,\) or \(2, 3\), got \(3, 3\)"):
        sim.check_crash(np.zeros((3, 3)))


def test_payload_pickup_changes_mujoco_mass_mid_flight():
    v = clean_vehicle()
    sim = QuadSim(v, 1, scenario="ideal", wind="none", payload_events=[(0.5, 0.5)])
    for _ in range(20):   # holds base-mass hover thrust; the pick-up at 0.5 s makes it sink
        sim.step(np.array([v.hover_thrust]), LEVEL)
    assert sim.mass[0] == pytest.approx(v.mass + 0.5)
    a_expected = sim.f_thrust[0, 2] / sim.mass[0] - GRAVITY
    assert a_expected == pytest.approx(GRAVITY * (v.mass / (v.mass + 0.5) - 1), rel=1e-3)
    assert sim.truth().a[0, 2] == pytest.approx(a_expected, rel=1e-9)


def test_control_delay_postpones_the_command():
    from ddbench.sim.scenario import Scenario

    v = load_vehicle().model_copy(update={"ground_effect": False})
    rises = []
    for d in (0, 12):
        sim = QuadSim(v, 1, scenario=Scenario(control_delay_steps=d), wind="none")
        sim.step(np.array([1.3 * v.hover_thrust]), LEVEL)
        rises.append(sim.f_thrust[0, 2] - v.hover_thrust)
    assert rises[0] > 0.5 and 0 < rises[1] < 0.3 * rises[0]


def test_battery_sag_and_motor_health_scale_thrust():
    from ddbench.sim.scenario import Scenario

    v = load_vehicle().model_copy(update={"ground_effect": False})
    sc = Scenario(battery_sag_per_s=0.1, motor_health={"efficiency": [0.9], "weights": [1.0]})
    sim = QuadSim(v, 1, scenario=sc, wind="none")
    sim.replace_stage("inner_loop", FixedRotors(np.full(4, v.hover_omega)))
    for _ in range(30):
        sim.step(np.zeros(1), LEVEL)
    assert sim.state.thrust_scale[0, 0] == pytest.approx(0.9 * (1 - 0.1 * (sim.t - sim.dt)), rel=1e-9)


def test_same_seed_same_flight_different_seed_different_flight():
    def fly(seeds):
        sim = QuadSim(load_vehicle(), len(seeds), scenario="windy", seeds=seeds)
        for _ in range(15):
            sim.step_force(np.tile([0.0, 0.0, sim.vehicle.hover_thrust], (len(seeds), 1)), 0.0)
        return sim.truth().p, sim.observe().p
    a, b, c = fly([4, 5]), fly([4, 5]), fly([6, 5])
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0][0], c[0][0])
