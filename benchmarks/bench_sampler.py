"""Sampler latency of the paper-size DDPM: fast path vs plain eager PyTorch, one thread.

Usage: .venv/bin/python benchmarks/bench_sampler.py [repeats]   (prints JSON)
"""

import json
import sys

from ddbench.models.ddpm.bench import sampler_bench

if __name__ == "__main__":
    print(json.dumps(sampler_bench(repeats=int(sys.argv[1]) if len(sys.argv) > 1 else 20), indent=2))
