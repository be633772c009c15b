"""Noise schedules for K-step DDPMs (Ho et al. 2020; cosine schedule of Nichol & Dhariwal 2021).

Convention: diffusion index k = 0 … K-1, k = 0 the least noisy step, and

    x_k = sqrt(ᾱ_k)·x_0 + sqrt(1 - ᾱ_k)·ε,   ᾱ_k = ∏_{i<=k} (1 - β_i),   ε ~ N(0, I).

The cosine schedule is ``diffusers``' ``squaredcos_cap_v2``:

    f(t) = cos²((t + 0.008) / 1.008 · π/2),   β_k = min(1 - f((k+1)/K) / f(k/K), β_max),  β_max = 0.999.

With K = 20 the last step has ᾱ ≈ 6e-6 (x̂0 amplifies ε̂ errors ≈ 400×: see ``clip`` in the samplers).
All constants are computed in float64 and stored as float32 torch tensors (dimensionless).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from ddbench.errors import UserError


def cosine_betas(K: int, max_beta: float = 0.999, s: float = 0.008) -> np.ndarray:
    """β_1…β_K (float64) of the cosine schedule, ``squaredcos_cap_v2``-equivalent."""
    if int(K) != K or K < 1:
        raise UserError(f"ddpm: number of diffusion steps K must be a positive integer (got {K})")

    def f(t):
        return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2

    return np.array([min(1.0 - f((i + 1) / K) / f(i / K), max_beta) for i in range(int(K))], dtype=np.float64)


@dataclass
class Schedule:
    """Precomputed per-step constants of a K-step schedule (index k = 0 … K-1)."""

    betas: torch.Tensor          # β_k
    alphas: torch.Tensor         # α_k = 1 - β_k
    alpha_bar: torch.Tensor      # ᾱ_k
    alpha_bar_prev: torch.Tensor  # ᾱ_{k-1}, with ᾱ_{-1} = 1
    post_var: torch.Tensor       # β̃_k = (1 - ᾱ_{k-1}) / (1 - ᾱ_k) · β_k (posterior variance)
    post_c0: torch.Tensor        # coefficient of x̂0 in the posterior mean μ̃_k
    post_ck: torch.Tensor        # coefficient of x_k in μ̃_k

    @property
    def K(self) -> int:
        return int(self.betas.shape[0])

    @functools.cached_property
    def alpha_bar_floats(self) -> list[float]:
        """ᾱ_k as Python floats (float64): the samplers' per-step constants, computed once — no
        tensor-to-float conversion inside a sampling loop (it would also stop graph export)."""
        return [float(a) for a in self.alpha_bar.double()]

    @classmethod
    def cosine(cls, K: int = 20, max_beta: float = 0.999) -> Schedule:
        b = cosine_betas(K, max_beta)
        a = 1.0 - b
        ab = np.cumprod(a)
        abp = np.concatenate([[1.0], ab[:-1]])
        post_var = (1.0 - abp) / (1.0 - ab) * b
        c0 = np.sqrt(abp) * b / (1.0 - ab)
        ck = np.sqrt(a) * (1.0 - abp) / (1.0 - ab)
        t = lambda x: torch.tensor(x, dtype=torch.float32)
        return cls(t(b), t(a), t(ab), t(abp), t(post_var), t(c0), t(ck))

    def q_sample(self, x0: torch.Tensor, k: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Forward process: x_k = sqrt(ᾱ_k) x0 + sqrt(1-ᾱ_k) ε for a batch of indices k (B,)."""
        ab = self.alpha_bar[k].view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * eps


def trailing_timesteps(K: int, steps: int) -> list[int]:
    """Sub-sequence of ``steps`` indices from K-1 down to ≥ 0 with "trailing" spacing.

    t_i = round(K - i·K/steps) - 1, i = 0 … steps-1 (diffusers ``timestep_spacing="trailing"``):
    always starts at the noisiest step K-1 (``"linspace"`` picks the wrong previous step).
    """
    if int(steps) != steps or not 1 <= steps <= K:
        raise UserError(f"ddpm: sampler steps must be an integer in 1..{K} (got {steps})")
    return list(_trailing(int(K), int(steps)))


@functools.lru_cache(maxsize=256)
def _trailing(K: int, steps: int) -> tuple[int, ...]:
    ts = np.round(K - np.arange(steps) * (K / steps)).astype(int) - 1
    return tuple(int(t) for t in ts)
