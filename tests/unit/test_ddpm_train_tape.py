"""The U-Net body as one autograd node on reused buffers (ddbench/accel/tape.py).

Its function and gradients against autograd through the eager network, the dropped padding taps,
gradient accumulation into existing ``.grad``, two live graphs, the refused second backward after
a buffer reuse, what it does not cover, and the GroupNorm + Mish kernels against torch."""

from __future__ import annotations

import os
import shutil

import pytest
import torch
import torch.nn.functional as F

from ddbench.accel import tape as TT
from ddbench.accel import train_kernels
from ddbench.models.ddpm.unet import TemporalUnet, used_taps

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
    """Output, ∂x and every parameter's gradient of a loss that weights every output."""
    if zero:
        net.zero_grad(set_to_none=True)
    x = x.clone().requires_grad_(True)
    y = TT.forward(net, x, k, c) if tape else net(x, k, c)
    (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
    return y.detach(), x.grad, {n: p.grad.clone() for n, p in net.named_parameters()}


@pytest.mark.parametrize("horizon,dim_mults,groups", [(16, (1, 2, 4, 8), 8), (8, (1, 2), 8), (32, (1, 2, 4), 4),
                                                      (8, (1, 2, 4, 8), 8)])
def test_tape_equals_autograd_through_the_eager_network(horizon, dim_mults, groups):
    net = _net(horizon, dim_mults, groups)
    x, k, c = _inputs(6, horizon)
    y0, dx0, g0 = _run(net, x, k, c, tape=False)
    y1, dx1, g1 = _run(net, x, k, c, tape=True)
    assert float((y0 - y1).abs().max()) <= 1e-4
    assert float((dx0 - dx1).abs().max()) <= 1e-4 * max(1.0, float(dx0.abs().max()))
    for n in g0:
        assert float((g0[n] - g1[n]).abs().max()) <= 1e-4 * max(1.0, float(g0[n].abs().max())), n
    # the two deepest levels (T <= kernel) run as dense block-Toeplitz products
    plan = next(iter(TT._PLANS[net].values()))
    toep = [op for op in plan.ops if isinstance(op, TT._Toeplitz)]
    assert bool(toep) == (horizon // 2 ** (len(dim_mults) - 1) <= 5)
    assert all(op.x.shape[1] <= op.k for op in toep)
    assert all(op.x.shape[1] > 5 for op in plan.ops if type(op) is TT._Im2colConv and op.s == 1)


def test_dropped_padding_taps_get_zero_gradient():
    """At T = 2 a kernel-5 convolution's outer taps only meet the zero padding (used_taps, the one
    derivation the eager, native and tape paths share): left out of the product, their gradient
    must still be exactly zero, as autograd's."""
    assert used_taps(2, 5, 1, 2) == (1, 4)
    assert used_taps(4, 5, 1, 2) == (0, 5)
    assert used_taps(2, 3, 2, 1) == (1, 3)              # the stride-2 down-sampling at T = 2
    net = _net()
    x, k, c = _inputs(4, 16)
    _, _, grads = _run(net, x, k, c, tape=True)
    deep = grads["mid.0.block1.conv.weight"]
    assert torch.all(deep[:, :, 0] == 0) and torch.all(deep[:, :, 4] == 0)
    assert float(deep[:, :, 1:4].abs().max()) > 0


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
    y1 = TT.forward(net, x1, k1, c1)
    y2 = TT.forward(net, x2, k2, c2)
    w = torch.linspace(-1, 1, y1.numel()).view_as(y1)
    (y2 * w).sum().backward()
    (y1 * w).sum().backward()
    for n, p in net.named_parameters():
        assert torch.allclose(p.grad, ga[n] + gb[n], rtol=1e-5, atol=1e-6), n


def test_second_backward_after_buffer_reuse_is_refused():
    net = _net()
    x, k, c = _inputs(4, 16)
    loss = TT.forward(net, x, k, c).sum()
    loss.backward(retain_graph=True)
    TT.forward(net, x, k, c).sum().backward()           # reuses the plan's buffers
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


def test_what_the_tape_does_not_cover_is_named():
    assert TT.why_unsupported(_net()) is None
    assert "FiLM" in TT.why_unsupported(TemporalUnet(3, 12, 16, 16, (1, 2, 4, 8), film=True))
    net = _net()
    net.mid[0].block1.conv.weight.requires_grad_(False)
    assert "frozen" in TT.why_unsupported(net)


def _gn_mish(x, gamma, beta, term, res, G, dy):
    """The C kernels (dd_gn_mish_fwd/bwd) on (B, T, C): y and (∂x, ∂γ, ∂β, ∂term)."""
    lib = train_kernels.load()
    B, T, C = x.shape
    y, mean, rstd = torch.empty_like(x), torch.empty(B, G), torch.empty(B, G)
    assert lib.dd_gn_mish_fwd(x.data_ptr(), B, T, C, G, gamma.data_ptr(), beta.data_ptr(), 1e-5, term.data_ptr(),
                              C, res.data_ptr(), y.data_ptr(), mean.data_ptr(), rstd.data_ptr()) == 0
    dx, dg, db, dt = torch.empty_like(x), torch.zeros(C), torch.zeros(C), torch.empty(B, C)
    lib.dd_gn_mish_bwd(x.data_ptr(), dy.data_ptr(), B, T, C, G, gamma.data_ptr(), beta.data_ptr(), mean.data_ptr(),
                       rstd.data_ptr(), dx.data_ptr(), dg.data_ptr(), db.data_ptr(), dt.data_ptr(), C)
    return [y, dx, dg, db, dt]


@pytest.mark.parametrize("C,G", [(32, 8), (128, 8), (16, 16), (24, 8), (12, 4)])
def test_groupnorm_mish_kernels_equal_torch(C, G):
    """The vector kernel (C % 16 == 0, C/G a power of two) and the scalar one (the others) against
    torch's GroupNorm + Mish, with the embedding term and the residual, forward and backward."""
    g = torch.Generator().manual_seed(C + G)
    B, T = 5, 4
    x = torch.randn(B, T, C, generator=g) * 3 + 1
    gamma, beta = torch.randn(C, generator=g), torch.randn(C, generator=g)
    term, res, dy = torch.randn(B, C, generator=g), torch.randn(B, T, C, generator=g), torch.randn(B, T, C, generator=g)
    xs, gs, bs, ts = (t.clone().requires_grad_(True) for t in (x, gamma, beta, term))
    y = F.mish(F.group_norm(xs.transpose(1, 2), G, gs, bs, 1e-5).transpose(1, 2)) + ts[:, None, :] + res
    y.backward(dy)
    want = [y.detach(), xs.grad, gs.grad, bs.grad, ts.grad]
    for a, b in zip(_gn_mish(x, gamma, beta, term, res, G, dy), want):
        assert float((a - b).abs().max()) <= 2e-5 * max(1.0, float(b.abs().max()))


def test_threaded_kernels_give_the_same_bits():
    """The C kernels split their batch loops over torch's threads and reduce over samples in order:
    1 and 2 threads give identical GroupNorm + Mish outputs and gradients."""
    lib = train_kernels.load()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 8, 32, generator=g)
    gamma, beta = torch.randn(32, generator=g), torch.randn(32, generator=g)
    term, res, dy = torch.randn(64, 32, generator=g), torch.randn(64, 8, 32, generator=g), torch.randn(64, 8, 32,
                                                                                                        generator=g)
    out = []
    for n in (1, 2):
        lib.dd_train_set_threads(n)
        out.append(_gn_mish(x, gamma, beta, term, res, 8, dy))
    lib.dd_train_set_threads(torch.get_num_threads())
    for a, b in zip(*out):
        assert torch.equal(a, b)
