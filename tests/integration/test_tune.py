"""`ddbench tune`: equal-budget gain tuning on a task's training trajectories only (ddbench.tune)."""

from __future__ import annotations

import json
import sys
import textwrap

import pandas as pd
import pytest
from patching import patch_everywhere

from ddbench import registry, trajectories
from ddbench.cli import main
from ddbench.control.base import Controller
from ddbench.eval import closed_loop
from ddbench.tune import tune

SPEC = """
trajectories = ["line-xy"]
speeds = [0.6]
hold = 0.5
"""
# PID at a fifth of its default gains: soft enough to lag a 0.6 m/s line by ~0.15 m
TASK = """
name = "toy-tune"
reference_method = "PID"
trials = 1
[training]
collect = "{spec}"
[methods]
"PID" = {{ controller = "pid", params = {{ kp = 1.2, kd = 0.8, ki = 0.3 }} }}
{extra}
[[matrix]]
trajectories = ["complex-a"]
"""


def write_task(tmp_path, extra=""):
    (tmp_path / "spec.toml").write_text(textwrap.dedent(SPEC))
    p = tmp_path / "task.toml"
    p.write_text(textwrap.dedent(TASK.format(spec=tmp_path / "spec.toml", extra=extra)))
    return p


def test_tune_improves_bad_gains_on_training_flights_only_and_resumes_within_budget(tmp_path, monkeypatch):
    looked_up, flown = [], []
    real_lookup, real_fly = trajectories.get_trajectory, closed_loop.fly
    closed_loop.measured_attitude_lag("iris")     # the vehicle's calibration flight (a training primitive), once

    def lookup(name, *a, **kw):
        # the task loader's validation (ddbench/eval/validate.py) reads every cell's flight time: not tuning
        if sys._getframe(1).f_globals.get("__name__") != "ddbench.eval.validate":
            looked_up.append(name)
        return real_lookup(name, *a, **kw)

    def fly(spec, *a, **kw):
        flown.extend([spec.trajectory] * len(a[2] if len(a) > 2 else kw["seeds"]))
        return real_fly(spec, *a, **kw)

    patch_everywhere(monkeypatch, real_lookup, lookup)
    patch_everywhere(monkeypatch, real_fly, fly)
    task, out = write_task(tmp_path), tmp_path / "study"
    res = tune(task, "PID", 8, out, seed=0)
    assert set(looked_up) == {"line-xy"}              # the test trajectory complex-a is never even looked up
    assert flown == ["line-xy"] * 8
    assert res["trials"] == 8 and res["flights_flown"] == 8 and res["flights_per_trial"] == 1
    assert res["best_value"] < 0.8 * res["baseline_value"]              # ≥ 20 % lower training RMSE
    saved = json.loads((out / "tuned_gains.json").read_text())
    assert saved["gains"] == res["gains"] and set(saved["gains"]) == {"kp", "kd", "ki"}
    assert saved["configured_gains"]["kp"] == [1.2, 1.2, 1.2] and saved["budget"] == 8
    # the same budget again: nothing left to fly; two more flights: two more trials
    n = len(flown)
    assert tune(task, "PID", 8, out, seed=0)["trials"] == 8 and len(flown) == n
    assert tune(task, "PID", 10, out, seed=0)["flights_flown"] == 10 and len(flown) == n + 2
    # paper-style and tuned gains side by side in one matrix: the tuned PID tracks an unseen path better
    from ddbench.eval.matrix import run_matrix

    side = write_task(tmp_path, extra=f'"PID-tuned" = {{ controller = "pid", gains = "tuned:{out}" }}')
    side.write_text(side.read_text().replace('trajectories = ["complex-a"]',
                                             'trajectories = ["circle-xy"]\nspeeds = [0.8]'))
    run_matrix(side, tmp_path / "run", workers=1, cache=tmp_path / "cache")
    df = pd.read_parquet(tmp_path / "run" / "records.parquet").set_index("method")
    assert df.loc["PID-tuned", "rmse_m"] < 0.8 * df.loc["PID", "rmse_m"]


