"""Bounded flight memory (issue 39 item 3): a flight's per-step rows spill to disk (ddbench/data/spill.py).

The spilled path must give the very same logs and metrics as the all-in-memory one, and a flight 10×
the longest built-in one must peak within 2× the RSS of a 60 s flight, with no growth while it flies.
Figures: docs/flight-memory.md.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

import ddbench.data.spill as spill
from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.data.spill import StepRows
from ddbench.errors import DiskFullError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.models.reference import OracleModel

REAL_SPILL_FILE = spill._spill_file


def _same(a: dict, b: dict, skip=()) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k in skip:
            continue
        va, vb = a[k], b[k]
        if isinstance(va, float) and math.isnan(va):
            assert isinstance(vb, float) and math.isnan(vb), k
        else:
            assert va == vb, (k, va, vb)


def _flights(monkeypatch, spill_steps: int, opened: list):
    """Two flights at a given spill threshold: 3 PID hover trials in lockstep with different payloads,
    and DM-AC with a noisy oracle, 40 ms latency and reuse 2 (rows_age, controller diagnostics, H_now)."""
    monkeypatch.setattr(spill, "SPILL_STEPS", spill_steps)
    real = REAL_SPILL_FILE

    def counting():
        opened.append(1)
        return real()

    monkeypatch.setattr(spill, "_spill_file", counting)
    pid = fly(FlightSpec(trajectory="hover", duration=2.0, hold=0.5), PIDController(), None, [1, 2, 3],
              payloads=[0.0, 0.2, 0.4])
    oracle = OracleModel(horizon=4, noise_n=0.2)
    oracle.fit(SequenceDataset.from_logs(pid.logs[:1], horizon=4, val_fraction=0.0))
    ac = fly(FlightSpec(trajectory="line-xy", speed=0.8, hold=0.2, reuse=2), build_controller("ac", has_model=True),
             oracle, [5, 6], latency_ms=40.0)
    return pid, ac


def test_spilled_flight_is_bit_identical_to_the_in_memory_one(monkeypatch):
    opened_mem, opened_spill = [], []
    mem = _flights(monkeypatch, 0, opened_mem)            # 0: never spill
    spl = _flights(monkeypatch, 7, opened_spill)          # a chunk every 7 steps
    assert not opened_mem and len(opened_spill) > 20      # the tiny threshold did spill, every key
    for a, b in zip(mem, spl):
        assert len(a.logs) == len(b.logs)
        for la, lb, ma, mb in zip(a.logs, b.logs, a.metrics, b.metrics):
            assert len(la) > 7 * 5
            # model_ms (and ETE from it) is the wall time of each model call: never reproducible
            _same(ma, mb, skip=("model_ms", "ete"))
            pd.testing.assert_frame_equal(la.df.drop(columns="model_ms"), lb.df.drop(columns="model_ms"),
                                          check_exact=True)
            assert list(la.df.columns) == list(lb.df.columns)
            assert (la.df.dtypes == lb.df.dtypes).all()
            _same(la.meta, lb.meta)
    assert "latency_steps" in spl[1].logs[0].df and "sigma_hat" in spl[1].logs[0].df


@pytest.mark.parametrize("entries", [
    [np.zeros(3, np.int8), np.ones(3, np.int8), np.full(3, 2.5), np.ones(3, np.int8)],   # promoted mid-flight
    [np.ones((2, 3), bool)] * 5,
    [np.arange(4.0) * i for i in range(9)],
])
def test_step_rows_stack_like_numpy(entries, tmp_path, monkeypatch):
    monkeypatch.setenv(spill.SPILL_DIR_ENV, str(tmp_path))
    r = StepRows(spill_steps=2)
    for e in entries:
        r.append(e)
    assert len(r) == len(entries) and r.spilled >= 2
    want = np.stack(entries)
    got = r.stack()
    assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)
    assert type(got) is np.ndarray and got.flags.writeable      # copy-on-write map, a plain ndarray
    got[0] = 0                                                   # private: the file is never written
    assert r.stack() is got
    assert list(tmp_path.iterdir()) == []                       # an unnamed file: nothing to clean up
    with pytest.raises(RuntimeError):
        r.append(entries[0])


def test_step_rows_refuse_a_shape_change_like_np_stack():
    r = StepRows(spill_steps=2)
    for e in (np.zeros(3), np.zeros(3), np.zeros(4)):
        r.append(e)
    with pytest.raises(ValueError, match="same shape"):
        r.append(np.zeros(4))


def test_a_full_disk_while_spilling_is_one_line(monkeypatch, tmp_path):
    import errno

    class Full:
        def write(self, b):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setenv(spill.SPILL_DIR_ENV, str(tmp_path))
    monkeypatch.setattr(spill, "_spill_file", Full)
    r = StepRows(spill_steps=2)
    r.append(np.zeros(3))
    with pytest.raises(DiskFullError) as e:
        r.append(np.zeros(3))
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path) in msg and "48 bytes needed" in msg


# ---- peak RSS ---------------------------------------------------------------------------------
PROBE = textwrap.dedent("""
    import json, sys
    def status(key):
        return [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(key)][0] / 1024
    from ddbench.control.pid import PIDController
    from ddbench.eval.closed_loop import FlightSpec, fly
    fly(FlightSpec(trajectory="hover", duration=1.0, hold=0.0), PIDController(), None, [0])   # lazy imports
    before = status("VmHWM")
    samples = []
    res = fly(FlightSpec(trajectory="hover", duration=float(sys.argv[1]), hold=0.0), PIDController(), None, [0],
              progress=lambda t, total: samples.append((t, status("VmRSS"))))
    print(json.dumps({"before_mb": before, "peak_mb": status("VmHWM"), "steps": len(res.logs[0]),
                      "samples": samples, "rmse_m": res.metrics[0]["rmse_m"]}))
