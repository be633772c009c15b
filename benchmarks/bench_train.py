"""Training step time of the paper preset (batch 256) and the implied 50 000-step wall time.

Usage: .venv/bin/python benchmarks/bench_train.py [steps] [batch] [threads]   (prints JSON)
"""

import json
import sys

from ddbench.models.ddpm.bench import train_bench

if __name__ == "__main__":
    a = sys.argv[1:]
    print(json.dumps(train_bench(steps=int(a[0]) if a else 5, batch=int(a[1]) if len(a) > 1 else 256,
                                 threads=int(a[2]) if len(a) > 2 else 1), indent=2))
