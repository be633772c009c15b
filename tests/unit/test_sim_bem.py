"""Blade-element momentum rotor (ddbench/sim/bem.py) on the calibrated Iris variant (vehicles/iris-bem.toml).

Independent references are computed here from the same blade table with a fine radial grid and scipy
root finding (not the module's Gauss quadrature or Newton iteration)."""

import numpy as np
import pytest
from scipy.optimize import brentq

from ddbench import GRAVITY
from ddbench.control.pid import PIDController
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.sim.bem import BEMRotor, BEMStage, vrs_curve
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import StepState
from ddbench.sim.vehicle import load_vehicle

VEH = load_vehicle("iris-bem")
ROT = BEMRotor(VEH.bem, VEH.rotor_radius)
W_H = VEH.hover_omega


class Blade:
    """The blade table on a fine radial grid (trapezoid rule), one azimuth, scalar inflow: the reference."""

    def __init__(self, g, radius, n=400):
        rr = np.asarray(g.r_over_R) * radius
        self.r = np.linspace(rr[0], radius, n)
        self.c = np.interp(self.r, rr, g.chord)
        self.th = np.radians(np.interp(self.r, rr, g.twist_deg) - g.alpha0_deg)
        self.g, self.rho, self.A = g, g.air_density, np.pi * radius**2

    def loads(self, UT, UP):
        """(f_T, f_Q) per unit span, all blades (N/m), at tangential / normal speeds (arrays over r)."""
        g = self.g
        phi = np.arctan2(UP, UT)
        cl = np.clip(g.lift_slope * np.sin(self.th - phi), -g.cl_max, g.cl_max)
        cd = g.cd0 + g.cd_k * cl**2
        q = 0.5 * self.rho * self.c * np.hypot(UT, UP) * g.blades
        return q * (cl * UT - cd * UP), q * (cl * UP + cd * UT)

    def thrust_uniform(self, w, Vc):
        """Blade-element thrust with one uniform inflow v from global momentum T = 2 rho A (V_c + v) v."""
        f = lambda v: np.trapezoid(self.loads(w * self.r, Vc + v + 0 * self.r)[0], self.r) \
            - 2 * self.rho * self.A * (Vc + v) * v
        v = brentq(f, 1e-6, 30.0)
        return np.trapezoid(self.loads(w * self.r, Vc + v + 0 * self.r)[0], self.r)

    def hover_inflow(self, w):
        """Per-annulus hover inflow v(r): f_T(r; v) = 4 pi rho r v^2, by bisection at every radius."""
        lo, hi = np.full_like(self.r, 1e-6), np.full_like(self.r, 30.0)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            pos = self.loads(w * self.r, mid)[0] - 4 * np.pi * self.rho * self.r * mid**2 > 0
            lo, hi = np.where(pos, mid, lo), np.where(pos, hi, mid)
        return 0.5 * (lo + hi)


REF = Blade(VEH.bem, VEH.rotor_radius)


def test_hover_thrust_equals_kf_omega_squared_and_torque_matches_km():
    for w in (300.0, W_H, VEH.omega_max):
        out = ROT.solve(w, 0.0, 0.0, iterations=80)
        assert out["T"] == pytest.approx(VEH.k_f * w * w, rel=0.02)
        assert out["Q"] / out["T"] == pytest.approx(VEH.km_over_kf, rel=0.02)
    # the simulator at rest, out of ground effect: 4 k_f w_h^2 = m g through the stage
    sim = QuadSim(VEH, 1, p0=(0.0, 0.0, 20.0), seeds=[0])
    st = sim.state
    sim.stage("aero")(st)
    np.testing.assert_allclose(st.extra["rotor_thrust"], VEH.k_f * st.rotor_omega**2, rtol=0.02)
    assert st.force_thrust[0, 2] == pytest.approx(VEH.mass * GRAVITY, rel=0.02)


