"""One validation of every flight condition a task file or a command can name, before any work.

``eval matrix``, ``tune`` and ``reproduce`` read tasks through :func:`ddbench.eval.task.load_task`,
which calls :func:`check_task`; ``fly`` calls :func:`check_fly`. Both build the same
:class:`~ddbench.eval.closed_loop.FlightSpec` for every condition (every cell of every ``[[matrix]]``
block; the one flight of ``fly``) and turn a refusal into ONE line naming the task field (or the
command option), the value and the limit, raised as :class:`~ddbench.errors.UserError` (exit 2) —
before any data are collected or any model is trained.

The limits are FlightSpec's own: a bound is read from the field's metadata (``Gt``/``Ge``/``Lt``/``Le``)
and its description, never restated here. Checked beyond FlightSpec's fields:

* a number that is not finite (NaN, ±inf) is refused as such (pydantic alone reads a NaN payload as
  "less than or equal to 2 (got nan)", and takes a NaN inside ``payload_events``);
* names: trajectory, wind, scenario (and the wind and gust regimes its file names), vehicle, gains;
* the vehicle can lift itself and its payload at nominal thrust (thrust-to-weight >= 1 through every
  payload event; the drawn per-trial feasibility of :mod:`ddbench.sim.feasibility` stays a record field);
* flight time: the simulated time of one flight — the trajectory's duration at its speed plus the final
  hold — must be at most :data:`MAX_FLIGHT_S` (a hover ``duration = 1e6`` or a 0.0001 m/s ``complex-a``,
  33 h, are refused up front). Memory no longer sets it (a flight's rows spill to disk,
  :mod:`ddbench.data.spill`, docs/flight-memory.md); it guards against absurd values.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache
from typing import Any

from pydantic import ValidationError

from ddbench import GRAVITY, OUTER_RATE_HZ
from ddbench.control.build import build_controller
from ddbench.control.gains import GEOMETRIC_PRESETS, L1_PRESETS, SLIDING_PRESETS
from ddbench.control.pid import PRESETS as PID_PRESETS
from ddbench.data.collect import expand_trajectories, resolve_spec
from ddbench.errors import ConfigError, UserError
from ddbench.eval.closed_loop import FlightSpec, flight_vehicle
from ddbench.sim.scenario import load_scenario
from ddbench.sim.wind import make_wind
from ddbench.trajectories import get_trajectory

#: the longest simulated flight (trajectory + hold), s: 600 s is 18 000 outer steps, a peak of about
#: 90 MB per trial (the longest built-in flight is a 60 s hover plus its hold)
MAX_FLIGHT_S = 600.0

#: option / key names of FlightSpec's fields for ``fly`` (the task's are per block: :func:`task_labels`)
FLY_LABELS = {"trajectory": "--trajectory", "speed": "--speed", "duration": "--duration", "payload": "--payload",
              "wind": "--wind", "scenario": "--scenario", "vehicle": "--vehicle",
              "payload_events": "--payload-step", "reuse": "--reuse"}


def task_labels(i: int) -> dict[str, str]:
    """FlightSpec field -> the task key of block ``matrix[i]`` that sets it."""
    keys = {"trajectory": "trajectories", "speed": "speeds", "payload": "payloads", "wind": "winds",
            "scenario": "scenarios", "duration": "duration", "vehicle": "vehicle",
            "payload_events": "payload_events", "reuse": "reuse", "a_max": "a_max"}
    return {**{f: f"matrix[{i}].{k}" for f, k in keys.items()}, "warmup_s": "warmup_s", "rate_hz": "rate_hz"}


def _flight_spec_cls():
    return FlightSpec


def limit_text(field: str) -> str:
    """``0 <= payload <= 2 (extra mass at the CoM, kg)``: FlightSpec's bounds of ``field``, from its metadata."""
    info = _flight_spec_cls().model_fields[field]
    lo = hi = ""
    for m in info.metadata:
        for attr, side, op in (("gt", "lo", "<"), ("ge", "lo", "<="), ("lt", "hi", "<"), ("le", "hi", "<=")):
            v = getattr(m, attr, None)
            if v is not None:
                txt = f"{v:g}" if isinstance(v, float) else str(v)
                if side == "lo":
                    lo = f"{txt} {op} "
                else:
                    hi = f" {op} {txt}"
    desc = f" ({info.description})" if info.description else ""
    return f"{lo}{field}{hi}{desc}" if (lo or hi) else f"{field}{desc}"


def _non_finite(v: Any) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, float)):
        return not math.isfinite(v)
    if isinstance(v, (list, tuple)):
        return any(_non_finite(x) for x in v)
    return False


