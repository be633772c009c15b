"""Training step time of the paper preset (batch 256) and the implied 50 000-step wall time.

Usage: ddbench bench train-step [steps] [batch] [threads]   (prints JSON; the part ``train`` of the
suite at other settings)
"""

from __future__ import annotations

import json

from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.ddpm import train_bench


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("steps", nargs="?", type=int, default=5, help="timed steps per round")
    ap.add_argument("batch", nargs="?", type=int, default=256)
    ap.add_argument("threads", nargs="?", type=int, default=1)
    a = ap.parse_args(argv)

    print(json.dumps(train_bench(steps=a.steps, batch=a.batch, threads=a.threads), indent=2))


if __name__ == "__main__":
    main()
