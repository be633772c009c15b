"""Closed-loop flight of B lockstep trials: simulator + controller + (optional) residual model.

Per outer step k (30 Hz), for all B trials at once (paper Algorithm 1):

1. ``est = sim.observe()`` (noisy pose/velocity, Kalman acceleration), ``ref = traj.at(t)``;
2. the model is queried once for the whole batch with ``cond = (p, v, a, u_{k-1})`` (receding horizon:
   every step; with ``reuse = n`` one sample serves n consecutive steps, the paper's horizon study);
3. a guard rejects non-finite or absurd Ĥ per trial (keeps the last good value, logs a fault);
4. ``F = controller.command(t, est, ref⁺, Ĥ_k)`` (desired world force; ref⁺ is ref with a_ref(t + τ),
   the attitude-lag feed-forward of :func:`lead_reference`, the same for every controller) -> collective
   thrust T and attitude (Mellinger & Kumar, :func:`ddbench.control.attitude.force_to_attitude`) -> ``sim.step``.

Every controller is reset with the *nominal* vehicle (:func:`nominal_vehicle`: the true one unless the
scenario names a ``nominal_mass``), and m̄ of the logged residual is its mass (:func:`flight_m_bar`).
A model that reads the simulator's truth (the oracles) gets H_now, the residual at the state the
controller sees (:func:`ddbench.data.residual.same_step_residual`), or the last period's for
``oracle-delayed``.

The thrust force that enters the residual is the paper's ``u = R f_u = R [0, 0, T]`` with R the
vehicle's (measured) attitude when the command is issued — not the desired force F, whose direction
the attitude loop reaches only after ~0.15 s. Logging F instead would put the attitude-loop lag
(F − R [0,0,T], about 1 N RMS on a 0.5 m/s circle) into H; a model fed u_{k-1} then learns
H_k ≈ H_{k-1} and, used in the loop, feeds that lag back positively (a 1 Hz limit cycle of ±10 N
was measured with the GP). Real logs give the same u: importers compute R_meas [0, 0, T_setpoint].
The desired force is kept as ``u_cmd``.

The log row k holds u_k and ``H_k = u_k - m̄·â_{k+1}`` (see :mod:`ddbench.data.flightlog`), and the
simulator truth (true acceleration, aerodynamic and applied thrust force over the period) for tests
and analyses.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Literal, Sequence

import numpy as np
from pydantic import Field, field_validator

from ddbench import GRAVITY, OUTER_RATE_HZ
from ddbench.accel.gcpause import young_collections_only
from ddbench.config import StrictModel
from ddbench.control.attitude import force_to_attitude
from ddbench.control.base import Controller
from ddbench.control.lag import direction_lag
from ddbench.control.pid import PIDController
from ddbench.data.flightlog import FlightLog
from ddbench.data.residual import same_step_residual, true_residual
from ddbench.data.spill import StepRows
from ddbench.errors import UserError
from ddbench.eval.latency import LatencyQueue
from ddbench.metrics.errors import rms, vector_rmse
from ddbench.models.base import predicts_leading_steps
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import resolve_vehicle
from ddbench.trajectories import get_trajectory
from ddbench.types import COND_DIM, H_DIM, Context, make_cond

#: |Ĥ| above this many vehicle weights is treated as absurd (fault)
ABSURD_WEIGHTS = 5.0


#: a sanity bound on any payload (kg); what a vehicle can lift is checked against its thrust
MAX_PAYLOAD_KG = 100.0


class FlightSpec(StrictModel):
    """One flight condition (a matrix cell without the method)."""

    trajectory: str = "hover"
    speed: float | None = Field(None, gt=0, le=5.0, description="mean speed, m/s (None: trajectory default)")
    duration: float | None = Field(None, gt=0, description="hover duration, s")
    payload: float = Field(0.0, ge=0.0, le=MAX_PAYLOAD_KG, description="extra mass at the CoM, kg; what "
                           "the vehicle can lift is checked against its thrust")
    wind: str = "none"
    scenario: str = "nominal"
    vehicle: str = "iris"
    payload_events: list[tuple[float, float]] = Field(default_factory=list,
                                                      description="(time s, delta kg) pick-up/drop events")
    hold: float = Field(1.0, ge=0.0, description="extra time at the final point after the trajectory, s")
    reuse: int = Field(1, ge=1, le=256, description="predictions used from one model sample")
    scale: float | None = Field(None, gt=0, description="path enlargement at the same mean speed "
                                                        "(ddbench.trajectories.ScaledTrajectory)")
    a_max: float | None = Field(None, gt=0, description="scale the path so that its peak acceleration is "
                                                        "<= a_max, m/s^2 (ddbench.trajectories.path_scale)")
    trajectory_spec: dict[str, Any] | None = Field(
        None, description="an inline trajectory table naming `trajectory` (ddbench.trajectories.parametric)")
    wind_spec: dict[str, Any] | None = Field(
        None, description="an inline wind table naming `wind` (ddbench.sim.wind.make_wind)")
    vehicle_spec: dict[str, Any] | None = Field(
        None, description="an inline vehicle table naming `vehicle` (ddbench.sim.vehicle.vehicle_from_table)")
    rate_hz: float = Field(OUTER_RATE_HZ, gt=0, le=500.0, description="outer-loop (controller and model) rate, Hz")
    warmup_s: float = Field(0.0, ge=0, description="time from take-off not scored by any RMSE, s")
    lead_s: float | Literal["measured"] = Field(
        "measured", description="attitude-lag feed-forward: every controller is given the reference "
                                "acceleration a_ref(t + lead_s), s (0 <= lead_s <= 1); \"measured\": the "
                                "vehicle's attitude-loop delay (ddbench.control.lag)")

    @field_validator("lead_s")
    @classmethod
    def _lead(cls, v):
        if isinstance(v, float) and not 0.0 <= v <= 1.0:
            raise ValueError("lead_s must be between 0 and 1 s, or \"measured\"")
        return v


@dataclass
class FlightResult:
    logs: list[FlightLog]
    metrics: list[dict[str, Any]]
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


class ModelGuard:
    """Calls the model for all trials, rejects non-finite / absurd outputs per trial.

    A rejected trial keeps its last good Ĥ plan and a fault is recorded: a model never crashes the
    flight (issue: faults).
    """

    def __init__(self, model, batch: int, limit_n: float, context: int = 20, steps: int | None = None,
                 m_bar: float | None = None):
        self.model = model
        #: the leading horizon steps a plan is used for (``reuse``): a model whose ``predict`` takes
        #: ``steps=`` (:func:`ddbench.models.base.predicts_leading_steps`) computes only those — the
        #: GPT's autoregressive rollout then runs ``reuse`` passes, not ``horizon``
        self.steps = steps if steps is not None and predicts_leading_steps(model) else None
        self.batch = batch
        self.limit = limit_n
        self.C = context
        self.hist_cond = np.zeros((batch, self.C, COND_DIM))
        self.hist_H = np.zeros((batch, self.C, H_DIM))
        self.hist_mask = np.zeros((batch, self.C), dtype=bool)
        self.plan: np.ndarray | None = None
        #: the model reads the simulator's truth (the ``oracle`` reference): pass it Context.h_true
        self.needs_truth = bool(getattr(model, "requires_truth", False))
        #: which truth such a model reads: "same-step" (H_now) or "delayed" (the last period's)
        self.truth_timing = str(getattr(model, "truth_timing", "same-step"))
        if self.needs_truth and self.truth_timing not in ("same-step", "delayed"):
            raise UserError(f"model {getattr(model, 'name', '?')}: truth_timing must be 'same-step' or "
                            f"'delayed' (got {self.truth_timing!r})")
        #: the flight's nominal mass m̄ (kg), handed to the model in every Context
        self.m_bar = m_bar
        self.calls = 0
        self.total_s = 0.0

    def push_history(self, cond: np.ndarray, H: np.ndarray) -> None:
        """Append the (cond_k, H_k) of a finished step (H_k is known one step later)."""
        if self.C == 0:
            return
        for h in (self.hist_cond, self.hist_H, self.hist_mask):     # shift left by one step, in place
            h[:, :-1] = h[:, 1:]
        self.hist_cond[:, -1] = cond
        self.hist_H[:, -1] = H
        self.hist_mask[:, -1] = True

    def query(self, cond: np.ndarray, h_true: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """Returns (plan (B, horizon, 3), fault (B,) bool, wall ms). ``h_true`` (B, 3): the true residual
        of the model's ``truth_timing`` (H_now or the last period's, chosen by :func:`fly`), handed only to
        models that declare
        ``requires_truth``."""
        ctx = Context(cond, self.hist_cond.copy(), self.hist_H.copy(), self.hist_mask.copy(),
                      h_true=np.array(h_true, dtype=float) if self.needs_truth and h_true is not None else None,
                      m_bar=self.m_bar)
        t0 = time.perf_counter()
        try:
            out = np.asarray(self.model.predict(ctx) if self.steps is None else
                             self.model.predict(ctx, steps=self.steps), dtype=float)
            ok_shape = out.ndim == 3 and out.shape[0] == self.batch and out.shape[2] == 3
        except Exception:  # a model never crashes the process
            out, ok_shape = None, False
        ms = (time.perf_counter() - t0) * 1e3
        self.calls += 1
        self.total_s += ms / 1e3
        horizon = getattr(self.model, "horizon", 1)
        if not ok_shape:
            fault = np.ones(self.batch, dtype=bool)
            out = np.full((self.batch, horizon, 3), np.nan)
        else:
            # one reduction: a NaN makes the maximum NaN and an infinity exceeds the limit, so "not
            # (max |Ĥ| <= limit)" is "non-finite or absurd"
            fault = ~(np.abs(out).max(axis=(1, 2), initial=0) <= self.limit)
        if self.plan is None:
            self.plan = np.zeros((self.batch, out.shape[1], 3))
        if out.shape[1] != self.plan.shape[1]:
            out = out[:, : self.plan.shape[1]] if out.shape[1] > self.plan.shape[1] else np.pad(
                out, ((0, 0), (0, self.plan.shape[1] - out.shape[1]), (0, 0)), mode="edge")
        np.copyto(self.plan, out, where=~fault[:, None, None])         # a faulted trial keeps its last plan
        return self.plan, fault, ms


def lead_reference(ref, traj, t: float, lead_s: float, batch: int):
    """``ref`` with its acceleration taken ``lead_s`` seconds ahead, a_ref(t + lead_s) (the attitude-lag
    feed-forward: the thrust direction reaches a command only after the attitude loop's delay, so the
    position law asks now for the acceleration the path needs then); ``ref`` itself when lead_s = 0."""
    if lead_s == 0.0:
        return ref
    ahead = traj.at(t + lead_s).broadcast(batch)
    return type(ref)(ref.p, ref.v, ahead.a, ref.jerk, ref.snap, ref.yaw)


def flight_lead(spec: FlightSpec) -> float:
    """The feed-forward lead (s) of a flight: ``spec.lead_s``, or the vehicle's measured attitude-loop
    delay (:func:`measured_attitude_lag`) when it is "measured"."""
    return measured_attitude_lag(spec.vehicle) if spec.lead_s == "measured" else float(spec.lead_s)


#: The attitude-lag measurement's flight (:mod:`ddbench.control.lag`): a training primitive (never a test
#: path), mean speed (m/s), seed, and PID at its fixed ``paper`` gains (so that τ does not depend on the
#: gain specification that is chosen from τ).
LAG_PATH, LAG_SPEED, LAG_SEED, LAG_GAINS = "kite-xy", 0.4, 0, "paper"


@lru_cache(maxsize=None)
def measured_attitude_lag(vehicle: str = "iris") -> float:
    """τ (s) of ``vehicle`` (name or file): a PID flight without feed-forward and the cross-correlation
    delay of its realised behind its commanded thrust direction (:func:`ddbench.control.lag.direction_lag`)."""
    log = fly(FlightSpec(trajectory=LAG_PATH, speed=LAG_SPEED, vehicle=vehicle, lead_s=0.0),
              PIDController(LAG_GAINS), None, [LAG_SEED]).logs[0]
    return direction_lag(log.vec("u_cmd"), log.vec("u"), float(np.median(np.diff(log.t))))


def nominal_vehicle(vehicle, scenario):
    """The vehicle the controllers are told about: ``vehicle`` itself, or a copy with the scenario's
    ``nominal_mass`` (kg) when it names one (``mass-mismatch``); the simulator flies the true one."""
    if scenario.nominal_mass is None:
        return vehicle
    return vehicle.model_copy(update={"mass": float(scenario.nominal_mass)})


def flight_m_bar(controller: Controller, nominal) -> float:
    """The flight's nominal mass m̄ (kg) of H = u − m̄ p̈: the controller's own ``m_bar`` (a gain override)
    when it has one, else the nominal vehicle's mass."""
    m = getattr(controller, "m_bar", None)
    return float(nominal.mass if m is None else m)


