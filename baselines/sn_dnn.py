"""SN-DNN residual model (Neural Lander, Shi et al. 2019): a ReLU MLP with spectrally normalised
weights, so the learned residual is Lipschitz-bounded.

Map (normalised units, ``x_n = norm.cond(cond)``, ``y_n = norm.H(H)``)::

    y_n = W_L σ(W_{L-1} … σ(W_1 x_n + b_1) …) + b_L,   σ = ReLU,   y_n ∈ R^{horizon·3}

The network predicts the whole horizon at once (output horizon×3, not the first step repeated).
After every optimiser step each weight is projected ``W ← W·min(1, c/‖W‖₂)`` with
``c = γ^(1/L)`` (exact spectral norm via ``torch.linalg.matrix_norm(ord=2)``, not torch's
approximate ``spectral_norm`` parametrisation — REFERENCE §6.2), so the network's Lipschitz
constant in normalised units is ≤ ∏‖W_i‖₂ ≤ γ (ReLU is 1-Lipschitz). In raw units (N per SI unit
of the condition) the bound becomes γ·max(σ_H)/min(σ_cond).

Presets: ``tiny`` and ``paper`` use Neural Lander's hidden sizes [25, 30, 15] (paper: Adam 1e-3,
batch 16, 5 epochs); ``cpu`` uses Neural-Fly's [50, 60, 50]. γ = 16 by default (‖W‖₂ ≤ 2 for 4 layers).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field
from torch import nn

from ddbench.config import StrictModel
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
from ddbench.types import H_DIM, Context


class SNDNNConfig(StrictModel):
    hidden: list[int] = [25, 30, 15]  # noqa: RUF012 (pydantic copies defaults)
    gamma: float = Field(16.0, gt=0)            # Lipschitz bound in normalised units
    spectral_norm: bool = True      # False = unconstrained control (for tests / ablations)
    lr: float = Field(1e-3, gt=0)
    batch: int = Field(64, ge=1)
    steps: int | None = Field(400, ge=1)        # None: epochs × ceil(N / batch)
    epochs: int = Field(5, ge=1)
    seed: int = 0


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"hidden": [25, 30, 15], "batch": 64, "steps": 600},
    "cpu": {"hidden": [50, 60, 50], "batch": 128, "steps": 4000},
    "paper": {"hidden": [25, 30, 15], "batch": 16, "steps": None, "epochs": 5},
}


def build_mlp(n_in: int, hidden: list[int], n_out: int):
    dims = [n_in, *hidden, n_out]
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def project_spectral(net, c: float) -> None:
    """W ← W·min(1, c/‖W‖₂) for every Linear layer (exact largest singular value)."""

    with torch.no_grad():
        for m in net:
            if isinstance(m, torch.nn.Linear):
                s = torch.linalg.matrix_norm(m.weight, ord=2)
                if s > c:
                    m.weight.mul_(c / s)


class SNDNNResidualModel(ResidualModel):
    """Spectrally normalised ReLU MLP: cond (cond_dim, 12 by default) → residual horizon (horizon×3). Deterministic."""

    name = "sn-dnn"
    stochastic = False
    devices = ("cpu", "cuda")

    def __init__(self, horizon: int = 16, preset: str = "tiny", **config: Any):
        super().__init__(horizon, preset, **config)
        self.cfg = resolve_config(SNDNNConfig, PRESETS, preset, config, self.name)
        self.net = None
        self._cache: dict[str, Any] = {}

    # ---- helpers --------------------------------------------------------------------------
    def _build(self):
        torch.manual_seed(self.cfg.seed)
        self.net = build_mlp(self.cond_dim, self.cfg.hidden, self.horizon * H_DIM).float().to(self.device)

    def _move(self, device: str) -> None:
        if self.net is not None:
            self.net.to(device)
            self._prepare()

    def _prepare(self) -> None:
        """Cache the normaliser as float32 tensors for a lean predict()."""

        n = self.norm
        self._cache = {k: torch.as_tensor(np.asarray(getattr(n, k)), dtype=torch.float32, device=self.device)
                       for k in ("cond_mean", "cond_std", "H_mean", "H_std")}
        self.net.eval()

    @property
    def n_layers(self) -> int:
        return len(self.cfg.hidden) + 1

    def lipschitz_bound(self) -> float:
        """∏_i ‖W_i‖₂ — an upper bound on the network's Lipschitz constant (normalised units)."""

        with torch.no_grad():
            return float(np.prod([float(torch.linalg.matrix_norm(m.weight, ord=2))
                                  for m in self.net if isinstance(m, torch.nn.Linear)]))

    # ---- contract -------------------------------------------------------------------------
    def fit(self, data, progress=None, checkpoint_dir=None, resume: bool = False) -> FitReport:
        """Adam on the MSE of normalised H over the horizon, spectral projection after each step.
        ``checkpoint_dir``/``resume``: see :func:`ddbench.models.torch_util.train_loop`."""

        self.check_data(data)
        self.norm = checkpoint_norm(data.norm)
        self._build()
        tr = data.train
        dev = self.device
        X = torch.as_tensor(self.norm.cond(tr.cond), dtype=torch.float32, device=dev)
        Y = torch.as_tensor(self.norm.H(tr.target[:, :self.horizon]).reshape(len(tr), -1), dtype=torch.float32,
                            device=dev)
        c = self.cfg.gamma ** (1.0 / self.n_layers)
        steps = self.cfg.steps if self.cfg.steps is not None else \
            self.cfg.epochs * int(np.ceil(len(tr) / self.cfg.batch))
        net = self.net
        net.train()

        def step_fn(idx):
            i = torch.as_tensor(idx, device=dev)
            return torch.mean((net(X[i]) - Y[i]) ** 2)

        after = (lambda: project_spectral(net, c)) if self.cfg.spectral_norm else None
        if after is not None:
            after()
        val = val_subset(data.val, seed=self.cfg.seed)

        def val_fn():
            net.eval()
            self._prepare()
            r = first_step_rmse(self.predict(val.context()), val.target)
            net.train()
            return r

        rep = train_loop(self.name, self.preset, params=list(net.parameters()), step_fn=step_fn,
                         n_train=len(tr), steps=steps, batch=self.cfg.batch, lr=self.cfg.lr,
                         seed=self.cfg.seed, after_step=after, progress=progress,
                         val_fn=val_fn if len(val) else None, val_every=max(1, steps // 10), module=net,
                         checkpoint_path=Path(checkpoint_dir) / "sn_dnn_train_state.pt" if checkpoint_dir else None,
                         checkpoint_every=max(1, steps // 20), resume=resume)
        self._prepare()
        if len(data.val):
            rep.val_rmse = first_step_rmse(predict_in_chunks(self.predict, data.val), data.val.target)
        rep.extra = {"lipschitz_bound": self.lipschitz_bound(), "gamma": self.cfg.gamma,
                     "spectral_norm": self.cfg.spectral_norm,
                     "n_params": int(sum(p.numel() for p in net.parameters()))}
        return rep

    def predict(self, ctx: Context) -> np.ndarray:
        self.check_context(ctx)
        c = self._cache
        with torch.inference_mode():
            x = (torch.as_tensor(ctx.cond, dtype=torch.float32, device=self.device) - c["cond_mean"]) / c["cond_std"]
            y = self.net(x).reshape(len(x), self.horizon, H_DIM) * c["H_std"] + c["H_mean"]
        return y.cpu().numpy().astype(np.float64)

    def feature_layer(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """φ = [the last hidden layer's activations, 1], W = the output layer's first-step rows in N
        (its weights are the spectrally projected ones: the projection is applied to them in place)."""

        self.check_context(ctx)
        c = self._cache
        with torch.inference_mode():
            x = (torch.as_tensor(ctx.cond, dtype=torch.float32, device=self.device) - c["cond_mean"]) / c["cond_std"]
            h = self.net[:-1](x).cpu().numpy().astype(np.float64)
            out = self.net[-1]
            W, b = out.weight[:H_DIM].cpu().numpy().astype(np.float64), out.bias[:H_DIM].cpu().numpy().astype(np.float64)
        std, mean = np.asarray(self.norm.H_std, float), np.asarray(self.norm.H_mean, float)
        return np.concatenate([h, np.ones((len(h), 1))], axis=1), np.vstack([W.T * std, b[None] * std + mean])

    def _save_weights(self, directory: Path) -> None:
        save_torch(Path(directory) / "sn_dnn.pt", "ddbench-sn-dnn", 1, self.net.state_dict())

    def _load_weights(self, directory: Path) -> None:
        path = Path(directory) / "sn_dnn.pt"
        state = load_torch(path, "ddbench-sn-dnn", 1)
        self._build()
        load_state_dict(self.net, state, path, self.name)
        self._prepare()
