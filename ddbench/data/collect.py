"""``ddbench data collect``: fly the PID controller over trajectories × payloads × speeds × wind ×
scenario × repeats and write one flight log (Parquet) per flight.

Resumable: each flight is written atomically under a name derived from its condition; a rerun skips
flights whose file already exists (and loads), so a collection killed midway leaves only whole files
and the rerun completes the rest without redoing finished flights. Flights that differ only in
payload / repeat share one lockstep batch.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pydantic import Field, field_validator

from ddbench import OUTER_RATE_HZ, registry
from ddbench.config import StrictModel, load_config
from ddbench.data.flightlog import FlightLog
from ddbench.definitions import Definitions
from ddbench.errors import DataError, UserError
from ddbench.eval.closed_loop import MAX_PAYLOAD_KG, FlightSpec, fly
from ddbench.io import write_json
from ddbench.provenance import provenance
from ddbench.sim.feasibility import spec_feasibility
from ddbench.sim.scenario import load_scenario
from ddbench.sim.wind import make_wind
from ddbench.trajectories import complex_names, get_trajectory, primitive_names


class CollectSpec(StrictModel):
    """What to fly. ``trajectories`` may use the groups ``primitives`` and ``complex``."""

    trajectories: list[str] = Field(default_factory=lambda: ["primitives"], min_length=1)
    payloads: list[float] = Field(default_factory=lambda: [0.0], min_length=1)
    speeds: list[float] = Field(default_factory=lambda: [0.4], min_length=1)
    winds: list[str] = Field(default_factory=lambda: ["none"], min_length=1)
    scenarios: list[str] = Field(default_factory=lambda: ["nominal"], min_length=1)
    repeats: int = Field(1, ge=1, le=1000)
    seed: int = 0
    controller: str = "pid"
    vehicle: str = "iris"
    hold: float = Field(1.0, ge=0.0)
    hover_duration: float = Field(20.0, gt=0.0)
    skip_infeasible: bool = Field(False, description="leave out the flights whose reference the vehicle cannot "
                                                     "fly (ddbench.sim.feasibility.spec_feasibility); "
                                                     "collect.json lists them")
    a_max: float | None = Field(None, gt=0.0, description="speed-scaled paths: enlarge each path so that its "
                                                          "peak acceleration is <= a_max, m/s^2 "
                                                          "(ddbench.trajectories.path_scale)")
    rate_hz: float = Field(OUTER_RATE_HZ, gt=0, le=500.0, description="outer-loop rate of every flight, Hz")
    #: named inline trajectories and winds (ddbench.definitions), as in a task
    define: Definitions = Field(default_factory=Definitions)

    @field_validator("payloads")
    @classmethod
    def _payloads(cls, v):
        if any(p < 0 or p > MAX_PAYLOAD_KG for p in v):   # NaN: check_collect names it; thrust: too
            raise ValueError(f"payloads must be in [0, {MAX_PAYLOAD_KG:g}] kg")
        return v

    @field_validator("speeds")
    @classmethod
    def _speeds(cls, v):
        if any(s <= 0 or s > 5.0 for s in v):
            raise ValueError("speeds must be in (0, 5] m/s")
        return v


#: nominal and the scenarios whose residual depends on a state the models do not see
HIDDEN_STATE_SCENARIOS = ["nominal", "suspended-payload", "rotor-loss", "battery-sag"]

#: tasks/agile.toml trains on one primitive of every shape, each plane twice
AGILE_TRAIN = ["line-xy", "square-xz", "kite-yz", "circle-xy", "sine-yz", "spiral-xz"]

PRESETS: dict[str, dict[str, Any]] = {
    # Paper §III-B: single demonstrations of every primitive, payloads {0.2, 0.6} kg, speeds {0.2, 0.4} m/s.
    "paper-train": {"trajectories": ["primitives"], "payloads": [0.2, 0.6], "speeds": [0.2, 0.4]},
    # Table II's in-distribution training set (tasks/paper-adaptation.toml, label "in-dist"): the primitives
    # at paper-train's speeds, flown in the test conditions: the test scenario `multimodal-feasible` (motor
    # health 100 % / 94 %, air-density spread), the test payloads {0.4, 0.8} kg, in still air and under the
    # test's fan wind. Speed stays the paper's extrapolation (0.5 m/s is outside {0.2, 0.4}), so the in-dist /
    # shifted contrast is about the scenario, payload and wind only. 144 flights, twice paper-train's 72
    # (the wind doubles the conditions): the gap also holds that difference in the amount of data.
    "paper-adaptation-indist": {"trajectories": ["primitives"], "payloads": [0.4, 0.8], "speeds": [0.2, 0.4],
                                "winds": ["none", "fan"], "scenarios": ["multimodal-feasible"]},
    # Paper §III-A: primitives at 0.4 m/s (Table I training set).
    "paper-sim-train": {"trajectories": ["primitives"], "payloads": [0.0], "speeds": [0.4]},
    # PID-flown held-out complex trajectories (Table I, prediction error).
    "paper-test": {"trajectories": ["complex"], "payloads": [0.0], "speeds": [0.4]},
    # Repeated double-infinity flights for the multimodality analysis (Appendix A).
    "multimodal-infinity": {"trajectories": ["double-infinity"], "speeds": [0.4], "scenarios": ["multimodal"],
                            "repeats": 12},
    # tasks/hidden-state.toml: six primitives (every shape, every plane) at 0.4 and 1.0 m/s in still air
    # and in the hidden regime wind, over nominal and the three hidden-state scenarios (96 flights).
    "hidden-state-train": {"trajectories": ["line-xy", "square-xz", "kite-yz", "circle-xy", "sine-yz", "spiral-xz"],
                           "speeds": [0.4, 1.0], "winds": ["none", "hmm-regimes"],
                           "scenarios": HIDDEN_STATE_SCENARIOS},
    # its PID-flown held-out test flights (prediction error): complex A and B, the same conditions.
    "hidden-state-test": {"trajectories": ["complex-a", "complex-b"], "speeds": [0.4, 1.0],
                          "winds": ["none", "hmm-regimes"], "scenarios": HIDDEN_STATE_SCENARIOS},
    # tasks/agile.toml: six primitives (every shape, every plane) on the BEM Iris at 1, 3 and 5 m/s, each
    # enlarged so that its peak acceleration is <= 4 m/s^2 (the task's rule), in still air and in the
    # windy variant's 6 and 12 m/s mean winds: 54 planned, of which the 8 vertical-plane flights at 5 m/s that
    # climb too fast for the BEM rotors' thrust (square-xz and sine-yz in still air, square-xz in 6 m/s,
    # kite-yz in all three, spiral-xz in 6 and 12 m/s: thrust fraction > 0.85) are left out;
    # collect.json lists them.
    "agile-train": {"trajectories": AGILE_TRAIN, "speeds": [1.0, 3.0, 5.0], "vehicle": "iris-bem", "a_max": 4.0,
                    "winds": ["none", "dryden-mean-6", "dryden-mean-12"], "skip_infeasible": True},
    # its PID-flown held-out test flights (prediction error): the complex paths and the double infinity
    # at the task's speeds, still air.
    "agile-test": {"trajectories": ["complex", "double-infinity"], "speeds": [1.0, 3.0], "vehicle": "iris-bem",
                   "a_max": 4.0},
    # A small set for the 5-minute demo and the tests.
    "quick-train": {"trajectories": ["line-xy", "circle-xy", "square-xz", "sine-yz"], "payloads": [0.0, 0.3],
                    "speeds": [0.5]},
}


def resolve_spec(collect: str | dict[str, Any], rate_hz: float | None = None) -> CollectSpec:
    """The CollectSpec a task's ``collect`` names: a preset, a spec file, or an inline table (already
    completed by :func:`ddbench.eval.task.inline_collect`). ``rate_hz`` sets a preset's or a file's outer
    rate (the task's); an inline table carries its own."""
    if isinstance(collect, dict):
        return CollectSpec.model_validate(collect)
    spec = load_spec(preset=collect) if collect in PRESETS else load_spec(spec=collect)
    return spec if rate_hz is None else spec.model_copy(update={"rate_hz": float(rate_hz)})


def load_spec(spec: str | Path | None = None, preset: str | None = None) -> CollectSpec:
    if (spec is None) == (preset is None):
        raise UserError("data collect: give exactly one of --spec FILE or --preset NAME "
                        f"(presets: {', '.join(PRESETS)})")
    if preset is not None:
        if preset not in PRESETS:
            raise UserError(f"unknown collect preset '{preset}'; known presets: {', '.join(PRESETS)}")
        return CollectSpec(**PRESETS[preset])
    return load_config(CollectSpec, spec)


def expand_trajectories(names: list[str], defined: Definitions | None = None) -> list[str]:
    out: list[str] = []
    for n in names:
        if n == "primitives":
            out += primitive_names()
        elif n == "complex":
            out += complex_names()
        elif defined is not None and n in defined.trajectory:
            out.append(n)
        else:
            get_trajectory(n)  # validates the name (UserError listing the known ones)
            out.append(n)
    return list(dict.fromkeys(out))


def flight_name(traj: str, speed: float, payload: float, wind: str, scenario: str, repeat: int) -> str:
    return f"{traj}_v{speed:g}_m{payload:g}_{wind}_{scenario}_r{repeat}"


def flight_seed(base: int, name: str) -> int:
    """Seed of one flight from SeedSequence over (base seed, flight name)."""
    return int(np.random.SeedSequence([base, *name.encode()]).generate_state(1)[0])


def plan(spec: CollectSpec, skipped: list[str] | None = None) -> list[dict[str, Any]]:
    """The flights of ``spec``; with ``skip_infeasible`` those whose reference is infeasible are left out
    and their names appended to ``skipped``."""

    for w in spec.winds:
        make_wind(spec.define.wind_spec(w) or w, f"winds: {w}")
    for s in spec.scenarios:
        load_scenario(s)
    flights = []
    for traj, speed, wind, scen in itertools.product(expand_trajectories(spec.trajectories, spec.define), spec.speeds,
                                                     spec.winds, spec.scenarios):
        for payload, rep in itertools.product(spec.payloads, range(spec.repeats)):
            name = flight_name(traj, speed, payload, wind, scen, rep)
            if spec.skip_infeasible:
                fs = flight_spec(spec, traj, speed, wind, scen).model_copy(update={"payload": payload})
                if not spec_feasibility(fs)["feasible"]:
                    if skipped is not None:
                        skipped.append(name)
                    continue
            flights.append({"name": name, "trajectory": traj, "speed": speed, "payload": payload, "wind": wind,
                            "scenario": scen, "repeat": rep, "seed": flight_seed(spec.seed, name)})
    return flights


def flight_spec(spec: CollectSpec, trajectory: str, speed: float, wind: str, scenario: str):
    """The FlightSpec of a planned flight (payload and seed are per trial, see ``plan``)."""

    hover = trajectory == "hover"
    return FlightSpec(trajectory=trajectory, speed=None if hover else speed,
                      duration=spec.hover_duration if hover else None, wind=wind, scenario=scenario,
                      vehicle=spec.vehicle, hold=spec.hold, a_max=None if hover else spec.a_max,
                      trajectory_spec=spec.define.trajectory_spec(trajectory), wind_spec=spec.define.wind_spec(wind),
                      vehicle_spec=spec.define.vehicle_spec(spec.vehicle), rate_hz=spec.rate_hz)


def _is_complete(path: Path) -> bool:
    if not path.is_file():
        return False
    try:
        FlightLog.load(path)
        return True
    except DataError:
        return False


def collect(spec: CollectSpec, out_dir: str | Path,
            progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Fly every planned flight not already on disk; returns a summary dict."""

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    skipped: list[str] = []
    flights = plan(spec, skipped)
    todo = [f for f in flights if not _is_complete(out / f"{f['name']}.parquet")]
    write_json(out / "collect.json", provenance(spec, spec.seed, flights=len(flights),
                                                **({"infeasible_skipped": skipped} if spec.skip_infeasible else {})))
    ctrl_cls = registry.controllers.get(spec.controller)
    groups: dict[tuple, list[dict]] = {}
    for f in todo:
        groups.setdefault((f["trajectory"], f["speed"], f["wind"], f["scenario"]), []).append(f)
    t0 = time.perf_counter()
    done = len(flights) - len(todo)
    for (traj, speed, wind, scen), fl in groups.items():
        fs = flight_spec(spec, traj, speed, wind, scen)
        res = fly(fs, ctrl_cls(), None, [f["seed"] for f in fl], payloads=[f["payload"] for f in fl],
                  trial_meta=[{"name": f["name"], "repeat": f["repeat"], "speed": speed} for f in fl])
        for f, log in zip(fl, res.logs):
            log.save(out / f"{f['name']}.parquet")
            done += 1
            if progress:
                progress(done, len(flights), f["name"])
    return {"flights": len(flights), "flown": len(todo), "skipped": len(flights) - len(todo),
            "out": str(out), "wall_s": time.perf_counter() - t0}