def check_flyable(model) -> None:
    """UserError unless ``model`` (or None) reads the default condition (p, v, a, u_prev), the only
    one a closed-loop flight builds (:mod:`ddbench.data.features`)."""
    if model is not None and getattr(model, "features", None):
        names = ", ".join(model.features.get("names", []))
        raise UserError(f"model {model.name} was trained on features ({names}, history "
                        f"{model.features.get('history', 0)}); closed-loop flights feed the default condition "
                        "(p, v, a, u_prev) only — evaluate it with `ddbench eval prediction`")


def fly(spec: FlightSpec, controller: Controller, model=None, seeds: Sequence[int] = (0,), *,
        record_truth: bool = True, progress: Callable[[float, float], None] | None = None,
        meta: dict[str, Any] | None = None, payloads: Sequence[float] | None = None,
        trial_meta: Sequence[dict[str, Any]] | None = None,
        latency_ms: float | str | None = None) -> FlightResult:
    """Fly ``len(seeds)`` trials of ``spec`` in lockstep; returns one FlightLog + metrics per trial.

    ``payloads`` (one per trial) overrides ``spec.payload`` so that flights differing only in payload
    share one lockstep batch; ``trial_meta`` adds per-trial metadata to each log. ``latency_ms`` (a delay
    in ms or "measured"; :mod:`ddbench.eval.latency`) applies each model estimate only once it would be
    ready; the logs then hold the applied Ĥ and its age ``latency_steps``, the metrics ``delay_steps``.
    """

    t_wall = time.perf_counter()
    seeds = [int(s) for s in seeds]
    B = len(seeds)
    if B < 1:
        raise UserError("fly: need at least one trial seed")
    check_flyable(model)
    vehicle = flight_vehicle(spec)
    traj = get_trajectory(spec.trajectory, speed=spec.speed, duration=spec.duration, scale=spec.scale,
                          a_max=spec.a_max, spec=spec.trajectory_spec)
    payload_arr = np.full(B, spec.payload) if payloads is None else np.asarray(payloads, dtype=float)
    sim = _flight_sim(spec, vehicle, traj, payload_arr, seeds)
    dt = sim.dt_outer
    lead_s = flight_lead(spec)
    nominal = nominal_vehicle(vehicle, sim.scenario)
    controller.reset(B, nominal, dt)
    m_bar = flight_m_bar(controller, nominal)
    guard = _flight_guard(model, spec, vehicle, payload_arr, seeds, m_bar)
    lat = None
    if guard is not None and latency_ms is not None:
        lat = LatencyQueue(latency_ms, dt, B)
    total_t = traj.duration + spec.hold
    n_steps = int(math.ceil(total_t / dt - 1e-9))
    # H_now (the same-step truth) is computed only where it is logged or a same-step oracle reads it
    need_now = record_truth or (guard is not None and guard.needs_truth and guard.truth_timing == "same-step")
    rows, diag_rows, rows_age, est = _fly_steps(sim, traj, controller, guard, lat, spec, vehicle, B, m_bar,
                                                lead_s, n_steps, total_t, need_now, progress)
    arr = _flight_arrays(rows, est.a, m_bar)
    diag = {k: v.stack() for k, v in diag_rows.items()}
    base_meta = {"m_bar": m_bar, "vehicle": spec.vehicle, "trajectory": spec.trajectory,
                 "speed": spec.speed, "payload": spec.payload, "wind": spec.wind, "scenario": spec.scenario,
                 "controller": controller.name, "model": getattr(model, "name", "") if model is not None else "",
                 "reuse": spec.reuse, "dt_outer": dt, "sim": sim.implementation, "lead_s": lead_s,
                 **({"latency_ms": latency_ms} if lat is not None else {}), **(meta or {})}
    logs, metrics = _trial_logs(arr, diag, rows_age, sim, spec, seeds, payload_arr, trial_meta, base_meta,
                                record_truth)
    return FlightResult(logs, metrics, time.perf_counter() - t_wall, {"sim": sim.implementation})


