"""The U-Net body as one autograd node on reused buffers (ddbench/models/ddpm/train_tape.py).

Its function and gradients against the per-layer fast path and eager (the eager comparison of the
default path is also in test_ddpm_train_fast.py), gradient accumulation into existing ``.grad``,
two live graphs, the refused second backward after a buffer reuse, and both GroupNorm kernels."""

from __future__ import annotations

import os
import shutil

import pytest
import torch
import torch.nn.functional as F

from ddbench.models.ddpm import train_fast as TF
from ddbench.models.ddpm import train_tape as TT
from ddbench.models.ddpm.unet import TemporalUnet

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: training uses the eager network")


def _net(horizon=16, dim_mults=(1, 2, 4, 8), groups=8, seed=0):
    torch.manual_seed(seed)
    net = TemporalUnet(3, 12, horizon, 16, dim_mults, groups=groups)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():                  # off the initial γ = 1, β = 0, which would hide their errors
        for p in net.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return net


def _inputs(B, horizon, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, horizon, 3, generator=g), torch.randint(0, 20, (B,), generator=g),
            torch.randn(B, 12, generator=g))


def _run(net, x, k, c, tape: bool, zero=True):
    old = TF.USE_TAPE
    TF.USE_TAPE = tape
    try:
        if zero:
            net.zero_grad(set_to_none=True)
        x = x.clone().requires_grad_(True)
        y = TF.forward(net, x, k, c)
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
    finally:
        TF.USE_TAPE = old
    return y.detach(), x.grad, {n: p.grad.clone() for n, p in net.named_parameters()}


@pytest.mark.parametrize("horizon,dim_mults,groups", [(16, (1, 2, 4, 8), 8), (8, (1, 2), 8), (32, (1, 2, 4), 4)])
def test_tape_equals_the_per_layer_path(horizon, dim_mults, groups):
    net = _net(horizon, dim_mults, groups)
    x, k, c = _inputs(6, horizon)
    y0, dx0, g0 = _run(net, x, k, c, tape=False)
    y1, dx1, g1 = _run(net, x, k, c, tape=True)
    assert float((y0 - y1).abs().max()) <= 1e-5
    assert float((dx0 - dx1).abs().max()) <= 1e-5 * max(1.0, float(dx0.abs().max()))
    for n in g0:
        assert float((g0[n] - g1[n]).abs().max()) <= 1e-5 * max(1.0, float(g0[n].abs().max())), n
    # the two deepest levels (T <= kernel) run as dense block-Toeplitz products
    plan = next(iter(TT._PLANS[net].values()))
    toep = [op for op in plan.ops if isinstance(op, TT._Toeplitz)]
    assert bool(toep) == (horizon // 2 ** (len(dim_mults) - 1) <= 5)
    assert all(op.x.shape[1] <= op.k for op in toep)
    assert all(op.x.shape[1] > 5 for op in plan.ops if type(op) is TT._Im2colConv and op.s == 1)


def test_tape_gradients_add_to_existing_grads():
    """Like autograd, a backward adds to .grad (it does not overwrite it): two identical backwards
    give twice one (to rounding: a GEMM that accumulates into .grad adds its partial products one by one)."""
    net = _net()
    x, k, c = _inputs(4, 16)
    _, _, once = _run(net, x, k, c, tape=True)
    _run(net, x, k, c, tape=True, zero=False)
    for n, p in net.named_parameters():
        assert torch.allclose(p.grad, 2 * once[n], rtol=1e-5, atol=1e-7), n


def test_two_live_graphs_keep_their_own_buffers():
    """A second forward before the first backward gets a fresh plan: both backwards stay right."""
    net = _net()
    (x1, k1, c1), (x2, k2, c2) = _inputs(4, 16, seed=1), _inputs(4, 16, seed=2)
    _, _, ga = _run(net, x1, k1, c1, tape=True)
    _, _, gb = _run(net, x2, k2, c2, tape=True)
    net.zero_grad(set_to_none=True)
    y1 = TF.forward(net, x1, k1, c1)
    y2 = TF.forward(net, x2, k2, c2)
    w = torch.linspace(-1, 1, y1.numel()).view_as(y1)
    (y2 * w).sum().backward()
    (y1 * w).sum().backward()
    for n, p in net.named_parameters():
        assert torch.allclose(p.grad, ga[n] + gb[n], rtol=1e-5, atol=1e-6), n


def test_second_backward_after_buffer_reuse_is_refused():
    net = _net()
    x, k, c = _inputs(4, 16)
    loss = TF.forward(net, x, k, c).sum()
    loss.backward(retain_graph=True)
    TF.forward(net, x, k, c).sum().backward()           # reuses the plan's buffers
    with pytest.raises(RuntimeError, match="reused by a later forward"):
        loss.backward()


def test_plans_do_not_keep_a_network_alive():
    import gc
    import weakref

    net = _net()
    x, k, c = _inputs(4, 16)
    _run(net, x, k, c, tape=True)
    assert net in TT._PLANS
    ref = weakref.ref(net)
    del net
    gc.collect()
    assert ref() is None


def test_film_and_frozen_networks_keep_the_per_layer_path():
    assert TT.supports(_net())
    assert not TT.supports(TemporalUnet(3, 12, 16, 16, (1, 2, 4, 8), film=True))
    net = _net()
    net.mid[0].block1.conv.weight.requires_grad_(False)
    assert not TT.supports(net)


@pytest.mark.parametrize("C,G", [(32, 8), (128, 8), (16, 16), (24, 8), (12, 4)])
def test_groupnorm_mish_kernels_equal_torch(C, G):
    """The vector kernel (C % 16 == 0, C/G a power of two) and the scalar one (the others) against
    torch's GroupNorm + Mish, with the embedding term and the residual, forward and backward."""
    g = torch.Generator().manual_seed(C + G)
    B, T = 5, 4
    x = torch.randn(B, T, C, generator=g) * 3 + 1
    gamma, beta = torch.randn(C, generator=g), torch.randn(C, generator=g)
    term, res, dy = torch.randn(B, C, generator=g), torch.randn(B, T, C, generator=g), torch.randn(B, T, C, generator=g)
    TF.load_library()
    outs = []
    for fast in (True, False):
        xs, gs, bs, ts = (t.clone().requires_grad_(True) for t in (x, gamma, beta, term))
        if fast:
            y = TF._GroupNormMish.apply(xs, gs, bs, ts, res, G, 1e-5)
        else:
            h = F.group_norm(xs.transpose(1, 2), G, gs, bs, 1e-5).transpose(1, 2)
            y = F.mish(h) + ts[:, None, :] + res
        y.backward(dy)
        outs.append([y.detach(), xs.grad, gs.grad, bs.grad, ts.grad])
    for a, b in zip(*outs):
        assert float((a - b).abs().max()) <= 2e-5 * max(1.0, float(b.abs().max()))
