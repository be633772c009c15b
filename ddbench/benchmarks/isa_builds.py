"""The native kernels' instruction-set builds against eager PyTorch, in one run, one thread.

For each build this CPU can execute (``native``, ``x86-64-v3`` = AVX2 + FMA, ``x86-64-v2`` = the
generic 128-bit path; ``x86-64-v4`` where the CPU has AVX-512) and for eager:

* sampler: K = 20 ancestral sample of the paper-size U-Net (horizon 16), B = 1 and B = 10 —
  median wall ms and median thread-CPU ms over ``repeats`` repeats, every configuration in turn in
  each repeat (load from other processes hits all alike), each as a warm block of consecutive calls
  (``ddbench.benchmarks.ddpm.timed_calls``, ``SAMPLER_BLOCK``);
* flight: a 60 s DM-AC hover with the default ``cpu``-preset network (``bench flight``'s
  ``dmac_cpu_k20``), real-time factor (simulated s per wall s), median of ``flights``; eager flies
  ``eager_flight_s`` seconds (it is ~10x slower) and is reported as a factor too (one flight
  each: a 60 s flight is 1 800 model calls, itself a median-free but long average);
* sim: the simulator's physics steps per second at B = 1 and 10 with each build of the rotor
  pipeline (``QuadSim(rotor_isa=...)``; the flights above use the native one) and with the numpy
  stages, median over 3 rounds;
* train: paper-preset Adam steps per second at batch 256 (``fit`` on the fast training path with
  the build's kernels; eager = the plain PyTorch loop), median over ``rounds`` rounds.

Ratios ``*_vs_eager`` are per repeat / round, then the median. Output: JSON on stdout and in ``out``.

Usage: ddbench bench isa-builds [out.json] [repeats] [sections, e.g. sim,train]
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np
import torch

from ddbench.accel.build import cpu_model, executable_isas
from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.ddpm import SAMPLER_BLOCK, _plain_eager_steps, paper_core, timed_calls
from ddbench.benchmarks.suite import sim_steps_per_s, untrained_paper_ddpm
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.io import write_json
from ddbench.provenance import provenance


def sampler(builds: list[str], repeats: int) -> dict:
    cores = {isa: paper_core(16, isa=isa, backend="native") for isa in builds}
    eager = paper_core(16, backend="eager")
    g = torch.Generator().manual_seed(0)
    out: dict = {}
    for B in (1, 10):
        c = torch.randn(B, 12, generator=g)
        noise = eager.draw(B, "ddpm", None, g)
        calls = {isa: (lambda core=core, c=c, noise=noise: core.sample_tensor(c, noise=noise))
                 for isa, core in cores.items()}
        calls["eager"] = lambda c=c, noise=noise: eager.sample_tensor(c, noise=noise)
        ref = calls["eager"]()
        for isa in builds:
            out[f"sampler_{isa}_b{B}_max_abs_diff"] = float((calls[isa]() - ref).abs().max())
        r = timed_calls(calls, repeats, block=SAMPLER_BLOCK)
        for k in calls:
            out[f"sampler_{k}_b{B}_ms"] = round(float(np.median(r[k]["wall"])), 3)
            out[f"sampler_{k}_b{B}_cpu_ms"] = round(float(np.median(r[k]["cpu"])), 3)
            if k != "eager":
                out[f"sampler_{k}_b{B}_speedup_vs_eager"] = round(float(np.median(r["eager"]["wall"] / r[k]["wall"])), 2)
    out["sampler_timed_block"] = SAMPLER_BLOCK
    for isa, core in cores.items():
        lib = core.native_sampler().native.lib
        out[f"{isa}_kernel_isa"], out[f"{isa}_cflags"] = lib.dd_isa().decode(), lib.cflags
    return out


def flight(builds: list[str], flights: int, eager_s: float) -> dict:
    models = {isa: untrained_paper_ddpm(preset="cpu", isa=isa, backend="native") for isa in builds}
    eager = untrained_paper_ddpm(preset="cpu", backend="eager")
    rt: dict[str, list[float]] = {k: [] for k in [*builds, "eager"]}
    for i in range(flights):
        for k, walls in rt.items():
            if k == "eager" and i > 0:
                continue
            dur = eager_s if k == "eager" else 60.0
            res = fly(FlightSpec(trajectory="hover", duration=dur, hold=0.0), build_controller("ac", has_model=True),
                      eager if k == "eager" else models[k], [0])
            walls.append(dur / res.wall_s)
    out = {f"flight_{k}_realtime_factor": round(float(np.median(v)), 1) for k, v in rt.items()}
    out["flight_eager_s"] = eager_s
    return out


def sim(builds: list[str], rounds: int, seconds: float = 2.0) -> dict:
    """Physics steps per second of the simulator (whole outer periods inside MuJoCo) at B = 1 and 10
    with each build of the rotor pipeline (``QuadSim(rotor_isa=...)``) and with the numpy stages;
    every configuration in turn in each round, medians; ``*_vs_numpy`` per round, then the median."""

    configs = [(k, B) for k in [*builds, "numpy"] for B in (1, 10)]
    rates: dict[tuple, list[float]] = {c: [] for c in configs}
    for _ in range(rounds):
        for k, B in configs:
            opts = {"native_rotor": False} if k == "numpy" else {"rotor_isa": k}
            rates[(k, B)].append(sim_steps_per_s(B, seconds, **opts)[0])
    out = {f"sim_{k}_b{B}_physics_steps_per_s": round(float(np.median(v))) for (k, B), v in rates.items()}
    for k in builds:
        for B in (1, 10):
            out[f"sim_{k}_b{B}_vs_numpy"] = round(float(np.median(np.array(rates[(k, B)])
                                                                   / np.array(rates[("numpy", B)]))), 2)
    return out


def train(builds: list[str], rounds: int, steps: int, batch: int = 256) -> dict:
    rng = np.random.default_rng(0)
    c = rng.normal(size=(batch * 4, 12)).astype(np.float32)
    x = rng.normal(size=(batch * 4, 16, 3)).astype(np.float32)
    cores = {isa: paper_core(16, isa=isa, backend="native") for isa in builds}
    eager = paper_core(16, backend="eager")
    runs = {isa: (lambda n, core=core: core.fit(c, x, steps=n, batch=batch, lr=2e-4)) for isa, core in cores.items()}
    runs["eager"] = lambda n: _plain_eager_steps(eager, c, x, n, batch)
    sps: dict[str, list[float]] = {k: [] for k in runs}
    for f in runs.values():
        f(1)                                                       # warm-up (builds the kernels)
    for _ in range(rounds):
        for k, f in runs.items():
            t0 = time.perf_counter()
            f(steps)
            sps[k].append(steps / (time.perf_counter() - t0))
    out = {f"train_{k}_steps_per_s": round(float(np.median(v)), 2) for k, v in sps.items()}
    for isa in builds:
        out[f"train_{isa}_speedup_vs_eager"] = round(float(np.median(np.array(sps[isa]) / np.array(sps["eager"]))), 2)
        out[f"train_{isa}_backend"] = cores[isa].backend.runs("training")
    return out


SECTIONS = ("sampler", "flight", "sim", "train")
OUT = "results/benchmarks/isa_builds.json"


def run(out_path: str = OUT, repeats: int = 9, sections: tuple[str, ...] = SECTIONS) -> dict:
    torch.set_num_threads(1)
    builds = [b for b in ("native", "x86-64-v4", "x86-64-v3", "x86-64-v2") if b in executable_isas()]
    t0 = time.perf_counter()
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    res: dict = {"cpu_model": cpu_model(), "machine": platform.machine(), "builds": builds, "threads": 1,
                 "loadavg_at_start": load, "repeats": repeats}
    runs = {"sampler": lambda: sampler(builds, repeats), "flight": lambda: flight(builds, flights=1, eager_s=3.0),
            "sim": lambda: sim(builds, rounds=3), "train": lambda: train(builds, rounds=3, steps=2)}
    res["sections"] = list(sections)
    for name in sections:
        res.update(runs[name]())
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    with open("/proc/loadavg") as f:
        res["loadavg_at_end"] = f.read().split()[:3]
    res["provenance"] = provenance({"script": "ddbench bench isa-builds", "repeats": repeats,
                                    "sections": list(sections)})
    write_json(out_path, res)
    return res


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("out", nargs="?", default=OUT, help=f"the JSON file (default {OUT})")
    ap.add_argument("repeats", nargs="?", type=int, default=9)
    ap.add_argument("sections", nargs="?", default=",".join(SECTIONS),
                    help="comma-separated, of " + ",".join(SECTIONS))
    a = ap.parse_args(argv)
    sections = tuple(a.sections.split(","))
    if bad := [s for s in sections if s not in SECTIONS]:
        ap.error(f"unknown section {bad[0]!r}; expected some of {','.join(SECTIONS)}")
    print(json.dumps(run(a.out, a.repeats, sections), indent=2))


if __name__ == "__main__":
    main()
