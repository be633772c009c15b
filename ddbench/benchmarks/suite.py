"""The suite of ``ddbench bench``: speed figures, each as a ratio against a baseline measured in the same run
(these machines are noisy; absolute numbers drift, ratios much less).

* ``sampler`` — K = 20 ancestral sample, horizon 16, paper-size U-Net, one thread, B = 1 and 10:
  fast path vs the same network in plain eager PyTorch (:mod:`ddbench.benchmarks.ddpm`).
* ``train``   — paper-preset training step at batch 256: fast vs eager.
* ``sim``     — physics steps per second with every stage, B = 1 and B = 10, native rotor pipeline
  against the numpy stages (and B = 10 against B = 1).
* ``flight``  — sim-seconds per wall-second of a PID hover flight, and of 60 s DM-AC flights at
  K = 20 with the paper-size network and the default ``cpu``-size one (target ≥ 20× real time on
  one core).

``isa`` (``--isa``) names the instruction-set build of the native kernels
(:data:`ddbench.accel.build.ISAS`: native, x86-64-v4, x86-64-v3, x86-64-v2); the output names it,
the compiler flags and the CPU model.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ddbench.accel.build import check_isa
from ddbench.accel.native_unet import load_library
from ddbench.benchmarks.ddpm import _isa_info, few_step_curve, sampler_bench, train_bench
from ddbench.control.pid import PIDController
from ddbench.data.dataset import Normaliser, SequenceDataset
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.ddpm.model import DDPMResidualModel
from ddbench.provenance import cpu_description
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle

PARTS = ("sampler", "train", "sim", "flight")     # ``all``
EXTRA = ("lockstep", "few-step")                 # run when named
#: the names ``run`` takes
NAMES = ("all", *PARTS, *EXTRA)


def _threads1() -> None:
    torch.set_num_threads(1)


def sim_bench(seconds: float = 2.0, rounds: int = 3) -> dict[str, Any]:
    """Physics steps per second (every stage, Dryden wind, sensors each outer tick) at B = 1 and 10:
    the default (the native rotor pipeline, :mod:`ddbench.sim.native_rotor`, running whole outer
    periods inside MuJoCo), and as baselines in the same run the same pipeline called once per
    physics step from Python (``_stepwise``) and the numpy stages (``_numpy``). Medians over
    ``rounds`` rounds that visit every configuration in turn (``seconds`` of simulated flight each):
    timing each configuration once, in a fixed order, charged the process's first-use costs to
    whichever came first."""
    out: dict[str, Any] = {}
    walls: dict[tuple, list[float]] = {}      # physics steps per second, per round
    configs = [(native, period, tag, B) for native, period, tag in
               ((True, True, ""), (True, False, "_stepwise"), (False, False, "_numpy")) for B in (1, 10)]
    for _ in range(rounds):
        for native, period, tag, B in configs:
            rate, sim = sim_steps_per_s(B, seconds, native_rotor=native, native_period=period)
            walls.setdefault((tag, B), []).append(rate)
            if native and period:
                out["rotor_backend"], out["period_backend"] = sim.rotor_backend, sim.period_backend
                out["implementation"] = {k: sim.implementation[k] for k in ("rotor", "aero", "period")}
    for (tag, B), rates in walls.items():
        rate = float(np.median(rates))
        out[f"physics_steps_per_s_b{B}{tag}"] = round(rate, 0)
        out[f"trial_steps_per_s_b{B}{tag}"] = round(rate * B, 0)
    out["ratio_b10_vs_b1_wall_per_step"] = round(out["physics_steps_per_s_b1"] / out["physics_steps_per_s_b10"], 2)
    out["native_vs_numpy_b1"] = round(out["physics_steps_per_s_b1"] / out["physics_steps_per_s_b1_numpy"], 2)
    out["native_vs_numpy_b10"] = round(out["physics_steps_per_s_b10"] / out["physics_steps_per_s_b10_numpy"], 2)
    for B in (1, 10):
        out[f"period_vs_stepwise_b{B}"] = round(out[f"physics_steps_per_s_b{B}"]
                                                / out[f"physics_steps_per_s_b{B}_stepwise"], 2)
    return out


def sim_steps_per_s(batch: int, seconds: float, **sim_options) -> tuple[float, Any]:
    """Physics steps per wall second of a hovering ``batch``-trial QuadSim (Iris, Dryden light wind,
    sensors read every outer tick) over ``seconds`` of simulated flight, and the simulator;
    ``sim_options`` go to QuadSim (``native_rotor``, ``native_period``, ``rotor_isa``)."""

    veh = load_vehicle("iris")
    sim = QuadSim(veh, batch, scenario="nominal", wind="dryden-light", seeds=list(range(batch)), **sim_options)
    u = np.tile([0.0, 0.0, veh.mass * 9.81], (batch, 1))
    n = int(seconds / sim.dt_outer)
    sim.step_force(u, 0.0)
    t0 = time.perf_counter()
    for _ in range(n):
        sim.step_force(u, 0.0)
        sim.observe()
    return n * sim.dt_outer / sim_dt(sim) / (time.perf_counter() - t0), sim


def sim_dt(sim) -> float:
    return float(getattr(sim, "dt", 0.002))


def flight_bench(duration: float = 60.0, with_ddpm: bool = True, repeats: int = 3,
                 backend: str = "auto", isa: str = "native") -> dict[str, Any]:
    """Real-time factors (simulated s per wall s) of a PID hover and of 60 s DM-AC hovers at K = 20
    with the paper-size DDPM (``dmac_k20_*``) and with the default ``cpu``-preset size
    (``dmac_cpu_k20_*``, the network ``ddbench train`` builds unless told otherwise); each the
    median of ``repeats`` flights (these machines are noisy)."""

    _threads1()
    out: dict[str, Any] = {}
    walls = [fly(FlightSpec(trajectory="hover", duration=20.0), PIDController(), None, [0]).wall_s
             for _ in range(repeats)]
    out["pid_hover_realtime_factor"] = round(20.0 / float(np.median(walls)), 1)
    if with_ddpm:
        for key, preset in (("dmac_k20", "paper"), ("dmac_cpu_k20", "cpu")):
            model = untrained_paper_ddpm(preset=preset, backend=backend, isa=isa)
            runs = [fly(FlightSpec(trajectory="hover", duration=duration, hold=0.0),
                        build_controller("ac", has_model=True), model, [0]) for _ in range(repeats)]
            wall = float(np.median([r.wall_s for r in runs]))
            out[f"{key}_60s_wall_s"] = round(wall, 2)
            out[f"{key}_realtime_factor"] = round(duration / wall, 1)
            out[f"{key}_realtime_factor_range"] = [round(duration / max(r.wall_s for r in runs), 1),
                                                   round(duration / min(r.wall_s for r in runs), 1)]
            out[f"{key}_model_ms"] = round(float(np.median([r.metrics[0]["model_ms"] for r in runs])), 3)
        out["dmac_model_ms"] = out["dmac_k20_model_ms"]

        out.update(_isa_info(load_library(isa)))
    return out


def lockstep_bench(batches=(1, 2, 4, 8, 16, 32, 64), duration: float = 4.0, backend: str = "auto",
                   isa: str = "native") -> dict[str, Any]:
    """DM-AC hover flights of B lockstep trials (one model call per control step for all B):
    flights per minute, counted as 60 s flights (B·duration/60 per wall minute), and the gain over
    B = 1 measured in the same run. Paper-size DDPM, K = 20, one thread."""

    _threads1()
    model = untrained_paper_ddpm(backend=backend, isa=isa)
    out: dict[str, Any] = {"lockstep_duration_s": duration, "isa": isa}
    base = None
    for B in batches:
        res = fly(FlightSpec(trajectory="hover", duration=duration, hold=0.0), build_controller("ac", has_model=True),
                  model, list(range(B)))
        per_min = B * duration / 60.0 / res.wall_s * 60.0
        base = base or per_min
        out[f"lockstep_b{B}_flights_per_min"] = round(per_min, 2)
        out[f"lockstep_b{B}_gain"] = round(per_min / base, 2)
    return out


def few_step_bench(checkpoint: str, data: str, repeats: int = 10, backend: str | None = None) -> dict[str, Any]:
    """DDIM and DPM-Solver++ at 1–20 steps against the K-step ancestral sampler of a trained DDPM
    checkpoint on 256 windows of held-out flight logs ``data`` (e.g. a ``paper-test`` collection):
    latency at B = 1, RMSE and energy score (N)."""

    _threads1()
    model = load_checkpoint(checkpoint, backend=backend)
    if model.name != "ddpm":
        raise UserError(f"{checkpoint}: bench few-step needs a ddpm checkpoint, got '{model.name}'")
    split = SequenceDataset.from_logs(data, horizon=model.horizon, val_fraction=0.0).train  # all held out
    rows = few_step_curve(model, split, repeats=repeats)
    ref = rows[0]
    out: dict[str, Any] = {"few_step": rows, "few_step_windows": min(256, len(split))}
    for r in rows[1:]:
        key = f"{r['sampler']}_s{r['steps']}"
        out[f"{key}_speedup"] = round(ref["latency_ms"] / r["latency_ms"], 2)
        out[f"{key}_rmse_ratio"] = round(r["rmse_N"] / ref["rmse_N"], 3)
    return out


def untrained_paper_ddpm(horizon: int = 16, preset: str = "paper", backend: str = "auto", isa: str = "native"):
    """A DDPM of the ``preset``'s size (default the paper's) with identity normalisation: latency is
    what is measured, not accuracy.

    Its outputs are arbitrary; the closed-loop guard rejects absurd values, so the flight is a
    speed measurement only.
    """

    m = DDPMResidualModel(horizon=horizon, preset=preset, backend=backend, isa=isa)
    m.norm = Normaliser(np.zeros(12), np.ones(12), np.array([0, 0, 15.0]), np.ones(3))
    return m


def run(what: str = "all", repeats: int = 20, log: Callable[[str], None] = print,
        model: str | None = None, data: str | None = None, backend: str = "auto",
        isa: str = "native") -> dict[str, Any]:
    """``all`` runs the four that need no trained model; ``lockstep`` and ``few-step`` (needs
    ``model`` and ``data``) run when named. ``backend``: the DDPM's (:mod:`ddbench.accel.backend`);
    ``isa``: the instruction-set build of its native kernels (:data:`ddbench.accel.build.ISAS`)."""

    check_isa(isa)
    if what not in NAMES:
        raise UserError(f"unknown benchmark '{what}'; expected one of: {', '.join(NAMES)}")
    if what == "few-step" and not (model and data):
        raise UserError("bench few-step: needs --model CHECKPOINT (a trained ddpm) and --data DIR (flight logs)")
    _threads1()

    res: dict[str, Any] = {"machine": {**cpu_description(), "isa_build": isa}}   # the page header (report benchmarks)
    todo = PARTS if what == "all" else (what,)
    for p in todo:
        if len(todo) > 1:
            log(f"bench {p} …")
        if p == "sampler":
            res.update(sampler_bench(repeats=repeats, backend=backend, isa=isa))
        elif p == "train":
            res.update(train_bench(backend=backend, isa=isa))
        elif p == "sim":
            res.update(sim_bench())
        elif p == "flight":
            res.update(flight_bench(backend=backend, isa=isa))
        elif p == "lockstep":
            res.update(lockstep_bench(backend=backend, isa=isa))
        elif p == "few-step":
            res.update(few_step_bench(model, data, repeats=max(3, repeats // 2), backend=backend))
    return res
