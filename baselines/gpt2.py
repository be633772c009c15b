"""GPT residual model: a small causal transformer in the decision-transformer style (Chen et al. 2021).

Tokens over a window of K steps (slots j = 0…K−1, the current step t in slot K−1)::

    c_0, h_0, c_1, h_1, …, c_{K−2}, h_{K−2}, c_{K−1}        (2K − 1 tokens)

with c_j = E_c·norm.cond(ζ_j, u_{j−1}) + P[j] and h_j = E_h·norm.H(H_j) + P[j] (separate linear
embeddings per modality, P a learned embedding of the slot *within the window*, not absolute time).
Ĥ_j is read (linear head) at token c_j, so it depends on c_0…c_j and h_0…h_{j−1} only: the causal
mask is built here (``attention_mask``-style padding alone would leak the future, REFERENCE §6.3),
and combined with the padding mask of left-padded windows (each token may always attend to itself,
so an all-padding row has no empty softmax).

Blocks are pre-LN: x ← x + MHA(LN(x)), x ← x + MLP_4d(LN(x)) (GELU), then LN → head.

Training is teacher-forced with the measured H: every real c_j token is a target (the history's H_j
and the current H_t), MSE in normalised units; AdamW, linear warm-up, grad clip 0.25.

Horizon (``rollout="autoregressive"``): after Ĥ_t the window slides one step, Ĥ_t is written in as
the H token and, because the future condition is unknown, the last condition is repeated
(zero-order hold); Ĥ_{t+1} is read at the new last slot, and so on — ``horizon`` forward passes per
call. ``rollout="hold"`` repeats Ĥ_t (one pass).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from ddbench.config import StrictModel
from ddbench.errors import ConfigError
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.torch_util import (
    checkpoint_norm,
    load_state_dict,
    load_torch,
    predict_in_chunks,
    resolve_config,
    save_torch,
    train_loop,
    val_subset,
)
from ddbench.types import COND_DIM, H_DIM, Context

FORMAT, VERSION = "ddbench-gpt", 1


class GPTConfig(StrictModel):
    context: int = Field(20, ge=1)         # K: window length in steps, the current step included
    width: int = Field(128, ge=1)
    layers: int = Field(3, ge=1)
    heads: int = Field(1, ge=1)
    dropout: float = Field(0.1, ge=0, lt=1)
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = 1e-4
    warmup: int = Field(10000, ge=0)
    batch: int = Field(64, ge=1)
    steps: int = Field(100000, ge=1)
    clip: float = 0.25
    rollout: Literal["autoregressive", "hold"] = "autoregressive"
    seed: int = 0


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # 1500 steps, chosen on the validation RMSE of the training sets (never on a test flight): it stops
    # falling after ~500-1500 steps while the training loss keeps falling (overfitting), so the earlier
    # 3000 steps cost 2x the training for no better model; 1000 were worse on agile's set
    # (docs/speed-notes.md, "GPT training").
    "cpu": {"steps": 1500, "warmup": 300, "lr": 3e-4},
    "tiny": {"context": 10, "width": 32, "layers": 2, "heads": 1, "dropout": 0.0, "lr": 2e-3,
             "warmup": 50, "batch": 32, "steps": 400},
}


@functools.cache
def _modules():
    class SelfAttention(nn.Module):
        def __init__(self, d: int, heads: int, dropout: float):
            super().__init__()
            if d % heads:
                raise ConfigError(f"gpt config: width {d} must be divisible by heads {heads}")
            self.h, self.p = heads, dropout
            self.qkv = nn.Linear(d, 3 * d)
            self.proj = nn.Linear(d, d)
            self.drop = nn.Dropout(dropout)

        def forward(self, x, mask):           # x (B, T, d), mask (B, 1, T, T) bool, True = attend
            B, T, d = x.shape
            q, k, v = self.qkv(x).view(B, T, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                               dropout_p=self.p if self.training else 0.0)
            return self.drop(self.proj(y.transpose(1, 2).reshape(B, T, d)))

    class Block(nn.Module):
        def __init__(self, d: int, heads: int, dropout: float):
            super().__init__()
            self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
            self.attn = SelfAttention(d, heads, dropout)
            self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d), nn.Dropout(dropout))

        def forward(self, x, mask):
            x = x + self.attn(self.ln1(x), mask)
            return x + self.mlp(self.ln2(x))

    class GPTNet(nn.Module):
        """(cond (B,K,12), H (B,K−1,3), real (B,K) bool) → Ĥ at every cond token (B,K,3), normalised."""

        def __init__(self, K: int, d: int, layers: int, heads: int, dropout: float, cond_dim: int = COND_DIM):
            super().__init__()
            self.K = K
            self.embed_c = nn.Linear(cond_dim, d)
            self.embed_h = nn.Linear(H_DIM, d)
            self.pos = nn.Embedding(K, d)
            self.ln_in = nn.LayerNorm(d)
            self.drop = nn.Dropout(dropout)
            self.blocks = nn.ModuleList([Block(d, heads, dropout) for _ in range(layers)])
            self.ln_f = nn.LayerNorm(d)
            self.head = nn.Linear(d, H_DIM)
            T = 2 * K - 1
            self.register_buffer("causal", torch.tril(torch.ones(T, T, dtype=torch.bool)), persistent=False)
            self.register_buffer("eye", torch.eye(T, dtype=torch.bool), persistent=False)

        def hidden(self, cond, H, real):
            """The final-LayerNorm state at every cond token (B, K, d): what the linear head reads."""
            B, K, _ = cond.shape
            P = self.pos.weight[:K]
            tc = self.embed_c(cond) + P
            th = self.embed_h(H) + P[:K - 1]
            x = torch.empty(B, 2 * K - 1, tc.shape[-1], dtype=tc.dtype, device=tc.device)
            x[:, 0::2] = tc
            x[:, 1::2] = th
            tok_real = torch.empty(B, 2 * K - 1, dtype=torch.bool, device=real.device)
            tok_real[:, 0::2] = real
            tok_real[:, 1::2] = real[:, :K - 1]
            T = 2 * K - 1
            mask = (self.causal[:T, :T] & tok_real[:, None, :]) | self.eye[:T, :T]
            x = self.drop(self.ln_in(x))
            for blk in self.blocks:
                x = blk(x, mask[:, None])
            return self.ln_f(x[:, 0::2])

        def forward(self, cond, H, real):
            return self.head(self.hidden(cond, H, real))

    return GPTNet


def build_net(cfg: GPTConfig, cond_dim: int = COND_DIM):
    torch.manual_seed(cfg.seed)
    return _modules()(cfg.context, cfg.width, cfg.layers, cfg.heads, cfg.dropout, cond_dim)


def window_arrays(cond_n, hist_cond_n, hist_H_n, hist_mask, K: int):
    """Left-padded windows of K slots (numpy, normalised): cond (N,K,w), H (N,K−1,3), real (N,K)
    (w = the condition width, 12 by default). Padding entries are zeroed so their stored values cannot matter."""
    N, C = len(cond_n), hist_mask.shape[1]
    n_h = min(C, K - 1)
    wc = np.zeros((N, K, cond_n.shape[-1]), np.float32)
    wh = np.zeros((N, K - 1, H_DIM), np.float32)
    real = np.zeros((N, K), bool)
    if n_h:
        m = hist_mask[:, C - n_h:].astype(bool)
        wc[:, K - 1 - n_h:K - 1] = np.where(m[..., None], hist_cond_n[:, C - n_h:], 0.0)
        wh[:, K - 1 - n_h:] = np.where(m[..., None], hist_H_n[:, C - n_h:], 0.0)
        real[:, K - 1 - n_h:K - 1] = m
    wc[:, K - 1] = cond_n
    real[:, K - 1] = True
    return wc, wh, real


class GPTResidualModel(ResidualModel):
    """Causal transformer over the (ζ, u_prev, H) history; deterministic at inference (eval mode)."""

    name = "gpt"
    stochastic = False
    devices = ("cpu", "cuda")

    def __init__(self, horizon: int = 16, preset: str = "tiny", **config: Any):
        super().__init__(horizon, preset, **config)
        self.cfg = resolve_config(GPTConfig, PRESETS, preset, config, self.name)
        self.net = None

    def _windows(self, cond, hist_cond, hist_H, hist_mask):
        n = self.norm
        return window_arrays(n.cond(cond), n.cond(hist_cond), n.H(hist_H), hist_mask, self.cfg.context)

    def fit(self, data, progress=None, checkpoint_dir=None, resume: bool = False) -> FitReport:
        """AdamW with warm-up on the masked MSE of every H token (teacher forcing).
        ``checkpoint_dir``/``resume``: see :func:`ddbench.models.torch_util.train_loop`."""

        self.check_data(data)
        self.norm = checkpoint_norm(data.norm)
        self.net = build_net(self.cfg, self.cond_dim).to(self.device)
        tr = data.train
        wc, wh, real = self._windows(tr.cond, tr.hist_cond, tr.hist_H, tr.hist_mask)
        target = np.concatenate([wh, self.norm.H(tr.target[:, :1]).astype(np.float32)], axis=1)
        dev = self.device
        WC, WH, R, Y = (torch.as_tensor(a, device=dev) for a in (wc, wh, real, target))
        w = R.float()[..., None]
        net = self.net
        net.train()

        def step_fn(idx):
            i = torch.as_tensor(idx, device=dev)
            err = (net(WC[i], WH[i], R[i]) - Y[i]) ** 2 * w[i]
            return err.sum() / (w[i].sum() * H_DIM)

        c = self.cfg
        val = val_subset(data.val, seed=c.seed)

        def first_step(ctx):
            # validation scores the first horizon step only: one forward pass, not ``horizon``
            return self.predict(ctx, steps=1)

        def val_fn():
            net.eval()
            r = first_step_rmse(first_step(val.context()), val.target)
            net.train()
            return r

        rep = train_loop(self.name, self.preset, params=list(net.parameters()), step_fn=step_fn,
                         n_train=len(tr), steps=c.steps, batch=c.batch, lr=c.lr, weight_decay=c.weight_decay,
                         warmup=c.warmup, clip=c.clip, adamw=True, seed=c.seed, progress=progress,
                         val_fn=val_fn if len(val) else None, val_every=max(1, c.steps // 10), module=net,
                         checkpoint_path=Path(checkpoint_dir) / "gpt_train_state.pt" if checkpoint_dir else None,
                         checkpoint_every=max(1, c.steps // 20), resume=resume)
        net.eval()
        if len(data.val):
            rep.val_rmse = first_step_rmse(predict_in_chunks(first_step, data.val, 1024), data.val.target)
        rep.extra = {"n_params": int(sum(p.numel() for p in net.parameters())), "context": c.context,
                     "rollout": c.rollout}
        return rep

    def predict(self, ctx: Context, steps: int | None = None) -> np.ndarray:
        """(B, n, 3) in N: the first n = ``steps`` (default ``horizon``) steps of the rollout — the
        rollout is causal, so step k is the same whatever n (the closed loop asks for ``reuse``)."""

        self.check_context(ctx)
        n = self.horizon if steps is None else max(1, min(int(steps), self.horizon))
        wc, wh, real = self._windows(ctx.cond, ctx.hist_cond, ctx.hist_H, ctx.hist_mask)
        out = np.empty((ctx.batch, n, H_DIM))
        with torch.inference_mode():
            dev = self.device
            c, h, m = (torch.from_numpy(a).to(dev) for a in (wc, wh, real))
            passes = n if self.cfg.rollout == "autoregressive" else 1
            ones = torch.ones(len(m), 1, dtype=torch.bool, device=dev)
            for k in range(passes):
                y = self.net(c, h, m)[:, -1]
                out[:, k] = y.cpu().numpy()
                if k < passes - 1:      # slide: write Ĥ as the H token, hold the last condition
                    c = torch.cat([c[:, 1:], c[:, -1:]], 1)
                    h = torch.cat([h[:, 1:], y[:, None]], 1)
                    m = torch.cat([m[:, 1:], ones], 1)
            if passes == 1:
                out[:] = out[:, :1]
        return self.norm.H_inv(out)

    def feature_layer(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """φ = [the last cond token's final-LayerNorm state, 1], W = the linear head in N (Ĥ_1 = φ W)."""

        self.check_context(ctx)
        wc, wh, real = self._windows(ctx.cond, ctx.hist_cond, ctx.hist_H, ctx.hist_mask)
        with torch.inference_mode():
            c, h, m = (torch.from_numpy(a).to(self.device) for a in (wc, wh, real))
            z = self.net.hidden(c, h, m)[:, -1].cpu().numpy().astype(np.float64)
            W = self.net.head.weight.cpu().numpy().astype(np.float64)
            b = self.net.head.bias.cpu().numpy().astype(np.float64)
        std, mean = np.asarray(self.norm.H_std, float), np.asarray(self.norm.H_mean, float)
        return np.concatenate([z, np.ones((len(z), 1))], axis=1), np.vstack([W.T * std, b[None] * std + mean])

    def _save_weights(self, directory: Path) -> None:
        save_torch(Path(directory) / "gpt.pt", FORMAT, VERSION, self.net.state_dict())

    def _load_weights(self, directory: Path) -> None:
        path = Path(directory) / "gpt.pt"
        state = load_torch(path, FORMAT, VERSION)
        self.net = build_net(self.cfg, self.cond_dim)
        load_state_dict(self.net, state, path, self.name)
        self.net.to(self.device).eval()

    def _move(self, device: str) -> None:
        if self.net is not None:
            self.net.to(device)
