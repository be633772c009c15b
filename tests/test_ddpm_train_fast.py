"""The fast training path (``train_fast``): the same function and gradients as the eager U-Net,
used by ``fit`` by default, and a clean fallback to eager without a C compiler."""

from __future__ import annotations

import copy
import os
import shutil

import numpy as np
import pytest
import torch

from ddbench.models.ddpm import train_fast as TF
from ddbench.models.ddpm.core import DiffusionCore
from ddbench.models.ddpm.unet import TemporalUnet

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: training uses the eager network (fallback tested below)")


def _perturbed(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Move every weight off its initial value (GroupNorm γ = 1, β = 0 would hide errors in their gradients)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return net


def _grads(net, fn, x, k, c):
    x = x.clone().requires_grad_(True)
    net.zero_grad(set_to_none=True)
    y = fn(x, k, c)
    (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()   # a loss that weights every output
    return y.detach(), x.grad, [p.grad.clone() for p in net.parameters()]


@pytest.mark.parametrize("dim_mults,film,horizon,groups", [((1, 2, 4, 8), False, 16, 8), ((1, 2, 4, 8), True, 16, 8),
                                                           ((1, 2), False, 8, 8), ((1, 2, 4), False, 32, 4)])
def test_fast_training_forward_and_gradients_equal_eager(dim_mults, film, horizon, groups):
    torch.manual_seed(0)
    net = _perturbed(TemporalUnet(3, 12, horizon, 16, dim_mults, film=film, groups=groups))
    B = 12
    x, k, c = torch.randn(B, horizon, 3), torch.randint(0, 20, (B,)), torch.randn(B, 12)
    y0, dx0, g0 = _grads(net, net, x, k, c)
    y1, dx1, g1 = _grads(net, lambda *a: TF.forward(net, *a), x, k, c)
    assert float((y0 - y1).abs().max()) <= 1e-4
    assert float((dx0 - dx1).abs().max() / dx0.abs().max()) <= 1e-4
    for (name, _), a, b in zip(net.named_parameters(), g0, g1):
        assert float((a - b).abs().max()) <= 1e-4 * max(1.0, float(a.abs().max())), name


def test_dropped_padding_taps_get_zero_gradient():
    """At T = 2 a kernel-5 convolution's outer taps only meet the zero padding: left out of the
    product, their gradient must still be exactly zero (as eager's)."""
    assert TF._used_taps(2, 5, 1, 2) == (1, 4)
    assert TF._used_taps(4, 5, 1, 2) == (0, 5)
    net = _perturbed(TemporalUnet(3, 12, 16, 16, (1, 2, 4, 8)))
    x, k, c = torch.randn(4, 16, 3), torch.randint(0, 20, (4,)), torch.randn(4, 12)
    _, _, grads = _grads(net, lambda *a: TF.forward(net, *a), x, k, c)
    deep = dict(zip([n for n, _ in net.named_parameters()], grads))["mid.0.block1.conv.weight"]
    assert torch.all(deep[:, :, 0] == 0) and torch.all(deep[:, :, 4] == 0)
    assert float(deep[:, :, 1:4].abs().max()) > 0


def test_fit_uses_the_fast_path_and_is_reproducible():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(256, 12)).astype(np.float32)
    x = (0.5 * c[:, :3, None].transpose(0, 2, 1) + 0.1 * rng.normal(size=(256, 8, 3))).astype(np.float32)

    def trained():
        core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), seed=3, fast_train=True)
        assert core.train_backend == "native"
        curve = core.fit(c, x, steps=150, batch=64, lr=2e-3, eval_every=30)
        return core, curve

    a, curve = trained()
    b, _ = trained()
    for pa, pb in zip(a.net.parameters(), b.net.parameters()):
        assert torch.equal(pa, pb)                                  # same seed: the same weights
    assert curve[-1]["train_loss"] < 0.8 * curve[0]["train_loss"]   # and it learns
    from ddbench.provenance import provenance

    assert provenance()["native"]["ddpm_training"].startswith("native (native: ")   # and the results record it, with the ISA build
    assert provenance()["native"]["ddpm_training_body"] == "tape"  # the whole-network body (train_tape)


def test_fast_and_eager_training_agree():
    """Same seed, fast vs eager network: the weights after 20 Adam steps agree to float rounding."""
    rng = np.random.default_rng(1)
    c = rng.normal(size=(128, 12)).astype(np.float32)
    x = rng.normal(size=(128, 8, 3)).astype(np.float32)
    cores = [DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), seed=1, fast_train=f) for f in (True, False)]
    for core in cores:
        core.fit(c, x, steps=20, batch=32, lr=1e-3)
    assert cores[0].train_backend == "native" and cores[1].train_backend == "eager"
    diff = max(float((p - q).detach().abs().max()) for p, q in zip(cores[0].net.parameters(), cores[1].net.parameters()))
    assert diff < 1e-4


def test_training_falls_back_to_eager_without_a_compiler(tmp_path, monkeypatch):
    monkeypatch.setattr(TF, "_LIB", copy.copy(TF._LIB))   # a fresh attempt, undone after the test
    TF._LIB.reset()
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("DDBENCH_NATIVE_CACHE", str(tmp_path / "cache"))
    core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), fast_train=True)
    assert core.train_backend == "eager" and "no C compiler" in TF.why_not()
    rng = np.random.default_rng(0)
    curve = core.fit(rng.normal(size=(64, 12)).astype(np.float32), rng.normal(size=(64, 8, 3)).astype(np.float32),
                     steps=3, batch=16, lr=1e-3)
    assert np.isfinite(curve[-1]["train_loss"])


def test_threaded_kernels_give_the_same_bits():
    """The C kernels split their batch loops over torch's threads and reduce over samples in order:
    1 and 2 threads give identical GroupNorm + Mish outputs and gradients."""
    TF.load_library()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 8, 32, generator=g)
    gamma, beta = torch.randn(32, generator=g), torch.randn(32, generator=g)
    term, res, dy = torch.randn(64, 32, generator=g), torch.randn(64, 8, 32, generator=g), torch.randn(64, 8, 32,
                                                                                                        generator=g)
    out = []
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            TF._lib.dd_train_set_threads(n)
            xs, gs, bs, ts = (t.clone().requires_grad_(True) for t in (x, gamma, beta, term))
            y = TF._GroupNormMish.apply(xs, gs, bs, ts, res, 8, 1e-5)
            y.backward(dy)
            out.append([y.detach(), xs.grad, gs.grad, bs.grad, ts.grad])
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*out):
        assert torch.equal(a, b)
