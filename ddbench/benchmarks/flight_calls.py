"""What small library calls cost inside a closed-loop flight, against the same calls in a tight loop.

Flies the 60 s DM-AC hover of ``bench flight`` (``cpu``-size untrained DDPM, K = 20, one thread) for
``--seconds`` with the model's ``predict`` wrapped: before each query it times each probe call once
(the first call of its kind in that control step), then lets the query run. The same probes are then
timed in a tight loop of ``--loop`` calls each. Per probe: the median µs in flight and in the loop,
and their ratio. The probes are the torch calls the DDPM query made before session 12 and, for
comparison, a numpy ufunc on a few numbers.

    ddbench bench flight-calls --out results/benchmarks/flight-calls.json
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.suite import untrained_paper_ddpm
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.provenance import cpu_description


def _probes() -> dict:
    a32 = np.zeros((1, 12), dtype=np.float32)
    a64 = np.zeros((1, 12))
    t = torch.zeros(21, 1, 16, 3)
    g = torch.Generator().manual_seed(0)

    def inference_mode():
        with torch.inference_mode():
            pass

    return {
        "torch.from_numpy": lambda: torch.from_numpy(a32),
        "Tensor.numpy": t.numpy,
        "torch.inference_mode (enter + exit)": inference_mode,
        "torch.randn (generator, 1008 numbers)": lambda: torch.randn((21, 1, 16, 3), generator=g),
        "Tensor.normal_ (generator, 1008 numbers)": lambda: t.normal_(generator=g),
        "np.abs (12 numbers)": lambda: np.abs(a64),
    }


def run(seconds: float, loop: int, isa: str) -> dict:
    torch.set_num_threads(1)
    model = untrained_paper_ddpm(preset="cpu", isa=isa)
    probes = _probes()
    in_flight: dict[str, list[float]] = {k: [] for k in probes}
    predict = type(model).predict

    def timed_predict(self, ctx):
        for name, f in probes.items():
            t0 = time.perf_counter_ns()
            f()
            in_flight[name].append((time.perf_counter_ns() - t0) / 1e3)
        return predict(self, ctx)

    spec = FlightSpec(trajectory="hover", duration=seconds, hold=0.0)
    fly(FlightSpec(trajectory="hover", duration=2.0, hold=0.0), build_controller("ac", has_model=True), model, [0])
    type(model).predict = timed_predict
    try:
        wall = fly(spec, build_controller("ac", has_model=True), model, [0]).wall_s
    finally:
        type(model).predict = predict
    out: dict = {"seconds": seconds, "isa": isa, "flight_realtime_factor": round(seconds / wall, 1),
                 "queries": len(next(iter(in_flight.values()))), "loop_calls": loop, "calls": {}}
    for name, f in probes.items():
        samples = []
        for _ in range(loop):
            t0 = time.perf_counter_ns()
            f()
            samples.append((time.perf_counter_ns() - t0) / 1e3)
        fl, lp = statistics.median(in_flight[name]), statistics.median(samples)
        out["calls"][name] = {"in_flight_us": round(fl, 2), "tight_loop_us": round(lp, 2), "ratio": round(fl / lp, 1)}
    return out


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--loop", type=int, default=2000)
    ap.add_argument("--isa", default="x86-64-v3")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)

    res = run(a.seconds, a.loop, a.isa)
    res["machine"] = cpu_description()
    text = json.dumps(res, indent=1)
    print(text)
    if a.out is not None:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