def test_axial_climb_thrust_falls_as_momentum_theory_predicts():
    """At fixed w_h, T(V_c)/T(0) against blade-element thrust with uniform inflow from global momentum
    T = 2 rho A (V_c + v) v (the classical combined theory) over 0-5 m/s: within 5 % (measured: 0.1 %)."""
    vc = np.arange(0.0, 5.01, 1.0)
    bem = ROT.solve(W_H, vc, 0.0)["T"]
    ref = np.array([REF.thrust_uniform(W_H, x) for x in vc])
    assert np.all(np.diff(bem) < 0)                               # thrust falls with climb speed
    np.testing.assert_allclose(bem / bem[0], ref / ref[0], rtol=0.05)
    assert bem[-1] / bem[0] < 0.7                                  # and substantially (40 % at 5 m/s)


def test_inplane_force_linear_at_small_advance_ratio_with_the_classical_slope():
    """H = c_H V_p for small mu. The slope is the classical closed form (hover inflow, first order in V_p):
    c_H = (N_b / 2) int d f_Q / d U_T dr (f_Q per blade; sin^2 averages to 1/2). BEM agrees with it.

    It is NOT the vehicle's linear rotor-drag coefficient lambda w_h (iris.toml, PX4's value): BEM's
    rigid-blade H-force is about 11x smaller (0.0123 vs 0.141 N/(m/s) per rotor at hover). The lumped
    PX4/RotorS coefficient stands for blade flapping and flexing (the dominant 'rotor drag' of real
    small props, which a rigid blade-element model does not have) and is a tuned value; measured
    quadrotor drag (e.g. Faessler et al. 2018, ~0.05-0.09 N/(m/s) per rotor) lies between the two.
    So the measured relation is asserted: BEM slope = closed form within 5 %, and < 0.2 lambda w_h."""
    vp = np.array([0.1, 0.25, 0.5, 1.0])
    H = ROT.solve(W_H, 0.0, vp)["H"]
    slope = H / vp
    assert np.ptp(slope) / slope.mean() < 0.02                     # linear in V_p (mu = V_p / (w R) < 0.01)
    vi = REF.hover_inflow(W_H)
    d = 1e-3
    fq = lambda dUT: REF.loads(W_H * REF.r + dUT, vi)[1]
    closed = 0.5 * np.trapezoid((fq(d) - fq(-d)) / (2 * d), REF.r)
    assert slope[0] == pytest.approx(closed, rel=0.05)
    assert slope[0] < 0.2 * VEH.rotor_drag * W_H


def _state(B, v, omega, w, z=20.0):
    st = StepState(B, VEH.n_rotors, 0.002)
    st.p[:, 2] = z
    st.v[:] = v
    st.omega[:] = omega
    st.rotor_omega[:] = w
    return st


def _run(stage, st, steps, t0=0.0):
    out = []
    stage.reset(st, None)
    for k in range(steps):
        st.t = t0 + k * st.dt
        stage(st)
        out.append((st.force_thrust + st.force_aero).copy())
    return np.array(out)


def test_mirrored_flight_gives_mirrored_forces_and_symmetric_climb_no_moment():
    M = np.diag([1.0, -1.0, 1.0])
    perm = [2, 3, 0, 1]                      # y -> -y maps rotor 0 <-> 2, 1 <-> 3 (spin reversed)
    v, om = np.array([3.0, 1.5, 1.0]), np.array([0.3, -0.2, 0.5])
    w = np.array([700.0, 820.0, 760.0, 900.0])
    rng = [np.random.default_rng(0)]
    a, b = BEMStage(VEH, rng), BEMStage(VEH, rng)
    sa, sb = _state(1, v, om, w), _state(1, M @ v, -M @ om, w[perm])
    _run(a, sa, 5)
    _run(b, sb, 5)
    np.testing.assert_allclose(sb.force_thrust + sb.force_aero, (sa.force_thrust + sa.force_aero) @ M, atol=1e-12)
    np.testing.assert_allclose(sb.torque, -(sa.torque @ M), atol=1e-12)
    np.testing.assert_allclose(sb.extra["rotor_thrust"][0, perm], sa.extra["rotor_thrust"][0], rtol=1e-12)
    # pure climb, equal rotor speeds: thrust along z, no net moment (x, y from geometry; yaw from 2 ccw + 2 cw)
    c = BEMStage(VEH, rng)
    sc = _state(1, [0.0, 0.0, 2.0], [0.0, 0.0, 0.0], W_H)
    _run(c, sc, 5)
    assert np.abs(sc.torque).max() < 1e-12
    assert np.abs(sc.force_aero[0, :2]).max() < 1e-12 and sc.force_thrust[0, 2] > 0


