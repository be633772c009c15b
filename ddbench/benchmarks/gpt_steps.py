"""The ``cpu`` GPT trained for a number of steps against another: training cost and the validation RMSE.

For each training seed, the ``cpu`` preset is trained on one training set at every ``--steps`` value
(in alternating order from seed to seed, one torch thread, in this process), and the run records each
training's wall time, final training loss (EMA) and validation RMSE (N, first horizon step on the
held-out validation flights of the set, what ``ddbench train`` reports), with the validation curve.
The cost of a training is proportional to its steps (same network, same batch); the wall times are
measured beside each other in one run, since this machine is noisy.

Usage: ddbench bench gpt-steps --data DIR [--steps 3000 1500] [--seeds 0 1] [--horizon 16] [--out FILE.json]
(DIR: a training set folder, e.g. one ``ddbench data collect --preset paper-sim-train`` wrote; prints JSON,
``--out`` writes it too).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from ddbench.benchmarks import arg_parser
from ddbench.io import write_json
from ddbench.provenance import provenance
from ddbench.train import load_dataset, train_model


def run(data: Path, steps: list[int], seeds: list[int], horizon: int = 16) -> dict:
    rows = []
    for i, seed in enumerate(seeds):
        ds = load_dataset(data, horizon, seed=seed)
        for n in (steps if i % 2 == 0 else steps[::-1]):
            with tempfile.TemporaryDirectory(prefix="ddbench-gpt-steps-") as out:
                r = train_model("gpt", data, "cpu", out=out, seed=seed, horizon=horizon, config={"steps": n},
                                dataset=ds)
                curve = json.loads((Path(out) / "fit.json").read_text())["curve"]
            rows.append({"seed": seed, "steps": n, "wall_s": round(r["wall_s"], 1), "train_loss": r["train_loss"],
                         "val_rmse_n": r["val_rmse_n"],
                         "val_curve": [(c["step"], c["val_rmse"]) for c in curve if "val_rmse" in c]})
    by = {(r["seed"], r["steps"]): r for r in rows}
    base, rest = steps[0], steps[1:]
    ratios = {str(n): {"cost": base / n,
                       "val_rmse": [by[s, n]["val_rmse_n"] / by[s, base]["val_rmse_n"] for s in seeds],
                       "train_loss": [by[s, n]["train_loss"] / by[s, base]["train_loss"] for s in seeds]}
              for n in rest}
    return {"data": str(data), "horizon": horizon, "baseline_steps": base, "runs": rows,
            "against_baseline": ratios,
            "provenance": provenance({"bench": "gpt-steps", "steps": steps, "seeds": seeds}, seeds[0])}


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--data", type=Path, required=True, help="a training set folder")
    ap.add_argument("--steps", type=int, nargs="+", default=[3000, 1500], help="the first is the baseline")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    res = run(a.data, a.steps, a.seeds, a.horizon)
    print(json.dumps(res, indent=2))
    if a.out:
        write_json(a.out, res)


if __name__ == "__main__":
    main()
