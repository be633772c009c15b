"""Plugin authors' cases (issue 21): a model registered by entry point from another package.

1. a class whose ``name`` differs from its entry point is refused at load, naming both;
2. an explicit constructor signature gets only the keys it accepts; an unknown key is a one-line
   error listing the accepted ones;
3. the model cache key (and provenance) changes when the plugin's module changes;
4. a plugin that fails to import is listed as broken with its reason, and train / task validation /
   eval matrix fail with one line, exit 2;
5. ``ddbench check model NAME`` trains only the named model.
"""

from __future__ import annotations

import json
import sys
from importlib import metadata

import numpy as np
import pytest
import torch
from fake_plugins import entry_points, write_module

from ddbench import registry
from ddbench.cli import main
from ddbench.errors import ConfigError, UserError
from ddbench.sim.vehicle import load_vehicle
from ddbench.testing import synthetic_dataset

torch.set_num_threads(1)

MEAN_PLUGIN = '''
import numpy as np
from ddbench.models.simple import MeanModel

CALLS = []


class Offset(MeanModel):
    """Ĥ = training mean + offset (N): an explicit constructor signature, no preset, no seed."""

    name = "{name}"

    def __init__(self, horizon: int = 16, offset: float = 0.0):
        super().__init__(horizon=horizon, offset=offset)
        self.offset = float(offset)

    def fit(self, data, progress=None):
        CALLS.append(type(self).__name__)
        return super().fit(data, progress)

    def predict(self, ctx):
        return super().predict(ctx) + self.offset
'''


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset(n_flights=4, steps=120, horizon=16, seed=0)


