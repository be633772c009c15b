"""The DDPM's explicit backend (ddbench/accel/backend.py): chosen once at construction, recorded in
provenance, a fallback warned once with its reason, ``native`` refused when it cannot run, and the
two backends giving the same samples and the same training curve."""

from __future__ import annotations

import copy
import json
import os
import shutil
import warnings

import numpy as np
import pytest
import torch

from ddbench.accel import backend as B
from ddbench.accel import native_unet, train_kernels
from ddbench.errors import UserError
from ddbench.models.ddpm.core import DiffusionCore

torch.set_num_threads(1)
native_only = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                 reason="no C compiler: only the fallback can be tested")


@pytest.fixture
def no_compiler(tmp_path, monkeypatch):
    """Both libraries as on a machine without a C compiler (a fresh attempt, undone after the test)."""
    monkeypatch.setattr(native_unet, "_LIB", copy.copy(native_unet._LIB))
    monkeypatch.setattr(train_kernels, "LIBRARY", copy.copy(train_kernels.LIBRARY))
    native_unet._LIB.reset()
    train_kernels.LIBRARY.reset()
    monkeypatch.setattr(B, "_warned", set())
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("DDBENCH_NATIVE_CACHE", str(tmp_path / "cache"))


def _data(n=128, horizon=8, seed=1):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n, 12)).astype(np.float32)
    x = (0.5 * c[:, None, :3] + 0.1 * rng.normal(size=(n, horizon, 3))).astype(np.float32)
    return c, x


def test_forced_fallback_warns_once_with_its_reason_and_samples_eager(no_compiler):
    with pytest.warns(RuntimeWarning) as rec:
        core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2))
    msgs = [str(w.message) for w in rec]
    assert len(msgs) == 2 and all("no C compiler" in m and "\n" not in m for m in msgs)
    assert {m.split(":")[1].split()[0] for m in msgs} == {"sampler", "training"}
    assert core.backend.parts == {"sampler": "eager", "training": "eager"}
    assert "no C compiler" in core.backend.record()["fallback"]["sampler"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")                      # the same reason again: no second warning
        again = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2))
        c = torch.randn(2, 12)
        noise = again.draw(2, "ddpm", None, torch.Generator().manual_seed(0))
        assert torch.isfinite(again.sample_tensor(c, noise=noise)).all()
    with pytest.raises(UserError, match="backend 'native' requested.*sampler.*no C compiler"):
        DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), backend="native")
    with pytest.raises(UserError, match="must be one of native, eager, auto"):
        DiffusionCore(12, 3, 8, backend="fast")


def test_eager_backend_builds_nothing(no_compiler):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), backend="eager")
    assert core.backend.record() == {"requested": "eager", "backend": "eager", "sampler": "eager",
                                     "training": "eager"}
    assert not native_unet._LIB.tried and not train_kernels.LIBRARY.tried


@native_only
def test_native_and_eager_models_draw_the_same_samples():
    from ddbench.data.dataset import Normaliser
    from ddbench.models.ddpm.model import DDPMResidualModel
    from ddbench.types import Context

    models = [DDPMResidualModel(horizon=8, preset="tiny", backend=b, seed=3) for b in ("native", "eager")]
    with torch.no_grad():
        for p in models[0].core.ema.parameters():               # off the initial weights, as after training
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    models[1].core.load_state_dict(models[0].core.state_dict())
    norm = Normaliser(np.zeros(12), np.ones(12), np.array([0, 0, 15.0]), np.ones(3))
    for m in models:
        m.norm = norm
    assert models[0].backend.name == "native" and models[1].backend.name == "eager"
    ctx = Context(cond=np.random.default_rng(0).normal(size=(4, 12)))
    draws = [m.sample(ctx, 3, np.random.default_rng(7)) for m in models]
    assert draws[0].shape == (4, 3, 8, 3)
    assert float(np.abs(draws[0] - draws[1]).max()) <= 1e-4


def trained_on_both_backends():
    """The same small net trained 30 Adam steps (lr 1e-3) natively and eagerly: [(core, curve)] for
    native, eager (also run on emulated AArch64 by `ddbench bench aarch64-emulated`)."""
    c, x = _data()
    cores = [DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), seed=1, backend=b) for b in ("native", "eager")]
    return [(core, core.fit(c, x, steps=30, batch=32, lr=1e-3, eval_every=5)) for core in cores]


@native_only
def test_native_and_eager_training_give_the_same_curve():
    cores, curves = zip(*trained_on_both_backends())
    assert cores[0].backend.runs("training") == "native" and cores[1].backend.runs("training") == "eager"
    la, lb = (np.array([r["train_loss"] for r in cv]) for cv in curves)
    assert len(la) == 6 and la[-1] < la[0]                       # it learns ...
    np.testing.assert_allclose(la, lb, rtol=1e-4)                # ... the same way on both backends
    # the weights: Adam divides by sqrt(v), so rounding in a near-zero gradient can move a weight by up
    # to lr per step; after 30 steps they agree to less than half a step (lr = 1e-3). Eager PyTorch
    # alone moves that weight by 3.7e-4 between x86-64 and AArch64 (results/benchmarks/aarch64-emulated.json)
    diff = max(float((p - q).detach().abs().max()) for p, q in zip(cores[0].net.parameters(),
                                                                   cores[1].net.parameters()))
    assert diff < 0.5e-3


@native_only
def test_backend_is_recorded_in_the_checkpoint_provenance(tmp_path):
    from ddbench.testing import synthetic_logs
    from ddbench.train import train_model

    data = tmp_path / "data"
    for i, log in enumerate(synthetic_logs(n_flights=3, steps=120, seed=0)):
        log.save(data / f"f{i}.parquet")
    res = train_model("ddpm", data, "tiny", out=tmp_path / "ck", horizon=8, device="cpu",
                      config={"steps": 4, "eval_every": 4, "val_rows": 8})
    prov = json.loads((tmp_path / "ck" / "model.json").read_text())["provenance"]
    assert prov["backend"] == res["backend"]
    assert {k: prov["backend"][k] for k in ("requested", "backend", "sampler", "training", "isa")} == {
        "requested": "auto", "backend": "native", "sampler": "native", "training": "native", "isa": "native"}
    assert prov["backend"]["isa_flags"] == "-march=native" and prov["backend"]["cpu"]   # the build that ran
    from ddbench.models.checkpoint import load_checkpoint
    from ddbench.provenance import backend_of

    assert backend_of(load_checkpoint(tmp_path / "ck", backend="eager"))["backend"] == "eager"   # --backend


def test_legacy_fast_keys_map_onto_the_backend():
    from ddbench.models.ddpm.presets import resolve

    assert resolve("tiny", {"fast": False})["backend"] == "eager"
    assert resolve("tiny", {"fast_train": True})["backend"] == "auto"
    assert "fast" not in resolve("tiny", {"fast": True})
    with pytest.raises(UserError, match="'backend' must be native, eager or auto"):
        resolve("tiny", {"backend": "gpu"})


def test_cli_native_unavailable_is_a_one_line_error(no_compiler, capsys):
    from ddbench.cli import _backend_override, main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "sampler", "--backend", "native"])
    assert exc.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "backend 'native' requested" in lines[0] and "no C compiler" in lines[0]
    assert _backend_override("ddpm", "eager") == {"backend": "eager"}
    assert _backend_override("gp", "auto") == {}
    with pytest.raises(UserError, match="model 'gp' has no native backend"):
        _backend_override("gp", "native")
