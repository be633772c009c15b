"""The 60 s DM-AC flight of ``bench flight``, this checkout against another one or a stubbed one.

The flight (``cpu``-size untrained DDPM, K = 20, one thread) is timed in alternating processes, because
this host's timing varies by more than the effects measured:

* ``--base DIR``: a checkout of another revision (``git worktree add DIR REV``) against this one;
* ``--stub``: this checkout against itself with ``force_to_attitude`` and ``Sensors.measure`` replaced by
  functions returning constants (an upper bound on what making both free could gain).

    ddbench bench flight-ab --base /tmp/base --rounds 4 --out results/benchmarks/flight-ab.json
    ddbench bench flight-ab --stub --rounds 3 --out results/benchmarks/flight-stub.json

Each process flies ``--flights`` flights after a 2 s warm-up; the JSON holds every wall time, the medians
and the real-time factors (60 s / median wall).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from ddbench.benchmarks import arg_parser, checkout

CHILD = r"""
import sys, numpy as np, torch
torch.set_num_threads(1)
try:
    from ddbench.benchmarks.suite import untrained_paper_ddpm
except ImportError:   # a checkout from before ddbench/benchmarks/ (issue #35)
    from ddbench.bench import untrained_paper_ddpm
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
if sys.argv[2] == "stub":
    import ddbench.control.attitude as A, ddbench.sim.sensors as S
    from ddbench.types import State
    T0, q0 = np.array([15.0]), np.array([[1.0, 0.0, 0.0, 0.0]])
    A.force_to_attitude = lambda u, yaw, t_max, max_tilt_rad=0.0: (T0.copy(), q0.copy())
    S.Sensors.measure = lambda self, tr: State(tr.p, tr.v, tr.a, tr.q, tr.omega)
m = untrained_paper_ddpm(preset="cpu", isa=sys.argv[3])
fly(FlightSpec(trajectory="hover", duration=2.0, hold=0.0), build_controller("ac", has_model=True), m, [0])
spec = FlightSpec(trajectory="hover", duration=60.0, hold=0.0)
print(" ".join(str(fly(spec, build_controller("ac", has_model=True), m, [0]).wall_s) for _ in range(int(sys.argv[1]))))
"""


def _walls(root: Path, flights: int, mode: str, isa: str) -> list[float]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", CHILD, str(flights), mode, isa], env=env, cwd=root,
                         capture_output=True, text=True, check=True)
    return [float(x) for x in out.stdout.split()]


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--base", type=Path, help="a checkout of the revision to compare with")
    ap.add_argument("--stub", action="store_true", help="compare with attitude and sensors made free")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--flights", type=int, default=2)
    ap.add_argument("--isa", default="x86-64-v3")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    if (a.base is None) == (not a.stub):
        ap.error("give exactly one of --base DIR and --stub")
    here = checkout()
    sides = {"base": (a.base, "real"), "this": (here, "real")} if a.base else \
        {"real": (here, "real"), "stub": (here, "stub")}
    walls: dict[str, list[float]] = {k: [] for k in sides}
    for _ in range(a.rounds):
        for k, (root, mode) in sides.items():
            walls[k] += _walls(root, a.flights, mode, a.isa)
    res = {"isa": a.isa, "rounds": a.rounds, "flights_per_process": a.flights, "walls_s": walls,
           "median_s": {k: statistics.median(v) for k, v in walls.items()},
           "realtime_factor": {k: round(60.0 / statistics.median(v), 1) for k, v in walls.items()},
           "realtime_factor_range": {k: [round(60.0 / max(v), 1), round(60.0 / min(v), 1)] for k, v in walls.items()}}
    first, second = list(sides)
    res["ratio"] = round(res["median_s"][first] / res["median_s"][second], 3)
    print(json.dumps(res, indent=1))
    if a.out:
        a.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
