"""Fast training forward of the temporal U-Net: the function of ``TemporalUnet.forward`` (equal to
float rounding, gradients included; tested), computed in a way that is cheap to differentiate on a CPU.

Why: in a paper-preset training step at batch 256, PyTorch's CPU ``convolution_backward`` for these
thin 1-D convolutions takes ≈ 3.5× its forward, and GroupNorm and Mish run at ≈ 3–5 ns per element
(measured with ``torch.profiler``). Here

* activations stay time-major, (B, T, C), so no transposes are needed between layers;
* every convolution is one matrix product on an explicit im2col, with a hand-written backward
  (taps that only meet the zero padding, as at the U-Net's deepest level, are left out):
  y = [cols | 1]·[W | b]ᵀ,  ∂[W | b] = gᵀ·[cols | 1],  ∂x = col2im(g·W)  (``train.c`` does
  im2col/col2im, PyTorch's GEMM does the products, at ≈ 100–140 GFLOP/s per core here; the bias
  rides in the product as a column of ones, so there is no broadcast copy and no separate sum);
* a convolution with more input than output channels (each up-sampling level's first, 2C → C/2)
  is arranged on the output side instead, Z = x·W_allᵀ, y = b + shift-sum of Z (:class:`_ConvOut`):
  its matrices are k·N wide instead of k·C;
* ConvTranspose1d(kernel 4, stride 2, padding 1) is a kernel-3 convolution to 2·C channels whose
  (B, T, 2C) output is the (B, 2T, C) result (even steps, then odd steps, per row):
  y[2s] = x[s−1]·W₃ + x[s]·W₁,  y[2s+1] = x[s]·W₂ + x[s+1]·W₀;
* GroupNorm followed by Mish — plus the residual block's embedding term or its residual input —
  is one fused C pass forward and one backward (``train.c`` gives the equations);
* every block's embedding term P_blk·Mish(e) + b_blk is one matrix product for all blocks.

For an additive-conditioning network (the default) :func:`forward` runs these same layers as one
autograd node on buffers reused from step to step, with the weight gradients produced straight into
``.grad`` and the two deepest levels (T ≤ kernel) as dense block-Toeplitz products
(:mod:`.train_tape`); FiLM networks keep one autograd node per layer (the classes below), which is
also the reference the tape is tested against (``USE_TAPE = False``).

The C kernels' batch loops run on torch's OpenMP threads (their results do not depend on the
thread count). Weights are the network's own parameters (packed into the im2col order per step, in
C), so the optimiser, EMA, checkpoints and the sampler are unchanged. Without a C compiler (or
``DDBENCH_NATIVE=0``) :func:`available` is False and training uses the eager network. The rest of
a training step (Adam, clipping, EMA) is :mod:`.flat`'s, the collector policy :mod:`ddbench.gcpause`'s; figures are in
``ddbench bench train`` (:func:`.bench.train_bench`) and the README.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ddbench.models.ddpm.unet import POLYPHASE, TemporalUnet
from ddbench.nativebuild import NativeLibrary

SOURCE = Path(__file__).with_name("native") / "train.c"
ABI_VERSION = 11
MAX_CHANNELS = 4096                   # MAXC in train.c

def _setup(lib: ctypes.CDLL) -> None:
    P, I, Fl = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    lib.dd_gn_mish_fwd.argtypes = [P, I, I, I, I, P, P, Fl, P, I, P, P, P, P]
    lib.dd_gn_mish_bwd.argtypes = [P, P, I, I, I, I, P, P, P, P, P, P, P, P, I]
    lib.dd_gn_mish_fwd.restype = lib.dd_gn_mish_bwd.restype = I
    lib.dd_im2col.argtypes = [P, I, I, I, I, I, I, I, P, I]
    lib.dd_col2im.argtypes = [P, I, I, I, I, I, I, I, P, I, I]
    lib.dd_im2col.restype = lib.dd_col2im.restype = None
    lib.dd_wpack.argtypes = [P, I, I, I, I, I, P, P, I]
    lib.dd_wunpack.argtypes = [P, I, I, I, I, I, P, I, P, I]
    lib.dd_wpack.restype = lib.dd_wunpack.restype = None
    lib.dd_shift_sum.argtypes = [P, I, I, I, I, I, P, P]
    lib.dd_shift_spread.argtypes = [P, I, I, I, I, I, P]
    lib.dd_shift_sum.restype = lib.dd_shift_spread.restype = None
    lib.dd_toep_pack.argtypes = [P, I, I, I, I, I, P]
    lib.dd_toep_unpack.argtypes = [P, I, I, I, I, I, P]
    lib.dd_toep_pack.restype = lib.dd_toep_unpack.restype = None
    D, L = ctypes.c_double, ctypes.c_long
    lib.dd_adam_step.argtypes = [P, P, P, P, P, L, D, D, D, D, D, D, D]
    lib.dd_adam_step.restype = D
    lib.dd_train_set_threads.argtypes = [I]
    lib.dd_train_set_threads.restype = None


_LIB = NativeLibrary(SOURCE, "ddtrain", ["-ffp-contract=fast"], "dd_train_abi_version", ABI_VERSION, _setup,
                     optional=["-fopenmp"])
_lib: ctypes.CDLL | None = None        # set by load_library() for the autograd functions below


def load_library(isa: str = "native") -> ctypes.CDLL | None:
    """The training kernels compiled for the instruction-set build ``isa`` (built once into the
    native cache), or None (see :func:`why_not`); the autograd functions below use the last one loaded."""
    global _lib
    _lib = _LIB.get(isa)
    return _lib


def why_not(isa: str = "native") -> str | None:
    """Why :func:`load_library` returned None (None when it loaded or was not tried)."""
    return _LIB.reason(isa)


def available(net: nn.Module, isa: str = "native") -> bool:
    """True when ``net`` is a TemporalUnet this path supports and the kernels are built."""
    if not isinstance(net, TemporalUnet):
        return False
    if any(m.num_channels > MAX_CHANNELS for m in net.modules() if isinstance(m, nn.GroupNorm)):
        return False
    return load_library(isa) is not None


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


class _Conv(torch.autograd.Function):
    """y (B, To, N) = im2col(x; k, s, p) · wmatᵀ + bias, x (B, T, C) contiguous.

    ``weight`` is either a Conv1d weight (N, C, k_full) of which taps lo … hi-1 are used (packed to
    wmat (N, (hi-lo)·C), wmat[o, (j-lo)·C + c] = weight[o, c, j], in C; the gradient of the unused
    taps is zero), or, with ``lo = -1``, an already packed wmat (N, k·C).

    The bias rides in the product: cols get a last column of ones and wmat the bias as its last
    column, so y = cols·[W | b]ᵀ is one GEMM (no broadcast copy of the bias into the output, which
    ``addmm`` makes) and ∂b is the last column of ∂[W | b] = gᵀ·cols (no separate sum)."""

    @staticmethod
    def forward(ctx, x, weight, bias, k: int, s: int, p: int, lo: int):
        B, T, C = x.shape
        To = (T + 2 * p - k) // s + 1
        kc = k * C
        ld = kc + 1
        N = weight.shape[0]
        if lo >= 0:
            wmat = torch.empty(N, ld)
            _lib.dd_wpack(_ptr(weight), N, C, weight.shape[2], lo, lo + k, _ptr(bias), _ptr(wmat), ld)
        else:
            wmat = torch.cat([weight, bias[:, None]], dim=1)
        cols = torch.empty(B * To, ld)
        _lib.dd_im2col(_ptr(x), B, T, C, k, s, p, To, _ptr(cols), ld)
        y = cols.mm(wmat.t())
        ctx.save_for_backward(cols, wmat)
        ctx.dims = (B, T, C, k, s, p, To, lo, weight.shape)
        return y.view(B, To, N)

    @staticmethod
    def backward(ctx, gy):
        cols, wmat = ctx.saved_tensors
        B, T, C, k, s, p, To, lo, wshape = ctx.dims
        kc = k * C
        g = gy.reshape(B * To, -1)
        if not g.is_contiguous():
            g = g.contiguous()
        dx = dw = db = None
        if ctx.needs_input_grad[0]:
            dcols = g.mm(wmat[:, :kc])
            dx = torch.empty(B, T, C)
            _lib.dd_col2im(_ptr(dcols), B, T, C, k, s, p, To, _ptr(dx), kc, 0)
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            dwm = g.t().mm(cols)                                    # (N, k·C + 1): [∂W | ∂b]
            if lo >= 0:
                dw, db = torch.empty(wshape), torch.empty(wshape[0])
                _lib.dd_wunpack(_ptr(dwm), wshape[0], C, wshape[2], lo, lo + k, _ptr(dw), kc + 1, _ptr(db), 0)
            else:
                dw, db = dwm[:, :kc], dwm[:, kc]
        return dx, dw, db, None, None, None, None


class _ConvOut(torch.autograd.Function):
    """The same stride-1 convolution as :class:`_Conv`, arranged on the output side, for layers with
    more input than output channels (the first convolution of each up-sampling level, 2C → C/2):
    Z = x·W_allᵀ (B·T, k·N), y[b, t] = b + Σ_j Z[b, t+j-p, block j] (``dd_shift_sum``).
    Backward: dZ = spread(g) (``dd_shift_spread``), ∂x = dZ·W_all, ∂W_all = dZᵀ·x, ∂b = Σ g.
    The matrices are k·N wide instead of im2col's k·C, and x itself is what backward keeps."""

    @staticmethod
    def forward(ctx, x, weight, bias, lo: int, hi: int, p: int):
        B, T, C = x.shape
        N, k = weight.shape[0], hi - lo
        wall = weight[:, :, lo:hi].permute(2, 0, 1).reshape(k * N, C)     # W_all[j·N + o, c]
        z = x.view(B * T, C).mm(wall.t())
        y = torch.empty(B, T, N)
        _lib.dd_shift_sum(_ptr(z), B, T, N, k, p, _ptr(bias.contiguous()), _ptr(y))
        ctx.save_for_backward(x, wall)
        ctx.dims = (B, T, C, N, k, lo, p, weight.shape)
        return y

    @staticmethod
    def backward(ctx, gy):
        x, wall = ctx.saved_tensors
        B, T, C, N, k, lo, p, wshape = ctx.dims
        g = gy.contiguous()
        dz = torch.empty(B * T, k * N)
        _lib.dd_shift_spread(_ptr(g), B, T, N, k, p, _ptr(dz))
        dx = dw = db = None
        if ctx.needs_input_grad[0]:
            dx = dz.mm(wall).view(B, T, C)
        if ctx.needs_input_grad[1]:
            dwall = dz.t().mm(x.view(B * T, C))                               # (k·N, C)
            dw = torch.zeros(wshape)
            dw[:, :, lo:lo + k] = dwall.view(k, N, C).permute(1, 2, 0)
        if ctx.needs_input_grad[2]:
            db = g.view(B * T, N).sum(0)
        return dx, dw, db, None, None, None


