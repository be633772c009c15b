"""The temporal U-Net's training forward and backward as one autograd node on reused buffers.

Why: in a paper-preset training step at batch 256, PyTorch's CPU ``convolution_backward`` for these
thin 1-D convolutions takes ≈ 3.5× its forward, GroupNorm and Mish run at ≈ 3–5 ns per element, and
the eager graph has ≈ 380 autograd nodes (200 of them ``AccumulateGrad``). Here the network's own
list of operations (``TemporalUnet.program(T)``, :mod:`ddbench.models.ddpm.unet`) becomes a fixed
list ("tape") of kernels on time-major (B, T, C) buffers allocated once per (network, batch, horizon):

* every convolution is one matrix product on an explicit im2col over the taps it uses, with a
  hand-written backward, y = [cols | 1]·[W | b]ᵀ, ∂[W | b] = gᵀ·[cols | 1], ∂x = col2im(g·W)
  (``train.c`` does im2col/col2im, PyTorch's GEMM the products; the bias rides in the product as a
  column of ones); a convolution with more input than output channels is arranged on the output
  side (:class:`_ConvOut`), the two deepest levels (T ≤ kernel) are dense block-Toeplitz products;
* ConvTranspose1d(kernel 4, stride 2, padding 1) is a kernel-3 convolution to 2·C channels whose
  (B, T, 2C) output is the (B, 2T, C) result (``POLYPHASE``);
* GroupNorm + Mish (+ the embedding term or the residual) is one fused C pass each way;

* **forward** runs the list, keeping what each backward needs (im2col matrices, pre-norm
  activations, group statistics) in the plan's own buffers;
* **backward** runs it in reverse. Each activation's gradient is written by its first consumer
  and added to by the others (dynamic ``written`` flags, so the reverse order alone makes it right);
  every weight gradient is produced straight into the parameter's ``.grad`` (``dd_wunpack`` and the
  GroupNorm kernel add there; the 1×1 convolutions use ``addmm_``), so there is no ``AccumulateGrad``;
* the whole U-Net body is one :class:`torch.autograd.Function` whose inputs are x and the blocks'
  embedding terms, concatenated (B, ΣC): the embedding MLP stays in ordinary autograd.

The function and its gradients are those of ``TemporalUnet.forward`` (equal to float rounding;
``tests/unit/test_ddpm_train_tape.py`` checks them against autograd through the eager network).
Additive conditioning only: a FiLM network, one with frozen parameters, or any architecture
:func:`why_unsupported` rejects trains eager (the DDPM's backend says so, :mod:`.backend`).

Buffer reuse is made safe this way: a plan is *busy* from its forward until its backward; a
forward that finds the cached plan busy (a graph that was never back-propagated, or a second loss
built before the first backward) builds a fresh plan, so two live graphs never share buffers. A
second backward through the same graph after its plan was reused raises instead of returning
wrong gradients. The output and the input gradients are fresh tensors (the caller may keep them).
"""

from __future__ import annotations

import weakref

import torch
from torch import nn

from ddbench.accel import train_kernels
from ddbench.accel.build import GN_MAX_CHANNELS
from ddbench.models.ddpm.unet import POLYPHASE, Conv, GNMish, TemporalUnet, UpConv


def kernels(isa: str = "native"):
    """The compiled training kernels of the instruction-set build ``isa`` (``train_kernels.load``)."""
    lib = train_kernels.load(isa)
    if lib is None:
        raise RuntimeError(f"training tape: kernels not available ({train_kernels.why_not(isa)})")
    return lib


def _p(t: torch.Tensor) -> int:
    return t.data_ptr()


