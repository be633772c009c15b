"""Are the native sampler's samples equal to the bit between two checkouts?

Runs the K = 20 ancestral sampler of the ``cpu`` and paper nets (untrained, fixed seeds) at several
batch sizes on every ISA build this CPU executes, in a child process of each checkout, under the
same noise, and compares the float32 bits. A kernel change that keeps each output's summation order
(register blocking, weight layout, alignment) must print ``true`` everywhere.

Usage: ddbench bench sampler-bits OTHER_CHECKOUT [--batches 1,3,10,40]
(prints JSON; e.g. ``git worktree add --detach /tmp/base REV``)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ddbench.benchmarks import arg_parser, checkout

CHILD = r"""
import sys, numpy as np, torch
torch.set_num_threads(1)
from ddbench.accel.build import executable_isas
try:
    from ddbench.benchmarks.ddpm import paper_core
    from ddbench.benchmarks.suite import untrained_paper_ddpm
except ImportError:   # a checkout from before ddbench/benchmarks/ (issue #35)
    from ddbench.bench import untrained_paper_ddpm
    from ddbench.models.ddpm.bench import paper_core
out = {}
for isa in executable_isas():
    for B in map(int, sys.argv[2].split(",")):
        torch.manual_seed(0)
        paper = paper_core(16, isa=isa, backend="native")
        g = torch.Generator().manual_seed(1)
        c, noise = torch.randn(B, 12, generator=g), paper.draw(B, "ddpm", None, g)
        out[f"paper/{isa}/B{B}"] = paper.sample_tensor(c, noise=noise, sampler="ddpm").numpy()
        cpu = untrained_paper_ddpm(preset="cpu", isa=isa).core
        out[f"cpu/{isa}/B{B}"] = cpu.sample_tensor(c, noise=noise, sampler="ddpm").numpy()
np.savez(sys.argv[1], **out)
"""


def _samples(checkout: Path, batches: str, into: Path) -> dict:
    subprocess.run([sys.executable, "-c", CHILD, str(into), batches], cwd=checkout, check=True,
                   env={**os.environ, "PYTHONPATH": str(checkout)})
    with np.load(into) as f:
        return {k: f[k] for k in f.files}


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("other", type=Path, help="the checkout to compare with")
    ap.add_argument("--batches", default="1,3,10,40")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        this = _samples(checkout(), a.batches, Path(d) / "this.npz")
        other = _samples(a.other.resolve(), a.batches, Path(d) / "other.npz")
    res = {k: bool(k in other and np.array_equal(v.view(np.uint32), other[k].view(np.uint32))) for k, v in this.items()}
    print(json.dumps({"bit_equal": res, "all": all(res.values())}, indent=1))


if __name__ == "__main__":
    main()