def _vrs_thrust(seeds, amp, vc, steps=400):
    veh = VEH.model_copy(update={"bem": VEH.bem.model_copy(update={"vrs_fluctuation": amp})})
    stage = BEMStage(veh, [np.random.default_rng(np.random.SeedSequence(s).spawn(5)[4]) for s in seeds])
    st = _state(len(seeds), [0.0, 0.0, vc], [0.0, 0.0, 0.0], W_H)
    T = []
    for k in range(steps):
        st.t = k * st.dt
        stage(st)
        T.append(st.extra["rotor_thrust"].copy())
    return np.array(T)                                             # (steps, B, n)


def test_vortex_ring_fluctuation_is_seeded_bounded_and_only_in_the_ring():
    amp = VEH.bem.vrs_fluctuation
    vh = np.sqrt(VEH.k_f * W_H**2 / (2 * VEH.bem.air_density * np.pi * VEH.rotor_radius**2))
    vc = -vh                                                       # V_c / v_h = -1: the heart of the ring
    base = _vrs_thrust([1, 2], 0.0, vc)
    f12 = _vrs_thrust([1, 2], amp, vc)
    rel = f12 / base - 1.0
    assert np.abs(rel).max() <= amp + 1e-12                        # bounded by the stated amplitude
    assert rel.std(axis=0).min() > 0.02                            # and a real fluctuation on every rotor
    np.testing.assert_array_equal(_vrs_thrust([1, 2], amp, vc), f12)              # same seeds, same values
    np.testing.assert_array_equal(_vrs_thrust([2], amp, vc)[:, 0], f12[:, 1])      # per trial, not per batch
    assert np.abs(_vrs_thrust([3, 4], amp, vc) - f12).max() > 0.01 * base.mean()  # other seeds differ
    np.testing.assert_array_equal(_vrs_thrust([1], amp, 2.0), _vrs_thrust([1], 0.0, 2.0))   # none in climb
    # the simulator seeds the stage from each trial's own stream
    s2, s1 = QuadSim(VEH, 2, seeds=[5, 6]), QuadSim(VEH, 1, seeds=[6])
    np.testing.assert_array_equal(s2.stage("aero").fl_phi[1], s1.stage("aero").fl_phi[0])


def test_vortex_ring_curve_joins_the_momentum_branches():
    assert vrs_curve(0.0) == pytest.approx(1.0) and vrs_curve(-2.0) == pytest.approx(1.0)
    assert vrs_curve(-1.0) > 0.5 + np.sqrt(1.25)                   # above the momentum climb branch there


def test_no_nan_on_a_grid_of_speeds_and_rotor_rates():
    vc, vp, w = np.meshgrid(np.linspace(-10, 20, 7), np.linspace(0, 20, 5), [0.0, 200.0, W_H, VEH.omega_max],
                            indexing="ij")
    vc, vp, w = vc.ravel(), vp.ravel(), w.ravel()
    B = vc.size
    rates = np.random.default_rng(1).uniform(-5, 5, (B, 3))
    st = _state(B, np.column_stack([vp, 0 * vp, vc]), rates, w[:, None])
    F = _run(BEMStage(VEH, [np.random.default_rng(i) for i in range(B)]), st, 30)
    assert np.isfinite(F).all() and np.isfinite(st.torque).all()
    out = ROT.solve(w, vc, vp, iterations=60)
    for k in ("T", "Q", "H", "M_r", "v"):
        assert np.isfinite(out[k]).all()
    assert np.all(out["T"][w == 0.0][(vc[w == 0.0] == 0) & (vp[w == 0.0] == 0)] == 0.0)
    # converged outside the vortex ring: the annulus equation holds to 0.1 % of the blade loading
    ring = (vc < 0) & (vc > -2.5 * 5.5)
    scale = np.abs(out["T"])[:, None] / (VEH.rotor_radius * 0.85) + 1e-3
    assert np.all(np.abs(out["residual"][~ring & (w > 0)]) < 1e-3 * scale[~ring & (w > 0)])