def _flight_sim(spec: FlightSpec, vehicle, traj, payload_arr: np.ndarray, seeds: list[int]):
    """The lockstep QuadSim of ``spec``: one trial per seed, starting at rest at the path's start (m, rad)."""

    ref0 = traj.at(0.0)
    return QuadSim(vehicle, len(seeds), scenario=spec.scenario, wind=flight_wind(spec),
                   payload_kg=payload_arr, seeds=seeds, outer_hz=spec.rate_hz,
                   p0=np.asarray(ref0.p, dtype=float), yaw0=float(np.asarray(ref0.yaw)),
                   payload_events=[tuple(e) for e in spec.payload_events])


def _flight_guard(model, spec: FlightSpec, vehicle, payload_arr: np.ndarray, seeds: list[int],
                  m_bar: float) -> ModelGuard | None:
    """The model, seeded from the trial seeds, behind a ModelGuard (|Ĥ| limit in N); None without a model."""
    if model is None:
        return None
    if hasattr(model, "seed"):
        model.seed(int(np.random.SeedSequence(seeds).generate_state(1)[0]))
    weight = (vehicle.mass + float(payload_arr.max()) + sum(d for _, d in spec.payload_events if d > 0)) * GRAVITY
    return ModelGuard(model, len(seeds), ABSURD_WEIGHTS * weight, steps=spec.reuse, m_bar=m_bar)


