"""The DDPM's native sampler: a whole reverse process (ancestral, DDIM or DPM-Solver++) in one C call.

Everything that does not depend on x_k is computed once per call instead of K times: the time
embedding e_t(k) of all K steps (at construction: it depends on the weights only), the condition
embedding e_c(c), and every residual block's projection P·Mish(e_t(k) ⊕ e_c) for all K steps
(``NativeUnet.embed_terms``, one C call, for additive conditioning; one stacked matmul for FiLM).
The sampler's arithmetic is the plan of linear steps of :mod:`ddbench.models.ddpm.samplers` — the
same plan the eager sampler runs — so the two agree to float rounding (tested: max |Δ| ≤ 1e-4 in
normalised units under the same noise). Built from the EMA weights, again after each weight change.
"""

from __future__ import annotations

import torch

from ddbench.accel.native_unet import NativeUnet, load_library
from ddbench.errors import UserError
from ddbench.models.ddpm import samplers as S


class NativeSampler:
    """Callable (c, noise, sampler, steps) -> x̂0 for the EMA network of a DiffusionCore."""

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
        self._cond_mlp = tuple((m.weight.detach().contiguous(), m.bias.detach().contiguous()) for m in (lin1, lin2))

    def _plan(self, sampler: str, steps: int | None) -> tuple:
        """The sampler's per-step constants for ``steps`` (cached: fixed per model)."""
        plan = self._plans.get((sampler, steps))
        if plan is None:
            core = self.core
            ts = S.trailing_timesteps(core.K, steps or core.K)
            plan = self._plans[(sampler, steps)] = self.native.plan_tensors(
                S.plan(sampler, core.sched, core.pred, ts, core.variance))
        return plan

    def _embeddings(self, c: torch.Tensor) -> torch.Tensor:
        """(K, B, E): the combined embedding e(k, c) for every diffusion step k and row of c."""
        emb = self.net.embedding
        K, B = self.e_t.shape[0], c.shape[0]
        e_c = emb.cond(c)
        return emb.combine(self.e_t[:, None].expand(K, B, -1), e_c[None].expand(K, B, -1))

    def __call__(self, c: torch.Tensor, noise: torch.Tensor, sampler: str, steps: int | None) -> torch.Tensor:
        with torch.inference_mode():
            core = self.core
            if self.net.embedding.film:
                terms_all = self.native.terms(self._embeddings(c))        # (K, B, n_terms)
            else:                                                          # the same in one C call
                terms_all = self.native.embed_terms(c, self._cond_mlp, self.e_t)
            need = self._need.get((sampler, steps))
            if need is None:                                           # n_noise checks the name
                need = self._need[(sampler, steps)] = S.n_noise(sampler, core.K, steps)
            if noise.shape[0] < need:
                raise UserError(f"ddpm: sampler '{sampler}' needs {need} noise tensors, got {noise.shape[0]}")
            return self.native.sample_plan(terms_all, noise, self._plan(sampler, steps), core.pred.mode,
                                           core.pred.clip)