class _Act:
    """One activation buffer (B, T, C) and its gradient buffer."""

    __slots__ = ("g", "needs_grad", "t", "written")

    def __init__(self, B: int, T: int, C: int, needs_grad: bool = True):
        self.t = torch.empty(B, T, C)
        self.g = torch.empty(B, T, C) if needs_grad else None
        self.written = False
        self.needs_grad = needs_grad

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.t.shape)

    def deliver(self, g: torch.Tensor) -> None:
        """Add g to this activation's gradient (the first delivery writes)."""
        if self.written:
            self.g.add_(g)
        else:
            self.g.copy_(g)
            self.written = True

    def deliver_mm(self, a: torch.Tensor, b: torch.Tensor) -> None:
        """Add a·b (the gradient viewed as (a rows, b columns)) to the gradient, in the GEMM itself."""
        g2 = self.g.view(a.shape[0], b.shape[1])
        if self.written:
            g2.addmm_(a, b)
        else:
            torch.mm(a, b, out=g2)
            self.written = True


def _grad_of(p: nn.Parameter) -> torch.Tensor:
    if p.grad is None:
        p.grad = torch.zeros_like(p)
    return p.grad


class _Plan:
    """Buffers and the operation list for one (network, B, T). It keeps the network's layers, not the
    network itself: the plans live in a WeakKeyDictionary keyed by the network, so a reference to it
    here would keep every trained network (and its buffers, ≈ 70 MB at batch 256) alive."""

    def __init__(self, net: TemporalUnet, B: int, T: int, cx: int, n_terms: int, lib):
        self.B = B
        self.lib = lib                     # the training kernels of the plan's ISA build
        self.ops: list = []
        self.acts: list[_Act] = []
        self._scratch: dict[tuple, torch.Tensor] = {}
        self.busy = False
        self.gen = 0
        self.x = self._act(T, cx, needs_grad=False)
        self.n_terms = n_terms
        self.terms: torch.Tensor | None = None      # the caller's (B, n_terms), during forward only
        self.dterms: torch.Tensor | None = None
        self.out = self._build(net)

    # -- building ------------------------------------------------------------------------------
    def _act(self, T: int, C: int, needs_grad: bool = True) -> _Act:
        a = _Act(self.B, T, C, needs_grad)
        self.acts.append(a)
        return a

    def scratch(self, role: str, *shape: int) -> torch.Tensor:
        """A buffer shared by the operations that need it only inside their own backward (one per
        role and shape, so that two buffers one operation uses at once are never the same)."""
        t = self._scratch.get((role, shape))
        if t is None:
            t = self._scratch[(role, shape)] = torch.empty(*shape)
        return t

    def _conv(self, x: _Act, op: Conv) -> _Act:
        conv = op.conv
        N, C, k = conv.weight.shape
        s, p = conv.stride[0], conv.padding[0]
        y = self._act(op.T_out, N)
        if k == 1 and p == 0 and s == 1:
            return self._op(_Linear(self, x, y, conv))
        if s == 1 and op.T <= k:
            return self._op(_Toeplitz(self, x, y, conv))
        if s == 1 and C > N:
            return self._op(_ConvOut(self, x, y, op))
        return self._op(_Im2colConv(self, x, y, conv, k=op.hi - op.lo, s=s, p=p - op.lo, lo=op.lo, N=N))

    def _op(self, op) -> _Act:
        self.ops.append(op)
        return op.y

    def _build(self, net: TemporalUnet) -> _Act:
        prog = net.program(self.x.shape[1])
        a: list = [None] * prog.n
        a[0] = self.x
        for op in prog.ops:
            if isinstance(op, Conv):
                a[op.y] = self._conv(a[op.x], op)
            elif isinstance(op, GNMish):
                x = a[op.x]
                term = prog.term_offsets[op.block] if op.block is not None else None
                res = a[op.res] if op.res is not None else None
                a[op.y] = self._op(_GNMish(self, x, self._act(x.shape[1], x.shape[2]), op.norm, term, res))
            elif isinstance(op, UpConv):
                x = a[op.x]
                a[op.y] = self._op(_ConvTranspose(self, x, self._act(2 * x.shape[1], op.conv.weight.shape[1]), op.conv))
            else:
                h, s = a[op.a0], a[op.a1]
                a[op.y] = self._op(_Cat(self, h, s, self._act(h.shape[1], h.shape[2] + s.shape[2])))
        return a[prog.out]

    # -- running -------------------------------------------------------------------------------
    def forward(self, x: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
        self.x.t.copy_(x)                  # kept: the first 1×1 skip convolution's ∂W needs it
        self.terms = terms                 # read in place (contiguous); backward does not need it
        try:
            for op in self.ops:
                op.forward()
        finally:
            self.terms = None
        return self.out.t.clone()

    def backward(self, gy: torch.Tensor, need_x: bool, need_terms: bool):
        for a in self.acts:
            a.written = False
        self.x.needs_grad = need_x
        if need_x and self.x.g is None:
            self.x.g = torch.empty_like(self.x.t)
        self.dterms = torch.empty(self.B, self.n_terms) if need_terms else None
        self.out.deliver(gy)
        for op in reversed(self.ops):
            op.backward()
        dx = None
        if need_x:
            dx = self.x.g.clone() if self.x.written else torch.zeros_like(self.x.t)
        return dx, self.dterms


class _Im2colConv:
    """Conv1d (or the even/odd arrangement of ConvTranspose1d, see subclass) as im2col + one GEMM,
    y = [cols | 1]·[W | b]ᵀ; backward ∂[W | b] = gᵀ·[cols | 1], ∂x = col2im(g·W)."""

    def __init__(self, plan: _Plan, x: _Act, y: _Act, conv, k: int, s: int, p: int, lo: int, N: int):
        """Taps lo … lo+k-1 of ``conv`` with padding p (lo = -1: the weights are packed by ``pack``)."""
        self.plan, self.x, self.y, self.conv = plan, x, y, conv
        C = x.shape[2]
        self.k, self.s, self.p, self.lo, self.N = k, s, p, lo, N
        self.To = y.shape[1] * y.shape[2] // N
        self.kc = k * C
        self.wmat = torch.empty(N, self.kc + 1)

    def pack(self) -> None:
        W = self.conv.weight
        self.plan.lib.dd_wpack(_p(W), self.N, W.shape[1], W.shape[2], self.lo, self.lo + self.k, _p(self.conv.bias),
                         _p(self.wmat), self.kc + 1)

    def im2col(self) -> torch.Tensor:
        """[cols | 1] of x, in a buffer all convolutions of this shape share (so it is in cache when
        the GEMM reads it; backward computes it again rather than keep one matrix per layer)."""
        B, T, C = self.x.shape
        cols = self.plan.scratch("cols", B * self.To, self.kc + 1)
        self.plan.lib.dd_im2col(_p(self.x.t), B, T, C, self.k, self.s, self.p, self.To, _p(cols), self.kc + 1)
        return cols

    def forward(self) -> None:
        B = self.x.shape[0]
        self.pack()
        torch.mm(self.im2col(), self.wmat.t(), out=self.y.t.view(B * self.To, self.N))

    def backward(self) -> None:
        B, T, C = self.x.shape
        g = self.y.g.view(B * self.To, self.N)
        if self.x.needs_grad:
            dcols = torch.mm(g, self.wmat[:, :self.kc], out=self.plan.scratch("dcols", B * self.To, self.kc))
            self.plan.lib.dd_col2im(_p(dcols), B, T, C, self.k, self.s, self.p, self.To, _p(self.x.g), self.kc,
                              int(self.x.written))
            self.x.written = True
        dwm = torch.mm(g.t(), self.im2col(), out=self.plan.scratch("dw", self.N, self.kc + 1))
        self.unpack(dwm)

    def unpack(self, dwm: torch.Tensor) -> None:
        W, b = self.conv.weight, self.conv.bias
        self.plan.lib.dd_wunpack(_p(dwm), self.N, W.shape[1], W.shape[2], self.lo, self.lo + self.k, _p(_grad_of(W)),
                           self.kc + 1, _p(_grad_of(b)), 1)


class _ConvTranspose(_Im2colConv):
    """ConvTranspose1d(C, C, 4, stride 2, padding 1) as a kernel-3 convolution to 2C channels whose
    (B, T, 2C) output is the (B, 2T, C) result: y[2s] = x[s−1]·W₃ + x[s]·W₁, y[2s+1] = x[s]·W₂ + x[s+1]·W₀."""

    def __init__(self, plan: _Plan, x: _Act, y: _Act, ct: nn.ConvTranspose1d):
        C = x.shape[2]
        super().__init__(plan, x, y, ct, k=3, s=1, p=1, lo=-1, N=2 * ct.weight.shape[1])
        self.wmat.zero_()                     # the two zero blocks stay zero
        n = ct.weight.shape[1]
        wm = self.wmat[:, :3 * C].view(2, n, 3, C)
        self.blocks = [(wm[r, :, t, :], j) for r, t, j in POLYPHASE]      # the other two stay zero
        self.n = n

    def pack(self) -> None:
        W, b = self.conv.weight, self.conv.bias
        for dst, j in self.blocks:
            dst.copy_(W[:, :, j].t())
        self.wmat[:self.n, self.kc].copy_(b)
        self.wmat[self.n:, self.kc].copy_(b)

    def unpack(self, dwm: torch.Tensor) -> None:
        W, b = self.conv.weight, self.conv.bias
        gW, gb = _grad_of(W), _grad_of(b)
        C, n = W.shape[0], self.n
        d = dwm[:, :3 * C].view(2, n, 3, C)
        for r, t, j in POLYPHASE:
            gW[:, :, j].add_(d[r, :, t, :].t())
        gb.add_(dwm[:n, self.kc] + dwm[n:, self.kc])


class _ConvOut:
    """A stride-1 convolution with more input than output channels (each up-sampling level's first,
    2C → C/2) arranged on the output side: Z = x·W_allᵀ (B·T, k·N), y[b, t] = b + Σ_j Z[b, t+j-p,
    block j] (``dd_shift_sum``); ∂Z = spread(g), ∂x = ∂Z·W_all, ∂W_all = ∂Zᵀ·x. Its matrices are
    k·N wide instead of im2col's k·C."""

    def __init__(self, plan: _Plan, x: _Act, y: _Act, op: Conv):
        self.plan, self.x, self.y, self.conv = plan, x, y, op.conv
        conv = op.conv
        B, T, C = x.shape
        N = conv.weight.shape[0]
        lo, hi = op.lo, op.hi
        self.lo, self.k, self.p, self.N = lo, hi - lo, conv.padding[0] - lo, N
        self.wall = torch.empty(self.k * N, C)
        self.z = torch.empty(B * T, self.k * N)

    def forward(self) -> None:
        B, T, C = self.x.shape
        W = self.conv.weight
        self.wall.view(self.k, self.N, C).copy_(W[:, :, self.lo:self.lo + self.k].permute(2, 0, 1))
        torch.mm(self.x.t.view(B * T, C), self.wall.t(), out=self.z)
        self.plan.lib.dd_shift_sum(_p(self.z), B, T, self.N, self.k, self.p, _p(self.conv.bias), _p(self.y.t))

    def backward(self) -> None:
        B, T, C = self.x.shape
        N, k = self.N, self.k
        dz = self.plan.scratch("dz", B * T, k * N)
        self.plan.lib.dd_shift_spread(_p(self.y.g), B, T, N, k, self.p, _p(dz))
        if self.x.needs_grad:
            self.x.deliver_mm(dz, self.wall)
        dwall = torch.mm(dz.t(), self.x.t.view(B * T, C), out=self.plan.scratch("dw", k * N, C))
        _grad_of(self.conv.weight)[:, :, self.lo:self.lo + k].add_(dwall.view(k, N, C).permute(1, 2, 0))
        _grad_of(self.conv.bias).add_(self.y.g.view(B * T, N).sum(0))


class _Toeplitz:
    """A stride-1 convolution over a short horizon (T ≤ k: the U-Net's two deepest levels) as one
    dense product per sample, y (B, T·N) = x (B, T·C)·Wt + b with the block-Toeplitz
    Wt[i·C + c, t·N + o] = W[o, c, i − t + p] (``dd_toep_pack``); ∂x = g·Wtᵀ, ∂Wt = xᵀ·g folded back
    onto W (``dd_toep_unpack``). No im2col, and fewer multiplications than im2col's k taps per step
    when T < k (at T = 2: 4 blocks against 2 × 3 taps with the padding taps dropped); the GEMMs are
    also squarer ((256, 256)·(256, 256) at T = 2, C = 128, batch 256)."""

    def __init__(self, plan: _Plan, x: _Act, y: _Act, conv: nn.Conv1d):
        self.plan, self.x, self.y, self.conv = plan, x, y, conv
        _, T, C = x.shape
        N, _, self.k = conv.weight.shape
        self.N, self.p = N, conv.padding[0]
        self.wt = torch.zeros(T * C, T * N)           # the blocks outside the band stay zero
        self.bias = torch.empty(T, N)
        self.dwt = plan.scratch("dwt", T * C, T * N)

    def forward(self) -> None:
        B, T, C = self.x.shape
        W = self.conv.weight
        self.plan.lib.dd_toep_pack(_p(W), self.N, C, self.k, T, self.p, _p(self.wt))
        self.bias.copy_(self.conv.bias.expand(T, self.N))
        torch.addmm(self.bias.view(-1), self.x.t.view(B, T * C), self.wt, out=self.y.t.view(B, T * self.N))

    def backward(self) -> None:
        B, T, C = self.x.shape
        g = self.y.g.view(B, T * self.N)
        if self.x.needs_grad:
            self.x.deliver_mm(g, self.wt.t())
        torch.mm(self.x.t.view(B, T * C).t(), g, out=self.dwt)
        self.plan.lib.dd_toep_unpack(_p(self.dwt), self.N, C, self.k, T, self.p, _p(_grad_of(self.conv.weight)))
        _grad_of(self.conv.bias).add_(g.sum(0).view(T, self.N).sum(0))


class _Linear:
    """A 1×1 convolution: y = x·Wᵀ + b over (B·T, C)."""

    def __init__(self, plan: _Plan, x: _Act, y: _Act, conv: nn.Conv1d):
        self.x, self.y, self.conv = x, y, conv

    def forward(self) -> None:
        W = self.conv.weight
        x2 = self.x.t.view(-1, W.shape[1])
        torch.addmm(self.conv.bias, x2, W.view(W.shape[0], -1).t(), out=self.y.t.view(-1, W.shape[0]))

    def backward(self) -> None:
        W = self.conv.weight
        N, C = W.shape[0], W.shape[1]
        g = self.y.g.view(-1, N)
        if self.x.needs_grad:
            self.x.deliver_mm(g, W.view(N, C))
        _grad_of(W).view(N, C).addmm_(g.t(), self.x.t.view(-1, C))
        _grad_of(self.conv.bias).add_(g.sum(0))


class _GNMish:
    """y = mish(GroupNorm(a)·γ + β) [+ term (B, C), a slice of the plan's terms] [+ res] (``train.c``)."""

    def __init__(self, plan: _Plan, a: _Act, y: _Act, norm: nn.GroupNorm, term: int | None, res: _Act | None):
        self.plan, self.a, self.y, self.norm, self.term, self.res = plan, a, y, norm, term, res
        self.G = norm.num_groups
        self.mean = torch.empty(plan.B, self.G)
        self.rstd = torch.empty(plan.B, self.G)

    def forward(self) -> None:
        B, T, C = self.a.shape
        n, pl = self.norm, self.plan
        term = None if self.term is None else _p(pl.terms) + 4 * self.term
        if self.plan.lib.dd_gn_mish_fwd(_p(self.a.t), B, T, C, self.G, _p(n.weight), _p(n.bias), float(n.eps), term,
                                  pl.n_terms, None if self.res is None else _p(self.res.t), _p(self.y.t),
                                  _p(self.mean), _p(self.rstd)):
            raise ValueError(f"GroupNorm: {C} channels in {self.G} groups is not supported")

    def backward(self) -> None:
        B, T, C = self.a.shape
        n, pl = self.norm, self.plan
        dterm = None
        if self.term is not None and pl.dterms is not None:
            dterm = _p(pl.dterms) + 4 * self.term
        # a is this operation's input only (a convolution's output), so its gradient is written here
        self.plan.lib.dd_gn_mish_bwd(_p(self.a.t), _p(self.y.g), B, T, C, self.G, _p(n.weight), _p(n.bias),
                               _p(self.mean), _p(self.rstd), _p(self.a.g), _p(_grad_of(n.weight)),
                               _p(_grad_of(n.bias)), dterm, pl.n_terms)
        self.a.written = True
        if self.res is not None:
            self.res.deliver(self.y.g)


class _Cat:
    """cat([h, s], channels) for the up-sampling path; backward hands each part its slice."""

    def __init__(self, plan: _Plan, h: _Act, s: _Act, y: _Act):
        self.h, self.s, self.y = h, s, y
        self.ch = h.shape[2]

    def forward(self) -> None:
        torch.cat([self.h.t, self.s.t], dim=2, out=self.y.t)

    def backward(self) -> None:
        self.h.deliver(self.y.g[:, :, :self.ch])
        self.s.deliver(self.y.g[:, :, self.ch:])


class _Body(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, terms, plan: _Plan):
        y = plan.forward(x, terms)
        plan.gen += 1
        ctx.plan, ctx.gen = plan, plan.gen
        return y

    @staticmethod
    def backward(ctx, gy):
        plan = ctx.plan
        if ctx.gen != plan.gen or not plan.busy:
            raise RuntimeError("training tape: this graph's saved activations were reused by a later forward "
                               "(a second backward through one graph is not supported on the training tape; "
                               "use backend 'eager' for that)")
        try:
            dx, dterms = plan.backward(gy.contiguous(), ctx.needs_input_grad[0], ctx.needs_input_grad[1])
        finally:
            plan.busy = False
        return dx, dterms, None


_PLANS: weakref.WeakKeyDictionary[nn.Module, dict] = weakref.WeakKeyDictionary()


def why_unsupported(net: nn.Module) -> str | None:
    """Why the tape cannot train ``net`` (None when it can): it covers the additive-conditioning
    TemporalUnet whose parameters all train, with GroupNorms of at most ``GN_MAX_CHANNELS`` channels."""
    if not isinstance(net, TemporalUnet):
        return f"{type(net).__name__} has no training tape (the temporal U-Net has)"
    if any(blk.film for blk in net.res_blocks()):
        return "FiLM conditioning (the tape covers additive conditioning)"
    if not all(p.requires_grad for n, p in net.named_parameters() if not n.startswith("embedding.")):
        return "frozen parameters in the U-Net body"
    widest = max(m.num_channels for m in net.modules() if isinstance(m, nn.GroupNorm))
    if widest > GN_MAX_CHANNELS:
        return f"GroupNorm over {widest} channels (the kernels take at most {GN_MAX_CHANNELS})"
    return None


def forward(net: TemporalUnet, x: torch.Tensor, k: torch.Tensor, c: torch.Tensor, isa: str = "native") -> torch.Tensor:
    """``net(x, k, c)`` with the U-Net body on the tape (the embedding MLP in ordinary autograd), on
    the kernels of the instruction-set build ``isa``: x (B, T, C_x) -> (B, T, C_x), differentiable
    in x, the terms and every parameter."""
    kernels(isa).dd_train_set_threads(torch.get_num_threads())      # the batch loops use torch's threads
    return body(net, x, net.emb_terms(net.embedding(k, c)), isa)


def body(net: TemporalUnet, x: torch.Tensor, terms: torch.Tensor, isa: str = "native") -> torch.Tensor:
    """The U-Net after its embedding: x (B, T, C_x), terms (B, ΣC) the blocks' embedding terms
    concatenated in ``net.res_blocks()`` order -> (B, T, C_x); differentiable in x and terms, and
    the body's parameters get their gradients in ``.grad`` on backward."""
    B, T, cx = x.shape
    key = (B, T, cx, isa)
    plans = _PLANS.setdefault(net, {})
    plan = plans.get(key)
    if plan is None or plan.busy:
        plan = plans[key] = _Plan(net, B, T, cx, terms.shape[1], kernels(isa))
    plan.busy = True
    try:
        return _Body.apply(x.contiguous(), terms.contiguous(), plan)
    except BaseException:
        plan.busy = False
        raise
