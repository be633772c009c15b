"""Position controllers on an ideal point mass with the residual structure of paper eq. 3.

Plant (ZOH, exact): m p̈ = u + m g_v + f_a, so the true residual is H = u − m̄ p̈ (eq. 3).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from baselines.l1_adaptive import L1AdaptiveController
from ddbench import GRAVITY
from ddbench.control.geometric import GeometricController
from ddbench.control.sliding import AdaptiveController, RobustController, SlidingModeController
from ddbench.errors import UserError
from ddbench.sim.vehicle import PositionLoopSpec
from ddbench.types import RefSample, State

G_V = np.array([0.0, 0.0, -GRAVITY])
VEH = SimpleNamespace(mass=1.545, inertia=np.array([0.029125, 0.029125, 0.055225]), max_thrust_total=28.28,
                      max_thrust=28.28, position_loop=PositionLoopSpec())
DT = 1.0 / 30.0


def quat_z_to(u: np.ndarray) -> np.ndarray:
    """Quaternions (B, 4) of the shortest rotation taking ẑ onto u/‖u‖ (perfect attitude tracking)."""
    n = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    q = np.concatenate([1.0 + n[:, 2:3], -n[:, 1:2], n[:, 0:1], np.zeros_like(n[:, :1])], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class PointMass:
    """m p̈ = u + m g_v + f_a with u held over each period (exact integration)."""

    def __init__(self, B=1, m=VEH.mass, p0=(0.0, 0.0, 1.0), f_a=(0.0, 0.0, 0.0)):
        self.m = m
        self.p = np.tile(np.asarray(p0, float), (B, 1))
        self.v = np.zeros((B, 3))
        self.a = np.zeros((B, 3))
        self.f_a = np.broadcast_to(np.asarray(f_a, float), (B, 3))
        self.q = np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))

    def state(self) -> State:
        return State(self.p.copy(), self.v.copy(), self.a.copy(), self.q.copy(), np.zeros_like(self.p))

    def step(self, u: np.ndarray, dt: float) -> None:
        self.a = (u + self.m * G_V + self.f_a) / self.m
        self.p = self.p + self.v * dt + 0.5 * self.a * dt * dt
        self.v = self.v + self.a * dt
        self.q = quat_z_to(u)


def hover_ref(p=(0.0, 0.0, 1.0)) -> RefSample:
    z = np.zeros(3)
    return RefSample(np.asarray(p, float), z, z, z, z)


def circle_ref(t: float, r=1.0, w=0.6) -> RefSample:
    c, s = np.cos(w * t), np.sin(w * t)
    p = np.array([r * c, r * s, 1.0 + 0.2 * s])
    v = np.array([-r * w * s, r * w * c, 0.2 * w * c])
    a = np.array([-r * w * w * c, -r * w * w * s, -0.2 * w * w * s])
    z = np.zeros(3)
    return RefSample(p, v, a, z, z)


def fly(ctrl, plant: PointMass, T: float, ref_fn, sigma=None, model="oracle", mass_step=None):
    """Closed loop; returns times, position errors (N, 3) and σ̂ (N,) if the controller logs it.

    model="oracle": Ĥ = H + sigma, solved exactly (u is affine in Ĥ with unit gain, so with
    u0 = command(Ĥ = 0): u = (m/m̄)(u0 + σ) − m g_v − f_a and Ĥ = u − u0).
    model="persist": Ĥ_k = H_{k−1} = u_{k−1} − m̄ a_{k−1}, the last measured residual.
    """
    sigma = np.zeros(3) if sigma is None else sigma
    ctrl.reset(plant.p.shape[0], VEH, DT)
    m_bar = ctrl.m_bar            # the vehicle's mass unless the gain m_bar is set
    ts, errs, sig = [], [], []
    H_prev = np.zeros_like(plant.p)
    for k in range(round(T / DT)):
        t = k * DT
        if mass_step is not None and t >= mass_step[0]:
            plant.m = VEH.mass + mass_step[1]
        ref = ref_fn(t)
        est = plant.state()
        if model == "oracle":
            u0 = ctrl.command(t, est, ref, np.zeros_like(plant.p))
            u = (plant.m / m_bar) * (u0 + sigma) - plant.m * G_V - plant.f_a
        else:
            u = ctrl.command(t, est, ref, H_prev)
        plant.step(u, DT)
        H_prev = u - m_bar * plant.a
        ts.append(t)
        errs.append(est.p - ref.broadcast(plant.p.shape[0]).p)
        sig.append(ctrl.diagnostics().get("sigma_hat", np.zeros(1))[0])
    return np.array(ts), np.array(errs)[:, 0], np.array(sig)


def test_smc_with_oracle_residual_converges_on_a_circle():
    t, e, _ = fly(SlidingModeController(), PointMass(p0=(0.0, 0.5, 0.5)), 20.0, circle_ref)
    n = np.linalg.norm(e, axis=1)
    assert n[0] > 0.9
    assert n[t > 15].max() < 2e-3


def test_smc_is_affine_in_h_hat_with_unit_gain():
    ctrl = SlidingModeController()
    ctrl.reset(4, VEH, DT)
    est = PointMass(B=4, p0=(0.3, -0.2, 1.4)).state()
    h = np.random.default_rng(0).normal(size=(4, 3)) * 5
    u0 = ctrl.command(0.0, est, circle_ref(1.0), np.zeros((4, 3)))
    u1 = ctrl.command(0.0, est, circle_ref(1.0), h)
    np.testing.assert_allclose(u1 - u0, h, atol=1e-12)


@pytest.mark.parametrize("ctrl_cls", [SlidingModeController, AdaptiveController, RobustController])
def test_constant_model_error_stays_inside_theorem_bound(ctrl_cls):
    sigma = np.array([1.0, 0.5, -0.5])
    sigma *= 2.0 / np.linalg.norm(sigma)                     # σ_m = 2 N
    ctrl = ctrl_cls("paper")             # unequal axes: with the spec's equal ones SMC sits on the bound itself
    t, e, _ = fly(ctrl, PointMass(), 25.0, circle_ref, sigma=sigma)
    bound = 2.0 / (ctrl.Lambda.min() * ctrl.Phi.min())
    steady = np.linalg.norm(e[t > 18], axis=1)
    assert steady.max() < bound
    if ctrl_cls is SlidingModeController:
        # closed loop m̄ṡ + Λs = σ: e → Φ⁻¹Λ⁻¹σ exactly
        np.testing.assert_allclose(e[-1], sigma / (ctrl.Lambda * ctrl.Phi), rtol=0.03, atol=2e-3)
    else:
        smc_t, smc_e, _ = fly(SlidingModeController("paper"), PointMass(), 25.0, circle_ref, sigma=sigma)
        assert steady.mean() < np.linalg.norm(smc_e[smc_t > 18], axis=1).mean()


def test_ac_sigma_hat_follows_adaptive_law_one_step():
    ctrl = AdaptiveController(nu=2.0, sigma0=0.1)
    ctrl.reset(2, VEH, DT)
    est = PointMass(B=2, p0=(0.4, 0.0, 1.0)).state()
    est.v[:] = [0.1, -0.2, 0.3]
    ctrl.command(0.0, est, hover_ref(), None)
    np.testing.assert_allclose(ctrl.diagnostics()["sigma_hat"], 0.1)     # σ̂(0) at the first step
    ctrl.command(DT, est, hover_ref(), None)
    s = est.v[0] + ctrl.Phi * (est.p[0] - [0.0, 0.0, 1.0])
    sn = np.linalg.norm(s)
    sig1 = ctrl.diagnostics()["sigma_hat"]
    exact = np.exp(-2 * DT) * 0.1 + (1 - np.exp(-2 * DT)) * sn / 2
    np.testing.assert_allclose(sig1, exact, rtol=1e-12)
    # the finite difference matches σ̂' = ‖s‖ − ν σ̂ to first order in dt
    np.testing.assert_allclose((sig1 - 0.1) / DT, sn - 2 * 0.1, rtol=0.05)
    assert np.allclose(ctrl.diagnostics()["s_norm"], sn)


def test_ac_sigma_hat_rises_after_payload_step_and_error_recovers():
    ctrl = AdaptiveController()
    t, e, sig = fly(ctrl, PointMass(), 25.0, lambda t: hover_ref(), model="persist", mass_step=(10.0, 0.4))
    n = np.linalg.norm(e, axis=1)
    before, after = (t > 7) & (t < 10), (t > 10) & (t < 13)
    assert n[before].max() < 1e-3
    assert sig[after].max() > 5 * sig[before].max()
    assert n[after].max() > 10 * n[before].max()            # the step disturbs the vehicle ...
    assert n[t > 20].max() < 0.2 * n[after].max()           # ... and the error recovers


def test_law_has_no_gravity_term_unless_feedforward_requested():
    # a model that supplies H (here the last measured residual) holds hover with the paper's law ...
    _, e, _ = fly(AdaptiveController(), PointMass(), 10.0, lambda t: hover_ref(), model="persist")
    assert np.abs(e[-30:]).max() < 1e-3
    # ... with no model at all (Ĥ = 0) the law has no gravity term and the vehicle sinks ...
    ctrl = AdaptiveController()
    plant = PointMass()
    ctrl.reset(1, VEH, DT)
    for k in range(150):
        plant.step(ctrl.command(k * DT, plant.state(), hover_ref(), None), DT)
    assert plant.p[0, 2] < 0.0
    # ... and the documented option gravity_feedforward (m_v g ẑ when h_hat is None) flies it
    ctrl = AdaptiveController(gravity_feedforward=True)
    plant = PointMass()
    ctrl.reset(1, VEH, DT)
    for k in range(300):
        plant.step(ctrl.command(k * DT, plant.state(), hover_ref(), None), DT)
    assert abs(plant.p[0, 2] - 1.0) < 1e-3


def run_l1(ctrl, dt: float, T: float, f_a=(3.0, 0.0, 0.0)):
    plant = PointMass(f_a=f_a)
    ctrl.reset(1, VEH, dt)
    est_hist, err = [], []
    for k in range(round(T / dt)):
        # the body z axis follows the command perfectly; the L1 reads it from est.q
        u = ctrl.command(k * dt, plant.state(), hover_ref(), None)
        plant.step(u, dt)
        est_hist.append(ctrl.diagnostics().get("sigma_hat_x", np.zeros(1))[0])
        err.append(np.linalg.norm(plant.p[0] - [0.0, 0.0, 1.0]))
    return np.array(est_hist), np.array(err)


def test_l1_estimates_constant_force_and_lowers_hover_error():
    T = 5.0                     # s, ≫ 5/ω_c = 0.5 s
    # at L1Quad's rate (400 Hz) the estimate is within a few % of the 3 N force after 5/ω_c
    est, _ = run_l1(L1AdaptiveController(), 0.0025, 1.5)
    k = round(0.5 / 0.0025)
    assert abs(est[k] - 3.0) < 0.09
    assert abs(est[-1] - 3.0) < 0.06
    # at the outer rate (30 Hz) it converges to the 3 N itself (the exact predictor's f̂, not the PWC
    # σ̂ = e^{A_v Ts} f), without sign flips, and cuts the hover error of the geometric baseline
    est30, err_l1 = run_l1(L1AdaptiveController(), DT, T)
    np.testing.assert_allclose(est30[-1], 3.0, rtol=0.01)
    assert np.all(np.diff(est30[: int(1.0 / DT)]) > -1e-9)
    geo = GeometricController()
    _, err_geo = run_l1(geo, DT, T)
    np.testing.assert_allclose(err_geo[-1], 3.0 / (VEH.mass * geo.kp[0]), rtol=0.03)   # f / (m k_p)
    assert err_l1[-1] < err_geo[-1] / 4


def test_gain_presets_exact_values():
    p = AdaptiveController("paper").g
    assert (p.Phi, p.Lambda, p.m_bar, p.sigma0, p.nu, p.varpi) == ((1.5, 1.5, 1.2), (2, 2, 4), None, 0.1, 2.0, 0.1)
    ctrl = AdaptiveController("paper")
    ctrl.reset(1, VEH, DT)
    assert ctrl.m_bar == VEH.mass                 # m̄ is the vehicle's mass (mass-mismatch is a scenario)
    assert p.switch == "smooth" and not p.per_axis and p.u_max is None and not p.gravity_feedforward
    r = AdaptiveController("reference-code").g
    assert (r.Lambda, r.Phi, r.nu, r.sigma0, r.sigma_floor) == ((2, 2, 8), (1.5, 1.5, 1.5), 1.0, 0.1, 1e-4)
    assert (r.switch, r.boundary, r.per_axis, r.adapt_dt_max, r.u_max) == ("sat", 0.1, True, 0.01, 16.0)
    g = GeometricController("paper").g
    np.testing.assert_allclose(np.array(g.kp) * 3.0, [18, 18, 27.6])     # L1Quad SITL forces for 3 kg
    np.testing.assert_allclose(np.array(g.kv) * 3.0, [4, 4, 6])
    l1 = L1AdaptiveController("paper").g
    assert (l1.a_v, l1.omega_c) == (-5.0, 10.0)
    o = SlidingModeController(Lambda=[1, 2, 3], Phi=0.5, m_bar=1.545).g
    assert (o.Lambda, o.Phi, o.m_bar) == ((1, 2, 3), (0.5, 0.5, 0.5), 1.545)


def test_bad_gains_and_inputs_raise_user_errors():
    with pytest.raises(UserError, match="unknown gain key.*Lambda.*Phi"):
        AdaptiveController(lambda_=2.0)
    with pytest.raises(UserError, match="Lambda"):
        AdaptiveController(Lambda=[1.0, -1.0, 1.0])
    with pytest.raises(UserError, match="preset"):
        SlidingModeController("fast")
    with pytest.raises(UserError, match="unknown gain key.*omega_c"):
        L1AdaptiveController(wc=3)
    ctrl = SlidingModeController()
    with pytest.raises(UserError, match="reset"):
        ctrl.command(0.0, PointMass().state(), hover_ref(), None)
    ctrl.reset(2, VEH, DT)
    with pytest.raises(UserError, match=r"h_hat must have shape \(2, 3\)"):
        ctrl.command(0.0, PointMass(B=2).state(), hover_ref(), np.zeros((2, 16, 3)))


@pytest.mark.parametrize("preset", ["paper", "reference-code"])
def test_commands_stay_finite_for_extreme_finite_inputs(preset):
    for ctrl in (AdaptiveController(preset), RobustController(preset), L1AdaptiveController()):
        ctrl.reset(3, VEH, DT)
        plant = PointMass(B=3, p0=(1e6, -1e6, 1e5))
        plant.v[:] = 1e4
        for k in range(50):
            u = ctrl.command(k * DT, plant.state(), hover_ref(), np.full((3, 3), 1e5) if ctrl.uses_model else None)
            assert np.all(np.isfinite(u))
            assert all(np.all(np.isfinite(v)) for v in ctrl.diagnostics().values())
    ref_ctrl = AdaptiveController("reference-code")
    ref_ctrl.reset(1, VEH, DT)
    u = ref_ctrl.command(0.0, PointMass(p0=(5.0, 5.0, 5.0)).state(), hover_ref(), np.zeros((1, 3)))
    assert np.linalg.norm(u) <= 16.0 + 1e-9
