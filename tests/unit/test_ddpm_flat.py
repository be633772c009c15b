"""Adam + clipping + EMA on flat buffers (ddbench/accel/flat.py) is torch's Adam, clip_grad_norm_ and EMA,
keeps torch's optimiser state format, and training leaves the garbage collector as it found it."""

from __future__ import annotations

import copy
import gc

import numpy as np
import pytest
import torch
from torch import nn

from ddbench.accel import flat as FL
from ddbench.accel import train_kernels
from ddbench.models.ddpm.core import DiffusionCore


def _net(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(7, 33), nn.Mish(), nn.Linear(33, 5))


def _grads(net, k):
    g = torch.Generator().manual_seed(100 + k)
    for p in net.parameters():
        p.grad = torch.randn(p.shape, generator=g) * (3.0 if k % 2 else 0.01)   # clipped, then not


def _reference_steps(net, ema, steps, lr=1e-2, clip=1.0, start=0, opt=None):
    opt = opt or torch.optim.Adam(net.parameters(), lr=lr)
    for k in range(start, start + steps):
        _grads(net, k)
        torch.nn.utils.clip_grad_norm_(net.parameters(), clip)
        opt.step()
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), net.parameters()):
                pe.lerp_(p, 0.1)
    return opt


def _flat_steps(net, ema, steps, lr=1e-2, clip=1.0, start=0, opt=None, kernels=None):
    opt = opt or FL.FlatAdam(net.parameters(), lr=lr, kernels=kernels)
    ema_flat = FL.flatten_(list(ema.parameters()))
    for k in range(start, start + steps):
        opt.zero_grad()
        g = torch.Generator().manual_seed(100 + k)
        for p in net.parameters():
            p.grad.copy_(torch.randn(p.shape, generator=g) * (3.0 if k % 2 else 0.01))
        opt.step(clip, (ema_flat, 0.1))
    return opt


@pytest.mark.parametrize("native", [True, False])
def test_flat_adam_equals_torch_adam_with_clipping_and_ema(native):
    kernels = train_kernels.load() if native else None             # else torch's fused kernel
    if native and kernels is None:
        pytest.skip("training kernels not built")
    a, b = _net(), _net()
    ea, eb = copy.deepcopy(a), copy.deepcopy(b)
    _reference_steps(a, ea, 12)
    _flat_steps(b, eb, 12, kernels=kernels)
    for x, y in zip(list(a.parameters()) + list(ea.parameters()), list(b.parameters()) + list(eb.parameters())):
        assert torch.allclose(x, y, rtol=1e-5, atol=1e-6)


def test_optimiser_state_round_trips_through_torch_adam():
    a, b = _net(), _net()
    ea, eb = copy.deepcopy(a), copy.deepcopy(b)
    ref = _reference_steps(a, ea, 3)
    fl = FL.FlatAdam(b.parameters(), lr=1e-2)
    with torch.no_grad():
        for x, y in zip(b.parameters(), a.parameters()):
            x.copy_(y)
        for x, y in zip(eb.parameters(), ea.parameters()):
            x.copy_(y)
    fl.load_state_dict(ref.state_dict())                          # torch's format in ...
    _reference_steps(a, ea, 3, start=3, opt=ref)
    _flat_steps(b, eb, 3, start=3, opt=fl)
    for x, y in zip(a.parameters(), b.parameters()):
        assert torch.allclose(x, y, rtol=1e-5, atol=1e-6)
    back = torch.optim.Adam(_net().parameters(), lr=1e-2)
    back.load_state_dict(fl.state_dict())                         # ... and out
    assert float(back.state_dict()["state"][0]["step"]) == 6.0
    with pytest.raises(ValueError, match="parameters"):
        FL.FlatAdam(nn.Linear(2, 2).parameters(), lr=1e-3).load_state_dict(fl.state_dict())


def test_native_adam_step_does_not_depend_on_the_thread_count():
    lib = train_kernels.load()
    if lib is None:
        pytest.skip("training kernels not built")
    rng = np.random.default_rng(0)
    n = 100_003
    base = [torch.from_numpy(rng.normal(size=n).astype(np.float32)) for _ in range(5)]
    base[3] = base[3].abs()                                      # v >= 0
    outs = []
    for threads in (1, 2):
        th, g, m, v, e = (t.clone() for t in base)
        lib.dd_train_set_threads(threads)
        norm = lib.dd_adam_step(th.data_ptr(), g.data_ptr(), m.data_ptr(), v.data_ptr(), e.data_ptr(), n, 1.0,
                                1e-3, 0.9, 0.999, 1e-8, 7.0, 0.05)
        outs.append((norm, th, m, v, e))
    lib.dd_train_set_threads(1)
    assert outs[0][0] == outs[1][0] == pytest.approx(float(torch.linalg.vector_norm(base[1].double())))
    for x, y in zip(outs[0][1:], outs[1][1:]):
        assert torch.equal(x, y)


@pytest.mark.parametrize("enabled", [True, False])
def test_fit_restores_the_garbage_collector(enabled):
    core = DiffusionCore(cond_dim=4, x_dim=3, horizon=4, dim=16, dim_mults=(1, 2), seed=0)
    rng = np.random.default_rng(0)
    c, x = rng.normal(size=(64, 4)).astype(np.float32), rng.normal(size=(64, 4, 3)).astype(np.float32)
    (gc.enable if enabled else gc.disable)()
    try:
        core.fit(c, x, steps=3, batch=16, lr=1e-3)
        assert gc.isenabled() is enabled
    finally:
        gc.enable()
