"""Issue 39: bad input at the edges — one validation (ddbench/eval/validate.py) for tasks and `fly`,
run before any data collection or training; a scenario's wind applied alike by `fly` and `eval matrix`;
a run whose every flight fails exits non-zero; a flight's duration is bounded."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
from clirun import run_in_process
from patching import patch_everywhere

from ddbench.errors import ConfigError, RunFailedError, UserError

TASK = """
name = "edges"
trials = 1
seed = 5
save_flights = 1
[methods]
"PID" = {{ controller = "pid" }}
[[matrix]]
trajectories = ["{traj}"]
duration = {duration}
payloads = [{payload}]
speeds = [{speed}]
scenarios = ["{scenario}"]
"""


def task_file(tmp_path: Path, traj="hover", duration=2.0, payload="0.0", speed="0.4", scenario="nominal",
              name="task.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(TASK.format(traj=traj, duration=duration, payload=payload, speed=speed,
                                             scenario=scenario)))
    return p


def cli(*args):
    return run_in_process(*args)


@pytest.mark.parametrize("kw, expect", [
    ({"payload": "nan"}, "matrix[0].payloads: nan is not a finite number; expected 0 <= payload <= 100"),
    ({"payload": "-1.0"}, "matrix[0].payloads: -1.0 is out of range; expected 0 <= payload <= 100"),
    ({"traj": "complex-a", "speed": "40.0"}, "matrix[0].speeds: 40.0 is out of range; expected 0 < speed <= 5"),
    ({"payload": "1.5"}, "matrix[0].payloads: 1.5 is infeasible for vehicle iris"),
    ({"duration": "1e6"}, "matrix[0].duration: 1000000.0 makes a 1e+06 s flight; the limit is 600 s"),
    ({"traj": "complex-a", "speed": "0.0001"}, "matrix[0].speeds: 0.0001 makes a"),
])
def test_task_refused_at_load_before_any_work(tmp_path, monkeypatch, kw, expect):
    """load_task (eval matrix, tune, reproduce) refuses the task; collection is never reached."""
    from ddbench.data import collect
    from ddbench.eval.task import load_task

    patch_everywhere(monkeypatch, collect.collect, lambda *a, **k: pytest.fail("collected data for a bad task"))
    with pytest.raises(ConfigError) as ei:
        load_task(task_file(tmp_path, **kw))
    msg = str(ei.value)
    assert expect in msg and "task.toml" in msg and len(msg.splitlines()) == 1, msg


def test_training_collect_spec_is_checked_like_the_cells(tmp_path):
    """A task's training data (a collect spec) is checked before anything is flown: NaN is not let
    through by the spec's own range check."""
    from ddbench.eval.task import load_task

    (tmp_path / "spec.toml").write_text('trajectories = ["line-xy"]\npayloads = [nan]\n')
    text = task_file(tmp_path).read_text().replace("[methods]", '[training]\ncollect = "spec.toml"\n'
                                                                '[models.ridge]\n[methods]\n'
                                                                '"R" = { controller = "ac", model = "ridge" }')
    (tmp_path / "task.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"training\.collect \(.*spec\.toml\): payloads: nan is not a finite"):
        load_task(tmp_path / "task.toml")


def test_limits_come_from_flightspec(monkeypatch):
    """The message's limit is read from FlightSpec's field metadata, not restated."""
    from annotated_types import Le

    from ddbench.eval import validate
    from ddbench.eval.closed_loop import FlightSpec

    info = FlightSpec.model_fields["payload"]
    monkeypatch.setattr(info, "metadata", [m if not isinstance(m, Le) else Le(1.25) for m in info.metadata])
    assert "0 <= payload <= 1.25" in validate.limit_text("payload")


def test_scenario_naming_an_unknown_wind_is_refused(tmp_path):
    from ddbench.eval.task import load_task

    sc = tmp_path / "gusty-typo.toml"
    sc.write_text('wind = "no-such-wind"\n')
    with pytest.raises(ConfigError, match=r"matrix\[0\]\.scenarios: .* cannot be flown: unknown wind 'no-such-wind'"):
        load_task(task_file(tmp_path, scenario=str(sc)))
    with pytest.raises(UserError, match=r"--scenario: .* unknown wind 'no-such-wind'"):
        from ddbench.eval.validate import check_fly

        check_fly({"trajectory": "hover", "scenario": str(sc)})


def test_cli_task_and_fly_one_line_exit_2_no_out_folder(tmp_path):
    out = tmp_path / "o"
    r = cli("eval", "matrix", str(task_file(tmp_path, payload="nan")), "--out", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "matrix[0].payloads: nan is not a finite number" in r.stderr
    assert not out.exists()
    r = cli("fly", "--payload", "nan", "--out", str(out))
    assert r.returncode == 2 and r.stderr.strip() == (
        "error: --payload: nan is not a finite number; expected 0 <= payload <= 100 (extra mass at the CoM, kg; what the vehicle can lift is checked against its thrust)")
    assert not out.exists()


@pytest.mark.parametrize("opts, expect", [
    (["--payload", "-3"], "--payload: -3.0 is out of range; expected 0 <= payload <= 100"),
    (["--duration", "1e6"], "--duration: 1000000.0 makes a 1e+06 s flight; the limit is 600 s"),
    (["--wind", "bogus"], "--wind: 'bogus' is not a wind"),
    (["--controller", "pid", "--gains", "bogus"], "--gains: 'bogus' is not a gain preset"),
    (["--payload-step", "1:nan"], "--payload-step:"),
])
def test_fly_uses_the_same_validation(opts, expect):
    from ddbench.eval.validate import check_fly

    kw = {"trajectory": "hover"}
    ctrl, gains = "pid", "paper"
    it = iter(opts)
    for o in it:
        v = next(it)
        if o == "--payload":
            kw["payload"] = float(v)
        elif o == "--duration":
            kw["duration"] = float(v)
        elif o == "--wind":
            kw["wind"] = v
        elif o == "--gains":
            gains = v
        elif o == "--controller":
            ctrl = v
        elif o == "--payload-step":
            t, d = v.split(":")
            kw["payload_events"] = [(float(t), float(d))]
    with pytest.raises(UserError) as ei:
        check_fly(kw, controller=ctrl, gains=gains)
    assert expect in str(ei.value), str(ei.value)


def test_every_flight_failed_exits_3_in_one_line(tmp_path, monkeypatch):
    import ddbench.eval.closed_loop as cl
    from ddbench.eval.matrix import run_matrix

    def boom(*a, **k):
        raise RuntimeError("simulator exploded")

    patch_everywhere(monkeypatch, cl.fly, boom)
    out = tmp_path / "o"
    with pytest.raises(RunFailedError) as ei:
        run_matrix(task_file(tmp_path), out, workers=1, cache=tmp_path / "cache")
    assert ei.value.exit_code == 3
    msg = str(ei.value)
    assert "every flight failed (1 of 1 records" in msg and "simulator exploded" in msg
    assert (out / "records.parquet").is_file()          # the records are kept


def test_scenario_wind_flies_the_same_in_fly_and_eval_matrix(tmp_path):
    """A scenario naming `constant-5` is flown in that wind by both paths, and the logs agree."""
    from ddbench.cli import main
    from ddbench.data.flightlog import FlightLog
    from ddbench.eval.matrix import run_matrix, trial_seeds
    from ddbench.eval.task import cells, load_task

    sc = tmp_path / "breezy.toml"
    sc.write_text('wind = "constant-5"\n')
    task = task_file(tmp_path, scenario=str(sc))
    cfg = load_task(task)
    run_matrix(cfg, tmp_path / "m", workers=1, cache=tmp_path / "cache")
    m_log = FlightLog.load(next((tmp_path / "m" / "flights").glob("*.parquet")))
    seed = trial_seeds(cfg.seed, cfg.name, cells(cfg)[0]["cond_id"], 1)[0]

    def fly(scenario, out):
        main(["fly", "--controller", "pid", "--trajectory", "hover", "--duration", "2", "--scenario", scenario,
              "--seed", str(seed), "--out", str(out), "--json"])       # returns on success
        return FlightLog.load(next(out.glob("*.parquet")))

    f_log, still = fly(str(sc), tmp_path / "f"), fly("nominal", tmp_path / "still")
    for col in ("true_p", "f_aero", "u"):
        np.testing.assert_allclose(f_log.vec(col), m_log.vec(col), rtol=0, atol=1e-9, err_msg=col)
    # the wind is really there: 5 m/s along +x drags the vehicle (still air has ~no aero force along x)
    assert abs(f_log.vec("f_aero")[:, 0].mean()) > 10 * abs(still.vec("f_aero")[:, 0].mean()) + 1e-3
