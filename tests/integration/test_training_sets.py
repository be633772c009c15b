"""Several training sets in one task (the in-dist / shifted split of Table II): the cache key of a
model without ``training`` is the one it had before the feature (pinned), every (model, set, seed)
is trained once on its own set's flights, records carry the set's label, the tables split into
blocks, and a misconfigured set is a one-line error."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pandas as pd
import pytest

from ddbench import registry
from ddbench.cli import main
from ddbench.data.collect import PRESETS, CollectSpec, collect
from ddbench.errors import ConfigError
from ddbench.eval import matrix
from ddbench.eval.task import load_task, method_training_label

#: model_dir(...).name of paper-adaptation's models at commit b78a968 (before training sets), with the
#: revision, versions and component info fixed as in ``_pinned`` — a model trained by a run of that
#: commit keeps its cache folder
#: re-pinned at issue 39: the key's "data" is the training flights' content digest (ddbench.io.data_digest;
#: for this absent stand-in folder, its name's), no longer their path — a copied cache is reused
PINNED_B78A968 = {"gp": "gp-cpu-5de5570bf2895706", "sn-dnn": "sn-dnn-cpu-8a4a59705fcaf5d1",
                  "gpt": "gpt-cpu-23455e66432fdb58", "ddpm": "ddpm-cpu-42650763bd7a927e",
                  "nominal": "nominal-tiny-20e5eae40000f1e5", "indi": "indi-tiny-b0ab31743c92547d",
                  "ridge": "ridge-tiny-4702de17a0b06f9b", "oracle": "oracle-tiny-b7430ad944124893"}


@pytest.fixture
def _pinned(monkeypatch):
    monkeypatch.setattr(matrix, "git_revision", lambda: "b78a9686b2c839f3a89d58f53b1fc4f46d21f9bc")
    # the keys' "code" was the git revision at b78a968, the source hash since (the same field)
    monkeypatch.setattr(matrix, "code_hash", lambda: "b78a9686b2c839f3a89d58f53b1fc4f46d21f9bc")
    monkeypatch.setattr(matrix, "package_versions", lambda: {"ddbench": "0.1.0"})
    monkeypatch.setattr(registry.models, "info", lambda name: {
        "module": f"pinned:{name}", "distribution": "ddbench", "version": "0.1.0", "module_hash": "0" * 16})


def test_cache_key_of_a_model_without_training_is_unchanged(_pinned):
    cfg = load_task("paper-adaptation")
    data = Path("/cache/data/paper-train-0123")
    got = {m: matrix.model_dir(m, cfg, data, Path("/cache"), 3).name for m in PINNED_B78A968}
    assert got == PINNED_B78A968
    # the in-dist twins differ only by their flights: the same key on the same folder, another elsewhere
    assert matrix.model_dir("ddpm-indist", cfg, data, Path("/cache"), 3).name == PINNED_B78A968["ddpm"]
    assert matrix.model_key("ddpm-indist", cfg, Path("/x"), 3) != matrix.model_key("ddpm", cfg, data, 3)


def test_paper_adaptation_declares_both_sets(_pinned):
    cfg = load_task("paper-adaptation")
    labels = {m: method_training_label(cfg, m) for m in cfg.methods}
    # models trained on data appear once per set; PID, L1 and the data-free references once, in no set
    assert {m for m, lab in labels.items() if lab == "in-dist"} == \
        {"GP-AC in-dist", "DNN-AC in-dist", "GPT-AC in-dist", "DM-AC in-dist", "Ridge-AC in-dist"}
    assert {m for m, lab in labels.items() if lab == "shifted"} == {"GP-AC", "DNN-AC", "GPT-AC", "DM-AC", "Ridge-AC"}
    assert {m for m, lab in labels.items() if lab == ""} == {"L1", "PID", "Nominal-AC", "INDI-AC", "Oracle-AC"}
    # the in-dist flights are the test conditions: the test scenario, payloads and wind
    spec = PRESETS[cfg.training_sets["indist"].collect]
    tests = {(s, p) for b in cfg.matrix for s in b.scenarios for p in b.payloads if s == "multimodal-feasible"}
    assert spec["scenarios"] == ["multimodal-feasible"] and {p for _, p in tests} <= set(spec["payloads"])
    assert set(spec["winds"]) == {w for b in cfg.matrix for w in b.winds}
    jobs = matrix.train_jobs(cfg, Path("/d/nominal"), Path("/c"), {"indist": Path("/d/indist")})
    # each (model, set, seed) once: 8 learned models x 5 seeds + 5 deterministic references
    assert len(jobs) == len({j.out for j in jobs}) == 8 * 5 + 5
    assert {j.model: str(j.data_dir) for j in jobs}["ddpm-indist"] == "/d/indist"
    assert {j.model: str(j.data_dir) for j in jobs}["ddpm"] == "/d/nominal"


BASE = """
name = "sets"
table = "II"
reference_method = "Ridge-AC"
trials = 1
train_seeds = [0, 1]
save_flights = 0
[training]
dataset = "A"
horizon = 4
label = "shifted"
[training_sets.indist]
dataset = "B"
horizon = 4
label = "in-dist"
reference_method = "Ridge-AC in-dist"
[models.ridge]
[models.nominal]
[models.ridge-indist]
type = "ridge"
training = "indist"
[methods]
"PID" = { controller = "pid" }
"Nominal-AC" = { controller = "ac", model = "nominal" }
"Ridge-AC" = { controller = "ac", model = "ridge" }
"Ridge-AC in-dist" = { controller = "ac", model = "ridge-indist" }
[[matrix]]
trajectories = ["hover"]
duration = 2.0
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sets")
    collect(CollectSpec(trajectories=["line-xy"], speeds=[0.8], hold=0.0), tmp / "a")
    collect(CollectSpec(trajectories=["circle-xy"], speeds=[0.8], payloads=[0.3], hold=0.0), tmp / "b")
    task = tmp / "task.toml"
    task.write_text(textwrap.dedent(BASE).replace('"A"', f'"{tmp / "a"}"').replace('"B"', f'"{tmp / "b"}"'))
    out = tmp / "run"
    summ = matrix.run_matrix(load_task(task), out, workers=1, cache=tmp / "cache")
    return tmp, task, out, summ, pd.read_parquet(out / "records.parquet")


