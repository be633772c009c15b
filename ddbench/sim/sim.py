"""Batched MuJoCo quadrotor simulator: B trials in lockstep, physics at dt (2 ms), outer loop at
``outer_hz`` (30 Hz) on a time accumulator.

Each physics step runs the named stages (default order)

    wind -> thrust_scale -> command_delay -> inner_loop -> motors -> aero -> impulses

on a shared :class:`~ddbench.sim.stage.StepState`, applies the world wrench (force_thrust +
force_aero + force_ext, torque) at the CoM through ``xfrc_applied`` and advances every live trial
one RK4 step in a persistent ``mujoco.batch.Batch``. A crashed trial is frozen. The aero stage is
the linear :class:`~ddbench.sim.aero.AeroStage` or, for a vehicle with ``aero = "bem"``, the
blade-element :class:`~ddbench.sim.bem.BEMStage`.

How a step runs is planned once, at construction (and again only when a stage is replaced or
inserted): :func:`~ddbench.sim.plan.build_plan` picks the C rotor pipeline
(:mod:`~ddbench.sim.native_rotor`: inner loop, motors and aero in one call, derived from and tested
against the numpy stages) or the numpy stages, and whether whole outer periods run in one
``Batch.step(nstep=n)`` call with the C pipeline as MuJoCo's control callback — no Python between
the physics steps, the stages ahead of it evaluated for the n steps first (``sequence`` methods),
the same flight bit for bit (tested). That needs nothing but the built-in stages acting between the
steps (no impulses, no custom stage, a wind that does not read the position, no cable payload).
Every choice and its reason is in :attr:`QuadSim.implementation` (and each stage is told its path);
a user's replacement that costs the C pipeline warns once. A period that must still go step by step
(a crashed trial, a payload event inside it) is counted in ``period_fallbacks``.

Momentum bookkeeping: over one outer period of n physics steps,
    a_true = (v_end - v_start)/(n dt) = g_v + mean_k(F_thrust,k + F_other,k)/m
exactly (RK4 integrates a held wrench on the CoM exactly), so
``mass * truth().a == mass * g_v + f_thrust + f_aero`` to rounding.

Hidden states (scenario ``rotor_loss``, ``battery``: :mod:`.hidden`, factors of the thrust scale,
drawn from a fifth per-trial stream; ``cable_payload``: a payload body on a ball joint, :mod:`.mjcf`).
With a cable payload the C period path cannot run (its callback handles the vehicle's free joint
only; the plan says so); the cable's pull on the vehicle over a period,
F_cable = mass (v_end - v_start)/(n dt) - mass g_v - mean_k(F_thrust,k + F_other,k), is reported
as ``f_cable`` and counted in ``f_aero`` so that the identity above still holds.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import mujoco.batch
import numpy as np

from ddbench import GRAVITY, OUTER_RATE_HZ
from ddbench.accel.build import ISAS
from ddbench.control.attitude import force_to_attitude
from ddbench.errors import ConfigError, UserError
from ddbench.sim import crash
from ddbench.sim.aero import AeroStage
from ddbench.sim.bem import BEMStage
from ddbench.sim.disturbance import CommandDelayStage, ImpulseStage, ThrustScaleStage, WindStage
from ddbench.sim.hidden import BatterySag, RotorLoss
from ddbench.sim.inner_loop import InnerLoopStage
from ddbench.sim.mjcf import build_model
from ddbench.sim.motors import MotorStage
from ddbench.sim.native_rotor import PeriodInputs
from ddbench.sim.open_loop import OpenLoopStage
from ddbench.sim.payload import PayloadSchedule
from ddbench.sim.plan import StepPlan, build_plan
from ddbench.sim.scenario import Scenario, draw_thrust_scales, load_scenario, trial_streams
from ddbench.sim.sensors import Sensors
from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import Vehicle
from ddbench.sim.wind import MarkovWind, SumWind, WindModel, make_wind
from ddbench.types import State

G_V = np.array([0.0, 0.0, -GRAVITY])


def _check_arguments(vehicle, batch, dt: float, outer_hz: float, rotor_isa: str) -> None:
    """UserError unless QuadSim's vehicle, batch, dt (s), outer_hz (Hz) and rotor_isa are valid."""
    if not isinstance(vehicle, Vehicle):
        raise UserError(f"QuadSim: vehicle must be a Vehicle (load_vehicle), got {type(vehicle).__name__}")
    if int(batch) < 1:
        raise UserError(f"QuadSim: batch must be >= 1, got {batch}")
    if not (0 < dt <= 0.01):
        raise UserError(f"QuadSim: dt must be in (0, 0.01] s, got {dt}")
    if not (0 < outer_hz <= 1.0 / dt):
        raise UserError(f"QuadSim: outer_hz must be in (0, 1/dt], got {outer_hz}")

    if rotor_isa not in ISAS:
        raise UserError(f"QuadSim: rotor_isa must be one of {', '.join(ISAS)}, got {rotor_isa!r}")


