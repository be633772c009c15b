"""Progress lines on a non-terminal stderr: periodic, one line each, with step, loss, val and time."""

from __future__ import annotations

import re

import pytest
from synthetic import synthetic_logs_dir
from typer.testing import CliRunner

from ddbench.cli import app
from ddbench.progress import LineBars, LineProgress

LINE = re.compile(r"^train (?P<m>[\w-]+): step (?P<s>\d+)/(?P<n>\d+)( loss [-\d.e+]+)?( val [-\d.e+]+ N)?, \d+ s$")


def test_line_progress_writes_every_period_and_at_the_end():
    now = [0.0]
    out: list[str] = []
    lp = LineProgress("train x", out.append, every_s=10.0, clock=lambda: now[0])
    for step in range(1, 101):                  # one step per second
        lp(step, 100, {"loss": 1.0 / step, **({"val_rmse": 0.5} if step == 50 else {})})
        now[0] += 1.0
    steps = [int(LINE.match(s)["s"]) for s in out]
    assert steps == [1, 11, 21, 31, 41, 51, 61, 71, 81, 91, 100]
    assert out[0] == "train x: step 1/100 loss 1, 0 s"
    assert "val" not in out[4] and out[5].endswith("val 0.5 N, 50 s") and out[-1].endswith(", 99 s")


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory):
    return synthetic_logs_dir(tmp_path_factory.mktemp("prog"), n_flights=5, steps=80, seed=4)


@pytest.mark.parametrize("model,sets", [("sn-dnn", ["steps=40"]), ("ddpm", ["steps=6", "eval_every=3", "val_rows=8"])])
def test_train_prints_progress_lines_when_stderr_is_not_a_terminal(logs_dir, tmp_path, model, sets):
    args = ["train", "--model", model, "--data", str(logs_dir), "--out", str(tmp_path / model), "--horizon", "8",
            "--progress-every", "0", "--json"]
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    lines = [s for s in res.stderr.splitlines() if s.startswith("train ")]
    n = int(sets[0].split("=")[1])
    assert [int(LINE.match(s)["s"]) for s in lines] == list(range(1, n + 1)), res.stderr   # every step at 0 s
    assert all(LINE.match(s)["m"] == model for s in lines)
    assert all("loss" in s for s in lines)
    assert "val" in lines[-1] and "\x1b[" not in res.stderr          # no bar, no terminal codes


def test_line_bars_report_periodically_and_once_at_completion():
    now = [0.0]
    out: list[str] = []
    with LineBars(out.append, every_s=5.0, clock=lambda: now[0]) as bars:
        t = bars.add_task("cells", total=10)
        for _ in range(10):
            now[0] += 2.0
            bars.advance(t)
    assert out == ["cells: 1/10, 2 s", "cells: 4/10, 8 s", "cells: 7/10, 14 s", "cells: 10/10, 20 s"]


def test_fly_prints_a_progress_line_not_a_bar_when_stderr_is_not_a_terminal():
    res = CliRunner().invoke(app, ["fly", "--trajectory", "hover", "--duration", "1", "--json"])
    assert res.exit_code == 0, res.output
    lines = [s for s in res.stderr.splitlines() if s.startswith("flight (sim s): ")]
    assert lines and re.match(r"^flight \(sim s\): [\d.]+/[\d.]+, \d+ s$", lines[-1]), res.stderr
    assert "\x1b[" not in res.stderr
