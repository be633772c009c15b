"""Peak memory of one flight with and without spilling its rows (a script, not a test; prints JSON).

    ddbench bench flight-memory [--durations 60 240 1193] [--trials 1 5]

Each (duration, trials, spill threshold) flies a PID hover in a fresh subprocess and reports VmHWM
(peak RSS) after a warm-up flight (imports done) and after the measured flight, the RSS sampled while
it flies (every 30 steps), and rmse_m (identical with and without spilling). ``spill_steps = 0`` is
the all-in-memory path the flight took before ddbench/data/spill.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from ddbench.benchmarks import arg_parser

PROBE = textwrap.dedent("""
    import json, sys, time
    def status(key):
        return [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(key)][0] / 1024
    import ddbench.data.spill as spill
    spill.SPILL_STEPS = int(sys.argv[3])
    from ddbench.control.pid import PIDController
    from ddbench.eval.closed_loop import FlightSpec, fly
    fly(FlightSpec(trajectory="hover", duration=1.0, hold=0.0), PIDController(), None, [0])
    before = status("VmHWM")
    rss = []
    B = int(sys.argv[2])
    t0 = time.perf_counter()
    res = fly(FlightSpec(trajectory="hover", duration=float(sys.argv[1]), hold=0.0), PIDController(), None,
              list(range(B)), progress=lambda t, total: rss.append(status("VmRSS")))
    wall = time.perf_counter() - t0
    n = len(res.logs[0])
    k = max(1, len(rss) // 10)
    log_mb = sum(l.df.memory_usage(index=False).sum() for l in res.logs) / 2 ** 20
    print(json.dumps({"before_mb": round(before, 1), "peak_mb": round(status("VmHWM"), 1), "steps": n,
                      "wall_s": round(wall, 2), "rss_at_10pct_mb": round(rss[k], 1),
                      "rss_at_last_step_mb": round(rss[-1], 1), "logs_mb": round(log_mb, 1),
                      "rmse_m": res.metrics[0]["rmse_m"]}))
""")


def probe(duration: float, trials: int, spill_steps: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", PROBE, str(duration), str(trials), str(spill_steps)],
                         capture_output=True, text=True, env=env, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r.update(duration_s=duration, trials=trials, spill_steps=spill_steps,
             flight_mb=round(r["peak_mb"] - r["before_mb"], 1),
             flight_bytes_per_trial_step=round((r["peak_mb"] - r["before_mb"]) * 2 ** 20 / r["steps"] / trials),
             in_flight_growth_mb=round(r["rss_at_last_step_mb"] - r["rss_at_10pct_mb"], 1))
    return r


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--durations", type=float, nargs="+", default=[60.0, 240.0, 1193.0])
    ap.add_argument("--trials", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--spill", type=int, nargs="+", default=[1024, 0], help="spill thresholds (0: never)")
    a = ap.parse_args(argv)
    rows = [probe(d, b, s) for b in a.trials for d in a.durations for s in a.spill]
    print(json.dumps({"runs": rows}, indent=1))


if __name__ == "__main__":
    main()