def _fail(src: str, label: str, value: Any, problem: str, err: type[UserError]) -> UserError:
    where = f"{src}: " if src else ""
    return err(f"{where}{label}: {value!r} {problem}")


def flight_spec(kw: dict[str, Any], labels: dict[str, str], src: str = "", err: type[UserError] = UserError):
    """``FlightSpec(**kw)``, or one line naming the field's label (task key or option), value and limit."""
    FlightSpec = _flight_spec_cls()
    for f, v in kw.items():
        if _non_finite(v):
            lim = limit_text(f) if f in FlightSpec.model_fields else f
            raise _fail(src, labels.get(f, f), v, f"is not a finite number; expected {lim}", err)
    try:
        return FlightSpec(**kw)
    except ValidationError as e:
        first = e.errors()[0]
        f = str(first["loc"][0]) if first["loc"] else ""
        value = kw.get(f, first.get("input"))
        if f in FlightSpec.model_fields and FlightSpec.model_fields[f].metadata:
            raise _fail(src, labels.get(f, f), value, f"is out of range; expected {limit_text(f)}", err) from None
        raise _fail(src, labels.get(f, f or "<root>"), value, f"is invalid: {first['msg']}", err) from None


@lru_cache(maxsize=64)
def wind_conflict(scenario: str, wind: str) -> str | None:
    """Why a flight cannot take both ``wind`` and ``scenario`` (a scenario that names its own wind): the
    flight's wind would replace the scenario's, so the pair is refused rather than one silently dropped."""

    if wind in (None, "none"):
        return None
    sc_wind = load_scenario(scenario).wind
    if sc_wind is None:
        return None
    return (f"cannot be combined with scenario '{scenario}', which brings its own wind "
            f"{sc_wind if isinstance(sc_wind, str) else 'table'}; give wind \"none\" to fly the scenario's "
            f"wind, or a scenario without one")


def _scenario_problem(scenario: str) -> str | None:
    """None, or why the scenario (or a wind it names) cannot be flown."""

    try:
        sc = load_scenario(scenario)
        if sc.wind is not None:
            make_wind(sc.wind, f"scenario {scenario}: wind")
        if sc.gust_regimes is not None:
            for j, r in enumerate(sc.gust_regimes.regimes):
                make_wind(r, f"scenario {scenario}: gust_regimes.regimes.{j}")
    except UserError as e:
        return str(e)
    return None


@lru_cache(maxsize=64)
def _wind_problem(wind: str) -> str | None:
    try:
        make_wind(wind)          # exactly what the simulator does with it (a file path is not a wind)
    except UserError as e:
        return str(e)
    return None


@lru_cache(maxsize=256)
def _flight_s(trajectory: str, speed: float | None, duration: float | None, scale: float | None,
              a_max: float | None) -> float:
    return float(get_trajectory(trajectory, speed=speed, duration=duration, scale=scale, a_max=a_max).duration)


def check_spec(spec, labels: dict[str, str], src: str = "", err: type[UserError] = UserError,
               feasibility: bool = True) -> None:
    """Names, vehicle feasibility (``feasibility``) and flight time of one FlightSpec (see the module doc)."""

    def lab(f: str) -> str:
        return labels.get(f, f)

    p = _scenario_problem(spec.scenario)
    if p is not None:
        raise _fail(src, lab("scenario"), spec.scenario, f"cannot be flown: {p}", err)
    p = wind_conflict(spec.scenario, spec.wind)
    if p is not None:
        raise _fail(src, lab("wind"), spec.wind, p, err)
    if spec.wind_spec is not None:
        try:
            make_wind(spec.wind_spec, f"wind {spec.wind}")
        except UserError as e:
            raise _fail(src, lab("wind"), spec.wind, f"is not a wind: {e}", err) from None
    elif spec.wind != "none":
        p = _wind_problem(spec.wind)
        if p is not None:
            raise _fail(src, lab("wind"), spec.wind, f"is not a wind: {p}", err)
    try:
        vehicle = flight_vehicle(spec)
    except UserError as e:
        raise _fail(src, lab("vehicle"), spec.vehicle, f"is not a vehicle: {e}", err) from None
    mass = spec.payload
    pay_hi = _flight_spec_cls().model_fields["payload"]
    for t, d in [(0.0, 0.0)] + sorted((float(t), float(d)) for t, d in spec.payload_events):
        if t < 0:
            raise _fail(src, lab("payload_events"), [t, d], "has a negative time; expected (time s >= 0, delta kg)",
                        err)
        mass += d
        if mass < 0 or not _within(pay_hi, mass):
            raise _fail(src, lab("payload_events" if d else "payload"), spec.payload if not d else [t, d],
                        f"puts the payload at {mass:g} kg from t = {t:g} s; expected {limit_text('payload')}", err)
        tw = vehicle.max_thrust / ((vehicle.mass + mass) * GRAVITY)
        if feasibility and tw < 1.0:
            lift = vehicle.max_thrust / GRAVITY - vehicle.mass
            raise _fail(src, lab("payload_events" if d else "payload"), spec.payload if not d else [t, d],
                        f"is infeasible for vehicle {spec.vehicle}: {vehicle.mass:g} kg + {mass:g} kg payload needs "
                        f"{(vehicle.mass + mass) * GRAVITY:.1f} N, its maximum thrust is {vehicle.max_thrust:.1f} N "
                        f"(payload <= {lift:.2f} kg)", err)
    try:
        if spec.trajectory_spec is not None:
            total = get_trajectory(spec.trajectory, speed=spec.speed, spec=spec.trajectory_spec).duration + spec.hold
        else:
            total = _flight_s(spec.trajectory, spec.speed, spec.duration, spec.scale, spec.a_max) + spec.hold
    except UserError as e:
        raise _fail(src, lab("trajectory"), spec.trajectory, f"cannot be flown: {e}", err) from None
    if not total <= MAX_FLIGHT_S:
        f = "duration" if spec.duration is not None else ("speed" if spec.speed is not None else "trajectory")
        val = {"duration": spec.duration, "speed": spec.speed, "trajectory": spec.trajectory}[f]
        raise _fail(src, lab(f), val, f"makes a {total:.6g} s flight; the limit is {MAX_FLIGHT_S:g} s of simulated "
                                      "time per flight (ddbench.eval.validate.MAX_FLIGHT_S, a guard against absurd values)",
                    err)
    if spec.warmup_s >= total:
        raise _fail(src, lab("warmup_s"), spec.warmup_s, f"is not shorter than the {total:.6g} s flight; expected "
                                                         "0 <= warmup_s < the flight's duration", err)


