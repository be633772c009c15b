"""Denoiser networks: the temporal U-Net (Janner et al. 2022, as in DroneDiffusion §II) and a small MLP.

Both map (x_k, k, c) -> network output of the same shape as x (ε̂ or x̂0, see ``prediction``):

* x: (B, T, C) noisy residual sequence in normalised units, T the horizon, C = 3 channels;
* k: (B,) integer diffusion index in 0 … K-1;
* c: (B, cond_dim) normalised condition (ζ, u_prev).

Embeddings (paper: "separate 2-layer MLPs with 64 hidden units and Mish", 16-dim output):

    e_t = W2·Mish(W1·PE(k) + b1) + b2,   PE = sinusoidal position embedding (16)
    e_c = V2·Mish(V1·c + a1) + a2
    e   = e_t + e_c                      (paper, default)  |  e = [e_t, e_c]   (``film=True``)

Residual block (two temporal convolutions, kernel 5, each followed by GroupNorm(8) and Mish):
(GroupNorm normalises over time *and* the channels of a group: with one channel per group it erases
anything constant over the horizon — including the condition term — so small nets need fewer groups.)

    h = Mish(GN(Conv(x)));  h = h + P·Mish(e)            (additive, default)
                            h = (1 + γ)·h + β, [γ, β] = P·Mish(e)   (FiLM, per channel)
    y = Mish(GN(Conv(h))) + R·x          (R a 1×1 conv when the channel count changes)

U-Net: channels dim·(1, 2, 4, 8); on the way down two residual blocks per level and a stride-2
convolution after every level but the last, two blocks in the middle, the mirror image with skip
concatenation on the way up (transposed convolutions), then Conv-GN-Mish and a 1×1 conv to C.
The horizon must therefore be divisible by 2^(len(dim_mults) - 1).

The network is defined once, as the list of operations :meth:`TemporalUnet.program` yields for a
horizon T (:class:`Conv` with the taps it uses, :class:`GNMish` with its embedding term or residual,
:class:`Cat`, :class:`UpConv`), over numbered activations. The eager forward interprets that list;
the native program builder and the training tape (:mod:`ddbench.accel`) translate it, so a change
to the network is made here and nowhere else.
"""

from __future__ import annotations

import itertools
import math
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ddbench.errors import UserError

EMB_DIM = 16
EMB_HIDDEN = 64


#: The up-sampling ConvTranspose1d(kernel 4, stride 2, padding 1) as a kernel-3 convolution to 2·C_out channels:
#: (output row block: 0 even steps, 1 odd steps; kernel-3 tap; ConvTranspose tap), i.e.
#: y[2s] = x[s−1]·W₃ + x[s]·W₁, y[2s+1] = x[s]·W₂ + x[s+1]·W₀; the other two (block, tap) pairs are zero
POLYPHASE = ((0, 0, 3), (0, 1, 1), (1, 1, 2), (1, 2, 0))


def check_horizon(horizon: int, dim_mults: tuple) -> None:
    """Raise UserError unless the U-Net's down/up path fits ``horizon`` exactly."""
    n_down = len(dim_mults) - 1
    if horizon < 1 or horizon % (2 ** n_down):
        raise UserError(f"ddpm: horizon {horizon} must be a positive multiple of 2^{n_down} = {2 ** n_down} "
                        f"for a U-Net with dim_mults {tuple(dim_mults)} ({n_down} down-samplings)")


def used_taps(T: int, k: int, s: int, p: int) -> tuple[int, int]:
    """Taps lo … hi-1 of a kernel-k, stride-s, padding-p convolution over an input of length T that
    meet the input for some output; the others only ever multiply the zero padding (taps 0 and 4 of
    a kernel-5 convolution at T = 2). Restricting the kernel to them (padding p − lo) changes no
    number. (0, k) when the restricted windows would not fit the padded input."""
    To = (T + 2 * p - k) // s + 1
    used = [j for j in range(k) if any(0 <= t * s + j - p < T for t in range(To))]
    lo, hi = used[0], used[-1] + 1
    if lo <= p and (To - 1) * s + (hi - lo) <= T + 2 * (p - lo):
        return lo, hi
    return 0, k


@dataclass(frozen=True)
class Conv:
    """a[y] = conv(a[x]), a Conv1d over length T (stride 1 or 2, or 1×1), of which taps lo … hi-1 meet
    the input (:func:`used_taps`)."""

    x: int
    y: int
    conv: nn.Conv1d
    T: int
    lo: int
    hi: int

    @property
    def T_out(self) -> int:
        k, s, p = self.conv.kernel_size[0], self.conv.stride[0], self.conv.padding[0]
        return (self.T + 2 * p - k) // s + 1


@dataclass(frozen=True)
class GNMish:
    """a[y] = Mish(GroupNorm(a[x])) then, with ``block`` (its index in :meth:`TemporalUnet.res_blocks`),
    + that block's term (additive) or ·(1 + γ) + β (``film``); with ``res`` + a[res]."""

    x: int
    y: int
    norm: nn.GroupNorm
    T: int
    block: int | None = None
    film: bool = False
    res: int | None = None


