"""The fast DDPM sampler gives the eager network's numbers under the same noise."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from ddbench.models.ddpm.bench import energy_score, paper_core
from ddbench.models.ddpm.core import DiffusionCore

torch.set_num_threads(1)


def _perturbed(core: DiffusionCore, seed: int = 0) -> DiffusionCore:
    """Give every EMA parameter (GroupNorm affine included) non-default values, as after training."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in core.ema.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    core._fast_sampler = None
    return core


@pytest.mark.parametrize("sampler,steps", [("ddpm", None), ("ddim", 4), ("dpmpp", 4), ("ddpm", 5), ("dpmpp", 20)])
@pytest.mark.parametrize("B", [1, 10])
def test_fast_equals_eager_paper_net(sampler, steps, B):
    core = _perturbed(paper_core())
    c = torch.randn(B, 12, generator=torch.Generator().manual_seed(B))
    noise = core.draw(B, sampler, steps, torch.Generator().manual_seed(1))
    eager = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps, fast=False)
    fast = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps, fast=True)
    assert fast.shape == (B, 16, 3)
    assert isinstance(core.fast_sampler().body, torch.jit.ScriptModule)   # no silent fallback
    assert float((fast - eager).abs().max()) <= 1e-4


@pytest.mark.parametrize("kw", [{"film": True}, {"prediction": "x0"}, {"eps_skip": False, "clip": None},
                                {"dim": 16, "dim_mults": (1, 2)}, {"net": "mlp"}])
def test_fast_equals_eager_variants(kw):
    horizon = 64 if kw.get("dim_mults") == (1, 2) else 16
    core = _perturbed(DiffusionCore(12, 3, horizon, **kw))
    c = torch.randn(3, 12, generator=torch.Generator().manual_seed(0))
    noise = core.draw(3, "ddpm", None, torch.Generator().manual_seed(1))
    eager = core.sample_tensor(c, noise=noise, fast=False)
    fast = core.sample_tensor(c, noise=noise, fast=True)
    # without clipping, plain ε-prediction amplifies rounding by 1/sqrt(ᾱ) ≈ 400 at the last step
    tol = 1e-3 if kw.get("eps_skip") is False else 1e-4
    assert float((fast - eager).abs().max()) <= tol


def test_fast_path_follows_weight_updates_and_pickles():
    core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2))
    c = torch.randn(2, 12)
    noise = core.draw(2, "ddim", 3, torch.Generator().manual_seed(0))
    before = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3, fast=True)
    rng = np.random.default_rng(0)
    core.fit(rng.normal(size=(64, 12)), rng.normal(size=(64, 8, 3)), steps=3, batch=16, lr=1e-2)
    after = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3, fast=True)
    eager = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3, fast=False)
    assert float((after - before).abs().max()) > 1e-4       # the cached fast net was rebuilt
    assert float((after - eager).abs().max()) <= 1e-4
    clone = pickle.loads(pickle.dumps(core))
    np.testing.assert_allclose(clone.sample_tensor(c, noise=noise, sampler="ddim", steps=3).numpy(),
                               after.numpy(), atol=1e-5)


def test_energy_score_prefers_the_true_distribution():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(400, 3))
    good = rng.normal(size=(400, 16, 3))
    biased = good + 1.0
    assert energy_score(good, y) < energy_score(biased, y)
    # for a point mass the energy score reduces to the mean Euclidean error
    point = np.repeat(np.zeros((400, 1, 3)), 2, axis=1)
    assert energy_score(point, y) == pytest.approx(np.linalg.norm(y, axis=1).mean())