def _within(info, v: float) -> bool:
    for m in info.metadata:
        if getattr(m, "le", None) is not None and not v <= m.le:
            return False
        if getattr(m, "lt", None) is not None and not v < m.lt:
            return False
    return True


def _gain_presets() -> tuple[str, ...]:
    """Every preset a built-in controller defines (their own tables, :mod:`ddbench.control.gains` and
    :mod:`ddbench.control.pid`), in order, each once."""

    return tuple(dict.fromkeys([*SLIDING_PRESETS, *GEOMETRIC_PRESETS, *L1_PRESETS, *PID_PRESETS]))


#: the gain presets a method or ``fly --gains`` may name (a task may also name ``tuned:PATH``); a
#: controller refuses those of them it does not define when it is built
GAIN_PRESETS = _gain_presets()


def check_gains(controller: str, gains: str, label: str = "--gains", src: str = "",
                err: type[UserError] = UserError, params: dict[str, Any] | None = None,
                has_model: bool = False) -> None:
    """``gains`` is a known preset and the controller is built with it and ``params`` (one line otherwise)."""

    if gains not in GAIN_PRESETS:
        raise _fail(src, label, gains, f"is not a gain preset; expected one of {', '.join(GAIN_PRESETS)}"
                                       + (" or tuned:PATH" if src else ""), err)
    try:
        build_controller(controller, gains, params, has_model=has_model)
    except UserError as e:
        raise _fail(src, label, gains, f"cannot build controller {controller!r}: {e}", err) from None


def check_fly(kw: dict[str, Any], controller: str | None = None, gains: str = "spec", has_model: bool = False,
              params: dict[str, Any] | None = None):
    """The FlightSpec of a ``fly`` command, checked like a task's cells (options named as typed);
    ``params``: its ``--gain`` keywords, checked by building the controller with them."""
    spec = flight_spec(kw, FLY_LABELS)
    check_spec(spec, FLY_LABELS)
    if controller is not None:
        check_gains(controller, gains, label="--gain" if params else "--gains", params=params, has_model=has_model)
    return spec


def block_specs(block, cfg=None) -> list[dict[str, Any]]:
    """The FlightSpec keyword sets of every condition of one ``[[matrix]]`` block (as :func:`conditions`),
    with the task ``cfg``'s optional keys (:func:`optional_condition`) when given."""
    out = []
    for traj, pay, spd, wind, scen, reuse in itertools.product(block.trajectories, block.payloads, block.speeds,
                                                               block.winds, block.scenarios, block.reuse):
        hover = traj == "hover"
        out.append({"trajectory": traj, "payload": float(pay), "speed": None if hover else spd, "wind": wind,
                    "scenario": scen, "reuse": int(reuse), "duration": block.duration if hover else None,
                    "payload_events": [tuple(e) for e in block.payload_events], "vehicle": block.vehicle,
                    "a_max": block.a_max if not hover else None,
                    **(optional_condition(cfg, traj, wind, block.vehicle) if cfg is not None else {})})
    return out


