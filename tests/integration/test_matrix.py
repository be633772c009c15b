"""Task matrix: validation errors, kill -9 + --resume equals an uninterrupted run, a 2-node Ray cluster == local."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest
from clirun import run_in_process

TIMING = ["model_ms", "ete", "versions", "git_revision"]

TINY_TASK = """
name = "tiny-matrix"
table = "generic"
reference_method = "AC0"
trials = 2
seed = 3
save_flights = 0
[methods]
"PID" = { controller = "pid" }
"AC0" = { controller = "ac" }
[[matrix]]
trajectories = ["hover"]
duration = 4.0
payloads = [0.0, 0.3]
winds = ["none", "breeze"]
"""


def cli(*args, **kw):
    """``ddbench ARGS`` in this process; with ``env`` (read at start-up) in a subprocess of its own."""
    if kw:
        return subprocess.run([sys.executable, "-m", "ddbench.cli", *args], capture_output=True, text=True, **kw)
    return run_in_process(*args)


def write_task(tmp_path: Path, text: str, name="task.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def comparable(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=[c for c in TIMING if c in df.columns]).sort_values(["cell_id", "trial"]).reset_index(drop=True)


@pytest.mark.parametrize("mutation, extra, expect", [
    ('trials = 2\nbogus = 1', "", "bogus: unknown key; allowed keys:"),
    ('trials = "many"', "", "trials"),
    ("trials = 2", '[methods.X]\ncontroller = "nope"\n', "methods.X.controller: unknown value 'nope'; allowed: ac"),
    ("trials = 2", '[methods.Y]\ncontroller = "ac"\nmodel = "ghost"\n', "methods.Y.model"),
    ("trials = 2", '[methods.Z]\ncontroller = "ac"\ngain = 3\n', "methods.Z.gain: unknown key; allowed keys: adapt, adapt_basis, controller"),
])
def test_bad_task_files_one_line_exit_2(tmp_path, mutation, extra, expect):
    text = TINY_TASK.replace("trials = 2", mutation, 1) + extra
    r = cli("eval", "matrix", str(write_task(tmp_path, text)), "--out", str(tmp_path / "o"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "task.toml" in line and expect in line, line


def test_unknown_trajectory_lists_allowed(tmp_path):
    r = cli("eval", "matrix", str(write_task(tmp_path, TINY_TASK.replace('["hover"]', '["loop-de-loop"]'))),
            "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "matrix[0].trajectories" in r.stderr and "complex-a" in r.stderr and "loop-de-loop" in r.stderr


def test_empty_matrix_is_an_error(tmp_path):
    text = TINY_TASK.split("[[matrix]]")[0] + "matrix = []\n"
    r = cli("eval", "matrix", str(write_task(tmp_path, text)), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "matrix" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_kill9_then_resume_equals_uninterrupted(tmp_path):
    task = write_task(tmp_path, TINY_TASK)
    ref_out = tmp_path / "ref"
    r = cli("eval", "matrix", str(task), "--out", str(ref_out), "--workers", "1", "--json")
    assert r.returncode == 0, r.stderr
    ref = pd.read_parquet(ref_out / "records.parquet")
    assert len(ref) == 16  # 4 conditions x 2 methods x 2 trials

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--out", str(out),
                             "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        if len(list((out / "records").glob("*.parquet"))) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = list((out / "records").glob("*.parquet"))
    assert 0 < len(partial) < 8, "the kill should land mid-run"
    for rec in partial:  # temp files may remain after SIGKILL, but only whole files carry final names
        assert not rec.name.startswith(".")
        pd.read_parquet(rec)
    r = cli("eval", "matrix", str(task), "--out", str(out), "--workers", "1", "--resume", "--json")
    assert r.returncode == 0, r.stderr
    got = pd.read_parquet(out / "records.parquet")
    assert not got.duplicated(["cell_id", "trial"]).any()
    pd.testing.assert_frame_equal(comparable(got), comparable(ref))


def test_rerun_without_resume_refuses_and_keeps_results(tmp_path):
    task = write_task(tmp_path, TINY_TASK.replace("trials = 2", "trials = 1"))
    out = tmp_path / "o"
    assert cli("eval", "matrix", str(task), "--out", str(out), "--workers", "1").returncode == 0
    before = (out / "records.parquet").read_bytes()
    r = cli("eval", "matrix", str(task), "--out", str(out))
    assert r.returncode == 2 and "--resume" in r.stderr
    assert (out / "records.parquet").read_bytes() == before


RAY_TASK = """
name = "ray-cluster"
table = "generic"
reference_method = "GP-AC"
trials = 1
seed = 5
train_seeds = 2
save_flights = 0
[training]
collect = "quick-train"
horizon = 16
[models.gp]
preset = "tiny"
[models.ridge]
[methods]
"GP-AC" = { controller = "ac", model = "gp" }
"Ridge-AC" = { controller = "ac", model = "ridge" }
"PID" = { controller = "pid" }
[prediction]
collect = "quick-train"
[[matrix]]
trajectories = ["hover"]
duration = 2.0
winds = ["breeze"]
"""


def test_a_two_node_ray_cluster_trains_and_flies_what_a_local_run_does(tmp_path):
    """`eval matrix --ray ADDRESS` on a local 2-node cluster (ray.cluster_utils.Cluster), from an empty
    cache of its own, so the trainings, the prediction scores and the cells all run on the cluster: its
    records and prediction table equal a local 2-worker run's."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    task = write_task(tmp_path, RAY_TASK)
    a, b = tmp_path / "local", tmp_path / "ray"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    r = cli("eval", "matrix", str(task), "--out", str(a), "--workers", "2",
            env={**env, "DDBENCH_CACHE": str(tmp_path / "cache-local")})
    assert r.returncode == 0, r.stderr
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        r = cli("eval", "matrix", str(task), "--out", str(b), "--ray", cluster.address,
                env={**env, "DDBENCH_CACHE": str(tmp_path / "cache-ray")})
    finally:
        cluster.shutdown()
    assert r.returncode == 0, r.stderr
    assert "trained" in r.stderr and list((tmp_path / "cache-ray" / "models").iterdir())
    pd.testing.assert_frame_equal(comparable(pd.read_parquet(a / "records.parquet")),
                                  comparable(pd.read_parquet(b / "records.parquet")))
    pa, pb = (pd.read_parquet(d / "prediction.parquet").drop(columns=["checkpoint"], errors="ignore") for d in (a, b))
    pd.testing.assert_frame_equal(pa, pb)
    assert json.loads((b / "provenance.json").read_text())["config"]["name"] == "ray-cluster"


