"""The DDPM's native sampler: a whole reverse process (ancestral, DDIM or DPM-Solver++) in one C call.

Everything that does not depend on x_k is computed once per call instead of K times: the time
embedding e_t(k) of all K steps (at construction: it depends on the weights only), the condition
embedding e_c(c), and every residual block's projection P·Mish(e_t(k) ⊕ e_c) for all K steps
(``dd_embed_terms``, one C call per chunk of rows, for additive conditioning; one stacked matmul for
FiLM). :meth:`NativeSampler.sample` works on numpy arrays: on the additive path its only torch call
is the noise draw, into a buffer it keeps (``DiffusionCore.sample_array``, the closed loop's query).
The sampler's arithmetic is the plan of linear steps of :mod:`ddbench.models.ddpm.samplers` — the
same plan the eager sampler runs — so the two agree to float rounding (tested: max |Δ| ≤ 1e-4 in
normalised units under the same noise). Built from the EMA weights, again after each weight change.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

from ddbench.accel.native_unet import NativeUnet, SamplerPlan, load_library
from ddbench.errors import UserError
from ddbench.models.ddpm import samplers as S

#: the largest noise buffer NativeSampler.sample keeps between calls (larger batches draw into a new one)
KEEP_NOISE_BYTES = 1 << 20


class NativeSampler:
    """:meth:`sample` (numpy) and its tensor form, the call (c, noise, sampler, steps) -> x̂0, for the
    EMA network of a DiffusionCore."""

    def __init__(self, core):
        self.core = core
        net = core.ema
        self.net = net
        self.native = NativeUnet(net, load_library(core.isa))
        self._plans: dict = {}
        self._need: dict = {}                # (sampler, steps) -> noise tensors it needs
        with torch.inference_mode():
            self.e_t = net.embedding.time(torch.arange(core.K))          # (K, E_t)
        lin1, _, lin2 = net.embedding.cond                              # Linear, Mish, Linear (unet.mlp2)
        cond_mlp = tuple((m.weight.detach().contiguous(), m.bias.detach().contiguous()) for m in (lin1, lin2))
        self._emb = self.native.embedding(cond_mlp, self.e_t)
        self._noise: tuple[torch.Tensor, np.ndarray] | None = None     # the last drawn noise's buffer
        self._noise_lock = threading.Lock()

    def _plan(self, sampler: str, steps: int | None) -> SamplerPlan:
        """The sampler's per-step constants for ``steps`` (cached: fixed per model)."""
        plan = self._plans.get((sampler, steps))
        if plan is None:
            core = self.core
            ts = S.trailing_timesteps(core.K, steps or core.K)
            plan = self._plans[(sampler, steps)] = self.native.sampler_plan(
                S.plan(sampler, core.sched, core.pred, ts, core.variance))
        return plan

    def _embeddings(self, c: torch.Tensor) -> torch.Tensor:
        """(K, B, E): the combined embedding e(k, c) for every diffusion step k and row of c."""
        emb = self.net.embedding
        K, B = self.e_t.shape[0], c.shape[0]
        e_c = emb.cond(c)
        return emb.combine(self.e_t[:, None].expand(K, B, -1), e_c[None].expand(K, B, -1))

    def sample(self, c: np.ndarray, sampler: str, steps: int | None, *, noise: np.ndarray | None = None,
               generator: torch.Generator | None = None) -> np.ndarray:
        """(B, T, C) float32 samples (normalised units) for conditions c (B, D), numpy in and out, under
        ``noise`` (n, B, T, C) — or, without it, noise drawn from ``generator`` (as
        :meth:`DiffusionCore.draw` draws it) into a buffer kept for the next call of the same shape
        (up to ``KEEP_NOISE_BYTES``). On the additive-embedding path the draw is the only torch call
        (:mod:`ddbench.accel.native_unet`)."""
        core = self.core
        need = self._need.get((sampler, steps))
        if need is None:                                           # n_noise checks the name
            need = self._need[(sampler, steps)] = S.n_noise(sampler, core.K, steps)
        if noise is None:
            shape = (need, c.shape[0], core.horizon, core.x_dim)
            with self._noise_lock:
                buf = self._noise
                if buf is None or buf[1].shape != shape:
                    t = torch.empty(shape, dtype=torch.float32)
                    buf = (t, t.numpy())
                    # kept for the next call of this shape up to KEEP_NOISE_BYTES (a flight's query: 4 KiB)
                    self._noise = buf if 4 * t.numel() <= KEEP_NOISE_BYTES else None
                S.draw_noise(need, shape[1:], generator, out=buf[0])
                return self._sample(c, buf[1], sampler, steps)
        if noise.shape[0] < need:
            raise UserError(f"ddpm: sampler '{sampler}' needs {need} noise tensors, got {noise.shape[0]}")
        return self._sample(c, noise, sampler, steps)

    def _sample(self, c: np.ndarray, noise: np.ndarray, sampler: str, steps: int | None) -> np.ndarray:
        core, plan = self.core, self._plan(sampler, steps)
        if self.net.embedding.film:
            with torch.inference_mode():
                terms_all = self.native.terms(self._embeddings(torch.from_numpy(np.asarray(c, np.float32))))
            return self.native.sample(noise, plan, core.pred.mode, core.pred.clip, terms_all=terms_all.numpy())
        return self.native.sample(noise, plan, core.pred.mode, core.pred.clip, c=c, emb=self._emb)

    def __call__(self, c: torch.Tensor, noise: torch.Tensor, sampler: str, steps: int | None) -> torch.Tensor:
        """:meth:`sample` on CPU tensors."""
        return torch.from_numpy(self.sample(c.detach().numpy(), sampler, steps, noise=noise.detach().numpy()))