def _fly_steps(sim, traj, controller: Controller, guard: ModelGuard | None, lat, spec: FlightSpec, vehicle,
               B: int, m_bar: float, lead_s: float, n_steps: int, total_t: float, need_now: bool,
               progress: Callable[[float, float], None] | None):
    """The closed loop of the module doc, at most ``n_steps`` steps: (rows, diagnostics, Ĥ ages, last est)."""

    rows_age = StepRows() if lat is not None else None
    rows = _step_rows(need_now)
    u_prev, F_prev, est, h_true = _initial_state(sim, vehicle, B, m_bar)
    u_last = None                  # the command the current forces realise (None: no command issued yet)
    plan, plan_idx, q_ready, ref_next = None, 0, 0, None
    diag_rows: dict[str, StepRows] = defaultdict(StepRows)
    with young_collections_only() as gc_tick:      # no full collections mid-flight (see ddbench.accel.gcpause)
        for k in range(n_steps):
            gc_tick()
            t = sim.t
            ref = (traj.at(t) if ref_next is None else ref_next).broadcast(B)
            cond = make_cond(est.p, est.v, est.a, u_prev)
            fault = np.zeros(B, dtype=bool)
            ms = np.nan
            h_hat = None
            h_now = None
            if need_now:
                f_thrust, f_other = sim.forces_now()
                h_now = same_step_residual(f_thrust if u_last is None else u_last, f_thrust, f_other, sim.mass, m_bar)
            if guard is not None:
                if plan is None or plan_idx >= min(spec.reuse, plan.shape[1]):
                    plan, fault, ms = guard.query(cond, h_now if guard.truth_timing == "same-step" else h_true)
                    plan_idx = 0
                    if lat is not None:
                        q_ready = k + lat.steps_for(ms)
                h_hat = plan[:, plan_idx].copy()
                plan_idx += 1
                if lat is not None:                      # the newest estimate ready by now
                    lat.push(k, h_hat, max(k, q_ready))
                    h_hat, age = lat.applied(k)
                    rows_age.append(np.full(B, age))
            F = np.asarray(controller.command(t, est, lead_reference(ref, traj, t, lead_s, B), h_hat), dtype=float)
            bad = ~np.isfinite(F).all(axis=1)
            if bad.any():  # a controller fed garbage keeps the previous command
                F[bad] = F_prev[bad]
                fault |= bad
            thrust, q_des = force_to_attitude(F, ref.yaw, vehicle.max_thrust, vehicle.max_tilt_rad)  # ref.yaw (B,)
            u = est.body_z() * thrust[:, None]                 # u = R [0, 0, T], R measured
            alive = ~sim.crashed.copy()
            rows["t"].append(np.full(B, t)); rows["p"].append(est.p); rows["v"].append(est.v); rows["a"].append(est.a)
            rows["q"].append(est.q); rows["omega"].append(est.omega); rows["u"].append(u); rows["u_prev"].append(u_prev)
            rows["u_cmd"].append(F)
            rows["ref_p"].append(ref.p); rows["ref_v"].append(ref.v); rows["ref_a"].append(ref.a)
            rows["fault"].append(fault.astype(np.int8)); rows["model_ms"].append(np.full(B, ms))
            rows["h_hat"].append(h_hat if h_hat is not None else np.full((B, 3), np.nan))
            rows["alive"].append(alive)
            if need_now:
                rows["H_now"].append(h_now)
            for key, val in controller.diagnostics().items():
                row = np.empty(B)
                row[...] = val                                   # a (B,) copy of a scalar or (B,) value
                diag_rows[key].append(row)
            sim.step(thrust, q_des)
            tr = sim.truth()
            rows["true_p"].append(tr.p); rows["true_v"].append(tr.v); rows["true_a"].append(tr.a)
            rows["f_aero"].append(np.array(sim.f_aero, dtype=float)); rows["f_thrust"].append(np.array(sim.f_thrust, dtype=float))
            rows["mass"].append(np.array(sim.mass, dtype=float))
            if guard is not None and guard.needs_truth:      # the oracle's input for the next query
                h_true = u - m_bar * tr.a
            ref_next = traj.at(sim.t)                   # also the next step's reference (the same t)
            sim.check_crash(ref_next.p)                 # (3,) or (B, 3); check_crash broadcasts
            est = sim.observe()
            if guard is not None:
                guard.push_history(cond, u - m_bar * est.a)
            u_prev = u_last = u
            F_prev = F
            if progress is not None and k % 30 == 0:
                progress(t, total_t)
            if sim.crashed.all():
                break
    return rows, diag_rows, rows_age, est


