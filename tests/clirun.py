"""``ddbench ARGS`` run in this test process, answered like ``subprocess.run(..., capture_output=True, text=True)``.

A subprocess pays the whole package's import (~4-5 s on 2 busy cores: torch, MuJoCo, every command) before
its command starts; in this process it is paid once. Use it where the test needs only the exit code and
the output. Tests about processes (kill -9, Ctrl-C, a second run holding a lock, Ray, environment
variables read at start-up) keep a real subprocess.
"""

from __future__ import annotations

import contextlib
import io
import subprocess

from ddbench.cli import main


def run_in_process(*args: str) -> subprocess.CompletedProcess:
    """``ddbench ARGS`` through :func:`ddbench.cli.main` (the console script's entry), its stdout and
    stderr captured and its exit code as ``returncode``."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
        except SystemExit as ex:
            code = ex.code if isinstance(ex.code, int) else (0 if ex.code is None else 1)
    return subprocess.CompletedProcess(["ddbench", *args], code, out.getvalue(), err.getvalue())
