"""Cost of one closed-loop query of the GPT residual model: the whole horizon against its leading steps.

The whole horizon (the autoregressive rollout, one forward pass per step) against the ``reuse`` leading
steps the closed loop asks for (``predict(ctx, steps=reuse)``, ``ddbench/models/base.py:
predicts_leading_steps``), in one run, interleaved, minimum over repeats (the machine is shared and noisy:
compare the ratio).

The network is randomly initialised at the ``cpu`` preset's size (the compute per query is that of a
trained one). Also checks that the leading steps equal the first steps of the whole rollout.

Usage: ddbench bench gpt-query [--batches 1 10] [--reuse 1] [--repeats 20] [--out FILE.json]
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np
import torch

from baselines.gpt2 import GPTResidualModel, build_net
from ddbench.benchmarks import arg_parser
from ddbench.data.dataset import Normaliser
from ddbench.types import Context


def gpt_model(horizon: int = 16, preset: str = "cpu"):
    m = GPTResidualModel(horizon=horizon, preset=preset)
    m.net = build_net(m.cfg, m.cond_dim).eval()
    m.norm = Normaliser(np.zeros(12), np.ones(12), np.array([0, 0, 15.0]), np.ones(3))
    return m


def context(m, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    C = m.cfg.context
    return Context(rng.standard_normal((batch, 12)) * 0.1, rng.standard_normal((batch, C, 12)) * 0.1,
                   rng.standard_normal((batch, C, 3)), np.ones((batch, C), bool))


def best_ms(fn, repeats: int) -> float:
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--reuse", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    torch.set_num_threads(1)
    m = gpt_model()
    res = {"model": "gpt", "preset": "cpu", "horizon": m.horizon, "context": m.cfg.context, "threads": 1,
           "reuse": a.reuse, "torch": torch.__version__, "machine": platform.machine(),
           "load_avg_1min": round(os.getloadavg()[0], 2)}
    for B in a.batches:
        ctx = context(m, B)
        full = m.predict(ctx)
        lead = m.predict(ctx, steps=a.reuse)
        res[f"b{B}_leading_equal_max_abs_diff"] = float(np.abs(full[:, :a.reuse] - lead).max())
        whole, leading = [], []
        for _ in range(3):   # interleaved rounds: a slow phase of the machine hits both
            whole.append(best_ms(lambda: m.predict(ctx), a.repeats // 3 or 1))
            leading.append(best_ms(lambda: m.predict(ctx, steps=a.reuse), a.repeats // 3 or 1))
        res[f"b{B}_whole_horizon_ms"] = round(min(whole), 3)
        res[f"b{B}_leading_steps_ms"] = round(min(leading), 3)
        res[f"b{B}_speedup"] = round(min(whole) / min(leading), 2)
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
