"""The INDI position controller (ddbench.control.indi) flown by the closed-loop runner on the default Iris
(30 Hz outer loop, nominal scenario): hover, a position step, a step push, and its gain errors."""

from __future__ import annotations

import numpy as np
import pytest
from patching import patch_everywhere
from scipy.signal import lti, step

import ddbench.sim.sim as sim_module
import ddbench.trajectories as trajectories
from ddbench import GRAVITY
from ddbench.control.indi import GAIN_KEYS, INDIController
from ddbench.control.pid import PIDController
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly, measured_attitude_lag
from ddbench.eval.matrix import build_controller
from ddbench.sim.stage import Stage
from ddbench.sim.vehicle import load_vehicle
from ddbench.trajectories.trajectory import HOVER_POINT, Trajectory
from ddbench.types import RefSample, State

VEH = load_vehicle("iris")
PUSH_N, T_ON = 5.0, 3.0          # N along world +x, from t = 3 s


def tracking_error(log) -> np.ndarray:
    """(T,) ‖p_true − p_ref‖ (m)."""
    return np.linalg.norm(log.vec("true_p") - log.vec("ref_p"), axis=1)


class PositionStep(Trajectory):
    """Hover at HOVER_POINT, then at t0 the reference jumps by ``step`` (m) and stays (v = a = 0)."""

    name = "position-step"

    def __init__(self, step_m=(1.0, 0.0, 0.0), t0: float = 1.0, duration: float = 6.0):
        self.step_m, self.t0, self.duration = np.asarray(step_m, float), float(t0), float(duration)

    def length(self) -> float:
        return float(np.linalg.norm(self.step_m))

    def waypoints(self) -> np.ndarray:
        return np.array([HOVER_POINT, np.add(HOVER_POINT, self.step_m)])

    def at(self, t):
        p = np.asarray(HOVER_POINT, float) + (self.step_m if t >= self.t0 else 0.0)
        z = np.zeros(3)
        return RefSample(p, z, z.copy(), z.copy(), z.copy(), 0.0)


class WorldPush(Stage):
    """A constant world-frame force ``f`` (N) on the CoM from ``t_on`` (s) on, zero before."""

    name = "world_push"

    def __init__(self, f, t_on: float):
        self.f, self.t_on = np.asarray(f, float), float(t_on)

    def __call__(self, st) -> None:
        st.force_ext = np.broadcast_to(self.f if st.t >= self.t_on - 1e-9 else 0.0 * self.f, (st.batch, 3)).copy()


@pytest.fixture
def pushed(monkeypatch):
    """Every simulator built in the test carries the 5 N step push (a stage ahead of the impulses)."""
    real = sim_module.QuadSim

    class PushedSim(real):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.insert_stage("impulses", WorldPush((PUSH_N, 0.0, 0.0), T_ON))

    patch_everywhere(monkeypatch, real, PushedSim)


def test_hover_holds_within_2cm_rms_after_2s():
    res = fly(FlightSpec(trajectory="hover", duration=10), INDIController(), None, [0, 1])
    for log, m in zip(res.logs, res.metrics):
        assert not m["crashed"]
        e = tracking_error(log)[log.t >= 2.0]
        assert np.sqrt(np.mean(e ** 2)) < 0.02
        for ax in "xyz":                                 # the disturbance estimate is logged every step
            assert np.isfinite(log.df[f"indi_h_{ax}"]).all()


def test_position_step_reaches_90_percent_within_the_spec_time_without_overshoot(monkeypatch):
    """A 1 m step in x. The spec's error dynamics ë + 2ζωė + ω²e = 0 ([position_loop]: ω = 1.6 rad/s,
    ζ = 1) reach 90 % of a step at t₉₀ = x₉₀/ω (x₉₀ = 3.89 for ζ = 1: 2.43 s), read off the step response
    of ω²/(s² + 2ζωs + ω²); the thrust direction reaches a command only after the attitude loop's
    measured delay τ (ddbench.control.lag, 0.165 s), so the bound is t₉₀ + τ. An ideal ζ = 1 loop does
    not overshoot; allowed: 20 %."""
    real = trajectories.get_trajectory
    patch_everywhere(monkeypatch, real,
                     lambda name, *a, **kw: PositionStep() if name == "position-step" else real(name, *a, **kw))
    w, z = VEH.position_loop.bandwidth[0], VEH.position_loop.damping[0]
    tt, y = step(lti([w * w], [1.0, 2 * z * w, w * w]), T=np.linspace(0.0, 20.0 / w, 20001))
    t_bound = tt[np.argmax(y >= 0.9)] + measured_attitude_lag("iris")
    assert 2.4 < t_bound < 2.7                           # 2.43 s + 0.165 s on the Iris

    log = fly(FlightSpec(trajectory="position-step", hold=0.0), INDIController(), None, [0]).logs[0]
    x = log.vec("true_p")[:, 0] - HOVER_POINT[0]
    after = log.t >= 1.0
    t90 = log.t[after][np.argmax(x[after] >= 0.9)] - 1.0
    assert x[after].max() >= 0.9 and t90 <= t_bound
    assert x.max() - 1.0 < 0.2
    assert abs(x[-1] - 1.0) < 0.02                       # and it settles on the new point