class _GroupNormMish(torch.autograd.Function):
    """y = mish(GroupNorm_G(x)·γ + β) [+ term (B, C) broadcast over T] [+ res (B, T, C)] over x (B, T, C)
    (statistics per sample and group, over T and C/G). ``term`` / ``res`` may be None."""

    @staticmethod
    def forward(ctx, x, gamma, beta, term, res, G: int, eps: float):
        B, T, C = x.shape
        y = torch.empty_like(x)
        mean, rstd = torch.empty(B, G), torch.empty(B, G)
        term = None if term is None else term.contiguous()
        res = None if res is None else res.contiguous()
        if _lib.dd_gn_mish_fwd(_ptr(x), B, T, C, G, _ptr(gamma), _ptr(beta), eps,
                               None if term is None else _ptr(term), C, None if res is None else _ptr(res),
                               _ptr(y), _ptr(mean), _ptr(rstd)):
            raise ValueError(f"GroupNorm: {C} channels in {G} groups is not supported")
        ctx.save_for_backward(x, gamma, beta, mean, rstd)
        ctx.G, ctx.has = G, (term is not None, res is not None)
        return y

    @staticmethod
    def backward(ctx, dy):
        x, gamma, beta, mean, rstd = ctx.saved_tensors
        B, T, C = x.shape
        dy = dy.contiguous()
        dx, dg, db = torch.empty_like(x), torch.zeros(C), torch.zeros(C)
        dterm = torch.empty(B, C) if ctx.has[0] and ctx.needs_input_grad[3] else None
        _lib.dd_gn_mish_bwd(_ptr(x), _ptr(dy), B, T, C, ctx.G, _ptr(gamma), _ptr(beta), _ptr(mean), _ptr(rstd),
                            _ptr(dx), _ptr(dg), _ptr(db), None if dterm is None else _ptr(dterm), C)
        return dx, dg, db, dterm, (dy if ctx.has[1] else None), None, None