def test_tuned_gains_reference_errors_name_the_field(tmp_path):
    from ddbench.errors import UserError
    from ddbench.eval.task import load_task

    task = write_task(tmp_path, extra=f'"T" = {{ controller = "pid", gains = "tuned:{tmp_path}/none" }}')
    with pytest.raises(UserError, match=r"methods\.T\.gains: .*/none: expected a tuned_gains"):
        load_task(task)
    (tmp_path / "g.json").write_text(json.dumps({"controller": "l1", "preset": "paper", "params": {},
                                                 "gains": {"kp": [1, 1, 1]}}))
    task = write_task(tmp_path, extra=f'"T" = {{ controller = "pid", gains = "tuned:{tmp_path}/g.json" }}')
    with pytest.raises(UserError, match="controller 'l1', not 'pid'"):
        load_task(task)


class Gainless(Controller):
    name = "gainless"

    def reset(self, batch, vehicle, dt):
        pass

    def command(self, t, est, ref, h_hat):
        raise AssertionError("never flown")


@pytest.mark.parametrize("args, word", [
    (["--method", "PID", "--budget", "-3"], "--budget"),
    (["--method", "PID", "--budget", "0"], "--budget"),
    (["--method", "FIXED", "--budget", "8"], "no tunable gains"),
    (["--method", "NOPE", "--budget", "8"], "no method 'NOPE'"),
    (["--method", "PID", "--budget", "8", "--train-seed", "1"], "flies training seeds 0, not 1"),
])
def test_tune_bad_requests_are_one_line_exit_2(tmp_path, monkeypatch, capsys, args, word):
    registry.controllers.register("gainless", Gainless)
    try:
        task = write_task(tmp_path, extra='"FIXED" = { controller = "gainless" }')
        with pytest.raises(SystemExit) as ex:
            main(["tune", str(task), *args, "--out", str(tmp_path / "o")])
    finally:
        registry.controllers.unregister("gainless")
    err = capsys.readouterr().err
    assert ex.value.code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and word in err, err
    assert not (tmp_path / "o" / "tuned_gains.json").exists()


def test_tune_flies_the_model_as_the_method_queries_it(tmp_path, monkeypatch):
    """A method's ``estimate`` (here the mean of 4 draws) applies while tuning as in the matrix."""
    from ddbench import tune as T
    from ddbench.models.estimate import DrawStatistic

    class Fake:
        name, horizon = "fake", 1

    seen = []
    monkeypatch.setattr(T, "_checkpoint", lambda *a: tmp_path / "ckpt")
    monkeypatch.setattr(T, "load_checkpoint", lambda path: Fake())
    monkeypatch.setattr(T, "evaluate", lambda fl, spec, ctrl, preset, gains, model: (
        seen.append(model) or {"value": 1.0, "flights": len(fl), "crashed": 0}))
    extra = """"AC-mean" = { controller = "ac", model = "gp", estimate = { draws = 4, statistic = "mean" } }
[models.gp]"""
    res = tune(write_task(tmp_path, extra=extra), "AC-mean", 2, tmp_path / "study", seed=0)
    assert res["trials"] == 2 and len(seen) == 2
    assert all(isinstance(m, DrawStatistic) and m.draws == 4 and isinstance(m.model, Fake) for m in seen)
    assert res["train_seed"] == 0                            # the task's first training seed by default


