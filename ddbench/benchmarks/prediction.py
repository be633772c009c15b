"""Time to score one flight with ``eval prediction`` (16 draws per window), a ``cpu``-size DDPM.

Before (the model calls of the previous ``evaluate_model``: ``predict`` on 1024-window chunks, ``sample``
on 1024-window chunks, i.e. up to 16 384 rows per sampler call) against after (``evaluate_model``:
seeded windows × draws in calls of at most ``BATCH_ROWS`` rows), and after with the eager sampler
(the same weights, ``backend = "eager"``), in one run, interleaved, minimum over repeats.

The network is randomly initialised at the ``cpu`` preset's size (the compute per row is that of a
trained one; the draws are meaningless). The flight is synthetic (30 Hz). The cost is linear in the rows
(window × draw) sampled; a flight shorter than ``--target-seconds`` is timed and the figure for
``--target-seconds`` extrapolated by the row count (``*_extrapolated_s``), so that the benchmark
stays short on a shared machine.

Usage: ddbench bench prediction [--seconds 50] [--repeats 1] [--isa x86-64-v3] [--out FILE.json]
(prints JSON; ``--out`` writes it too).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.suite import untrained_paper_ddpm
from ddbench.data.dataset import windows
from ddbench.eval.prediction import BATCH_ROWS, CONTEXT, evaluate_model
from ddbench.io import write_json
from ddbench.models.ddpm.model import DDPMResidualModel
from ddbench.testing.synthetic import synthetic_flight

TARGET_S = 10.0           # issue 20: a 50 s flight, 16 draws per window, on the AVX2 host


def legacy_model_calls(model, w, n_samples: int, stride: int, seed: int, fi: int, batch: int = 1024):
    """The model calls of ``evaluate_model`` before the batching change (its scoring arithmetic,
    ≈ 0.2 s per flight, is left out)."""
    model.seed(seed + fi)
    pred = np.concatenate([model.predict(w.context(slice(i, i + batch))) for i in range(0, len(w), batch)])
    idx = np.arange(0, len(w), stride)
    rng = np.random.default_rng(seed + fi)
    samp = np.concatenate([model.sample(w.context(idx[i:i + batch]), n_samples, rng)
                           for i in range(0, len(idx), batch)])
    return pred, samp


def rows_of(seconds: float, horizon: int, n_samples: int, stride: int = 3, rate: float = 30.0) -> int:
    """Rows (window × draw) one flight of ``seconds`` costs: every scored window once, every
    ``stride``-th ``n_samples`` times."""

    n = round(seconds * rate) - horizon + 1 - CONTEXT
    return n + -(-n // stride) * n_samples


def host() -> dict:
    info = {"machine": platform.machine(), "cpu": "", "avx2": False, "avx512f": False}
    try:
        text = Path("/proc/cpuinfo").read_text()
        info["cpu"] = next(ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name"))
        flags = next(ln for ln in text.splitlines() if ln.startswith("flags")).split()
        info["avx2"], info["avx512f"] = "avx2" in flags, "avx512f" in flags
    except (OSError, StopIteration):
        pass
    info["loadavg"] = list(os.getloadavg())
    return info


def run(seconds: float = 50.0, repeats: int = 1, n_samples: int = 16, target_seconds: float = 50.0,
        isa: str = "native") -> dict:
    torch.set_num_threads(1)
    native = untrained_paper_ddpm(preset="cpu", isa=isa)
    eager = DDPMResidualModel(horizon=native.horizon, preset="cpu", backend="eager")
    eager.core.load_state_dict(native.core.state_dict())
    eager.norm = native.norm
    log = synthetic_flight(np.random.default_rng(0), steps=round(seconds * 30), name="bench")
    w = windows(log, native.horizon, CONTEXT, 0)
    w = w.subset(np.flatnonzero(w.step >= CONTEXT))
    variants = {
        "before_native": lambda: legacy_model_calls(native, w, n_samples, 3, 0, 0),
        "after_native": lambda: evaluate_model(native, [log], n_samples=n_samples),
        "after_eager": lambda: evaluate_model(eager, [log], n_samples=n_samples),
    }
    native.core.sample(np.zeros((1, 12)))                   # build the native program outside the timing
    walls: dict[str, list[float]] = {k: [] for k in variants}
    load0 = host()
    for _ in range(repeats):
        for k, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            walls[k].append(time.perf_counter() - t0)
    rows = rows_of(seconds, native.horizon, n_samples)
    scale = rows_of(target_seconds, native.horizon, n_samples) / rows
    out = {"flight_s": seconds, "draws_per_window": n_samples, "stride": 3, "rows": rows,
           "batch_rows": BATCH_ROWS, "net": "cpu preset, random init", "n_params": native.n_params,
           "K": native.cfg["K"], "sampler_backend": native.backend.parts["sampler"], "isa": native.backend.isa, "threads": 1,
           "repeats": repeats, "host": load0, "loadavg_end": list(os.getloadavg()),
           "target_s": TARGET_S, "target_flight_s": target_seconds}
    for k, v in walls.items():
        out[f"{k}_s"] = min(v)
        out[f"{k}_ms_per_row"] = 1e3 * min(v) / rows
        out[f"{k}_extrapolated_s"] = min(v) * scale
    out["speedup_after_native"] = out["before_native_s"] / out["after_native_s"]
    out["speedup_after_eager"] = out["before_native_s"] / out["after_eager_s"]
    out["target_met"] = min(out["after_native_extrapolated_s"], out["after_eager_extrapolated_s"]) <= TARGET_S
    return out


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--seconds", type=float, default=50.0, help="flight length timed (s)")
    ap.add_argument("--target-seconds", type=float, default=50.0, help="flight length the figure is for (s)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--draws", type=int, default=16)
    ap.add_argument("--isa", default="native", help="native kernels' build: native | x86-64-v4 | x86-64-v3 | x86-64-v2")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = run(a.seconds, a.repeats, a.draws, a.target_seconds, a.isa)
    if a.out is not None:
        write_json(a.out, res)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