def run_cli(capsys, *args):
    """``ddbench ARGS`` in this process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as ex:
        main(list(args))
        raise SystemExit(0)
    out = capsys.readouterr()
    return (ex.value.code or 0), out.out, out.err


def test_mismatched_class_name_is_refused_naming_both(tmp_path, capsys):
    mod = write_module(tmp_path, MEAN_PLUGIN.format(name="offset-model"))
    with entry_points(registry.models, **{"my-offset": f"{mod}:Offset"}):
        with pytest.raises(UserError) as err:
            registry.models.get("my-offset")
        msg = str(err.value)
        assert "'my-offset'" in msg and "'offset-model'" in msg and "\n" not in msg
        # listed as broken with that reason; training with it is a one-line error, exit 2
        code, out, _ = run_cli(capsys, "list", "models", "--json")
        listed = json.loads(out)
        assert "my-offset" in listed["models"] and "offset-model" in listed["broken"]["models"]["my-offset"]
        code, _, err_text = run_cli(capsys, "train", "--model", "my-offset", "--data", str(tmp_path))
        assert code == 2 and len(err_text.strip().splitlines()) == 1 and "offset-model" in err_text
    from ddbench.models.simple import MeanModel

    with pytest.raises(UserError, match="'mean'"):          # register() refuses the same way
        registry.models.register("not-mean", MeanModel)
    assert "not-mean" not in registry.models


def test_explicit_constructor_signature(tmp_path, data):
    from ddbench.models import load_checkpoint
    from ddbench.train import train_model

    mod = write_module(tmp_path, MEAN_PLUGIN.format(name="offset"))
    with entry_points(registry.models, offset=f"{mod}:Offset"):
        # train offers seed, preset and horizon; the class takes horizon and offset only
        res = train_model("offset", None, out=tmp_path / "ck", dataset=data, config={"offset": 0.5})
        m = load_checkpoint(res["checkpoint"])
        ctx = data.val.context(slice(0, 4))
        np.testing.assert_allclose(m.predict(ctx)[:, 0], np.tile(m.norm.H_mean + 0.5, (4, 1)))   # the offset survived save/load
        with pytest.raises(UserError) as err:
            train_model("offset", None, out=tmp_path / "ck2", dataset=data, config={"ofset": 0.5})
        assert "'ofset'" in str(err.value) and "accepts: horizon, offset" in str(err.value)


def test_model_cache_key_follows_the_plugin_source(tmp_path):
    from ddbench.eval.matrix import model_dir, model_key
    from ddbench.eval.task import MatrixBlock, MethodSpec, ModelSpec, TaskConfig, TrainingSpec

    mod = write_module(tmp_path, MEAN_PLUGIN.format(name="offset"))
    cfg = TaskConfig(name="t", training=TrainingSpec(dataset="d"), models={"offset": ModelSpec()},
                     methods={"M": MethodSpec(controller="pid", model="offset")},
                     matrix=[MatrixBlock(trajectories=["hover"])])
    with entry_points(registry.models, offset=f"{mod}:Offset"):
        k1 = model_key("offset", cfg, tmp_path)
        assert model_key("offset", cfg, tmp_path) == k1                    # stable while the file is
        assert k1["component"]["module"] == f"{mod}:Offset" and k1["component"]["module_hash"]
        d1 = model_dir("offset", cfg, tmp_path, tmp_path / "cache")
        src = tmp_path / f"{mod}.py"
        src.write_text(src.read_text().replace("self.offset = float(offset)", "self.offset = 2 * float(offset)"))
        k2 = model_key("offset", cfg, tmp_path)
        assert k2["component"]["module_hash"] != k1["component"]["module_hash"]
        assert model_dir("offset", cfg, tmp_path, tmp_path / "cache") != d1   # retrained, not reused
    # built-ins carry their distribution and version (in keys and in checkpoint provenance)
    info = registry.models.info("mean")
    assert info["distribution"] == "ddbench" and info["version"] == metadata.version("ddbench")


def test_checkpoint_provenance_names_the_component(tmp_path, data):
    from ddbench.train import train_model

    res = train_model("mean", None, out=tmp_path / "ck", dataset=data)
    prov = json.loads((tmp_path / "ck" / "model.json").read_text())["provenance"]
    assert prov["component"] == registry.models.info("mean") and res["model"] == "mean"


BROKEN = '''
import ddbench_no_such_dependency_xyz   # the plugin's missing dependency

from ddbench.models.simple import MeanModel


class Broken(MeanModel):
    name = "broken-plugin"
'''


def test_broken_plugin_listed_and_every_use_one_line_exit_2(tmp_path, capsys):
    from ddbench.eval.task import load_task

    mod = write_module(tmp_path, BROKEN, "broken")
    task = tmp_path / "task.toml"
    task.write_text('name = "b"\n[training]\ndataset = "logs"\n[models.broken-plugin]\n'
                    '[methods]\n"B" = { controller = "ac", model = "broken-plugin" }\n'
                    '[[matrix]]\ntrajectories = ["hover"]\n')
    with entry_points(registry.models, **{"broken-plugin": f"{mod}:Broken"}):
        code, out, _ = run_cli(capsys, "list", "models")
        line = next(ln for ln in out.splitlines() if ln.startswith("models:"))
        assert "broken-plugin [broken: cannot import" in line and "ddbench_no_such_dependency_xyz" in line
        assert "mean" in line   # the others are still listed
        with pytest.raises(ConfigError, match=r"task.toml: models.broken-plugin.type: model 'broken-plugin' is broken"):
            load_task(task)
        for args in (("train", "--model", "broken-plugin", "--data", str(tmp_path)),
                     ("eval", "matrix", str(task), "--out", str(tmp_path / "run")),
                     ("check", "model", "broken-plugin")):
            code, _, err_text = run_cli(capsys, *args)
            assert code == 2, args
            assert len(err_text.strip().splitlines()) == 1 and "ddbench_no_such_dependency_xyz" in err_text, args
    assert mod not in sys.modules


def test_check_model_trains_only_the_named_model(tmp_path, capsys, monkeypatch):
    mod = write_module(tmp_path, MEAN_PLUGIN.format(name="offset"))
    asked = []
    real_get = registry.models.get
    monkeypatch.setattr(registry.models, "get", lambda name: asked.append(name) or real_get(name))
    with entry_points(registry.models, offset=f"{mod}:Offset"):
        code, out, _ = run_cli(capsys, "check", "model", "offset", "--no-learns", "--json")
        rep = json.loads(out)
        assert code == 0 and rep["ok"] and rep["model"] == "offset"
        assert {r["check"] for r in rep["results"] if r["status"] == "pass"} >= {
            "fit", "shapes", "save-load", "deterministic", "bad-condition", "nan-training-data",
            "other-model-checkpoint"}
        assert set(asked) == {"offset"}                          # no other model was looked up
        assert sys.modules[mod].CALLS == ["Offset"] * 3          # fit, the seeded refit, the NaN-data fit
        # a model that does not learn fails its beats-zero check (exit 1) when asked to learn
        code, out, _ = run_cli(capsys, "check", "model", "offset", "--learns", "--json")
        failed = {r["check"]: r["message"] for r in json.loads(out)["results"] if r["status"] == "fail"}
        assert code == 1 and list(failed) == ["beats-zero-and-mean"] and "0.9 x zero" in failed["beats-zero-and-mean"]


def test_fit_without_norm_fails_the_contract_and_training(tmp_path, data):
    from ddbench.testing import check_model
    from ddbench.train import train_model

    mod = write_module(tmp_path, '''
        from ddbench.models.simple import ZeroModel

        class NoNorm(ZeroModel):
            name = "no-norm"

            def fit(self, data, progress=None):
                rep = super().fit(data, progress)
                self.norm = None
                return rep
        ''')
    with entry_points(registry.models, **{"no-norm": f"{mod}:NoNorm"}):
        rep = check_model("no-norm", raise_on_failure=False, data=data)
        assert rep.results[0].status == "fail" and "self.norm" in rep.results[0].message
        with pytest.raises(AssertionError, match="no-norm fails the contract"):
            check_model("no-norm", data=data)
        with pytest.raises(UserError, match="did not set self.norm"):
            train_model("no-norm", None, out=tmp_path / "ck", dataset=data)


def test_task_dataset_is_relative_to_the_task_file(tmp_path, monkeypatch):
    from ddbench.eval.task import load_task

    sub = tmp_path / "project"
    (sub / "logs").mkdir(parents=True)
    (sub / "task.toml").write_text('name = "rel"\n[training]\ndataset = "logs"\n[models.mean]\n'
                                   '[methods]\n"M" = { controller = "ac", model = "mean" }\n'
                                   '[[matrix]]\ntrajectories = ["hover"]\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_task(sub / "task.toml")
    assert cfg.training.dataset == str(sub / "logs")


def test_controller_gets_only_the_keys_it_accepts(tmp_path):
    from ddbench.eval.matrix import build_controller

    mod = write_module(tmp_path, '''
        import numpy as np
        from ddbench.control.pid import PIDController

        class Stiff(PIDController):
            name = "stiff"
            uses_model = True

            def __init__(self, kp: float = 9.0):     # no preset, no gravity_feedforward
                super().__init__(kp=(kp, kp, kp))
        ''')
    with entry_points(registry.controllers, stiff=f"{mod}:Stiff"):
        stiff = build_controller("stiff", "paper", {"kp": 7.0}, has_model=False)
        stiff.reset(1, load_vehicle("iris"), 0.03)             # gains resolve against the vehicle
        assert stiff.kp.tolist() == [7.0] * 3
        with pytest.raises(UserError, match=r"controller stiff: parameters: unknown key\(s\) 'kd'.*accepts: kp"):
            build_controller("stiff", "paper", {"kd": 1.0})


def test_cache_keys_follow_the_code_they_depend_on_not_the_commit(monkeypatch, tmp_path):
    """A commit that changes only reports, analyses, benchmarks, task files or the CLI keeps every cache
    key (a protocol run in pieces resumes across it); a change anywhere else in ddbench is hashed."""
    from ddbench import plugins
    from ddbench.eval import matrix
    from ddbench.eval.task import load_task

    root = tmp_path / "ddbench"
    files = [root / p for p in ("report/tables.py", "analysis/toy.py", "tasks/quick.toml", "cli.py",
                                "benchmarks/suite.py", "sim/sim.py", "models/ddpm/model.py", "eval/matrix.py",
                                "newmodule.py")]
    kept = {f.relative_to(root).as_posix() for f in plugins.cache_input_files("ddbench", root, files)}
    assert kept == {"sim/sim.py", "models/ddpm/model.py", "eval/matrix.py", "newmodule.py"}
    assert plugins.cache_input_files("baselines", root, files) == files       # a plugin: every file
    cfg = load_task("quick")
    k1 = matrix.model_key("ddpm", cfg, tmp_path, 0)
    monkeypatch.setattr(matrix, "git_revision", lambda: "another-commit")
    assert matrix.model_key("ddpm", cfg, tmp_path, 0) == k1 and k1["code"]


def test_every_kind_is_one_registry_and_a_plugin_vehicle_or_scenario_works_like_a_built_in(tmp_path, capsys):
    """Issue 35 item 2: six kinds, one mechanism. A vehicle and a scenario added through their entry-point
    groups load by name, are listed by ``ddbench list``, and a built-in name cannot be taken over."""
    from ddbench.catalog import listing
    from ddbench.sim.scenario import load_scenario

    assert set(listing()) == set(registry.ALL) == {"models", "controllers", "trajectories", "winds", "vehicles",
                                                   "scenarios"}
    (tmp_path / "heavy.toml").write_text('extends = "iris"\nmass = 2.0\n')
    (tmp_path / "calm.toml").write_text('wind = "none"\n')
    mod = write_module(tmp_path, f"VEHICLE = {str(tmp_path / 'heavy.toml')!r}\n"
                                 f"SCENARIO = {str(tmp_path / 'calm.toml')!r}\n", "files")
    with entry_points(registry.vehicles, heavy=f"{mod}:VEHICLE"), \
            entry_points(registry.scenarios, calm=f"{mod}:SCENARIO"):
        assert load_vehicle("heavy").mass == 2.0 and load_vehicle("iris").mass != 2.0
        assert load_scenario("calm").name == "calm"
        main(["list", "vehicles", "--json"])
        out = json.loads(capsys.readouterr().out)
        assert "heavy" in out["vehicles"] and "iris" in out["vehicles"]
    with pytest.raises(UserError, match="built in"):
        registry.vehicles.register("iris", str(tmp_path / "heavy.toml"))
    with pytest.raises(ConfigError, match="unknown vehicle 'nosuch'; known vehicles: crazyflie, iris"):
        load_vehicle("nosuch")