def test_each_training_seed_flies_the_gains_tuned_with_its_model(tmp_path, monkeypatch):
    """``tune --train-seed N`` tunes with seed N's model and records it; ``tuned:DIR/seed-{train_seed}``
    gives every seed's model its own gains, and a seed's model flown with another seed's gains is an error.
    A method without a seed-dependent model tuned per seed is flown once per seed, one study each."""
    from ddbench import tune as T
    from ddbench.control.tuned import method_gains
    from ddbench.errors import UserError
    from ddbench.eval.task import load_task

    asked = []
    monkeypatch.setattr(T, "_checkpoint", lambda cfg, m, cache, log, ts: asked.append(ts) or tmp_path / "ckpt")
    monkeypatch.setattr(T, "load_checkpoint", lambda path: object())
    monkeypatch.setattr(T, "evaluate", lambda fl, spec, ctrl, preset, gains, model: {
        "value": 1.0 / gains["Lambda"][0], "flights": len(fl), "crashed": 0})
    extra = '"AC" = { controller = "ac", model = "gp" }\n[models.gp]'
    task = write_task(tmp_path, extra=extra)
    task.write_text(task.read_text().replace("trials = 1", "trials = 1\ntrain_seeds = 2"))
    for ts in (0, 1):
        assert tune(task, "AC", 3, tmp_path / f"seed-{ts}", seed=ts, train_seed=ts)["train_seed"] == ts
    assert asked == [0, 1]
    with pytest.raises(UserError, match="--train-seed: .* training seeds 0, 1, not 2"):
        tune(task, "AC", 3, tmp_path / "seed-2", train_seed=2)
    per_seed = f"tuned:{tmp_path}/seed-{{train_seed}}"
    g = [method_gains(per_seed, "ac", {}, "w", train_seed=ts)[1]["Lambda"] for ts in (0, 1)]
    saved = [json.loads((tmp_path / f"seed-{ts}" / "tuned_gains.json").read_text())["gains"]["Lambda"]
             for ts in (0, 1)]
    assert g == saved and g[0] != g[1]                       # two studies (TPE seeds 0, 1): two gain sets
    with pytest.raises(UserError, match="tuned for training seed 0, not seed 1"):
        method_gains(f"tuned:{tmp_path}/seed-0", "ac", {}, "w", train_seed=1)
    with pytest.raises(UserError, match="needs the training seed"):
        method_gains(per_seed, "ac", {}, "w", train_seed=None)
    tuned = f'"AC tuned" = {{ controller = "ac", model = "gp", gains = "{per_seed}" }}'
    both = write_task(tmp_path, extra=extra.replace("\n", f"\n{tuned}\n", 1))
    both.write_text(both.read_text().replace("trials = 1", "trials = 1\ntrain_seeds = 2"))
    assert load_task(both).methods["AC tuned"].gains == per_seed
    both.write_text(both.read_text().replace("train_seeds = 2", "train_seeds = 3"))
    with pytest.raises(UserError, match=r"methods\.AC tuned\.gains: .*seed-2: expected a tuned_gains"):
        load_task(both)


def test_per_seed_gains_replicate_a_method_without_a_seed_dependent_model():
    from ddbench.eval.matrix import model_seed
    from ddbench.eval.task import load_task, method_fly_seeds

    cfg = load_task("paper-sim")                                    # 5 training seeds
    pid, ridge = cfg.methods["PID"], cfg.methods["Ridge-AC"]
    per_seed = {"gains": "tuned:tune/X/seed-{train_seed}"}
    assert method_fly_seeds(pid, cfg) == [0] and method_fly_seeds(ridge, cfg) == [0]
    assert method_fly_seeds(pid.model_copy(update=per_seed), cfg) == [0, 1, 2, 3, 4]
    assert method_fly_seeds(ridge.model_copy(update=per_seed), cfg) == [0, 1, 2, 3, 4]
    assert model_seed("ridge", cfg, 3) == 0 and model_seed("ddpm", cfg, 3) == 3    # one ridge fit serves all


def test_studies_spread_over_worker_processes_find_what_one_process_finds(tmp_path):
    """reproduce's tune stage runs its studies as executor jobs (ddbench.tune.tune_work) in spawned workers:
    each study is seeded and in its own folder, so it finds the gains a study in this process finds, and
    its log lines are kept in its folder's tune.log."""
    from ddbench.eval.executors import run_local
    from ddbench.eval.task import load_task
    from ddbench.tune import tune_work

    task = load_task(write_task(tmp_path))
    jobs = [{"id": f"s{s}", "task": task.model_dump(mode="json"), "method": "PID", "budget": 3,
             "out": str(tmp_path / f"pool-{s}"), "seed": s, "flights": None, "cache": str(tmp_path / "cache"),
             "train_seed": None} for s in (0, 1)]
    pooled = {job_id: r for job_id, (r,) in run_local(jobs, workers=2, work=tune_work)}
    for s in (0, 1):
        here = tune(task, "PID", 3, tmp_path / f"here-{s}", seed=s, cache=tmp_path / "cache")
        assert pooled[f"s{s}"]["gains"] == here["gains"] and pooled[f"s{s}"]["best_value"] == here["best_value"]
        assert "trial 2: mean RMSE" in (tmp_path / f"pool-{s}" / "tune.log").read_text()
    assert pooled["s0"]["gains"] != pooled["s1"]["gains"]        # two TPE seeds, two searches
