"""Reverse-process samplers over a network output function ``f(x_k, k) -> ε̂ or x̂0``.

Each sampler is written once, as a plan of linear steps (``*_plan``) that :func:`run_plan` (eager)
and the native sampler (:mod:`ddbench.accel.sampler`) both execute. All samplers take the pre-drawn
Gaussian noise ``noise`` (see :func:`draw_noise`) so that the eager and native backends can be
compared under identical noise, and a
per-call ``torch.Generator`` makes every draw reproducible *and* different between calls.

Prediction → (x̂0, ε̂) at index k (``to_x0_eps``):
    ε-prediction:  x̂0 = (x_k - sqrt(1-ᾱ_k)·ε̂) / sqrt(ᾱ_k)
    x0-prediction: x̂0 = f(x_k, k)
    with ``clip`` = c: x̂0 ← clamp(x̂0, -c, c) (normalised units; wide, e.g. ±8σ, never [-1, 1]),
    then ε̂ = (x_k - sqrt(ᾱ_k)·x̂0) / sqrt(1-ᾱ_k) so the two stay consistent.

* ``ddpm``   — ancestral sampling, paper eq. (6), written with the posterior mean
               μ̃_k = c0_k·x̂0 + ck_k·x_k (identical to eq. (6) without clipping) and
               x_{k-1} = μ̃_k + σ_k·z, σ_k² = β̃_k (``variance="beta_tilde"``, default) or β_k
               (``"beta"``, eq. (6) literally); no noise at the last step. Uses all K steps
               (``steps`` < K runs DDIM-style strided ancestral steps with η = 1).
* ``ddim``   — deterministic DDIM (η = 0), trailing spacing: x_{s} = sqrt(ᾱ_s)·x̂0 + sqrt(1-ᾱ_s)·ε̂.
* ``dpmpp``  — DPM-Solver++(2M) (Lu et al. 2022) in data prediction with x̂0 clipping (thresholding)
               on, first order at the first and last step, λ = log(sqrt(ᾱ)/sqrt(1-ᾱ)):
               x_s = (σ_s/σ_t)·x_t - α_s·(e^{-h} - 1)·D,  h = λ_s - λ_t,
               D = (1 + 1/(2r))·x̂0_t - 1/(2r)·x̂0_prev, r = h_prev / h.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ddbench.errors import UserError
from ddbench.models.ddpm.schedule import Schedule, trailing_timesteps

SAMPLERS = ("ddpm", "ddim", "dpmpp")
NetFn = Callable[[torch.Tensor, int], torch.Tensor]


def n_noise(sampler: str, K: int, steps: int | None = None) -> int:
    """How many (B, T, C) noise tensors a sampler draws: x_K plus one per stochastic step."""
    check_sampler(sampler)
    if sampler == "ddpm":
        return len(trailing_timesteps(K, steps or K))
    return 1


def check_sampler(sampler: str) -> None:
    if sampler not in SAMPLERS:
        raise UserError(f"ddpm: unknown sampler '{sampler}'; expected one of {', '.join(SAMPLERS)}")


def draw_noise(n: int, shape: tuple, generator: torch.Generator | None, out: torch.Tensor | None = None) -> torch.Tensor:
    """(n, *shape) standard normal noise from ``generator`` (float32), written into ``out`` when given
    (a float32 tensor of that shape: the same numbers, without a new tensor)."""
    out = torch.empty((n, *shape), dtype=torch.float32) if out is None else out
    return out.normal_(generator=generator)


class Predictor:
    """Turns the raw network output at index k into (x̂0, ε̂) with optional x̂0 clipping.

    ``eps_skip`` (ε-prediction only): the ε-network is skip-parameterised as
    ε̂ = sqrt(1-ᾱ_k)·x_k + sqrt(ᾱ_k)·F_θ, hence x̂0 = sqrt(ᾱ_k)·x_k - sqrt(1-ᾱ_k)·F_θ. The training
    objective stays eq. (7) on ε̂; but an error in F_θ reaches x̂0 multiplied by ≤ 1 instead of by
    1/sqrt(ᾱ_k) ≈ 400 at the last step of the K = 20 cosine schedule.
    """

    def __init__(self, sched: Schedule, prediction: str = "epsilon", clip: float | None = 8.0,
                 eps_skip: bool = True):
        if prediction not in ("epsilon", "x0"):
            raise UserError(f"ddpm: prediction must be 'epsilon' or 'x0' (got '{prediction}')")
        if clip is not None and not clip > 0:
            raise UserError(f"ddpm: clip must be a positive number of standard deviations or None (got {clip})")
        self.eps = prediction == "epsilon"
        self.skip = bool(eps_skip) and self.eps
        self.clip = None if clip is None else float(clip)
        ab = sched.alpha_bar.double()
        self.sa = [math.sqrt(float(a)) for a in ab]
        self.s1a = [math.sqrt(1.0 - float(a)) for a in ab]
        self.sa_t = ab.sqrt().float()
        self.s1a_t = (1.0 - ab).sqrt().float()

    @property
    def mode(self) -> int:
        """0: skip-parameterised ε, 1: plain ε, 2: x0 prediction (the native sampler's ``pred_mode``)."""
        return 0 if self.skip else (1 if self.eps else 2)

    def eps_of(self, x: torch.Tensor, out: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """ε̂ for a batch of indices k (B,), used by the training loss (ε-prediction only)."""
        if not self.skip:
            return out
        shape = (-1,) + (1,) * (x.dim() - 1)
        return self.s1a_t[k].view(shape) * x + self.sa_t[k].view(shape) * out

    def __call__(self, x: torch.Tensor, out: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        sa, s1a = self.sa[k], self.s1a[k]
        if self.skip:
            x0 = sa * x - s1a * out
            if self.clip is None:
                return x0, s1a * x + sa * out
        elif self.eps:
            x0 = (x - s1a * out) / sa
            if self.clip is None:
                return x0, out
        else:
            x0 = out
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        return x0, (x - sa * x0) / s1a


def sample(net: NetFn, sched: Schedule, pred: Predictor, noise: torch.Tensor, sampler: str = "ddpm",
           steps: int | None = None, variance: str = "beta_tilde") -> torch.Tensor:
    """Run ``sampler`` from x_K = noise[0]; returns x̂0 of shape noise.shape[1:]."""
    check_sampler(sampler)
    K = sched.K
    ts = trailing_timesteps(K, steps or K)
    if noise.shape[0] < n_noise(sampler, K, steps):
        raise UserError(f"ddpm: sampler '{sampler}' needs {n_noise(sampler, K, steps)} noise tensors, got {noise.shape[0]}")
    return run_plan(net, pred, noise, plan(sampler, sched, pred, ts, variance))


def ancestral_plan(sched: Schedule, pred: Predictor, ts: list[int], variance: str) -> list[tuple]:
    """Per-step constants of the ancestral sampler: (t, sqrt ᾱ_t, sqrt(1-ᾱ_t), c0, ck, σ) for each
    index t of ``ts``, so that x_s = c0·x̂0 + ck·x_t + σ·z (σ = 0 at the last step)."""
    if variance not in ("beta_tilde", "beta"):
        raise UserError(f"ddpm: variance must be 'beta_tilde' or 'beta' (got '{variance}')")
    ab = sched.alpha_bar_floats
    plan = []
    for i, t in enumerate(ts):
        s = ts[i + 1] if i + 1 < len(ts) else -1
        ab_t, ab_s = ab[t], (ab[s] if s >= 0 else 1.0)
        beta = 1.0 - ab_t / ab_s                              # effective β of the (strided) step
        c0 = math.sqrt(ab_s) * beta / (1.0 - ab_t)
        ck = math.sqrt(1.0 - beta) * (1.0 - ab_s) / (1.0 - ab_t)
        var = 0.0 if s < 0 else ((1.0 - ab_s) / (1.0 - ab_t) * beta if variance == "beta_tilde" else beta)
        plan.append((t, pred.sa[t], pred.s1a[t], c0, ck, math.sqrt(var)))
    return plan


def ddim_plan(sched: Schedule, pred: Predictor, ts: list[int]) -> list[tuple]:
    """DDIM (η = 0) as linear steps: with ε̂ = (x_t - sqrt ᾱ_t·x̂0)/sqrt(1-ᾱ_t)
    (what :class:`Predictor` returns once x̂0 is clipped, and algebraically what it returns otherwise),
    x_s = sqrt ᾱ_s·x̂0 + sqrt(1-ᾱ_s)·ε̂ = c0·x̂0 + ck·x_t with
    c0 = sqrt ᾱ_s - sqrt(1-ᾱ_s)·sqrt ᾱ_t/sqrt(1-ᾱ_t), ck = sqrt(1-ᾱ_s)/sqrt(1-ᾱ_t); the last step x = x̂0.
    Rows (t, sqrt ᾱ_t, sqrt(1-ᾱ_t), c0, ck, σ = 0)."""
    ab = sched.alpha_bar_floats
    plan = []
    for i, t in enumerate(ts):
        s = ts[i + 1] if i + 1 < len(ts) else -1
        if s < 0:
            c0, ck = 1.0, 0.0
        else:
            ck = math.sqrt(1.0 - ab[s]) / pred.s1a[t]
            c0 = math.sqrt(ab[s]) - ck * pred.sa[t]
        plan.append((t, pred.sa[t], pred.s1a[t], c0, ck, 0.0))
    return plan


def dpmpp_plan(sched: Schedule, pred: Predictor, ts: list[int]) -> list[tuple]:
    """DPM-Solver++(2M) as linear steps: x_s = (σ_s/σ_t)·x_t − α_s·expm1(−h)·D,
    D = (1 + 1/(2r))·x̂0 − 1/(2r)·x̂0_prev (D = x̂0 at the first step), the last step x = x̂0.
    Rows (t, sqrt ᾱ_t, sqrt(1-ᾱ_t), c0, ck, σ = 0, cp) with x_s = c0·x̂0 + ck·x_t + cp·x̂0_prev."""
    ab = sched.alpha_bar_floats
    lam = lambda a: 0.5 * math.log(a / (1.0 - a))
    plan, h_prev = [], None
    for i, t in enumerate(ts):
        s = ts[i + 1] if i + 1 < len(ts) else -1
        if s < 0:
            plan.append((t, pred.sa[t], pred.s1a[t], 1.0, 0.0, 0.0, 0.0))
            break
        h = lam(ab[s]) - lam(ab[t])
        m = -math.sqrt(ab[s]) * math.expm1(-h)
        ck = math.sqrt(1.0 - ab[s]) / math.sqrt(1.0 - ab[t])
        if h_prev is None:
            c0, cp = m, 0.0
        else:
            r = h_prev / h
            c0, cp = m * (1.0 + 0.5 / r), -m * (0.5 / r)
        plan.append((t, pred.sa[t], pred.s1a[t], c0, ck, 0.0, cp))
        h_prev = h
    return plan


def plan(sampler: str, sched: Schedule, pred: Predictor, ts: list[int], variance: str) -> list[tuple]:
    """The plan of ``sampler`` ("ddpm" | "ddim" | "dpmpp"), run by :func:`run_plan` and the native sampler."""
    check_sampler(sampler)
    if sampler == "ddpm":
        return ancestral_plan(sched, pred, ts, variance)
    return ddim_plan(sched, pred, ts) if sampler == "ddim" else dpmpp_plan(sched, pred, ts)


def run_plan(net: NetFn, pred: Predictor, noise: torch.Tensor, rows: list[tuple]) -> torch.Tensor:
    """Every sampler as its plan of linear steps (the only definition of their updates; the native
    sampler runs the same rows): per row (t, ·, ·, c0, ck, σ[, cp]), with x̂0 from the network at t,
    x ← c0·x̂0 + ck·x + cp·x̂0_prev + σ·z_{i+1}  (no noise after the last row)."""
    x, x0_prev = noise[0], None
    for i, row in enumerate(rows):
        t, c0, ck, sd = row[0], row[3], row[4], row[5]
        cp = row[6] if len(row) > 6 else 0.0
        x0, _ = pred(x, net(x, t), t)
        x_new = c0 * x0 + ck * x
        if cp:
            x_new = x_new + cp * x0_prev
        if sd and i + 1 < len(rows):
            x_new = x_new + sd * noise[i + 1]
        x, x0_prev = x_new, x0
    return x