def _step_rows(need_now: bool) -> dict[str, StepRows]:
    """The empty per-step row buffers of a flight (H_now only when ``need_now``)."""
    # per-step rows, spilled to a temporary file every SPILL_STEPS steps (bounded memory, ddbench.data.spill)
    rows: dict[str, StepRows] = {k: StepRows() for k in (
        "t", "p", "v", "a", "q", "omega", "u", "u_cmd", "u_prev", "ref_p", "ref_v", "ref_a", "fault", "model_ms",
        "h_hat", "true_p", "true_v", "true_a", "f_aero", "f_thrust", "mass", "alive", "H_now")}
    if not need_now:
        del rows["H_now"]
    return rows


def _initial_state(sim, vehicle, B: int, m_bar: float):
    """(u_prev, F_prev, est, h_true) before the first step: no command, hover force (N), the first estimate."""
    u_prev = np.zeros((B, 3))
    F_prev = np.tile([0.0, 0.0, vehicle.mass * GRAVITY], (B, 1))
    est = sim.observe()
    # the delayed oracle's residual of the latest period, H = u − m̄·p̈_true (paper eq. 3 with the true
    # acceleration); before the first period the vehicle rests on a hover command: H = m·g·ẑ
    h_true = true_residual(np.array(sim.mass, dtype=float), np.zeros((B, 3)), np.zeros((B, 3)), m_bar)
    return u_prev, F_prev, est, h_true