def test_simulator_runs_bem_in_the_c_pipeline_and_records_it():
    sim = QuadSim(VEH, 1, seeds=[0])
    assert type(sim.stage("aero")) is BEMStage
    imp = sim.implementation
    assert imp["aero"] == "bem" and imp["rotor"] == "c" and imp["period"] == "c"   # nominal: whole periods in C
    assert imp["stages"]["aero"] == "c" and sim.stage("aero").path == "c"
    lin = QuadSim(load_vehicle("iris"), 1)
    assert type(lin.stage("aero")) is not BEMStage        # the linear laws stay the default
    assert lin.implementation["aero"] == "linear"


def _descent_flight(native, period, scenario="nominal", wind=None, periods=45):
    """A hover command while sinking through the vortex ring (V_c from -5 m/s towards 0) from 30 m."""
    sim = QuadSim(VEH, 2, scenario=scenario, wind=wind, seeds=[4, 5], native_rotor=native, native_period=period)
    sim.set_state(p=[0.0, 0.0, 30.0], v=[[0.5, 0.0, -5.0], [0.0, -1.0, -4.0]])
    out = []
    for k in range(periods):
        sim.step_force(np.tile([0.3 * np.sin(k / 7), 0.0, VEH.mass * GRAVITY], (2, 1)), 0.1 * k)
        tr = sim.truth()
        out.append(np.concatenate([tr.p, tr.v, tr.q, tr.omega, sim.f_thrust, sim.f_aero, sim.rotor_omega,
                                   sim.state.extra["rotor_thrust"], sim.state.extra["rotor_torque"]], axis=1))
    return sim, np.array(out)


def test_c_bem_equals_the_numpy_bem_stage_over_flights():
    """The C pipeline's BEM (rotor.c) against the numpy definition (bem.py) through the vortex ring (VRS
    fluctuation on) and in heavy-tailed gusty flight: states and forces within 1e-12 (relative to their
    scale: measured 2e-16) over 1.5 s; whole C periods equal C step by step exactly."""
    from ddbench.sim import native_rotor

    if native_rotor.load_library() is None:
        pytest.skip(f"no native rotor library: {native_rotor.why_not()}")
    c, a = _descent_flight(True, True)
    assert c.implementation["period"] == "c" and not c.period_fallbacks
    assert (a[:10, :, 5] < -2.0).all() and VEH.bem.vrs_fluctuation > 0     # sinking inside the ring
    _, b = _descent_flight(False, False)
    assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()
    _, s = _descent_flight(True, False)
    assert np.array_equal(a, s)
    c, a = _descent_flight(True, True, "heavy-tailed", "dryden-moderate", periods=20)
    assert c.implementation["period"] == "python" and "impulses" in c.implementation["period_reason"]
    _, b = _descent_flight(False, False, "heavy-tailed", "dryden-moderate", periods=20)
    assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()


def test_bem_without_blade_table_is_a_config_error(tmp_path):
    from ddbench.errors import ConfigError

    f = tmp_path / "v.toml"
    f.write_text('extends = "iris"\nname = "x"\naero = "bem"\n')
    with pytest.raises(ConfigError, match="bem"):
        load_vehicle(f)


def test_pid_hover_with_bem_rotors_holds_within_a_few_cm():
    res = fly(FlightSpec(trajectory="hover", duration=6.0, vehicle="iris-bem"), PIDController(), seeds=[3])
    assert res.metrics[0]["rmse_m"] < 0.02          # measured 3 mm, as with the linear rotors


def test_extends_errors_name_the_file_and_field(tmp_path):
    from ddbench.errors import ConfigError

    f = tmp_path / "v.toml"
    f.write_text('extends = "no-such-vehicle"\nname = "x"\n')
    with pytest.raises(ConfigError, match=r"v\.toml: extends: unknown vehicle 'no-such-vehicle'"):
        load_vehicle(f)
    f.write_text(f'extends = "{f}"\nname = "x"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_vehicle(f)
