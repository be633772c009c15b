"""Position controllers in the MuJoCo Iris simulator (30 Hz outer loop, 500 Hz physics, nominal noise).

Residual of eq. 3 w.r.t. the command: H = u − m̄ p̈ (p̈ the true mean acceleration over the period), so the
closed loop of the sliding law is m̄ṡ + Λs = H − Ĥ and the realised model error is σ = H − Ĥ.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.l1_adaptive import L1AdaptiveController
from ddbench import GRAVITY
from ddbench.control.geometric import GeometricController
from ddbench.control.pid import PIDController
from ddbench.control.sliding import AdaptiveController
from ddbench.sim.sim import QuadSim
from ddbench.sim.stage import Stage
from ddbench.sim.vehicle import load_vehicle
from ddbench.trajectories import get_trajectory

G_V = np.array([0.0, 0.0, -GRAVITY])
VEH = load_vehicle("iris")


class ConstantForce(Stage):
    """A constant external world force (N) on the CoM."""

    name = "constant_force"

    def __init__(self, f):
        self.f = np.asarray(f, dtype=float)

    def __call__(self, st) -> None:
        st.force_ext = np.broadcast_to(self.f, (st.batch, 3)).copy()


def physical_oracle(sim, est, m_bar, mass):
    """Ĥ = (m − m̄) p̈ − m g_v − f_aero with the Kalman p̈ and the aero force of the last period."""
    return (mass - m_bar) * est.a - mass * G_V - sim.f_aero


def measured_residual(u_prev, est, m_bar):
    """Ĥ = R e3 (u_{t−1}·R e3) − m̄ p̈: the residual measured one period ago with the applied thrust."""
    z = est.rotation()[:, :, 2]
    return z * np.einsum("bi,bi->b", u_prev, z)[:, None] - m_bar * est.a


def fly(ctrl, traj, model=None, payload_events=(), force=None):
    """Returns t (N,), true position error norm (N,), realised σ = H − Ĥ norm (N,), σ̂ (N,)."""
    sim = QuadSim(VEH, 1, scenario="nominal", wind="none", seeds=[0], p0=traj.at(0.0).p,
                  payload_events=list(payload_events))
    if force is not None:
        sim.insert_stage("impulses", ConstantForce(force))
    ctrl.reset(1, VEH, sim.dt_outer)
    m_bar = getattr(ctrl, "m_bar", 1.0)
    est, u = sim.observe(), np.array([[0.0, 0.0, VEH.mass * GRAVITY]])
    out = {k: [] for k in ("t", "err", "sigma", "sigma_hat")}
    for _ in range(round(traj.duration / sim.dt_outer)):
        t, ref = sim.t, traj.at(sim.t).broadcast(1)
        h = None
        if model == "oracle":
            h = physical_oracle(sim, est, m_bar, VEH.mass)
        elif model == "measured":
            h = measured_residual(u, est, m_bar)
        p_true = sim.truth().p
        u = ctrl.command(t, est, ref, h)
        sim.step_force(u, ref.yaw)
        H = u - m_bar * sim.truth().a
        out["t"].append(t)
        out["err"].append(np.linalg.norm(p_true - ref.p))
        out["sigma"].append(np.linalg.norm(H - h) if h is not None else np.nan)
        out["sigma_hat"].append(ctrl.diagnostics().get("sigma_hat", np.zeros(1))[0])
        est = sim.observe()
    assert not sim.crashed.any()
    return {k: np.array(v) for k, v in out.items()}


def test_ac_with_oracle_residual_tracks_complex_a_inside_theorem_bound():
    ctrl = AdaptiveController()
    r = fly(ctrl, get_trajectory("complex-a"), model="oracle")
    steady = r["t"] > 3.0
    sigma_m = r["sigma"][steady].max()
    bound = sigma_m / (ctrl.Lambda.min() * ctrl.Phi.min())
    rmse = np.sqrt(np.mean(r["err"][steady] ** 2))
    print(f"\ncomplex-a AC+oracle: max err {r['err'][steady].max():.4f} m, RMSE {rmse:.4f} m, "
          f"sigma_m {sigma_m:.3f} N, bound {bound:.4f} m")
    assert r["err"][steady].max() < bound
    assert rmse < 0.05


def test_payload_step_during_hover_ac_adapts_and_recovers_pid_compared():
    traj = get_trajectory("hover", duration=20.0)
    ac = fly(AdaptiveController(), traj, model="measured", payload_events=[(10.0, 0.4)])
    pid = fly(PIDController(), traj, payload_events=[(10.0, 0.4)])
    t = ac["t"]
    before, after, late = (t > 7) & (t < 10), (t >= 10) & (t < 13), t > 17
    for name, r in (("AC+measured H", ac), ("PID", pid)):
        print(f"\n{name}: err before {r['err'][before].max():.4f} m, peak after {r['err'][after].max():.4f} m, "
              f"late {r['err'][late].max():.4f} m, sigma_hat before {r['sigma_hat'][before].max():.4f} "
              f"peak {r['sigma_hat'][after].max():.4f} N")
    # σ̂ answers the step; with m̄ = the vehicle's mass the measured residual carries most of the payload
    # (measured: σ̂ rose 1.6×; it rose > 2× when m̄ was 1 kg and H carried 0.55 kg of model error)
    assert ac["sigma_hat"][after].max() > 1.2 * ac["sigma_hat"][before].max()
    assert ac["err"][after].max() > 2 * ac["err"][before].max()
    late_rms = np.sqrt(np.mean(ac["err"][late] ** 2))      # RMS: the hover wanders ~1 cm with noise
    assert late_rms < 0.5 * ac["err"][after].max()
    assert ac["err"][late].max() < 0.05


def test_l1_lowers_hover_error_under_constant_lateral_force():
    traj = get_trajectory("hover", duration=8.0)
    f = (3.0, 0.0, 0.0)
    geo_ctrl = GeometricController()
    geo = fly(geo_ctrl, traj, force=f)
    l1 = fly(L1AdaptiveController(), traj, force=f)
    late = geo["t"] > 5.0
    e_geo, e_l1 = geo["err"][late].mean(), l1["err"][late].mean()
    est = l1["sigma_hat"][late].mean()
    print(f"\n3 N lateral force: geometric {e_geo:.4f} m, L1 {e_l1:.4f} m, L1 |sigma_hat| {est:.3f} N")
    assert e_geo == pytest.approx(3.0 / (VEH.mass * geo_ctrl.kp[0]), rel=0.15)      # f / (m k_p)
    assert e_l1 < e_geo / 3
    assert 0.75 * 3.0 < est < 1.05 * 3.0
