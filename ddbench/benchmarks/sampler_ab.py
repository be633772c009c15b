"""The native K = 20 ancestral sampler of this checkout against another, in alternating processes.

This host's timing varies by more than a kernel change moves it, so each round runs one process per
checkout and ISA build, the order alternating between rounds; each process times 40 calls (this
thread's CPU time, after 3 untimed ones: ``ddbench.benchmarks.ddpm.timed_calls``) of three
configurations:

* ``H16_B1``, ``H16_B10``: the paper-size net (horizon 16) at batch 1 and 10 — the rows of its
  matrix products are B·T with T = 16, 8, 4, 2;
* ``H8_B3``: the same widths at horizon 8 and batch 3 — its innermost level (T = 1) multiplies
  3-row matrices.

    git worktree add --detach /tmp/base REV
    ddbench bench sampler-ab --base /tmp/base --rounds 6 --isa x86-64-v3 x86-64-v2 \\
        --out results/benchmarks/sampler-ab.json
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from ddbench.benchmarks import arg_parser, checkout

ROOT = checkout()
CONFIGS = ((16, 1), (16, 10), (8, 3))

CHILD = r"""
import json, sys
import numpy as np, torch
torch.set_num_threads(1)
try:
    from ddbench.benchmarks.ddpm import paper_core, timed_calls
except ImportError:   # a checkout from before ddbench/benchmarks/ (issue #35)
    from ddbench.models.ddpm.bench import paper_core, timed_calls
out = {}
for H, B in json.loads(sys.argv[2]):
    core = paper_core(H, isa=sys.argv[1], backend="native")
    g = torch.Generator().manual_seed(0)
    c, noise = torch.randn(B, 12, generator=g), core.draw(B, "ddpm", None, g)
    r = timed_calls({"f": lambda: core.sample_tensor(c, noise=noise)}, repeats=40, warmup=3)
    out[f"H{H}_B{B}"] = float(np.median(r["f"]["cpu"]))
print(json.dumps(out))
"""


def _child(tree: Path, isa: str) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", CHILD, isa, json.dumps(CONFIGS)], env=env, cwd=tree,
                       capture_output=True, text=True, check=False)
    if r.returncode:
        sys.exit(f"bench sampler-ab: {tree} ({isa}) failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--base", type=Path, required=True, help="a checkout of the other revision")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--isa", nargs="+", default=["x86-64-v3"])
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if not (args.base / "ddbench" / "accel").is_dir():
        ap.error(f"--base {args.base}: not a ddbench checkout (no ddbench/accel/ there)")
    trees = {"base": args.base.resolve(), "new": ROOT}
    raw = {isa: {"base": [], "new": []} for isa in args.isa}
    for r in range(args.rounds):
        for isa in args.isa:
            for name in ("base", "new") if r % 2 == 0 else ("new", "base"):
                raw[isa][name].append(_child(trees[name], isa))
    revs = {k: subprocess.run(["git", "rev-parse", "HEAD"], cwd=t, capture_output=True, text=True,
                              check=False).stdout.strip()
            for k, t in trees.items()}
    summary = {}
    for isa, d in raw.items():
        for key in d["base"][0]:
            b, n = (statistics.median(x[key] for x in d[side]) for side in ("base", "new"))
            summary[f"{isa} {key}"] = {"base_ms": round(b, 3), "new_ms": round(n, 3), "new/base": round(n / b, 3)}
    res = {"revisions": revs, "new_has_uncommitted_changes": bool(subprocess.run(
               ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
               text=True, check=False).stdout.strip()),
           "rounds": args.rounds, "clock": "thread CPU time, median of 40 calls per process",
           "summary": summary, "raw_ms": raw}
    text = json.dumps(res, indent=1) + "\n"
    if args.out:
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, args.out)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
