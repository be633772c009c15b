"""docs/writing-a-model.md is a working example: its code blocks, written into a package and
registered through the entry-point code path (as the page's pyproject.toml would), pass the model
contract, train through ``ddbench train``'s code path with a task-style config, load from the
checkpoint, and the controller flies a hover."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_plugins import entry_points

from ddbench import registry

torch.set_num_threads(1)

DOC = Path(__file__).resolve().parents[2] / "docs" / "writing-a-model.md"


def doc_files() -> dict[str, str]:
    """path -> code of each ``<!-- file: PATH -->`` block of the page."""
    text = DOC.read_text()
    return dict(re.findall(r"<!-- file: (\S+) -->\n```python\n(.*?)```", text, flags=re.DOTALL))


def doc_entry_points() -> dict[str, dict[str, str]]:
    """group -> {name: value} from the page's pyproject.toml block."""
    import tomllib

    block = re.search(r"```toml\n(\[project\].*?)```", DOC.read_text(), flags=re.DOTALL).group(1)
    return tomllib.loads(block)["project"]["entry-points"]


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    files = doc_files()
    assert {"my_models/ridge.py", "my_models/pd.py", "tests/test_contract.py"} <= set(files)
    for rel, code in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(code)
    (tmp_path / "my_models" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = doc_entry_points()
    with entry_points(registry.models, **eps["ddbench.models"]), \
            entry_points(registry.controllers, **eps["ddbench.controllers"]):
        yield tmp_path
    for name in [m for m in sys.modules if m == "my_models" or m.startswith("my_models.")]:
        del sys.modules[name]


def test_documented_model_and_controller_work(plugin, tmp_path):
    from ddbench.eval.closed_loop import FlightSpec, fly
    from ddbench.eval.matrix import build_controller
    from ddbench.models import load_checkpoint
    from ddbench.testing import synthetic_dataset
    from ddbench.train import train_model

    # the page's own test (trains only my-ridge and runs every check)
    sys.path.insert(0, str(plugin / "tests"))
    try:
        import test_contract

        test_contract.test_my_ridge_meets_the_contract()
    finally:
        sys.path.remove(str(plugin / "tests"))
        sys.modules.pop("test_contract", None)
    # ddbench train's code path: seed/preset offered, alpha from the config, checkpoint reloads
    data = synthetic_dataset(n_flights=6, steps=240, horizon=16, seed=1)
    res = train_model("my-ridge", None, out=tmp_path / "ck", dataset=data, config={"alpha": 0.1})
    model = load_checkpoint(res["checkpoint"])
    assert type(model).__module__ == "my_models.ridge" and model.alpha == 0.1
    zero_rmse = float(np.sqrt(np.mean(np.sum(data.val.target[:, 0] ** 2, axis=1))))   # val_rmse_n's norm RMSE
    assert res["val_rmse_n"] < 0.5 * zero_rmse        # the linear residual is learnt
    # the controller, built as a task method builds it, holds a hover without a model
    ctrl = build_controller("pd-comp", params={"kp": 6.0}, has_model=False)
    out = fly(FlightSpec(trajectory="hover", duration=3.0), ctrl, None, [0])
    m = out.metrics[0]
    assert not m["crashed"] and m["rmse_m"] < 0.02, m