def check_task(cfg, src: str) -> None:
    """Every condition of every block of task ``cfg`` (file ``src``) as FlightSpec + :func:`check_spec`."""
    seen: set[str] = set()
    for i, b in enumerate(cfg.matrix):
        labels = task_labels(i)
        for kw in block_specs(b, cfg):
            key = repr(sorted(kw.items()))
            if key in seen:
                continue
            seen.add(key)
            spec = flight_spec(kw, labels, src, ConfigError)
            check_spec(spec, labels, src, ConfigError)
    sets = [("training", cfg.training if cfg.models else None), ("prediction", cfg.prediction),
            *[(f"training_sets.{n}", ts) for n, ts in cfg.training_sets.items()]]
    for key, ts in sets:
        if ts is not None and ts.collect is not None:
            check_collect(ts.collect, f"{key}.collect", src, ConfigError)
    for meth, ms in cfg.methods.items():
        if not ms.gains.startswith("tuned:"):     # tuned gains: resolved by check_names
            check_gains(ms.controller, ms.gains, f"methods.{meth}.gains", src, ConfigError, ms.params,
                        has_model=ms.model is not None)


def check_collect(collect: str, label: str = "", src: str = "", err: type[UserError] = UserError):
    """Every flight of a ``data collect`` preset or spec file (a task's training data) checked like a
    cell, before any is flown; the fields are named ``LABEL (spec or preset): payloads`` etc. Returns
    the CollectSpec. A spec with ``skip_infeasible`` leaves out the flights its vehicle cannot fly, so
    the lift check is not applied to it."""

    try:
        cs = resolve_spec(collect)
        trajs = expand_trajectories(cs.trajectories, cs.define)
    except UserError as e:
        raise err(f"{src + ': ' if src else ''}{label + ': ' if label else ''}{e}") from None
    where = f"{label} ({collect if isinstance(collect, str) else 'inline'})" if label else str(collect)
    keys = {"trajectory": "trajectories", "speed": "speeds", "payload": "payloads", "wind": "winds",
            "scenario": "scenarios", "duration": "hover_duration", "vehicle": "vehicle", "hold": "hold",
            "a_max": "a_max"}
    labels = {f: f"{where}: {k}" for f, k in keys.items()}
    seen: set[str] = set()
    for traj, speed, wind, scen, pay in itertools.product(trajs, cs.speeds, cs.winds, cs.scenarios, cs.payloads):
        hover = traj == "hover"
        kw = {"trajectory": traj, "speed": None if hover else speed, "payload": float(pay), "wind": wind,
              "scenario": scen, "duration": cs.hover_duration if hover else None, "vehicle": cs.vehicle,
              "hold": cs.hold, "a_max": None if hover else cs.a_max, "rate_hz": cs.rate_hz,
              "trajectory_spec": cs.define.trajectory_spec(traj), "wind_spec": cs.define.wind_spec(wind),
              "vehicle_spec": cs.define.vehicle_spec(cs.vehicle)}
        k = repr(sorted(kw.items()))
        if k in seen:
            continue
        seen.add(k)
        check_spec(flight_spec(kw, labels, src, err), labels, src, err, feasibility=not cs.skip_infeasible)
    return cs


def optional_condition(cfg: Any, trajectory: str, wind: str, vehicle: str = "iris") -> dict[str, Any]:
    """The condition keys that exist only when a task sets them (so older tasks' condition ids, and so
    their trial seeds and cached cells, are unchanged): inline trajectory / wind tables, the outer rate
    and the warm-up cut. Every key is a FlightSpec field of the same name. ``cfg``: a task
    (:class:`ddbench.eval.task.TaskConfig`, which imports this module: its ``define``, ``rate_hz`` and
    ``warmup_s``)."""
    out: dict[str, Any] = {}
    if trajectory in cfg.define.trajectory:
        out["trajectory_spec"] = cfg.define.trajectory[trajectory]
    if wind in cfg.define.wind:
        out["wind_spec"] = cfg.define.wind[wind]
    if vehicle in cfg.define.vehicle:
        out["vehicle_spec"] = cfg.define.vehicle[vehicle]
    if cfg.rate_hz != OUTER_RATE_HZ:
        out["rate_hz"] = float(cfg.rate_hz)
    if cfg.warmup_s:
        out["warmup_s"] = float(cfg.warmup_s)
    return out


#: the optional condition keys (:func:`optional_condition`), each a FlightSpec field
OPTIONAL_CONDITION_KEYS = ("trajectory_spec", "wind_spec", "vehicle_spec", "rate_hz", "warmup_s")