def _flight_arrays(rows: dict[str, StepRows], a_last: np.ndarray, m_bar: float) -> dict[str, np.ndarray]:
    """The stacked (T, B, ...) rows plus H = u − m̄·â_{k+1}, H_true, H_oracle (N); ``a_last``: the final â."""
    arr = {k: v.stack() for k, v in rows.items()}
    a_next = np.concatenate([arr["a"][1:], a_last[None]])  # (T, B, 3): â_{k+1}
    arr["H"] = arr["u"] - m_bar * a_next
    # truth columns, vectorised over the flight: the force-term residual and the oracle's u − m̄·p̈_true
    arr["H_true"] = true_residual(arr["mass"], arr["true_a"], arr["f_aero"], m_bar)
    arr["H_oracle"] = arr["u"] - m_bar * arr["true_a"]
    return arr


def _trial_logs(arr: dict[str, np.ndarray], diag: dict[str, np.ndarray], rows_age: StepRows | None, sim,
                spec: FlightSpec, seeds: list[int], payload_arr: np.ndarray,
                trial_meta: Sequence[dict[str, Any]] | None, base_meta: dict[str, Any],
                record_truth: bool) -> tuple[list[FlightLog], list[dict[str, Any]]]:
    """One FlightLog (up to its crash, at least 2 rows) and its metrics per trial of the flight's arrays."""
    dt = sim.dt_outer
    logs, metrics = [], []
    for b in range(len(seeds)):
        n = int(arr["alive"][:, b].sum()) if sim.crashed[b] else len(arr["t"])
        n = max(n, 2)
        sl = slice(0, n)
        cols = {name: arr[name][sl, b] for name in ("p", "v", "a", "omega", "u", "u_cmd", "u_prev", "H", "ref_p",
                                                    "ref_v", "ref_a", "q", "fault", "model_ms")}
        cols["h_hat"] = arr["h_hat"][sl, b]
        for dk, dv in diag.items():
            cols[dk] = dv[sl, b]
        if rows_age is not None:
            cols["latency_steps"] = rows_age.stack()[sl, b]
        if record_truth:
            for name in ("true_p", "true_v", "true_a", "f_aero", "f_thrust", "mass", "H_true", "H_oracle", "H_now"):
                cols[name] = arr[name][sl, b]
        crashed = bool(sim.crashed[b])
        meta_b = {**base_meta, "seed": seeds[b], "trial": b, "crashed": crashed, "payload": float(payload_arr[b]),
                  **(trial_meta[b] if trial_meta is not None else {}),
                  "crash_time": float(sim.crash_time[b]) if crashed else None}
        log = FlightLog.from_arrays(arr["t"][sl, b], meta=meta_b, **cols)
        logs.append(log)
        metrics.append(flight_metrics(log, dt * spec.reuse, crashed, float(sim.crash_time[b]), spec.warmup_s))
        if rows_age is not None:
            metrics[-1]["delay_steps"] = float(np.mean(cols["latency_steps"]))
    return logs, metrics


