"""Hidden-state scenarios: cable-suspended payload (energy, equilibrium pull, the vehicle's momentum
bookkeeping), a rotor losing efficiency once at a seeded time, battery sag on a discharge curve."""

import mujoco
import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.sim.hidden import LIPO_OCV, cell_voltage
from ddbench.sim.mjcf import build_mjcf
from ddbench.sim.scenario import CablePayloadSpec, Scenario, load_scenario
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle

VEH = load_vehicle("iris")


def _hover(sim, seconds, extra_kg=0.0, record=None, hold=False):
    """Hover at a constant force (m + extra) g, or with ``hold`` an altitude PI loop on the truth
    (so a thrust loss does not sink the vehicle into the ground effect)."""
    m = VEH.mass + extra_kg
    u = np.tile([0.0, 0.0, m * GRAVITY], (sim.batch, 1))
    z0, integ = sim.truth().p[:, 2].copy(), np.zeros(sim.batch)
    out = []
    for _ in range(int(round(seconds * sim.outer_hz))):
        if hold:
            tr = sim.truth()
            integ += (z0 - tr.p[:, 2]) * sim.dt_outer
            u[:, 2] = m * (GRAVITY + 4.0 * (z0 - tr.p[:, 2]) - 3.0 * tr.v[:, 2] + 2.0 * integ)
        sim.step_force(u)
        if record is not None:
            out.append(record(sim))
    return out


# ---- cable-suspended payload ------------------------------------------------------------------
def test_pendulum_energy_conserved_with_the_vehicle_held():
    """Vehicle welded in place (its free joint removed), payload swung 30 deg: E = KE + m g (z - z_low)
    stays within 0.1 % of E_0 = m g L (1 - cos 30 deg) over 10 s of RK4 at the simulator's dt."""
    L, m = 0.75, 0.4
    xml = build_mjcf(VEH, 0.002, CablePayloadSpec(length=L, mass=m)).replace('<freejoint name="root"/>', "")
    model = mujoco.MjModel.from_xml_string(xml)
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    data = mujoco.MjData(model)
    th = np.deg2rad(30.0)
    data.qpos[:] = [np.cos(th / 2), np.sin(th / 2), 0.0, 0.0]       # ball joint: 30 deg about x
    mujoco.mj_forward(model, data)
    z_low = -L                                                       # payload CoM hanging straight down
    energy = lambda: data.energy[1] + m * GRAVITY * (data.xipos[2, 2] - z_low)    # KE (MuJoCo) + PE
    E0 = m * GRAVITY * L * (1 - np.cos(th))
    assert energy() == pytest.approx(E0, rel=1e-9)
    Es, zs = [], []
    for _ in range(5000):                                            # 10 s
        mujoco.mj_step(model, data)
        Es.append(energy())
        zs.append(data.xipos[2, 2])
    assert np.max(np.abs(np.array(Es) - E0)) < 1e-3 * E0
    assert np.min(zs) == pytest.approx(z_low, abs=1e-3)              # it really swings through the bottom


def _cable_sim(B=2, swing=0.0, **kw):
    sc = Scenario(name="cable-test", cable_payload=CablePayloadSpec(length=0.75, mass=0.4, initial_swing_deg=swing))
    return QuadSim(VEH, B, scenario=sc, **kw)


