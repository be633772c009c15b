"""Issue 39: a run holds a lock on its --out (flock, ddbench.io.dir_lock); a second run into the same
folder exits 2 naming the holder's PID; a killed holder's lock is taken over; workers die with their
parent (kill -9 of `eval matrix --workers 2` leaves no process behind)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

TASK = """
name = "lock-task"
trials = 1
save_flights = 0
[methods]
"PID" = { controller = "pid" }
[[matrix]]
trajectories = ["hover"]
duration = 1.0
"""

HOLD = "import sys, time; from ddbench.io import dir_lock\nwith dir_lock(sys.argv[1]):\n print('held', flush=True); time.sleep(60)"


def cli(*args):
    return subprocess.run([sys.executable, "-m", "ddbench.cli", *args], capture_output=True, text=True, timeout=120, check=False)


def hold(folder: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_run_into_a_held_out_exits_2_naming_the_pid_then_takes_over_a_stale_lock(tmp_path):
    task = tmp_path / "task.toml"
    task.write_text(textwrap.dedent(TASK))
    out = tmp_path / "run"
    holder = hold(out)
    try:
        r = cli("eval", "matrix", str(task), "--out", str(out), "--workers", "1")
        assert r.returncode == 2, r.stderr
        line = r.stderr.strip()
        assert len(line.splitlines()) == 1 and f"in use by another ddbench run (PID {holder.pid}" in line, line
        assert not (out / "records").exists()            # nothing was started
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (out / ".ddbench.lock").read_text().strip() == str(holder.pid)   # the stale PID is still written
    r = cli("eval", "matrix", str(task), "--out", str(out), "--workers", "1")
    assert r.returncode == 0, r.stderr                    # the dead holder's lock is taken over
    assert (out / "records.parquet").is_file()


def test_dir_lock_in_process(tmp_path):
    from ddbench.errors import UserError
    from ddbench.io import dir_lock

    with dir_lock(tmp_path / "a") as p:
        assert p.read_text().strip() == str(os.getpid())
        with pytest.raises(UserError, match=f"PID {os.getpid()}"), dir_lock(tmp_path / "a"):
            pass
    with dir_lock(tmp_path / "a"):                        # released on exit
        pass


def test_a_training_waits_for_the_cache_entry_lock(tmp_path):
    """Two runs training one cache entry: the second waits for the first, then reuses its model."""
    import json
    import threading

    from ddbench.eval import matrix

    entry = tmp_path / "models" / "x"
    holder = hold(entry)
    got = {}

    def second():
        got["res"] = matrix._train_cached({"type": "zero"}, str(tmp_path), str(entry))

    t = threading.Thread(target=second)
    t.start()
    time.sleep(0.5)
    assert t.is_alive()                                   # blocked on the holder's lock
    (entry / "model.json").write_text("{}")
    (entry / "fit.json").write_text(json.dumps({"val_rmse": 0.25}))
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    t.join(10)
    assert got["res"]["reused"] and got["res"]["val_rmse_n"] == 0.25


def _children(pid: int) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_kill9_of_the_parent_leaves_no_worker_behind(tmp_path):
    task = tmp_path / "task.toml"
    task.write_text(textwrap.dedent(TASK.replace("duration = 1.0", "duration = 60.0\npayloads = [0.0, 0.1, 0.2, 0.3]")))
    proc = subprocess.Popen([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--out",
                             str(tmp_path / "o"), "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    kids: set[int] = set()
    while time.time() < deadline:            # 2 pool workers (+ the resource tracker) once the pool starts
        kids = _children(proc.pid)
        if len(kids) >= 3 or (len(kids) >= 2 and time.time() > deadline - 50):
            break
        time.sleep(0.1)
    assert len(kids) >= 2, "the pool never started"
    # workers through their start: a spawned worker first re-imports the entry module (the CLI, whose
    # module-level imports take ~4-5 s on 2 busy cores), then runs its initializer (die_with_parent)
    time.sleep(8.0)
    kids = _children(proc.pid) | kids
    assert proc.poll() is None, "the run ended before the kill: nothing was tested"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    t0 = time.time()
    while time.time() - t0 < 5 and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:                           # do not leak them into the rest of the suite
        os.kill(k, signal.SIGKILL)
    assert not left, f"processes left 5 s after kill -9 of the parent: {left}"


def test_resume_into_a_held_out_waits_for_the_holder_then_reuses_its_cells(tmp_path):
    """With --resume the second run waits (one logged line naming the PID), then flies only what the
    holder left undone."""
    task = tmp_path / "task.toml"
    task.write_text(textwrap.dedent(TASK))
    out = tmp_path / "run"
    assert cli("eval", "matrix", str(task), "--out", str(out), "--workers", "1").returncode == 0
    holder = hold(out)
    t0 = time.monotonic()
    second = subprocess.Popen([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--out", str(out),
                               "--workers", "1", "--resume"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    waiting = ""
    while "PID" not in waiting and second.poll() is None:  # what it logs before it waits (after its imports)
        waiting += second.stderr.readline()
    assert f"PID {holder.pid}" in " ".join(waiting.split()), waiting   # it says whom it waits for
    time.sleep(1.0)
    assert second.poll() is None                       # still waiting for the holder
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    out_text, err = second.communicate(timeout=120)
    assert second.returncode == 0, err
    assert time.monotonic() - t0 >= 1.0
    assert "(0 cells run, 1 resumed)" in out_text + err  # the finished cell was reused, not flown again
