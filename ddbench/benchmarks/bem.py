"""Physics steps/s of the blade-element momentum rotors (iris-bem) against the linear laws (iris).

The blade-element momentum rotors (``iris-bem``) against today's default (``iris``: linear rotor laws
in the native C pipeline), same run, B = 1 and B = 10 (prints JSON, and writes it to ``--out`` with the
machine).

    ddbench bench bem [--seconds 3] [--repeats 3] [--out results/benchmarks/bem.json]

Same workload as the physics rate of ``ddbench bench sim-throughput`` (all stages: Dryden wind, impulses,
delay, battery sag, noise: one Python iteration per physics step), and the nominal scenario in light Dryden wind
(``*_period``: whole outer periods inside MuJoCo). The variants are measured alternately and each
ratio uses the best of ``repeats``, so load from other processes on a shared machine hits all alike.
Also reported: BEM against the linear laws in numpy, and BEM in numpy (``bem_numpy``, the stage's
definition) against BEM in C.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ddbench.benchmarks import arg_parser
from ddbench.benchmarks.sim_throughput import physics_rate
from ddbench.io import write_json
from ddbench.provenance import cpu_description


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="best of N, alternating the variants")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here (with the machine)")
    args = ap.parse_args(argv)
    nominal = {"scenario": "nominal", "wind": "dryden-light"}
    variants = {"default": {"native": True, "vehicle": "iris"}, "numpy_linear": {"native": False, "vehicle": "iris"},
                "bem": {"native": True, "vehicle": "iris-bem"}, "bem_numpy": {"native": False, "vehicle": "iris-bem"},
                "default_period": {"native": True, "vehicle": "iris", **nominal},
                "bem_period": {"native": True, "vehicle": "iris-bem", **nominal}}
    out: dict = {}
    for B in (1, 10):
        best: dict[str, dict] = {}
        for _ in range(args.repeats):
            for name, kw in variants.items():
                r = physics_rate(B, args.seconds, **kw)
                if name not in best or r["physics_steps_per_s"] > best[name]["physics_steps_per_s"]:
                    best[name] = r
        rate = {k: r["physics_steps_per_s"] for k, r in best.items()}
        out[f"b{B}"] = best
        out[f"bem_over_default_b{B}"] = rate["bem"] / rate["default"]
        out[f"bem_over_numpy_linear_b{B}"] = rate["bem"] / rate["numpy_linear"]
        out[f"bem_c_over_bem_numpy_b{B}"] = rate["bem"] / rate["bem_numpy"]
        out[f"bem_over_default_period_b{B}"] = rate["bem_period"] / rate["default_period"]

    out["machine"] = cpu_description()
    out["command"] = "ddbench bench bem " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.out is not None:
        write_json(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
