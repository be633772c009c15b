"""Per-row cost of the native K = 20 ancestral sampler against the rows it gets per C call, one thread.

A batch of ``rows`` samples (1 024 by default, the size `eval prediction` asks for) is drawn with the
C sampler called on chunks of 8 ... 1 024 rows (``NativeUnet.sample(rows_per_call=...)``) and
with the default chunking (``rows_per_call`` from ``ARENA_BUDGET_BYTES``), for the ``cpu`` and
``paper`` nets (random init: the arithmetic of a trained one), every variant timed in turn in each
repeat (``timed_calls``: load from other processes hits all alike). Per variant: ms per row (median
over repeats, thread CPU time) and its ratio to one call of all rows in the same run. The arena
size of one call is given beside it.

Usage: ddbench bench sampler-rows [out.json] [repeats] [isa]
"""

from __future__ import annotations

import json
from functools import partial

import numpy as np
import torch

from ddbench.accel import native_unet as R
from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.ddpm import _isa_info, timed_calls
from ddbench.benchmarks.suite import untrained_paper_ddpm
from ddbench.io import write_json
from ddbench.provenance import cpu_description

CHUNKS = (8, 16, 32, 64, 128, 256, 1024)


def run(rows: int = 1024, repeats: int = 3, isa: str = "x86-64-v3") -> dict:
    torch.set_num_threads(1)
    out: dict = {"rows": rows, "repeats": repeats, "K": 20, "threads": 1, "clock": "thread CPU",
                 "arena_budget_bytes": R.ARENA_BUDGET_BYTES}
    for preset in ("cpu", "paper"):
        model = untrained_paper_ddpm(preset=preset, isa=isa)
        core, fs = model.core, model.core.native_sampler()
        native = fs.native
        g = torch.Generator().manual_seed(0)
        c = torch.randn(rows, 12, generator=g)
        noise = core.draw(rows, "ddpm", None, g)
        args = (noise.numpy(), fs._plan("ddpm", None), core.pred.mode, core.pred.clip)
        kw = {"c": c.numpy(), "emb": fs._emb}
        default = native.rows_per_call(model.horizon)
        calls = {f"chunk_{n}": partial(native.sample, *args, **kw, rows_per_call=n) for n in CHUNKS}
        calls["default"] = partial(native.sample, *args, **kw)
        res = timed_calls(calls, repeats, warmup=1)
        whole = res[f"chunk_{rows}"]["cpu"] if rows in CHUNKS else None
        for k, v in res.items():
            out[f"{preset}_{k}_ms_per_row"] = round(float(np.median(v["cpu"])) / rows, 4)
            if whole is not None:
                out[f"{preset}_{k}_vs_one_call"] = round(float(np.median(v["cpu"] / whole)), 3)
        for n in CHUNKS:
            out[f"{preset}_chunk_{n}_arena_kib"] = round(native.program(min(n, rows), model.horizon)[1].numel() * 4 / 1024)
        out[f"{preset}_default_rows_per_call"] = default
        out.update({f"{preset}_{k}": v for k, v in _isa_info(native.lib).items() if k in ("isa", "kernel_isa", "cflags")})
    out["machine"] = cpu_description()
    return out


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("out", nargs="?", default=None, help="also write the JSON here")
    ap.add_argument("repeats", nargs="?", type=int, default=3)
    ap.add_argument("isa", nargs="?", default="x86-64-v3", help="native kernels' build")
    a = ap.parse_args(argv)
    res = run(repeats=a.repeats, isa=a.isa)
    if a.out:
        write_json(a.out, res)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
