"""Data-parallel DDPM training (``DiffusionCore.fit(workers=2)``): reproducible, resumable, and it learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ddbench.errors import UserError
from ddbench.models.ddpm.core import DiffusionCore

torch.set_num_threads(1)


def _data(n: int = 512, seed: int = 0):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n, 12)).astype(np.float32)
    x = np.repeat(c[:, :3, None], 8, axis=2).transpose(0, 2, 1).astype(np.float32)   # learnable: x = c[:3]
    return c, x + 0.1 * rng.normal(size=x.shape).astype(np.float32)


def _core() -> DiffusionCore:
    return DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2))


def _weights(core: DiffusionCore) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in core.ema.parameters()])


def test_two_workers_are_reproducible_resumable_and_learn(tmp_path):
    c, x = _data()
    kw = {"steps": 24, "batch": 32, "lr": 2e-3, "eval_every": 8}
    a, b = _core(), _core()
    curve_a = a.fit(c, x, workers=2, **kw)
    b.fit(c, x, workers=2, **kw)
    assert torch.equal(_weights(a), _weights(b))                 # same seed, same W: the same model
    assert curve_a[-1]["train_loss"] < curve_a[0]["train_loss"]   # it learns
    # killed after step 12 (a checkpoint), resumed: the uninterrupted run's weights exactly
    ck = tmp_path / "state.pt"
    first = _core()
    first.fit(c, x, workers=2, checkpoint_every=12, checkpoint_path=ck, **{**kw, "steps": 12})
    resumed = _core()
    resumed.fit(c, x, workers=2, checkpoint_every=12, checkpoint_path=ck, resume=True, **kw)
    assert torch.equal(_weights(resumed), _weights(a))
    # and the data-parallel gradient is the full batch's: one worker at the same seed differs only
    # in which windows were drawn, so the losses stay alike
    single = _core().fit(c, x, workers=1, **kw)
    assert abs(single[-1]["train_loss"] - curve_a[-1]["train_loss"]) < 0.5 * curve_a[0]["train_loss"]


def test_workers_must_divide_the_batch():
    c, x = _data(64)
    with pytest.raises(UserError, match="divide the batch"):
        _core().fit(c, x, steps=1, batch=33, lr=1e-3, workers=2)