""")


def _probe(duration: float) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", PROBE, str(duration)], capture_output=True, text=True, env=env,
                         check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


def longest_builtin_flight_s() -> float:
    """The longest simulated flight (trajectory + hold, s) of any cell of any built-in task."""
    from ddbench.eval.task import builtin_tasks, load_task
    from ddbench.eval.validate import _flight_s, block_specs
    from ddbench.trajectories import get_trajectory

    longest = 0.0
    for path in builtin_tasks().values():
        cfg = load_task(str(path))
        for block in cfg.matrix:
            for kw in block_specs(block, cfg):
                s = FlightSpec(**kw)
                if s.trajectory_spec is not None:          # a task's inline trajectory (its timing is its own)
                    d = get_trajectory(s.trajectory, speed=s.speed, spec=s.trajectory_spec).duration
                else:
                    d = _flight_s(s.trajectory, s.speed, s.duration, s.scale, s.a_max)
                longest = max(longest, d + s.hold)
    return longest


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads VmHWM from /proc (Linux)")
def test_ten_times_the_longest_builtin_flight_peaks_within_twice_a_60s_flight():
    longest = longest_builtin_flight_s()
    assert longest >= 60.0
    ref = _probe(60.0)
    long = _probe(10 * longest)           # a hover: memory per step does not depend on the path
    assert long["steps"] >= 10 * longest * 30 - 1
    # the criterion: the whole process's peak RSS
    assert long["peak_mb"] <= 2 * ref["peak_mb"], (long, ref)
    # and the flight itself does not grow: after the first spill, RSS stays flat to the last step
    # (the in-memory rows grew about 4.2 kB per step: ~135 MB over this span, docs/flight-memory.md)
    s = long["samples"]
    first = next(r for t, r in s if t >= 2 * spill.SPILL_STEPS / 30.0)
    assert s[-1][1] - first < 16.0, s[::50]