def test_step_push_is_estimated_within_half_a_second_and_compensated(pushed):
    """A constant 5 N world-frame push along +x from t = 3 s, on hover (three seeds).

    INDI's force command is u = m ν + h, h = u_f − m a_f its filtered estimate of the force the thrust
    does not explain, H = m g ẑ − f_ext (f_ext: the logged ``f_aero``, the push plus the rotor and body
    drag). From 0.5 s after the onset on, h is within 5 % of the push (0.25 N) of H (both averaged over
    0.2 s against sensor noise). The vehicle drifts before the thrust turns (3.2 m/s² for the attitude
    loop's 0.165 s and more), and the spec's PD loop (ω = 1.6 rad/s, ζ = 1) then brings it back at its own
    pace, so from 3 s (≈ 5/ω) after the onset on the position error is < 5 cm and the logged thrust
    u = R [0, 0, T] compensates ≥ 95 % of the push (its mean over that time against the hover command).
    The peak error is less than half PID's (whose integrator must take up the push)."""
    spec = FlightSpec(trajectory="hover", duration=8.0, hold=0.0)
    res = fly(spec, INDIController(), None, [0, 1, 2])
    pid = fly(spec, PIDController(), None, [0, 1, 2])
    f = np.array([PUSH_N, 0.0, 0.0])
    for log, pid_log in zip(res.logs, pid.logs):
        t, u, e = log.t, log.vec("u"), tracking_error(log)
        h = np.column_stack([log.df[f"indi_h_{ax}"].to_numpy() for ax in "xyz"])
        f_ext = np.vstack([np.zeros((1, 3)), log.vec("f_aero")[:-1]])   # row k: the period before step k
        H = VEH.mass * GRAVITY * np.array([0.0, 0.0, 1.0]) - f_ext
        before = (t >= 2.0) & (t < T_ON)
        assert e[before].max() < 0.01 and np.abs(H[before] - h[before]).max() < 0.25
        late = t >= T_ON + 0.5
        assert np.abs(moving_mean(h) - moving_mean(H))[late].max() <= 0.05 * PUSH_N
        settled = t >= T_ON + 3.0
        assert e[settled].max() < 0.05
        assert np.abs(u[settled].mean(0) - u[before].mean(0) + f).max() <= 0.05 * PUSH_N
        assert e[t >= T_ON].max() < 0.5 * tracking_error(pid_log)[pid_log.t >= T_ON].max()


def moving_mean(x: np.ndarray, n: int = 6) -> np.ndarray:
    """(T, 3) trailing mean over n rows (the first n − 1 rows over fewer)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    k = np.arange(1, len(x) + 1)
    lo = np.maximum(k - n, 0)
    return (c[k] - c[lo]) / (k - lo)[:, None]


def test_unknown_gain_or_preset_is_a_one_line_user_error():
    with pytest.raises(UserError) as err:
        INDIController(kp=1.0, k_i=2.0)
    msg = str(err.value)
    assert "\n" not in msg and "k_i" in msg and all(k in msg for k in GAIN_KEYS)
    with pytest.raises(UserError, match="allowed"):
        build_controller("indi", "spec", {"ki": 1.0})     # the registered entry point, as a task builds it
    with pytest.raises(UserError, match="preset 'paper'"):
        build_controller("indi", "paper")
    for bad in ({"filter_hz": 0.0}, {"kp": [1.0, -1.0, 1.0]}, {"tau_act": -0.01}):
        with pytest.raises(UserError):
            INDIController(**bad)
    ctrl = INDIController(filter_hz=20.0)
    with pytest.raises(UserError, match="Nyquist"):
        ctrl.reset(1, VEH, 1 / 30)


def test_ignores_h_hat_and_survives_a_non_finite_estimate():
    ctrl = INDIController(kp=4.0, filter_hz=3.0, tau_act=0.0)
    assert ctrl.uses_model is False and ctrl.name == "indi"
    B = 3
    ctrl.reset(B, VEH, 1 / 30)
    assert np.allclose(ctrl.kp, 4.0) and ctrl.tau_act == 0.0
    ref = RefSample(np.array(HOVER_POINT), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))
    est = State(np.tile(HOVER_POINT, (B, 1)), np.zeros((B, 3)), np.zeros((B, 3)), quat, np.zeros((B, 3)))
    hover = np.tile([0.0, 0.0, VEH.mass * GRAVITY], (B, 1))
    assert np.allclose(ctrl.command(0.0, est, ref, None), hover)            # at rest on the hover command
    twin = INDIController(kp=4.0, filter_hz=3.0, tau_act=0.0)
    twin.reset(B, VEH, 1 / 30)
    twin.command(0.0, est, ref, np.full((B, 3), 1e3))
    est.a[1] = np.nan
    u, u_twin = ctrl.command(1 / 30, est, ref, None), twin.command(1 / 30, est, ref, np.full((B, 3), -7.0))
    assert np.array_equal(u, u_twin) and np.isfinite(u).all() and u.shape == (B, 3)
    assert set(ctrl.diagnostics()) == {"indi_h_x", "indi_h_y", "indi_h_z"}