@dataclass(frozen=True)
class Cat:
    """a[y] = [a[a0], a[a1]] along channels (the skip connection of an up-sampling level)."""

    a0: int
    a1: int
    y: int
    T: int


@dataclass(frozen=True)
class UpConv:
    """a[y] = ConvTranspose1d(kernel 4, stride 2, padding 1)(a[x]): T -> 2T. As a kernel-3
    convolution to 2·C_out channels (``POLYPHASE``), taps lo … hi-1 of which meet the input."""

    x: int
    y: int
    conv: nn.ConvTranspose1d
    T: int
    lo: int
    hi: int


@dataclass(frozen=True)
class Program:
    """The U-Net body for horizon T: ``ops`` over activations 0 … n-1 (0 the input x, ``out`` the
    output); ``term_offsets[i]`` is block i's slice start in the concatenated terms (``n_terms`` wide)."""

    ops: tuple
    n: int
    out: int
    term_offsets: tuple[int, ...]
    n_terms: int


#: network -> {T: Program}; weak, so that a network's programs go with it
_PROGRAMS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class SinusoidalPosEmb(nn.Module):
    """PE(k)_i = sin(k·ω_i) for i < d/2, cos(k·ω_{i-d/2}) otherwise, ω_i = 10000^(-i/(d/2-1))."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(torch.arange(half) * (-math.log(10000.0) / (half - 1))),
                             persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        a = k.float()[:, None] * self.freqs[None]
        return torch.cat([a.sin(), a.cos()], dim=-1)


def mlp2(d_in: int, d_out: int = EMB_DIM, hidden: int = EMB_HIDDEN) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.Mish(), nn.Linear(hidden, d_out))


class Embedding(nn.Module):
    """e(k, c): time MLP over the sinusoidal embedding plus the condition MLP (summed or stacked)."""

    def __init__(self, cond_dim: int, film: bool):
        super().__init__()
        self.film = film
        self.time = nn.Sequential(SinusoidalPosEmb(EMB_DIM), mlp2(EMB_DIM))
        self.cond = mlp2(cond_dim)
        self.dim = 2 * EMB_DIM if film else EMB_DIM

    def combine(self, e_t: torch.Tensor, e_c: torch.Tensor) -> torch.Tensor:
        return torch.cat([e_t, e_c], dim=-1) if self.film else e_t + e_c

    def forward(self, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.combine(self.time(k), self.cond(c))


def _groups(channels: int, n_groups: int = 8) -> int:
    if n_groups < 1:
        raise UserError(f"ddpm: groups must be >= 1 (got {n_groups})")
    g = min(n_groups, channels)
    if channels % g:
        raise UserError(f"ddpm: channel count {channels} is not divisible by GroupNorm groups {g}; "
                        f"choose dim as a multiple of groups")
    return g


class ConvBlock(nn.Module):
    """Mish(GroupNorm(Conv1d(x))), kernel 5, 'same' padding. x: (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 5, groups: int = 8):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(_groups(c_out, groups), c_out)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    """Residual temporal block conditioned on the embedding e (additive or FiLM, see module doc)."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, film: bool, kernel: int = 5, groups: int = 8):
        super().__init__()
        self.film = film
        self.c_out = c_out
        self.block1 = ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = ConvBlock(c_out, c_out, kernel, groups)
        self.emb = nn.Sequential(nn.Mish(), nn.Linear(emb_dim, 2 * c_out if film else c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    @property
    def term_width(self) -> int:
        """Width of the block's embedding term P·Mish(e) + b: C_out additive, 2·C_out FiLM."""
        return self.emb[1].out_features