def test_equilibrium_pull_is_payload_weight_and_step_path_is_chosen():
    sim = _cable_sim()
    assert sim.period_backend == "python" and "cable_payload" in sim.period_reason
    f = np.array(_hover(sim, 2.0, 0.4, lambda s: s.f_cable.copy()))
    np.testing.assert_allclose(f[-30:, :, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(f[-30:, :, 2], -0.4 * GRAVITY, rtol=0.01)
    # the pull counts in f_aero, so the momentum identity holds: m a = m g_v + f_thrust + f_aero
    m = sim.mass[:, None]
    np.testing.assert_allclose(m * sim.truth().a, m * np.array([0, 0, -GRAVITY]) + sim.f_thrust + sim.f_aero,
                               atol=1e-9)


def _payload_com(sim, L=0.75):
    """World position of the payload's CoM from qpos: p + R(q_vehicle) R(q_joint) [0, 0, -L]."""
    out = np.empty((sim.batch, 3))
    for b in range(sim.batch):
        qp = sim._qpos[b]
        q = np.empty(4)
        mujoco.mju_mulQuat(q, qp[3:7].copy(), qp[7:11].copy())
        r = np.empty(3)
        mujoco.mju_rotVecQuat(r, np.array([0.0, 0.0, -L]), q)
        out[b] = qp[:3] + r
    return out


def test_swinging_pull_matches_payload_momentum():
    """While it swings (25 deg start), the reported pull equals -m_p (a_p - g_v), a_p from the
    payload CoM's second difference (independent of the vehicle's bookkeeping), within 3 % of m_p g."""
    sim = _cable_sim(B=2, swing=25.0, seeds=[3, 4])
    assert (sim.cable_swing0 > 0).all()
    rec = _hover(sim, 3.0, 0.4, lambda s: (_payload_com(s), s.f_cable.copy(), s.t))
    x = np.array([r[0] for r in rec])
    f = np.array([r[1] for r in rec])
    t = np.array([r[2] for r in rec])[:, None, None]                  # 16 or 17 physics steps per tick
    h0, h1 = t[1:-1] - t[:-2], t[2:] - t[1:-1]
    a_p = 2 * ((x[2:] - x[1:-1]) / h1 - (x[1:-1] - x[:-2]) / h0) / (h0 + h1)    # around tick k+1
    pull = -0.4 * (a_p - np.array([0, 0, -GRAVITY]))
    f_mid = (h0 * f[1:-1] + h1 * f[2:]) / (h0 + h1)                  # the two periods around that tick
    assert np.abs(f[:, :, :2]).max() > 0.5                           # it does swing sideways
    np.testing.assert_allclose(f_mid, pull, atol=0.03 * 0.4 * GRAVITY)


# ---- rotor loss --------------------------------------------------------------------------------
def test_rotor_loss_happens_once_at_a_seeded_time_with_size_in_range():
    sc = load_scenario("rotor-loss").model_copy(update={"rotor_loss": load_scenario("rotor-loss").rotor_loss.model_copy(
        update={"window": (1.0, 4.0)})})                # onsets inside a short test flight
    seeds = [11, 12, 13, 14, 15, 16]
    sim = QuadSim(VEH, len(seeds), scenario=sc, seeds=seeds)
    assert sim.period_reason is None                 # the factors are known ahead: C periods still run
    rl = sim.rotor_loss
    assert ((rl.onset >= 1.0) & (rl.onset <= 4.0)).all() and len(np.unique(rl.onset)) == len(seeds)
    assert ((rl.loss >= 0.2) & (rl.loss <= 0.4)).all()
    rec = _hover(sim, 5.0, 0.0, hold=True, record=lambda s: (s.t, np.broadcast_to(s.state.thrust_scale, (s.batch, 4)).copy(),
                                             s.state.extra["rotor_thrust"] / s.state.rotor_omega**2))
    t = np.array([r[0] for r in rec])
    scale = np.array([r[1] for r in rec])                           # (ticks, B, 4)
    kf = np.array([r[2] for r in rec])
    for b in range(len(seeds)):
        changed = np.flatnonzero(np.any(np.diff(scale[:, b], axis=0) != 0, axis=1))
        assert len(changed) == 1                                       # once
        k = changed[0] + 1
        assert t[k - 1] - sim.dt_outer < rl.onset[b] <= t[k] + 1e-12   # in the period it was drawn for
        lost = np.flatnonzero(scale[k, b] < 1)
        assert lost.tolist() == [rl.rotor[b]]
        assert scale[k, b, rl.rotor[b]] == pytest.approx(1 - rl.loss[b], rel=1e-12)
        # the realised thrust per w^2 of that rotor against the others' (same inflow at hover)
        others = np.delete(kf[-1, b], rl.rotor[b]).mean()
        assert kf[-1, b, rl.rotor[b]] / others == pytest.approx(1 - rl.loss[b], rel=0.01)
    again = QuadSim(VEH, 2, scenario=sc, seeds=seeds[:2]).rotor_loss     # seeded: the same draws per trial
    np.testing.assert_array_equal(again.onset, rl.onset[:2])


# ---- battery sag -------------------------------------------------------------------------------
def test_battery_sag_is_monotone_with_the_stated_end_magnitude():
    """battery-sag: thrust per w^2 falls monotonically to (V(0.25)/V(0.85))^2 = 0.845 at 30 s
    (-15.5 %, the scenario's stated figure), in the realised rotor thrust too."""
    assert cell_voltage(1.0) == LIPO_OCV[-1] == 4.2 and cell_voltage(0.5) == 3.84
    sim = QuadSim(VEH, 1, scenario="battery-sag", seeds=[0])
    assert sim.period_reason is None
    rec = _hover(sim, 30.0, 0.0, hold=True, record=lambda s: (s.t, float(np.ravel(s.state.thrust_scale)[0]),
                                            float(np.mean(s.state.extra["rotor_thrust"] / s.state.rotor_omega**2))))
    t, s, kf = (np.array(c) for c in zip(*rec))
    assert (np.diff(s) <= 0).all() and s[0] > 0.999
    assert s[-1] == pytest.approx(0.845, abs=0.0005)
    assert s[-1] == pytest.approx((cell_voltage(0.85 - 0.02 * (t[-1] - sim.dt)) / cell_voltage(0.85)) ** 2, rel=1e-12)
    assert kf[-1] / kf[30] == pytest.approx(s[-1] / s[30], rel=0.01)   # from 1 s on (motor transient)
    assert abs(sim.truth().p[0, 2] - 0.8) < 0.05 and not sim.crashed.any()


@pytest.mark.parametrize("scenario", ["rotor-loss", "battery-sag"])
def test_whole_period_path_flies_the_hidden_factors_like_step_by_step(scenario):
    runs = []
    for period in (True, False):
        sim = QuadSim(VEH, 2, scenario=scenario, seeds=[5, 6], native_period=period)
        _hover(sim, 4.0, 0.0, hold=True)
        runs.append(sim.truth().p)
    np.testing.assert_array_equal(runs[0], runs[1])


def test_hidden_state_task_validates_and_covers_every_hidden_state():
    from ddbench.eval.task import cells, load_task

    cfg = load_task("hidden-state")
    got = {(c["scenario"], c["wind"]) for c in cells(cfg)}
    assert got == {("nominal", "none"), ("suspended-payload", "none"), ("rotor-loss", "none"),
                   ("battery-sag", "none"), ("nominal", "hmm-regimes")}
    assert {c["speed"] for c in cells(cfg)} == {0.4, 1.0} and cfg.trials == 3
    assert {"PID", "L1", "GP-AC", "DNN-AC", "GPT-AC", "DM-AC"} <= set(cfg.methods)
