"""The tuned-gains task treats references as the learned rows: tuned with the same budget, one study per
training seed, and always flown at the paper's gains too (reproduce's ``_tuned_task``)."""

from __future__ import annotations

from pathlib import Path

from ddbench.eval.task import load_task
from ddbench.reproduce import TUNED, TUNED_REFERENCES, _slug, _tuned_task


def test_full_run_tunes_the_references_with_the_learned_rows():
    cfg = _tuned_task(load_task("paper-sim"), Path("tune"))
    for m in TUNED:                                 # one study per method and training seed
        assert m in cfg.methods and cfg.methods[m].gains == "spec"
        assert cfg.methods[f"{m} tuned"].gains == f"tuned:{Path('tune') / _slug(m)}/seed-{{train_seed}}"
    for m in TUNED_REFERENCES:
        assert f"{m} tuned" in cfg.methods
    assert cfg.train_seeds == [0, 1, 2, 3, 4] and cfg.reference_method == "PID"


def test_tiny_run_keeps_the_references_at_their_configured_gains():
    cfg = _tuned_task(load_task("paper-sim"), Path("tune"), ("PID", "DM-AC"))
    assert set(cfg.methods) == {"PID", "PID tuned", "DM-AC", "DM-AC tuned", *TUNED_REFERENCES}
    assert all(cfg.methods[m].gains == "spec" for m in TUNED_REFERENCES)


def test_published_task_file_is_the_task_reproduce_builds():
    """results/tuned-gains/tuned-gains.toml (what `eval matrix` flew) and reproduce's _tuned_task are two
    spellings of one task: they must not drift apart."""
    published = load_task(Path(__file__).parents[2] / "results" / "tuned-gains" / "tuned-gains.toml")
    built = _tuned_task(load_task("paper-sim"), Path("results/tuned-gains/tune"))
    a, b = (c.model_dump(mode="json", exclude={"description"}) for c in (published, built))
    assert a == b
