"""Fast inference path for :class:`~ddbench.models.ddpm.core.DiffusionCore` (same numbers as eager).

Two back ends for the U-Net (``FastSampler.backend``):

* ``native`` (default) — the C program of :mod:`ddbench.models.ddpm.native`: the whole sampler
  (ancestral, DDIM or DPM-Solver++, as a plan of linear steps from :mod:`.samplers`) in one call
  (≈ 2–3 ms for K = 20 at B = 1 with the paper-size net, one thread, against ≈ 45 ms eager and
  ≈ 21 ms TorchScript; measured by ``ddbench bench sampler``).
  Built on first use with the system C compiler; without one the TorchScript body below is used.
* ``torchscript`` — the body below, scripted.

Per call, everything that does not depend on x_k is computed once instead of K times:

* the time embedding e_t(k) for all K steps (at construction: it depends on the weights only);
* the condition embedding e_c(c) (once per call: the condition is fixed across the K steps);
* every residual block's projection P·Mish(e_t(k) ⊕ e_c) for all K steps in one batched matmul.

The x-dependent part of the U-Net is rebuilt (from the EMA weights, on first use after each weight
change) as a TorchScript module (:class:`FastUnetBody`) whose
convolutions are one matmul each over an unfolded (im2col) view — PyTorch routes these tiny
1-D convolutions to its slow generic conv2d path (≈ 18 µs each at batch 1) — with

    Conv1d(x)[o, t]   = Σ_{c,j} W[o, c, j] · x_pad[c, s·t + j]                  (im2col · W)
    ResBlock skip     = 1×1 conv of x = the centre tap of the same im2col: fused into conv 1
    ConvTranspose1d(stride 2, kernel 4, padding 1), polyphase:
        y[2m]   = W[:, :, 1]ᵀ x[m] + W[:, :, 3]ᵀ x[m-1]
        y[2m+1] = W[:, :, 2]ᵀ x[m] + W[:, :, 0]ᵀ x[m+1]   (a kernel-3 conv to 2·C, interleaved)

The sampler arithmetic (:mod:`.samplers`) is shared with the eager path, so results agree to float
rounding (tested: max |Δ| ≤ 1e-4 in normalised units under the same noise).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from ddbench.models.ddpm import samplers as S
from ddbench.models.ddpm.unet import MLPDenoiser, ResBlock, TemporalUnet


def _conv(x: torch.Tensor, wt: torch.Tensor, b: torch.Tensor, k: int, s: int, p: int) -> torch.Tensor:
    """Conv1d as one matmul: y[o, t] = Σ_{c,j} W[o, c, j]·x_pad[c, s·t + j] + b[o].

    x (B, C, T) -> (B, O, T'); wt = Wᵀ (C·k, O), b (1, O). The im2col is built as (B·T', C·k) and
    multiplied from the left — (B·T', C·k)·(C·k, O) is ≈ 4× faster than W·cols when B·T' is tiny
    (deep U-Net levels at batch 1) — and a whole batch is one 2-D GEMM (PyTorch otherwise sends these
    1-D convolutions to a slow generic conv2d path). The result is a non-contiguous view.
    """
    B, C = x.shape[0], x.shape[1]
    if p > 0:
        x = F.pad(x, (p, p))
    cols = x.unfold(2, k, s)                            # (B, C, T', k)
    T = cols.shape[2]
    cols = cols.permute(0, 2, 1, 3).reshape(B * T, C * k)
    return torch.addmm(b, cols, wt).view(B, T, -1).permute(0, 2, 1)


class _FBlock(nn.Module):
    def __init__(self, blk: ResBlock):
        super().__init__()
        c1, c2 = blk.block1.conv, blk.block2.conv
        O, C, k = c1.weight.shape
        w1 = c1.weight.detach().reshape(O, C * k)
        b1 = c1.bias.detach()
        self.has_skip = not isinstance(blk.skip, nn.Identity)
        if self.has_skip:                      # 1×1 skip conv = centre tap of conv 1's im2col
            ws = torch.zeros(O, C, k)
            ws[:, :, k // 2] = blk.skip.weight.detach()[:, :, 0]
            w1 = torch.cat([w1, ws.reshape(O, C * k)], 0)
            b1 = torch.cat([b1, blk.skip.bias.detach()], 0)
        self.register_buffer("w1", w1.t().contiguous())
        self.register_buffer("b1", b1.view(1, -1).contiguous())
        self.register_buffer("w2", c2.weight.detach().reshape(O, -1).t().contiguous())
        self.register_buffer("b2", c2.bias.detach().view(1, -1).contiguous())
        n1, n2 = blk.block1.norm, blk.block2.norm
        self.g = n1.num_groups
        self.eps = n1.eps
        for name, t in (("n1w", n1.weight), ("n1b", n1.bias), ("n2w", n2.weight), ("n2b", n2.bias)):
            self.register_buffer(name, t.detach().contiguous())
        self.O, self.k = O, k
        self.film = blk.film

    def forward(self, x: torch.Tensor, term: torch.Tensor) -> torch.Tensor:
        y = _conv(x, self.w1, self.b1, self.k, 1, self.k // 2)
        O = self.O
        if self.has_skip:
            res = y[:, O:]
            y = y[:, :O]
        else:
            res = x
        h = F.mish(F.group_norm(y, self.g, self.n1w, self.n1b, self.eps))
        if self.film:
            h = h * (1.0 + term[:, :O]) + term[:, O:]
        else:
            h = h + term
        h = _conv(h, self.w2, self.b2, self.k, 1, self.k // 2)
        return F.mish(F.group_norm(h, self.g, self.n2w, self.n2b, self.eps)) + res


class _FDown(nn.Module):
    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        O, C, k = conv.weight.shape
        self.register_buffer("w", conv.weight.detach().reshape(O, C * k).t().contiguous())
        self.register_buffer("b", conv.bias.detach().view(1, -1).contiguous())
        self.k, self.s, self.p = k, conv.stride[0], conv.padding[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _conv(x, self.w, self.b, self.k, self.s, self.p)


class _FUp(nn.Module):
    """ConvTranspose1d(C, O, 4, stride 2, padding 1) as a polyphase kernel-3 conv to 2·O channels."""

    def __init__(self, conv: nn.ConvTranspose1d):
        super().__init__()
        assert conv.kernel_size[0] == 4 and conv.stride[0] == 2 and conv.padding[0] == 1
        W = conv.weight.detach()                       # (C, O, 4)
        C, O, _ = W.shape
        w = torch.zeros(2, O, C, 3)
        w[0, :, :, 0] = W[:, :, 3].T                   # even outputs: x[m-1]·W3 + x[m]·W1
        w[0, :, :, 1] = W[:, :, 1].T
        w[1, :, :, 1] = W[:, :, 2].T                   # odd outputs:  x[m]·W2 + x[m+1]·W0
        w[1, :, :, 2] = W[:, :, 0].T
        self.register_buffer("w", w.reshape(2 * O, C * 3).t().contiguous())
        self.register_buffer("b", conv.bias.detach().repeat(2).view(1, -1).contiguous())
        self.O = O

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T = x.shape[0], x.shape[2]
        y = _conv(x, self.w, self.b, 3, 1, 1)          # (B, 2·O, T)
        return y.view(B, 2, self.O, T).permute(0, 2, 3, 1).reshape(B, self.O, 2 * T)


class _FLevel(nn.Module):
    """Two residual blocks and the resampling conv of one U-Net level."""

    def __init__(self, b1: ResBlock, b2: ResBlock, resample: nn.Module):
        super().__init__()
        self.b1, self.b2 = _FBlock(b1), _FBlock(b2)
        if isinstance(resample, nn.Conv1d):
            self.resample = _FDown(resample)
        elif isinstance(resample, nn.ConvTranspose1d):
            self.resample = _FUp(resample)
        else:
            self.resample = nn.Identity()

    def forward(self, h: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor) -> list[torch.Tensor]:
        h = self.b2(self.b1(h, t1), t2)
        return [h, self.resample(h)]


class FastUnetBody(nn.Module):
    """The x-dependent part of a :class:`TemporalUnet`, given the per-block embedding terms."""

    def __init__(self, net: TemporalUnet):
        super().__init__()
        self.downs = nn.ModuleList([_FLevel(b1, b2, d) for b1, b2, d in net.downs])
        self.mid1, self.mid2 = _FBlock(net.mid[0]), _FBlock(net.mid[1])
        self.ups = nn.ModuleList([_FLevel(b1, b2, u) for b1, b2, u in net.ups])
        cb, out = net.final[0], net.final[1]
        self.final_conv = _FDown(cb.conv)
        self.fg, self.feps = cb.norm.num_groups, cb.norm.eps
        self.register_buffer("fnw", cb.norm.weight.detach().contiguous())
        self.register_buffer("fnb", cb.norm.bias.detach().contiguous())
        self.register_buffer("ow", out.weight.detach()[:, :, 0].t().contiguous())
        self.register_buffer("ob", out.bias.detach().view(1, -1).contiguous())

    def forward(self, x: torch.Tensor, terms: list[torch.Tensor]) -> torch.Tensor:
        h = x.transpose(1, 2)
        skips: list[torch.Tensor] = []
        i = 0
        for lvl in self.downs:
            r = lvl(h, terms[i], terms[i + 1])
            i += 2
            skips.append(r[0])
            h = r[1]
        h = self.mid2(self.mid1(h, terms[i]), terms[i + 1])
        i += 2
        j = len(skips) - 1                  # as the eager net: the first level's skip is unused
        for lvl in self.ups:
            h = torch.cat([h, skips[j]], dim=1)
            j -= 1
            h = lvl(h, terms[i], terms[i + 1])[1]
            i += 2
        h = F.mish(F.group_norm(self.final_conv(h), self.fg, self.fnw, self.fnb, self.feps))
        B, T = h.shape[0], h.shape[2]
        y = torch.addmm(self.ob, h.transpose(1, 2).reshape(B * T, h.shape[1]), self.ow)   # 1×1 conv
        return y.view(B, T, -1)


def _script(body: nn.Module):
    """TorchScript the body (≈ 1.5× faster than running it op by op); fall back to the module itself."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)   # torch.jit.script is deprecated in 2.x
            return torch.jit.script(body)
    except Exception:  # noqa: BLE001 — scripting is an optimisation only; the module gives the same numbers
        return body


BACKENDS = ("native", "torchscript", "module")
_warned = False


def _warn_fallback(isa: str = "native") -> None:
    """Say once per process why the native sampler is not used (unless the user switched it off)."""
    global _warned
    from ddbench.models.ddpm.native import native_disabled_reason

    reason = native_disabled_reason(isa) or "unknown"
    if not _warned and not reason.startswith("disabled"):
        warnings.warn(f"ddpm: native sampler unavailable ({reason}); using TorchScript, ≈ 10× slower", stacklevel=3)
        _warned = True


def _backend_choice(backend: str | None) -> str:
    """``backend`` or ``$DDBENCH_FAST_BACKEND`` or "native" (which falls back to TorchScript when the
    C library cannot be built, e.g. without a C compiler)."""
    import os

    b = backend or os.environ.get("DDBENCH_FAST_BACKEND") or "native"
    if b not in BACKENDS:
        from ddbench.errors import UserError

        raise UserError(f"ddpm: unknown fast backend '{b}' (DDBENCH_FAST_BACKEND); expected one of {', '.join(BACKENDS)}")
    return b


class FastSampler:
    """Callable (c, noise, sampler, steps) -> x̂0 for the EMA network of a DiffusionCore.

    ``backend`` (U-Net only): "native" — the C program of :mod:`.native` (the default; the whole
    ancestral sampler is one C call, other samplers one C call per network evaluation);
    "torchscript" — :class:`FastUnetBody` scripted; "module" — the same body run op by op.
    ``self.backend`` says which one is in use.
    """

    def __init__(self, core, script: bool = True, backend: str | None = None, isa: str | None = None):
        self.core = core
        #: the instruction-set build of the native library (:data:`ddbench.nativebuild.ISAS`)
        self.isa = isa or getattr(core, "isa", "native")
        net = core.ema
        self.net = net
        self.native = None
        self._plans: dict = {}
        self._need: dict = {}                # (sampler, steps) -> noise tensors it needs
        with torch.inference_mode():
            self.e_t = net.embedding.time(torch.arange(core.K))          # (K, E_t)
        lin1, act, lin2 = net.embedding.cond                   # Linear, Mish, Linear (unet.mlp2)
        assert isinstance(act, nn.Mish)
        #: the condition MLP's weights for NativeUnet.embed_terms
        self._cond_mlp = tuple((m.weight.detach().contiguous(), m.bias.detach().contiguous()) for m in (lin1, lin2))
        if isinstance(net, TemporalUnet):
            choice = _backend_choice(backend if script else "module")
            if choice == "native":
                from ddbench.models.ddpm.native import NativeUnet, load_library

                lib = load_library(self.isa)
                if lib is None:
                    _warn_fallback(self.isa)
                try:
                    self.native = NativeUnet(net, lib) if lib is not None else None
                except NotImplementedError:          # a configuration the C program does not cover
                    self.native = None
                if self.native is None:
                    choice = "torchscript"
            if self.native is None:
                body = FastUnetBody(net).eval()
                self.body = _script(body) if choice == "torchscript" else body
                choice = "torchscript" if isinstance(self.body, torch.jit.ScriptModule) else "module"
            self.backend = choice
        else:
            assert isinstance(net, MLPDenoiser)
            self.body = net.forward_terms
            self.backend = "module"

    def _plan(self, sampler: str, steps: int | None) -> tuple:
        """The sampler's per-step constants for ``steps`` (cached: fixed per model)."""
        core = self.core
        key = (sampler, steps)
        if key not in self._plans:
            ts = S.trailing_timesteps(core.K, steps or core.K)
            self._plans[key] = self.native.plan_tensors(S.plan(sampler, core.sched, core.pred, ts, core.variance))
        return self._plans[key]

    def _embeddings(self, c: torch.Tensor) -> torch.Tensor:
        """(K, B, E): the combined embedding e(k, c) for every diffusion step k and row of c
        (the native path with an additive embedding does this and the terms in C, embed_terms)."""
        emb = self.net.embedding
        K, B = self.e_t.shape[0], c.shape[0]
        e_c = emb.cond(c)
        return emb.combine(self.e_t[:, None].expand(K, B, -1), e_c[None].expand(K, B, -1))

    def terms(self, c: torch.Tensor) -> list:
        """Per-block embedding terms for all K steps: list over k of lists of (B, C_blk, 1)."""
        K, B = self.e_t.shape[0], c.shape[0]
        per_block = [t.reshape(K, B, *t.shape[1:]) for t in self.net.emb_terms(self._embeddings(c).reshape(K * B, -1))]
        return [[t[k] for t in per_block] for k in range(K)]

    def __call__(self, c: torch.Tensor, noise: torch.Tensor, sampler: str, steps: int | None) -> torch.Tensor:
        if torch.is_inference_mode_enabled():      # the usual caller (sample_tensor) is already inside
            return self._sample(c, noise, sampler, steps)
        with torch.inference_mode():
            return self._sample(c, noise, sampler, steps)

    def _sample(self, c: torch.Tensor, noise: torch.Tensor, sampler: str, steps: int | None) -> torch.Tensor:
        core = self.core
        if self.native is not None:
            if self.net.embedding.film:
                terms_all = self.native.terms(self._embeddings(c))        # (K, B, n_terms)
            else:                                                          # the same in one C call
                terms_all = self.native.embed_terms(c, self._cond_mlp, self.e_t)
            need = self._need.get((sampler, steps))
            if need is None:                                           # n_noise checks the name
                need = self._need[(sampler, steps)] = S.n_noise(sampler, core.K, steps)
            if noise.shape[0] < need:
                from ddbench.errors import UserError

                raise UserError(f"ddpm: sampler '{sampler}' needs {need} noise tensors, got {noise.shape[0]}")
            return self.native.sample_plan(terms_all, noise, self._plan(sampler, steps), core.pred.mode,
                                           core.pred.clip)
        terms = self.terms(c)
        body = self.body
        return S.sample(lambda x, k: body(x, terms[k]), core.sched, core.pred, noise, sampler, steps,
                        core.variance)