def test_an_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path):
    pytest.importorskip("ray")
    import socket

    with socket.socket() as s:                 # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    task = write_task(tmp_path, TINY_TASK)
    for args in (["eval", "matrix", str(task), "--out", str(tmp_path / "o")],
                 ["reproduce", "--budget", "smoke", "--out", str(tmp_path / "o")]):
        r = cli(*args, "--ray", f"127.0.0.1:{port}")
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "no Ray cluster answers there" in r.stderr
        assert not (tmp_path / "o").exists()
    r = cli("eval", "matrix", str(task), "--ray", "not-an-address")
    assert r.returncode == 2 and "expected HOST:PORT" in r.stderr


def test_task_lockstep_false_flies_one_by_one_with_the_same_results(tmp_path):
    """`lockstep = false` in a task (per-vehicle latency figures) changes how trials are batched,
    not what model-free controllers fly: records equal the lockstep run's, and the summary says
    which was used. (A DDPM draws its noise per batch, so its trials are other draws then.)"""
    text = TINY_TASK.replace("payloads = [0.0, 0.3]", "payloads = [0.3]").replace('winds = ["none", "breeze"]',
                                                                                     'winds = ["breeze"]')
    a, b = tmp_path / "batch", tmp_path / "single"
    r = cli("eval", "matrix", str(write_task(tmp_path, text, "a.toml")), "--out", str(a), "--workers", "1", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["lockstep"] is True
    one = text.replace("save_flights = 0", "save_flights = 0\nlockstep = false")
    r = cli("eval", "matrix", str(write_task(tmp_path, one, "b.toml")), "--out", str(b), "--workers", "1", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["lockstep"] is False
    got, want = (comparable(pd.read_parquet(d / "records.parquet")) for d in (b, a))
    pd.testing.assert_frame_equal(got.drop(columns=["config_hash"]), want.drop(columns=["config_hash"]))