class TemporalUnet(nn.Module):
    """Conditional temporal U-Net denoiser; outputs the x channels only."""

    def __init__(self, x_dim: int, cond_dim: int, horizon: int, dim: int = 16, dim_mults: tuple = (1, 2, 4, 8),
                 film: bool = False, kernel: int = 5, groups: int = 8):
        super().__init__()
        check_horizon(horizon, dim_mults)
        k = {"kernel": kernel, "groups": groups}
        self.embedding = Embedding(cond_dim, film)
        E = self.embedding.dim
        dims = [x_dim] + [dim * m for m in dim_mults]
        in_out = list(itertools.pairwise(dims))
        self.downs = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.downs.append(nn.ModuleList([ResBlock(a, b, E, film, **k), ResBlock(b, b, E, film, **k),
                                             nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        mid = dims[-1]
        self.mid = nn.ModuleList([ResBlock(mid, mid, E, film, **k), ResBlock(mid, mid, E, film, **k)])
        self.ups = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            self.ups.append(nn.ModuleList([ResBlock(2 * b, a, E, film, **k), ResBlock(a, a, E, film, **k),
                                           nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(ConvBlock(dim, dim, **k), nn.Conv1d(dim, x_dim, 1))

    def res_blocks(self) -> list[ResBlock]:
        """Every residual block in evaluation order (down, mid, up)."""
        out = []
        for lvl in self.downs:
            out += [lvl[0], lvl[1]]
        out += list(self.mid)
        for lvl in self.ups:
            out += [lvl[0], lvl[1]]
        return out

    def term_projection(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every block's projection stacked: (W (n_terms, E), b (n_terms,)) in ``res_blocks`` order."""
        lins = [blk.emb[1] for blk in self.res_blocks()]
        return torch.cat([m.weight for m in lins]), torch.cat([m.bias for m in lins])

    def emb_terms(self, e: torch.Tensor) -> torch.Tensor:
        """(B, n_terms): every block's P·Mish(e) + b, concatenated, as one matrix product."""
        W, b = self.term_projection()
        return F.linear(F.mish(e), W, b)

    def program(self, T: int) -> Program:
        """The body's operations for horizon T (see the module doc); the one definition of the topology
        (built once per network and T)."""
        cache = _PROGRAMS.setdefault(self, {})
        if T not in cache:
            cache[T] = self._program(T)
        return cache[T]

    def _program(self, T: int) -> Program:
        ops: list = []
        n = 1
        blocks = self.res_blocks()
        offsets = list(itertools.accumulate([0] + [b.term_width for b in blocks]))
        bi = 0

        def new() -> int:
            nonlocal n
            n += 1
            return n - 1

        def conv(x: int, c: nn.Conv1d, t: int) -> tuple[int, int]:
            op = Conv(x, new(), c, t, *used_taps(t, c.kernel_size[0], c.stride[0], c.padding[0]))
            ops.append(op)
            return op.y, op.T_out

        def block(x: int, cb: ConvBlock, t: int, blk: int | None = None, film: bool = False,
                  res: int | None = None) -> int:
            a, t = conv(x, cb.conv, t)
            ops.append(GNMish(a, new(), cb.norm, t, blk, film, res))
            return ops[-1].y

        def resblock(x: int, t: int) -> int:
            nonlocal bi
            rb = blocks[bi]
            h = block(x, rb.block1, t, blk=bi, film=rb.film)
            bi += 1
            skip = x if isinstance(rb.skip, nn.Identity) else conv(x, rb.skip, t)[0]
            return block(h, rb.block2, t, res=skip)

        h, t, skips = 0, T, []
        for _b1, _b2, down in self.downs:
            h = resblock(resblock(h, t), t)
            skips.append((h, t))
            if isinstance(down, nn.Conv1d):
                h, t = conv(h, down, t)
        for _ in self.mid:
            h = resblock(h, t)
        for _b1, _b2, up in self.ups:
            s, ts = skips.pop()
            assert ts == t
            ops.append(Cat(h, s, new(), t))
            h = resblock(resblock(ops[-1].y, t), t)
            ops.append(UpConv(h, new(), up, t, *used_taps(t, 3, 1, 1)))
            h, t = ops[-1].y, 2 * t
        h = block(h, self.final[0], t)
        h, t = conv(h, self.final[1], t)
        assert t == T
        return Program(tuple(ops), n, h, tuple(offsets[:-1]), offsets[-1])

    def forward_terms(self, x: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
        """x: (B, T, C); terms (B, n_terms) from :meth:`emb_terms`. Returns (B, T, C): the program run
        op by op with PyTorch's modules (channels-first)."""
        prog = self.program(x.shape[1])
        a: list = [None] * prog.n
        a[0] = x.transpose(1, 2)
        for op in prog.ops:
            if isinstance(op, (Conv, UpConv)):
                a[op.y] = op.conv(a[op.x])
            elif isinstance(op, GNMish):
                h = F.mish(op.norm(a[op.x]))
                if op.block is not None:
                    o, C = prog.term_offsets[op.block], h.shape[1]
                    if op.film:
                        h = h * (1.0 + terms[:, o:o + C, None]) + terms[:, o + C:o + 2 * C, None]
                    else:
                        h = h + terms[:, o:o + C, None]
                a[op.y] = h if op.res is None else h + a[op.res]
            else:
                a[op.y] = torch.cat([a[op.a0], a[op.a1]], dim=1)
        return a[prog.out].transpose(1, 2)

    def forward(self, x: torch.Tensor, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.forward_terms(x, self.emb_terms(self.embedding(k, c)))


class MLPDenoiser(nn.Module):
    """Small MLP denoiser for horizon-1 / toy problems: y = MLP([flatten(x), e]) reshaped to x's shape.

    Three hidden layers of width ``hidden`` with Mish; no down-sampling, so any horizon works.
    """

    def __init__(self, x_dim: int, cond_dim: int, horizon: int, hidden: int = 128, film: bool = False):
        super().__init__()
        if horizon < 1:
            raise UserError(f"ddpm: horizon must be >= 1 (got {horizon})")
        self.embedding = Embedding(cond_dim, film)
        n = horizon * x_dim
        self.net = nn.Sequential(nn.Linear(n + self.embedding.dim, hidden), nn.Mish(),
                                 nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, hidden), nn.Mish(),
                                 nn.Linear(hidden, n))

    def forward(self, x, k, c):
        B = x.shape[0]
        return self.net(torch.cat([x.reshape(B, -1), self.embedding(k, c)], dim=-1)).view_as(x)


def n_params(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