def _used_taps(T: int, k: int, s: int, p: int) -> tuple[int, int]:
    """Taps lo … hi-1 of a stride-1 kernel that meet the input of length T for some output; the
    others only ever multiply the zero padding (e.g. taps 0 and 4 of a kernel-5 convolution at
    T = 2). Dropping them changes no number (their gradient is zero) and saves their FLOPs."""
    if s != 1:
        return 0, k
    lo, hi = max(0, p - (T - 1)), min(k, p + T)
    if lo >= hi or (T + 2 * (p - lo) - (hi - lo)) != (T + 2 * p - k):
        return 0, k
    return lo, hi


def _conv(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    W = conv.weight
    N, C, k = W.shape
    s, p = conv.stride[0], conv.padding[0]
    if k == 1 and p == 0 and s == 1:
        return F.linear(x, W.view(N, C), conv.bias)
    lo, hi = _used_taps(x.shape[1], k, s, p)
    bias = conv.bias if conv.bias is not None else W.new_zeros(N)
    if s == 1 and C > N:                     # the narrower arrangement (see _ConvOut)
        return _ConvOut.apply(x.contiguous(), W, bias, lo, hi, p - lo)
    return _Conv.apply(x.contiguous(), W.contiguous(), bias, hi - lo, s, p - lo, lo)


def _conv_transpose(x: torch.Tensor, ct: nn.ConvTranspose1d) -> torch.Tensor:
    """ConvTranspose1d(C, C, 4, stride 2, padding 1) on (B, T, C) -> (B, 2T, C) (see module doc)."""
    W = ct.weight                                        # (C_in, C_out, 4)
    B, T, C = x.shape
    zero = torch.zeros_like(W[:, :, 0].t())
    slots = [[zero, zero, zero], [zero, zero, zero]]
    for r, t, j in POLYPHASE:
        slots[r][t] = W[:, :, j].t()
    wmat = torch.stack([torch.stack(slots[0], dim=1), torch.stack(slots[1], dim=1)]).reshape(2 * W.shape[1], 3 * C)
    y = _Conv.apply(x.contiguous(), wmat, torch.cat([ct.bias, ct.bias]), 3, 1, 1, -1)
    return y.view(B, 2 * T, W.shape[1])


def _block(x: torch.Tensor, cb, term: torch.Tensor | None = None, res: torch.Tensor | None = None) -> torch.Tensor:
    """ConvBlock: mish(GN(conv(x))) [+ term] [+ res], the additions fused into the GroupNorm pass."""
    n = cb.norm
    return _GroupNormMish.apply(_conv(x, cb.conv), n.weight, n.bias, term, res, n.num_groups, float(n.eps))


def _resblock(x: torch.Tensor, blk, term: torch.Tensor) -> torch.Tensor:
    if blk.film:
        h = _block(x, blk.block1)
        h = h * (1.0 + term[:, None, : blk.c_out]) + term[:, None, blk.c_out:]
    else:
        h = _block(x, blk.block1, term=term)
    skip = x if isinstance(blk.skip, nn.Identity) else _conv(x, blk.skip)
    return _block(h, blk.block2, res=skip)


def _check_supported(net: TemporalUnet) -> None:
    for lvl in net.downs:
        d = lvl[2]
        if not isinstance(d, nn.Identity) and (d.kernel_size[0], d.stride[0], d.padding[0]) != (3, 2, 1):
            raise ValueError("train_fast: down-sampling must be Conv1d(kernel 3, stride 2, padding 1)")
    for lvl in net.ups:
        u = lvl[2]
        if (u.kernel_size[0], u.stride[0], u.padding[0], u.output_padding[0]) != (4, 2, 1, 0):
            raise ValueError("train_fast: up-sampling must be ConvTranspose1d(kernel 4, stride 2, padding 1)")


def _emb_terms_cat(net: TemporalUnet, e: torch.Tensor) -> torch.Tensor:
    """Every block's ``blk.emb(e)`` = P_blk·Mish(e) + b_blk, concatenated (B, ΣC_blk) in
    ``net.res_blocks()`` order, as one Mish and one matrix product with the blocks' projections
    stacked (instead of a Mish and a Linear per block)."""
    lins = [blk.emb[1] for blk in net.res_blocks()]
    W = torch.cat([m.weight for m in lins])
    b = torch.cat([m.bias for m in lins])
    return F.linear(F.mish(e), W, b)


def _emb_terms(net: TemporalUnet, e: torch.Tensor) -> list[torch.Tensor]:
    """:func:`_emb_terms_cat`, split per block."""
    sizes = [blk.emb[1].out_features for blk in net.res_blocks()]
    return list(_emb_terms_cat(net, e).split(sizes, dim=1))


#: run the U-Net body as one autograd node on reused buffers (:mod:`.train_tape`) where it applies;
#: False keeps one autograd node per layer (the reference the tape is tested against)
USE_TAPE = True


def forward(net: TemporalUnet, x: torch.Tensor, k: torch.Tensor, c: torch.Tensor, isa: str = "native") -> torch.Tensor:
    """``net(x, k, c)`` computed on the fast path (kernels of the ISA build ``isa``): x (B, T, C_x) ->
    (B, T, C_x), differentiable."""
    if load_library(isa) is None:
        raise RuntimeError(f"train_fast: kernels not available ({why_not(isa)})")
    _check_supported(net)
    _lib.dd_train_set_threads(torch.get_num_threads())      # the batch loops use torch's threads
    e = net.embedding(k, c)
    if USE_TAPE:
        from ddbench.models.ddpm import train_tape  # imports this module
        if train_tape.supports(net):
            return train_tape.body(net, x, _emb_terms_cat(net, e))
    terms = _emb_terms(net, e)
    h = x.contiguous()
    skips = []
    i = 0
    for b1, b2, down in net.downs:
        h = _resblock(_resblock(h, b1, terms[i]), b2, terms[i + 1])
        i += 2
        skips.append(h)
        if not isinstance(down, nn.Identity):
            h = _conv(h, down)
    for blk in net.mid:
        h = _resblock(h, blk, terms[i])
        i += 1
    for b1, b2, up in net.ups:
        h = torch.cat([h, skips.pop()], dim=2)
        h = _resblock(_resblock(h, b1, terms[i]), b2, terms[i + 1])
        i += 2
        h = _conv_transpose(h, up)
    return _conv(_block(h, net.final[0]), net.final[1])