def _flight_wind(sc: Scenario, wind) -> WindModel:
    """The wind model flown: the flight's ``wind`` or the scenario's own, plus its gust regimes if any."""
    # None and "none" (the default of a task cell and of `fly`) fly the scenario's own wind (still air
    # when it names none); a flight's wind and a scenario's are never both given: one rule for every caller
    own = wind is None or (isinstance(wind, str) and wind == "none")
    if not own and sc.wind is not None:     # never drop one silently (ddbench.eval.validate.wind_conflict)
        raise ConfigError(f"wind: scenario '{sc.name}' brings its own wind; a flight's wind cannot replace it "
                          f"(give wind \"none\" or a scenario without a wind)")
    wm = make_wind(sc.wind if own else wind)
    if sc.gust_regimes is not None:
        gr = sc.gust_regimes
        wm = SumWind([wm, MarkovWind([make_wind(r, f"scenario {sc.name}: gust_regimes.regimes.{i}")
                                      for i, r in enumerate(gr.regimes)], gr.mean_dwell)])
    return wm

class QuadSim:
    def __init__(self, vehicle: Vehicle, batch: int = 1, *, scenario: Scenario | str = "nominal",
                 wind: WindModel | str | dict | None = None, payload_kg: float | np.ndarray = 0.0,
                 seeds: Sequence[int] | None = None, p0=(0.0, 0.0, 0.8), yaw0: float = 0.0,
                 dt: float = 0.002, outer_hz: float = OUTER_RATE_HZ,
                 payload_events: Sequence[tuple[float, float]] = (), native_rotor: bool = True,
                 native_period: bool = True, rotor_isa: str = "native"):
        _check_arguments(vehicle, batch, dt, outer_hz, rotor_isa)
        self._rotor_isa = rotor_isa
        B = self.batch = int(batch)
        self.vehicle = vehicle
        self.dt = float(dt)
        self.outer_hz = float(outer_hz)
        self.dt_outer = 1.0 / self.outer_hz
        self.scenario = load_scenario(scenario)
        seeds = list(range(B)) if seeds is None else [int(s) for s in seeds]
        if len(seeds) != B:
            raise UserError(f"QuadSim: got {len(seeds)} seeds for batch {B}")
        self.seeds = seeds
        rng_flight, rng_wind, rng_sens, rng_imp, rng_hidden, rng_aero = trial_streams(seeds)

        # ---- per-flight draws, wind -------------------------------------------------------
        sc = self.scenario
        self.motor_efficiency, self.density_scale = draw_thrust_scales(sc, rng_flight)
        scale0 = self.motor_efficiency * self.density_scale
        self.wind = _flight_wind(sc, wind)
        self.wind.reset(rng_wind, self.dt)

        # ---- MuJoCo, step state and stages, bookkeeping ---------------------------------------
        self._build_mujoco(payload_kg, payload_events, p0, yaw0, rng_hidden)
        self._build_stages(scale0, rng_flight, rng_sens, rng_imp, rng_hidden, rng_aero)
        self._init_bookkeeping()

        # ---- the step plan (.plan) --------------------------------------------------------------
        self._native_rotor, self._native_period = bool(native_rotor), bool(native_period)
        cable = sc.cable_payload
        self._blocked_period = None if cable is None else (
            f"scenario {sc.name}: cable_payload adds a ball joint (nq = {self.model.nq}); "
            "the C period callback handles the vehicle's free joint only")
        #: periods that ran step by step although the plan runs them in C, by reason (payload event, crash)
        self.period_fallbacks: dict[str, int] = {}
        self._plan: StepPlan | None = None
        self._replan(warn=True)
        self._est = self.sensors.measure(self._truth_state(np.zeros((B, 3))))

    def _build_mujoco(self, payload_kg, payload_events, p0, yaw0, rng_hidden) -> None:
        """The payload schedule, the MuJoCo model and batch (bound arrays) and the initial pose (m, rad)."""
        B, vehicle, cable = self.batch, self.vehicle, self.scenario.cable_payload
        self.payload = PayloadSchedule(vehicle.mass, payload_kg, B, payload_events)
        self.model = build_model(vehicle, self.dt, cable)
        self._mj = mujoco.batch.Batch(self.model, B, nthread=1, persistent=True)
        self._qpos = self._mj.bind("qpos")
        self._qvel = self._mj.bind("qvel")
        self._xfrc = self._mj.bind("xfrc_applied")
        self._body_mass = self._mj.expand("body_mass")
        self._body_inertia = self._mj.expand("body_inertia")
        self._set_mass()
        p0 = np.broadcast_to(np.asarray(p0, dtype=float), (B, 3))
        yaw0 = np.broadcast_to(np.asarray(yaw0, dtype=float), (B,))
        self._qpos[:, :3] = p0
        self._qpos[:, 3] = np.cos(yaw0 / 2)
        self._qpos[:, 4:6] = 0.0
        self._qpos[:, 6] = np.sin(yaw0 / 2)
        self._qvel[:] = 0.0
        self.cable_swing0 = np.zeros(B)
        if cable is not None:                  # the cable swung by theta ~ U[0, max] at a uniform azimuth
            th = np.array([np.deg2rad(g.uniform(0.0, cable.initial_swing_deg)) for g in rng_hidden])
            az = np.array([g.uniform(0.0, 2 * np.pi) for g in rng_hidden])
            self._qpos[:, 7] = np.cos(th / 2)
            self._qpos[:, 8] = np.sin(th / 2) * np.cos(az)
            self._qpos[:, 9] = np.sin(th / 2) * np.sin(az)
            self._qpos[:, 10] = 0.0
            self.cable_swing0 = th
        self._mj.bind("userdata")[:, 0] = np.arange(B)      # each trial's index, for rotor.c's callback
        self._mj.forward()
        self._xmat = self._mj.bind("xmat")
        self._xfrc_body = (self._xfrc[:, 1, :3], self._xfrc[:, 1, 3:])     # the vehicle's force, torque rows
        self._sums = (np.zeros((B, 3)), np.zeros((B, 3)))                 # F_thrust, F_other over a period

    def _build_stages(self, scale0, rng_flight, rng_sens, rng_imp, rng_hidden, rng_aero) -> None:
        """The step state at hover (rotor speeds, rad/s), the physics stages in order, and the sensors."""
        B, vehicle, sc = self.batch, self.vehicle, self.scenario
        cable = sc.cable_payload
        st = self.state = StepState(B, vehicle.n_rotors, self.dt)
        self._sync_state()
        self.cable_mass = float(cable.mass) if cable is not None else 0.0
        hover_T = (self.mass + self.cable_mass) * GRAVITY
        st.rotor_omega[:] = np.sqrt(hover_T / (vehicle.n_rotors * vehicle.k_f * scale0))[:, None]
        st.omega_cmd[:] = st.rotor_omega
        q_level = st.q.copy()
        self.delay = CommandDelayStage(sc.control_delay_steps, hover_T / scale0, q_level)
        self.stages: list[Stage] = [
            WindStage(self.wind),
            ThrustScaleStage(scale0, sc.battery_sag_per_s, sc.battery_floor,
                             self._hidden_factors(sc, vehicle.n_rotors, rng_hidden)),
            self.delay,
            InnerLoopStage(vehicle, self.dt),
            MotorStage(vehicle, self.dt),
            BEMStage(vehicle, rng_aero) if vehicle.aero == "bem" else AeroStage(vehicle),
            ImpulseStage(sc.impulses, self.dt, rng_imp),
        ]
        for s in self.stages:
            s.reset(st, rng_flight)
        self.sensors = Sensors(sc.noise, sc.kalman, self.dt_outer, rng_sens, vehicle.accel_vibration)

    def _init_bookkeeping(self) -> None:
        """Clock (s), crash flags and the per-period force (N) and acceleration records, all zero."""
        B = self.batch
        self.t = 0.0
        self._n_phys = 0
        self._k_outer = 0
        self.crashed = np.zeros(B, dtype=bool)
        self._all_live = True
        self.crash_time = np.full(B, np.nan)
        self.crash_reason = np.array([""] * B, dtype=object)
        self.f_thrust = np.zeros((B, 3))
        self.f_aero = np.zeros((B, 3))
        self._a_true = np.zeros((B, 3))
        #: True if the mass changed inside the last outer period (the momentum identity then mixes masses)
        self.mass_changed = False
        self.f_cable = np.zeros((B, 3))

    # ---- public API ---------------------------------------------------------------------------------
    @property
    def mass(self) -> np.ndarray:
        """(B,) current true mass incl. payload, kg."""
        return self.payload.mass

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise UserError(f"no stage '{name}'; stages: {', '.join(s.name for s in self.stages)}")

    def replace_stage(self, name: str, stage: Stage | None) -> None:
        """Replace the stage called ``name`` (None removes it). The new stage is reset now and the step is
        planned again (:mod:`.plan`): the stage learns its path through ``planned``, and a replacement
        that costs the C rotor pipeline warns once with the reason."""
        self._replace(name, stage, warn=True)

    def insert_stage(self, before: str, stage: Stage) -> None:
        """Insert ``stage`` ahead of the stage called ``before``; reset and planned as in :meth:`replace_stage`."""
        stage.reset(self.state, None)
        self.stages.insert(self.stages.index(self.stage(before)), stage)
        self._replan(warn=True)

    @property
    def implementation(self) -> dict:
        """How a physics step runs (chosen at construction, see :mod:`.plan`): ``rotor`` 'c' or 'numpy'
        (the inner loop, motors and aero as one C call or as the numpy stages), ``aero`` ('linear', 'bem'),
        ``period`` 'c' (whole outer periods inside MuJoCo) or 'python', their reasons when not 'c', and
        each stage's path. Periods that had to run step by step anyway are counted in ``period_fallbacks``."""
        return {**self._plan.implementation(), "period_fallbacks": dict(self.period_fallbacks)}

    def step(self, thrust: np.ndarray, q_des: np.ndarray) -> None:
        """Hold (thrust (B,) N, q_des (B, 4)) and integrate physics + inner loop up to the next outer tick."""
        B = self.batch
        thrust, q_des = np.asarray(thrust, dtype=float), np.asarray(q_des, dtype=float)
        if thrust.shape != (B,):
            thrust = np.broadcast_to(thrust, (B,))
        if q_des.shape != (B, 4):
            q_des = np.broadcast_to(q_des, (B, 4))
        if not (np.isfinite(thrust).all() and np.isfinite(q_des).all()):
            raise UserError("QuadSim.step: thrust or q_des contains NaN or inf")
        nq = np.sqrt(np.add.reduce(q_des * q_des, axis=1))[:, None]
        if (nq < 1e-9).any():
            raise UserError("QuadSim.step: q_des must be non-zero quaternions (w, x, y, z)")
        self.delay.hold(thrust, q_des / nq)
        self._k_outer += 1
        t_end = self._k_outer * self.dt_outer
        v0 = self._qvel[:, :3].copy()
        sum_t, sum_a = self._sums                  # reused (so the C call's pointers stay valid)
        sum_t.fill(0.0)
        sum_a.fill(0.0)
        self.mass_changed = False
        nsub, t_last = self._substeps(t_end)
        n = self._period(nsub, t_last) if self._plan.period and nsub else 0
        while n < nsub:
            self._physics_step()
            n += 1
        self.t = self._n_phys * self.dt
        self.f_thrust = sum_t / n
        self.f_aero = sum_a / n
        self._a_true = (self._qvel[:, :3] - v0) / (n * self.dt)
        if self.cable_mass:                    # the cable's pull: what the vehicle's momentum balance leaves
            m = self.mass[:, None]
            self.f_cable = m * (self._a_true - G_V) - self.f_thrust - self.f_aero
            self.f_cable[self.crashed] = 0.0
            self.f_aero = self.f_aero + self.f_cable
        self._check_physical()
        self._est = self.sensors.measure(self._truth_state(self._a_true))

    def _physics_step(self) -> None:
        """One physics step of the plan: the Python stages, the C pipeline (if planned) and the stages
        after it, the wrench into MuJoCo, one RK4 step of the live trials, the period sums."""
        st, plan = self.state, self._plan
        st.t = self._n_phys * self.dt
        if self.payload.has_pending and self.payload.due(st.t):
            self._set_mass()
            self.mass_changed = True
        for s in plan.before:
            s(st)
        self._n_phys += 1
        sum_t, sum_a = self._sums
        if plan.rotor is not None:
            if plan.apply_in_c and self._all_live:   # the C call writes the wrench and adds to the sums
                plan.rotor(st, apply=True)
                self._mj.step(nstep=1, stage=mujoco.mjtStage.mjSTAGE_POS)
                return
            plan.rotor(st)
            for s in plan.after:
                s(st)
        f_other = st.force_aero + st.force_ext if plan.with_ext else st.force_aero
        xf, xm = self._xfrc_body
        xf[:] = st.force_thrust + f_other
        xm[:] = st.torque
        if self._all_live:
            self._mj.step(nstep=1, stage=mujoco.mjtStage.mjSTAGE_POS)
            sum_t += st.force_thrust
            sum_a += f_other
        else:
            live = ~self.crashed
            ids = np.flatnonzero(live)
            if ids.size:
                self._mj.step(ids, nstep=1, stage=mujoco.mjtStage.mjSTAGE_POS)
            sum_t[live] += st.force_thrust[live]
            sum_a[live] += f_other[live]

    def _period(self, nsub: int, t_last: float) -> int:
        """The next ``nsub`` physics steps inside MuJoCo (the C pipeline as its control callback), the
        stages ahead of it evaluated for all of them first; returns nsub, or 0 (nothing changed) when this
        period must go step by step — a crashed trial, a payload event inside it, another control
        callback — counted in ``period_fallbacks``."""
        why = None
        if not self._all_live:
            why = "a crashed trial"
        elif self.payload.has_pending and self.payload.pending_by(t_last):
            why = "a payload event"
        elif mujoco.get_mjcb_control() is not None:
            why = "another MuJoCo control callback"
        if why is not None:
            self.period_fallbacks[why] = self.period_fallbacks.get(why, 0) + 1
            return 0
        st, rotor = self.state, self._plan.rotor
        wind, scale, delay = self._period_stages
        times = (self._n_phys + np.arange(nsub)) * self.dt
        T, Q = delay.sequence(nsub, st) if delay is not None else (st.cmd_thrust[None], st.cmd_q[None])
        inputs = PeriodInputs(cmd_q=Q, cmd_thrust=T, wind=wind.sequence(times, st) if wind is not None else st.wind[None],
                              thrust_scale=scale.sequence(times, st) if scale is not None else st.thrust_scale[None],
                              eta=rotor.eta_sequence(times, st))
        xf, xm = self._xfrc_body
        rotor.target(xf, xm, *self._sums)
        rotor.period(self._mj, st, inputs, nsub, mujoco.mjtStage.mjSTAGE_POS)
        st.t = t_last
        self._n_phys += nsub
        return nsub

    def set_state(self, p=None, v=None, q=None, omega=None, rotor_omega=None) -> None:
        """Set the full initial state before the first step (each (B, k) or (k,); None keeps the
        constructor's value): position p (m, world), velocity v (m/s, world), attitude q (w, x, y, z,
        body -> world; normalised here), body rates omega (rad/s, FLU) and rotor speeds rotor_omega
        (rad/s, n per trial). The sensors restart from the new state."""
        if self._k_outer:
            raise UserError("QuadSim.set_state: only before the first step (the flight has started)")
        B, n = self.batch, self.vehicle.n_rotors

        def arr(x, k, name):
            try:
                a = np.broadcast_to(np.asarray(x, dtype=float), (B, k))
            except ValueError:
                raise UserError(f"QuadSim.set_state: {name} must have shape ({B}, {k}) or ({k},), "
                                f"got {np.shape(x)}") from None
            if not np.isfinite(a).all():
                raise UserError(f"QuadSim.set_state: {name} contains NaN or inf")
            return a

        if p is not None:
            self._qpos[:, :3] = arr(p, 3, "p")
        if q is not None:
            qq = arr(q, 4, "q")
            nq = np.linalg.norm(qq, axis=1, keepdims=True)
            if (nq < 1e-9).any():
                raise UserError("QuadSim.set_state: q must be non-zero quaternions (w, x, y, z)")
            self._qpos[:, 3:7] = qq / nq
        if v is not None:
            self._qvel[:, :3] = arr(v, 3, "v")
        if omega is not None:
            self._qvel[:, 3:6] = arr(omega, 3, "omega")     # MuJoCo free joint: body-frame rates
        if rotor_omega is not None:
            w = arr(rotor_omega, n, "rotor_omega")
            if (w < 0).any():
                raise UserError("QuadSim.set_state: rotor_omega must be >= 0 rad/s")
            self.state.rotor_omega[:] = w
            self.state.omega_cmd[:] = w
        self._mj.forward()
        for s in self.stages:                       # inner-loop memory (rate, integrator) restarts
            if s.name == "inner_loop":
                s.reset(self.state, None)
        self.sensors.x = None
        self._est = self.sensors.measure(self._truth_state(np.zeros((B, 3))))

    def step_rotors(self, speeds: np.ndarray | None = None, thrusts: np.ndarray | None = None) -> None:
        """Open loop: hold per-rotor ``speeds`` (rad/s) or ``thrusts`` (N), (B, n) or (n,), for one
        outer period, bypassing the attitude/rate inner loop (:class:`~ddbench.sim.open_loop.OpenLoopStage`
        takes the ``inner_loop`` slot at the first call and keeps it for the rest of the flight;
        the motor lag, aerodynamics and disturbances still act). Thrust T_i maps to the speed
        command sqrt(T_i / k_f)."""

        stage = self.stage("inner_loop")
        if not isinstance(stage, OpenLoopStage):
            stage = OpenLoopStage(self.vehicle, self.batch)
            self._replace("inner_loop", stage, warn=False)      # the numpy stages, by design (recorded)
        stage.command(speeds, thrusts)
        self.step(self.state.cmd_thrust.copy(), self.state.cmd_q.copy())

    def step_force(self, u: np.ndarray, yaw: np.ndarray | float = 0.0) -> None:
        """force_to_attitude(u, yaw, limits from the vehicle) then step(). u (B, 3) world N."""
        T, q = force_to_attitude(np.asarray(u, dtype=float).reshape(self.batch, 3), yaw, self.vehicle.max_thrust,
                                  self.vehicle.max_tilt_rad)
        self.step(T, q)

    def observe(self) -> State:
        """Sensor estimate at this outer tick: noisy p, v, q, omega and the Kalman acceleration."""
        e = self._est
        return State(e.p.copy(), e.v.copy(), e.a.copy(), e.q.copy(), e.omega.copy())

    def truth(self) -> State:
        """True p, v, q, omega; a = mean true acceleration over the last outer period."""
        return self._truth_state(self._a_true)

    def forces_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(f_thrust, f_other), each (B, 3) world N: the rotor thrust force and every other force on the
        vehicle (rotor and body drag, impulses) of the latest physics step, i.e. at the state an outer
        controller sees now (one physics step, ``dt``, old), not averaged over the period like
        ``f_thrust``/``f_aero``. A cable payload's pull is only known per period (momentum balance), so its
        latest period mean is added to f_other. Crashed trials: zeros."""
        st = self.state
        f_thrust = np.array(st.force_thrust, dtype=float)
        f_other = np.array(st.force_aero, dtype=float)
        if self._plan.with_ext:
            f_other += st.force_ext
        if self.cable_mass:
            f_other += self.f_cable
        f_thrust[self.crashed] = 0.0
        f_other[self.crashed] = 0.0
        return f_thrust, f_other

    def check_crash(self, ref_p: np.ndarray) -> np.ndarray:
        """Mark live trials farther than 1.5 m from ref_p, (B, 3) or one (3,) for all, as crashed now;
        returns ``crashed``."""
        ref_p = np.asarray(ref_p, dtype=float)
        if ref_p.shape not in ((3,), (self.batch, 3)):
            raise UserError(f"QuadSim.check_crash: ref_p must have shape (3,) or ({self.batch}, 3), "
                            f"got {ref_p.shape}")
        self._mark(crash.too_far(self.state.p, ref_p), "distance")      # p - ref_p broadcasts a (3,) one
        return self.crashed

    @property
    def rotor_omega(self) -> np.ndarray:
        return self.state.rotor_omega.copy()

    @property
    def rotor_backend(self) -> str:
        """'native' when the inner loop, motors and aero run as one C call, else 'numpy' (see :attr:`implementation`)."""
        return "native" if self._plan.rotor is not None else "numpy"

    @property
    def rotor_backend_reason(self) -> str | None:
        """Why :attr:`rotor_backend` is 'numpy' (None when it is 'native')."""
        return self._plan.rotor_reason

    @property
    def period_backend(self) -> str:
        """'native' when whole outer periods run inside MuJoCo's loop, else 'python' (see :attr:`implementation`)."""
        return "native" if self._plan.period else "python"

    @property
    def period_reason(self) -> str | None:
        """Why :attr:`period_backend` is 'python' (None when it is 'native')."""
        return self._plan.period_reason

    # ---- internals -------------------------------------------------------------------------------
    def _hidden_factors(self, sc: Scenario, n_rotors: int, rngs) -> list:
        """The hidden thrust-scale factors of the scenario (:mod:`.hidden`), drawn from ``rngs``."""

        out = []
        if sc.rotor_loss is not None:
            self.rotor_loss = RotorLoss(n_rotors, sc.rotor_loss.loss, sc.rotor_loss.window, rngs)
            out.append(self.rotor_loss)
        if sc.battery is not None:
            out.append(BatterySag(sc.battery.soc_start, sc.battery.drain_per_s))
        return out

    def _replace(self, name: str, stage: Stage | None, warn: bool) -> None:
        i = self.stages.index(self.stage(name))
        if stage is None:
            del self.stages[i]
        else:
            stage.reset(self.state, None)
            self.stages[i] = stage
        self._replan(warn, stacklevel=5)

    def _replan(self, warn: bool, stacklevel: int = 4) -> None:
        """Build the step plan (:mod:`.plan`) for the current stage list; the C call's outputs target
        MuJoCo's wrench rows and the period sums."""
        self._plan = build_plan(self.stages, self.state, native_rotor=self._native_rotor,
                                native_period=self._native_period, blocked_period=self._blocked_period,
                                previous=self._plan, warn=warn, stacklevel=stacklevel, isa=self._rotor_isa)
        if self._plan.rotor is not None:
            self._plan.rotor.target(*self._xfrc_body, *self._sums)
        kinds = {type(x): x for x in self._plan.before}
        #: the stages whose ``sequence`` feeds a C period (None where the plan has none)
        self._period_stages = (kinds.get(WindStage), kinds.get(ThrustScaleStage), kinds.get(CommandDelayStage))

    def _substeps(self, t_end: float) -> tuple[int, float]:
        """(number of physics steps before t_end, time of the last one), as the step loop counts."""
        # start at most a step short of the answer (k dt <= t_end - dt there), then count as the loop counts
        k = max(self._n_phys, int(t_end / self.dt) - 1)
        while k * self.dt < t_end - 1e-9 * self.dt:
            k += 1
        return k - self._n_phys, (k - 1) * self.dt

    def _truth_state(self, a: np.ndarray) -> State:
        st = self.state
        return State(st.p.copy(), st.v.copy(), a.copy(), st.q.copy(), st.omega.copy())

    def _sync_state(self) -> None:
        """Point the step state at MuJoCo's live arrays (updated in place by every Batch.step)."""
        st = self.state
        st.p = self._qpos[:, 0:3]
        st.q = self._qpos[:, 3:7]
        st.v = self._qvel[:, 0:3]
        st.omega = self._qvel[:, 3:6]
        st.R = self._xmat[:, 1].reshape(self.batch, 3, 3)

    def _set_mass(self) -> None:
        self._body_mass[:, 1] = self.payload.mass
        self._body_inertia[:, 1] = np.asarray(self.vehicle.inertia)[None, :] + self.payload.added_inertia()
        self._mj.set_const()

    def _mark(self, hit: np.ndarray, reason: str) -> None:
        new = hit & ~self.crashed
        if new.any():
            self.crashed |= new
            self._all_live = False
            self.crash_time[new] = self.t
            self.crash_reason[new] = reason

    def _check_physical(self) -> None:
        """Mark the trials that tilted, hit the ground or diverged this period (the first reason wins)."""
        st = self.state
        hits = (crash.tilted(st.R), crash.ground_impact(st.p, st.v), ~np.isfinite(st.p).all(axis=1))
        if not (hits[0] | hits[1] | hits[2]).any():        # the usual period: nothing to mark
            return
        for hit, reason in zip(hits, ("tilt", "ground", "diverged")):
            self._mark(hit, reason)
