"""Simulator throughput, step by step, native and numpy stages, and a PID flight (prints JSON).

    ddbench bench sim-throughput [--seconds 10] [--repeats 3]

* physics steps/s with all stages active (Dryden wind, impulses, delay, battery sag, noise) for
  B = 1 and B = 10 (trial-steps/s = B x steps/s), and the B = 10 / B = 1 cost ratio per step;
* the same with the numpy rotor stages instead of the native pipeline (the baseline of
  ``native_over_numpy_*``, measured in the same run);
* sim-seconds per wall-second of a PID hover flight (B = 1, nominal scenario, sensing included).
"""

from __future__ import annotations

import json
import time

import mujoco
import numpy as np

from ddbench.benchmarks import arg_parser
from ddbench.control.pid import PIDController
from ddbench.sim.mjcf import build_model
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle
from ddbench.types import RefSample


def physics_rate(batch: int, seconds: float, native: bool = True, vehicle: str = "iris",
                 scenario: str = "heavy-tailed", wind: str = "dryden-moderate") -> dict:
    v = load_vehicle(vehicle)
    sim = QuadSim(v, batch, scenario=scenario, wind=wind, seeds=range(batch), native_rotor=native)
    T = np.full(batch, v.hover_thrust)
    q = np.tile([1.0, 0, 0, 0], (batch, 1))
    n_outer = int(seconds * sim.outer_hz)
    sim.step(T, q)
    n0, t0 = sim._n_phys, time.perf_counter()
    for _ in range(n_outer):
        sim.step(T, q)
    wall = time.perf_counter() - t0
    steps = sim._n_phys - n0
    imp = sim.implementation
    return {"batch": batch, "vehicle": vehicle, "scenario": scenario, "rotor": imp["rotor"], "period": imp["period"],
            "physics_steps_per_s": steps / wall,
            "us_per_step": 1e6 * wall / steps, "trial_steps_per_s": batch * steps / wall}


def pid_flight(seconds: float) -> dict:
    v = load_vehicle()
    sim = QuadSim(v, 1, scenario="nominal", seeds=[0])
    pid = PIDController()
    pid.reset(1, v, sim.dt_outer)
    ref = RefSample(np.array([0.0, 0, 0.8]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    t0 = time.perf_counter()
    for _ in range(int(seconds * sim.outer_hz)):
        sim.step_force(pid.command(sim.t, sim.observe(), ref, None), 0.0)
        sim.check_crash(ref.p[None])
    wall = time.perf_counter() - t0
    return {"sim_seconds": sim.t, "wall_seconds": wall, "realtime_factor": sim.t / wall}


def calibration() -> dict:
    """This machine's speed for two primitives, to compare figures across machines."""

    b = mujoco.batch.Batch(build_model(load_vehicle()), 1, nthread=1, persistent=True)
    t0 = time.perf_counter()
    for _ in range(5000):
        b.step(nstep=1)
    mj = (time.perf_counter() - t0) / 5000
    a = np.ones((1, 4))
    t0 = time.perf_counter()
    for _ in range(20000):
        a * a
    op = (time.perf_counter() - t0) / 20000
    return {"bare_mujoco_rk4_step_us_b1": 1e6 * mj, "numpy_small_op_us": 1e6 * op}


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="best of N (the machine may be shared)")
    args = ap.parse_args(argv)
    best = lambda f, key: max((f() for _ in range(args.repeats)), key=lambda r: r[key])
    b1 = best(lambda: physics_rate(1, args.seconds), "physics_steps_per_s")
    b10 = best(lambda: physics_rate(10, args.seconds), "physics_steps_per_s")
    n1 = best(lambda: physics_rate(1, args.seconds, native=False), "physics_steps_per_s")
    n10 = best(lambda: physics_rate(10, args.seconds, native=False), "physics_steps_per_s")
    out = {"physics_all_stages": [b1, b10], "b10_over_b1_cost_per_step": b10["us_per_step"] / b1["us_per_step"],
           "physics_numpy_stages": [n1, n10],
           "native_over_numpy_b1": b1["physics_steps_per_s"] / n1["physics_steps_per_s"],
           "native_over_numpy_b10": b10["physics_steps_per_s"] / n10["physics_steps_per_s"],
           "pid_flight_b1": best(lambda: pid_flight(args.seconds), "realtime_factor"),
           "calibration": calibration()}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