def flight_vehicle(spec: FlightSpec):
    """The Vehicle of ``spec``: its inline table, else the named or file vehicle."""

    return resolve_vehicle(spec.vehicle, spec.vehicle_spec)


def flight_wind(spec: FlightSpec):
    """What the simulator's ``wind`` argument is for ``spec``: its inline table, else its wind name."""
    return spec.wind_spec if spec.wind_spec is not None else spec.wind


def flight_metrics(log: FlightLog, query_period: float, crashed: bool, crash_time: float,
                   warmup_s: float = 0.0) -> dict[str, Any]:
    """Tracking and model metrics of one flight, over the steps at t >= t_0 + ``warmup_s`` (s; all steps
    when the flight ended before that).

    rmse_m = sqrt(mean_t ‖p_true − p_ref‖²) (true position when logged, else the estimate);
    pred_rmse_n = sqrt(mean_t ‖Ĥ_t − H_t‖²) over steps with a model; truth_rmse_n the same against the
    residual with the true acceleration, ``H_oracle`` = u − m̄·p̈_true (no estimator noise); ETE = model time
    per query / time between queries (paper §III-C).
    """
    full = log
    if warmup_s > 0:
        keep = log.t >= log.t[0] + warmup_s
        if keep.sum() >= 2:
            log = FlightLog(log.df[keep].reset_index(drop=True), log.meta)
    p = log.vec("true_p") if log.has("true_p") else log.vec("p")
    e = p - log.vec("ref_p")
    en = np.linalg.norm(e, axis=1)
    out: dict[str, Any] = {
        "rmse_m": rms(en),
        "rmse_x": rms(e[:, 0]),
        "rmse_y": rms(e[:, 1]),
        "rmse_z": rms(e[:, 2]),
        "max_error_m": float(en.max()),
        "crashed": bool(crashed),
        "crash_time": float(crash_time) if crashed else float("nan"),
        "effort": float(np.mean(np.linalg.norm(log.vec("u"), axis=1))),
        "faults": int(log.df["fault"].sum()),
        "duration_s": float(full.t[-1] - full.t[0]),
    }
    if log.has("h_hat") and np.isfinite(log.vec("h_hat")).any():
        hh = log.vec("h_hat")
        ok = np.all(np.isfinite(hh), axis=1)
        d = hh[ok] - log.vec("H")[ok]
        out["pred_rmse_n"] = vector_rmse(d) if ok.any() else float("nan")
        if log.has("H_oracle") and ok.any():
            dt_ = hh[ok] - log.vec("H_oracle")[ok]
            out["truth_rmse_n"] = vector_rmse(dt_)
        else:
            out["truth_rmse_n"] = float("nan")
        ms = log.df["model_ms"].to_numpy(dtype=float)
        ms = ms[np.isfinite(ms)]
        out["model_ms"] = float(ms.mean()) if len(ms) else float("nan")
        out["ete"] = float(out["model_ms"] / 1e3 / query_period) if len(ms) else float("nan")
    else:
        out.update(pred_rmse_n=float("nan"), truth_rmse_n=float("nan"), model_ms=float("nan"), ete=float("nan"))
    return out
