"""Sampler latency of the paper-size DDPM: fast path vs plain eager PyTorch, one thread.

Usage: ddbench bench sampler-latency [repeats]   (prints JSON; the part ``sampler`` of the suite,
without its machine header)
"""

from __future__ import annotations

import json

from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.ddpm import sampler_bench


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("repeats", nargs="?", type=int, default=20, help="timed repeats (medians reported)")
    a = ap.parse_args(argv)

    print(json.dumps(sampler_bench(repeats=a.repeats), indent=2))


if __name__ == "__main__":
    main()