def test_each_model_trains_once_on_its_own_set_and_records_carry_the_label(run):
    tmp, task, out, summ, df = run
    labels = df.groupby("method")["training_set"].agg(lambda s: set(s))
    assert labels.to_dict() == {"PID": {""}, "Nominal-AC": {""}, "Ridge-AC": {"shifted"},
                                "Ridge-AC in-dist": {"in-dist"}}
    ckpts = sorted(p.name.split("-")[0] for p in (tmp / "cache" / "models").iterdir())
    assert ckpts == ["nominal", "ridge", "ridge"]          # ridge once per set, nominal once
    # the two ridges were fitted to different flights, so they fly differently
    a = df[df.method == "Ridge-AC"].sort_values(["train_seed", "trial"]).rmse_m.to_numpy()
    b = df[df.method == "Ridge-AC in-dist"].sort_values(["train_seed", "trial"]).rmse_m.to_numpy()
    assert (a != b).all()
    # a resumed run finds every model and cell in place
    again = matrix.run_matrix(load_task(task), out, workers=1, cache=tmp / "cache", resume=True)
    assert again["run"] == 0 and again["skipped"] == summ["cells"]


def test_tables_show_one_block_per_set(run):
    from ddbench.report.tables import build_tables

    *_, out, _summ, _df = run
    tables = {t.name: t for t in build_tables(out, n_boot=200)}
    assert tables["table-II"].rows == ["Nominal-AC", "PID", "Ridge-AC"] and tables["table-II"].reference == "Ridge-AC"
    assert tables["table-II-in-dist"].rows == ["Nominal-AC", "PID", "Ridge-AC in-dist"]
    assert tables["table-II-in-dist"].reference == "Ridge-AC in-dist"
    assert "in-dist training" in tables["table-II-in-dist"].title


