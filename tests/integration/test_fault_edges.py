"""Issue 39: out of disk space (one line, path and bytes, exit 4, nothing stored lost); Ctrl-C (what
was kept and the resume command); `report tables` on an unfinished run; a folder where a file is
expected; no empty --out folder left by a command that failed before writing."""

from __future__ import annotations

import errno
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest
from patching import patch_everywhere

from ddbench.errors import DiskFullError, UserError

TASK = """
name = "fault-task"
trials = 1
save_flights = 0
[methods]
"PID" = { controller = "pid" }
[[matrix]]
trajectories = ["hover"]
duration = DURATION
payloads = [0.0, 0.1, 0.2, 0.3]
"""


def task_file(tmp_path: Path, duration: float = 1.0) -> Path:
    p = tmp_path / "task.toml"
    p.write_text(textwrap.dedent(TASK.replace("DURATION", str(duration))))
    return p


def enospc(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


def run_main(capsys, *args) -> tuple[int, str]:
    from ddbench.cli import main

    try:
        main(list(args))
        code = 0
    except SystemExit as e:
        code = e.code or 0
    return code, capsys.readouterr().err.strip()


def test_disk_full_write_keeps_the_old_file_and_names_path_and_bytes(tmp_path, monkeypatch):
    from ddbench.io import write_json

    target = tmp_path / "summary.json"
    write_json(target, {"old": 1})
    before = target.read_bytes()
    monkeypatch.setattr(Path, "write_bytes", enospc)
    with pytest.raises(DiskFullError) as ei:
        write_json(target, {"new": list(range(100))})
    msg = str(ei.value)
    assert ei.value.exit_code == 4 and len(msg.splitlines()) == 1
    assert str(target) in msg and "bytes needed" in msg and "bytes free" in msg, msg
    assert target.read_bytes() == before                                   # nothing stored lost
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]        # no temporary file left


def test_disk_full_mid_matrix_exit_4_one_line_cells_kept(tmp_path, monkeypatch, capsys):
    real = Path.write_bytes
    calls = {"n": 0}

    def second_cell_fails(self, data):          # the disk fills while the second cell is stored
        if self.parent.name == "records":
            calls["n"] += 1
            if calls["n"] == 2:
                enospc()
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", second_cell_fails)
    out = tmp_path / "o"
    code, err = run_main(capsys, "eval", "matrix", str(task_file(tmp_path)), "--out", str(out), "--workers", "1",
                         "--cache", str(tmp_path / "cache"))
    assert code == 4, err
    line = err.splitlines()[-1]
    assert line.startswith("error: ") and "no space left on device" in line and str(out / "records") in line
    assert re.search(r"\(\d+ bytes needed, \d+ bytes free on ", line) and "--resume" in line, line
    kept = [p for p in (out / "records").glob("*.parquet")]
    assert len(kept) == 1 and len(pd.read_parquet(kept[0])) == 1       # the stored cell is whole
    assert not [p for p in (out / "records").iterdir() if p.name.startswith(".")]


def test_ctrl_c_says_what_was_kept_and_how_to_resume_then_report_tables_points_there(tmp_path, capsys):
    task = task_file(tmp_path, duration=60.0)    # a PID hover runs > 100x real time: 60 s flights leave the
    out = tmp_path / "o"                          # signal ~0.5 s per cell to land before the run ends
    # a user's Ctrl-C reaches a process whose SIGINT is at its default; a test runner's worker may have it
    # ignored, which a child inherits (and Python then installs no KeyboardInterrupt): reset it in the child
    proc = subprocess.Popen([sys.executable, "-m", "ddbench.cli", "eval", "matrix", str(task), "--out", str(out),
                             "--workers", "1", "--cache", str(tmp_path / "cache")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 90
    while time.time() < deadline and not list((out / "records").glob("*.parquet")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (err, f"SIGINT in the test process: {signal.getsignal(signal.SIGINT)}")
    line = err.strip().splitlines()[-1]
    n = len(list((out / "records").glob("*.parquet")))
    assert 1 <= n < 4
    assert line.startswith(f"interrupted: {n} cells stored in {out / 'records'}; resume with: ddbench eval matrix "), line
    assert line.endswith("--resume"), line
    code, err = run_main(capsys, "report", "tables", str(out))
    assert code == 2 and f"an unfinished run ({n} cells stored" in err and \
        f"ddbench eval matrix TASK --out {out} --resume (TASK: the task file of 'fault-task')" in err, err


def test_a_folder_given_as_a_file_says_so(tmp_path, capsys):
    code, err = run_main(capsys, "data", "import", str(tmp_path), "--format", "csv", "--out", str(tmp_path / "o"))
    assert code == 2 and err == f"error: {tmp_path}: is a folder; expected a csv flight log file", err
    assert not (tmp_path / "o").exists()


def test_failed_commands_leave_no_empty_out_folder(tmp_path, monkeypatch, capsys):
    import ddbench.eval.closed_loop as cl
    from ddbench.eval import matrix

    def refuse(*a, **k):
        raise UserError("refused for the test")

    patch_everywhere(monkeypatch, cl.fly, refuse)          # the CLI binds it as run_fly
    out = tmp_path / "deep" / "fly-out"
    code, err = run_main(capsys, "fly", "--duration", "1", "--out", str(out))
    assert code == 2 and "refused for the test" in err
    assert not (tmp_path / "deep").exists()
    monkeypatch.setattr(matrix, "_run_matrix", refuse)      # fails inside the run lock, before writing
    out = tmp_path / "m-out"
    code, err = run_main(capsys, "eval", "matrix", str(task_file(tmp_path)), "--out", str(out))
    assert code == 2 and not out.exists()
    out.mkdir()                                              # an existing folder is never removed
    code, err = run_main(capsys, "eval", "matrix", str(task_file(tmp_path)), "--out", str(out))
    assert code == 2 and out.is_dir()
