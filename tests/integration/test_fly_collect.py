"""`ddbench fly` and `ddbench data collect`: JSON output, faults never crash a flight, kill-safe collection."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from clirun import run_in_process

from ddbench import registry
from ddbench.data.flightlog import FlightLog, list_logs
from ddbench.models.simple import ZeroModel


def cli(*args):
    return run_in_process(*args)


def test_fly_pid_hover_json_and_files(tmp_path):
    r = cli("fly", "--controller", "pid", "--trajectory", "hover", "--duration", "5", "--seed", "0",
            "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert {"rmse_m", "max_error_m", "crashed", "model_ms", "ete"} <= set(obj)
    assert obj["crashed"] is False and obj["rmse_m"] < 0.05
    pq = [f for f in obj["files"] if f.endswith(".parquet")]
    png = [f for f in obj["files"] if f.endswith(".png")]
    assert pq and png and Path(png[0]).stat().st_size > 1000
    log = FlightLog.load(pq[0])
    assert abs(log.t[-1] - 5.0) < 1.1 and log.meta["controller"] == "pid"
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["sim"] == log.meta["sim"] and prov["sim"]["rotor"] in ("c", "numpy")   # the simulator's plan


def test_fly_unknown_controller_lists_names():
    r = cli("fly", "--controller", "warp-drive")
    assert r.returncode == 2
    msg = r.stderr.strip()
    assert len(msg.splitlines()) == 1 and "warp-drive" in msg and "pid" in msg and "l1" in msg


def test_fly_unknown_model_lists_names():
    r = cli("fly", "--controller", "ac", "--model", "crystal-ball")
    assert r.returncode == 2 and "crystal-ball" in r.stderr and "ddpm" in r.stderr


class NaNModel(ZeroModel):
    """Returns NaN every other call: the runner must keep flying on the last good value."""

    name = "nan-test"

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.calls = 0

    def predict(self, ctx):
        self.calls += 1
        out = np.zeros((ctx.batch, self.horizon, 3))
        out[..., 2] = 15.2
        return out * np.nan if self.calls % 2 == 0 else out


def test_nan_model_flight_completes_with_faults(tmp_path):
    from ddbench.cli import main
    from ddbench.data.dataset import Normaliser

    registry.models.register("nan-test", NaNModel)
    try:
        m = NaNModel(horizon=4)
        m.norm = Normaliser(np.zeros(12), np.ones(12), np.zeros(3), np.ones(3))
        m.save(tmp_path / "ck")
        out = tmp_path / "fly"
        with pytest.raises(SystemExit) as ex:
            import contextlib
            import io

            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                main(["fly", "--controller", "ac", "--model", "nan-test", "--checkpoint", str(tmp_path / "ck"),
                      "--trajectory", "hover", "--duration", "3", "--out", str(out), "--json"])
                raise SystemExit(0)
        assert ex.value.code in (0, None)
        obj = json.loads(buf.getvalue())
        assert obj["faults"] > 30  # every other of ~90 calls
        log = FlightLog.load([f for f in obj["files"] if f.endswith(".parquet")][0])
        assert np.isfinite(log.vec("u")).all() and log.df["fault"].sum() == obj["faults"]
    finally:
        registry.models.unregister("nan-test")


SPEC = """
trajectories = ["hover"]
payloads = [0.0]
speeds = [0.4]
winds = ["none", "constant-5", "breeze"]
scenarios = ["nominal", "ideal"]
hover_duration = 15.0
"""


def test_collect_killed_midway_then_rerun_completes(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    out = tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "ddbench.cli", "data", "collect", "--spec", str(spec),
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("*.parquet"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    first = {p.name: p.stat().st_mtime_ns for p in out.glob("*.parquet")}
    assert 0 < len(first) < 6
    for p in out.glob("*.parquet"):
        FlightLog.load(p)  # only whole files under final names
    r = cli("data", "collect", "--spec", str(spec), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["flights"] == 6 and res["skipped"] >= len(first) and res["flown"] == 6 - res["skipped"]
    assert len(list_logs(out)) == 6
    for name, mt in first.items():
        assert (out / name).stat().st_mtime_ns == mt, "finished flights must not be redone"


def test_collect_bad_spec_one_line(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text('trajectories = ["hover"]\npayloads = [-1.0]\n')
    r = cli("data", "collect", "--spec", str(spec), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "payloads" in r.stderr and "bad.toml" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