@pytest.mark.parametrize("edit, words", [
    (('training = "indist"', 'training = "nope"'), "models.ridge-indist.training: unknown training set 'nope'"),
    (('label = "shifted"\n', ""), "training.label: required"),
    (('label = "in-dist"', 'label = "shifted"'), "labels must be distinct"),
    (('reference_method = "Ridge-AC in-dist"', 'reference_method = "Ridge-AC"'),
     "training_sets.indist.reference_method: Ridge-AC is trained on the 'shifted' set"),
    (('train_seeds = [0, 1]', 'train_seeds = []'), "train_seeds: Value error, expected at least one training seed"),
    (('train_seeds = [0, 1]', 'train_seeds = 0'), "train_seeds: Value error, a count of training seeds must be >= 1"),
])
def test_bad_training_config_is_one_line_exit_2(tmp_path, capsys, edit, words):
    task = tmp_path / "task.toml"
    task.write_text(textwrap.dedent(BASE).replace('"A"', f'"{tmp_path}"').replace('"B"', f'"{tmp_path}"')
                    .replace(*edit))
    with pytest.raises(ConfigError, match="task.toml: "):
        load_task(task)
    with pytest.raises(SystemExit) as ex:
        main(["eval", "matrix", str(task), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert ex.value.code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and words in err and str(task) in err, err
    assert not (tmp_path / "o" / "records.parquet").exists()


#: sha256[:16] of the sorted (cell_id, config hash) pairs of paper-adaptation's 182 cells, computed with
#: the fakes of ``_dry_run`` — a resumed run keeps its stored cells. Re-pinned on purpose after b78a968
#: ("0644bdb327d00900"): the default gain preset became ``spec`` (issue 36) and model keys hash the
#: training data's contents instead of its path (issue 39), so cells flown before are flown again.
PINNED_CELLS = ("cb61d4511dc11c79", 182)


def _dry_run(monkeypatch, task) -> dict[str, tuple[str, str]]:
    """cell_id -> (method, config hash) of every cell ``run_matrix`` would fly, without data, training or flights."""
    monkeypatch.setattr(matrix, "git_revision", lambda: "rev")
    monkeypatch.setattr(matrix, "code_hash", lambda: "rev")
    monkeypatch.setattr(matrix, "package_versions", lambda: {"ddbench": "0.1.0"})
    monkeypatch.setattr(registry.models, "info", lambda name: {"module": name})
    monkeypatch.setattr(matrix, "ensure_data", lambda collect, dataset, cache, log, rate_hz=30.0: Path(f"/data/{collect}"))
    monkeypatch.setattr(matrix, "train_missing", lambda jobs, log, workers=1, **kw: None)
    monkeypatch.setattr(matrix, "write_json", lambda *a, **k: None)
    monkeypatch.setattr(matrix, "provenance", lambda *a, **k: {})
    seen = {}

    def fake_executor(kind, workers, address, threads=1, *, work):
        def run(jobs):
            seen.update({j["cell"]["cell_id"]: (j["cell"]["method"], j["config_hash"]) for j in jobs})
            return []
        return run

    class Store:
        def __init__(self, out): pass
        def any_records(self): return False
        def consolidate(self, ids): return pd.DataFrame()

    monkeypatch.setattr(matrix, "make_executor", fake_executor)
    monkeypatch.setattr(matrix, "ResultStore", Store)
    matrix.run_matrix(task, "/nonexistent", cache="/nonexistent")
    return seen


def test_cells_of_the_shifted_set_keep_their_config_hash(monkeypatch):
    import hashlib
    import json

    cfg = load_task("paper-adaptation")
    seen = _dry_run(monkeypatch, cfg)
    old = {c: h for c, (m, h) in seen.items() if method_training_label(cfg, m) != "in-dist"}
    digest = hashlib.sha256(json.dumps(sorted(old.items())).encode()).hexdigest()[:16]
    assert (digest, len(old)) == PINNED_CELLS
    # the in-dist rows are new cells: 4 learned models x 5 seeds + ridge once, in each of the 7 conditions
    assert len(seen) - len(old) == (4 * 5 + 1) * 7
