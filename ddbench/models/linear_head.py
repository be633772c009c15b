"""The linear head: any residual model, learning only what a ridge map of its condition leaves.

    Ĥ(c) = L(c) + M(c),    L = the ``ridge`` reference fitted on the training windows (cross-validated α,
                            :class:`ddbench.models.reference.RidgeModel`), M = the wrapped model fitted on
                            the residual targets H − L(c) (and history H − L(c_hist), for sequence models)

The distribution learned is the same p(H | c) — L is a fixed shift per condition — but M no longer has
to encode the strong, exactly linear dependences of H on the condition (H_z follows u_{t−1,z} one for one
across payloads). It is a task option for every model alike (``linear_head = true`` under
``[models.NAME]``, ``ddbench train --linear-head``), so that a comparison gives it to all models or to
none; the ablation task ``linear-head`` runs each model with and without it.

Checkpoint: ``model.json`` of the wrapped model's name with ``"linear_head": true``, the ridge map in
``linear-head/`` and the wrapped model in ``inner/`` (each an ordinary checkpoint).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ddbench.data.dataset import Normaliser
from ddbench.io import write_json
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import (
    FitReport,
    ResidualModel,
    exposes_features,
    load_registered,
    predicts_leading_steps,
)
from ddbench.models.reference import RidgeModel
from ddbench.models.torch_util import predict_in_chunks
from ddbench.types import Context

INNER, HEAD = "inner", "linear-head"


class LinearHead(ResidualModel):
    """Ĥ = ridge(c) + inner(c); ``name``, ``stochastic``, ``seed_dependent`` and ``devices`` are the inner model's."""

    def __init__(self, inner: ResidualModel):
        self.inner = inner
        self._inner_leading = predicts_leading_steps(inner)   # once: inspect.signature is ~20 µs a query
        self.head = RidgeModel(horizon=inner.horizon)
        self.horizon, self.preset, self.config = inner.horizon, inner.preset, inner.config
        self._rng = np.random.default_rng(0)

    # the wrapper is the inner model as far as registries, records and the contract are concerned
    name = property(lambda self: self.inner.name)                           # type: ignore[assignment]
    stochastic = property(lambda self: self.inner.stochastic)               # type: ignore[assignment]
    seed_dependent = property(lambda self: self.inner.seed_dependent)       # type: ignore[assignment]
    devices = property(lambda self: self.inner.devices)                     # type: ignore[assignment]
    device = property(lambda self: self.inner.device)                       # type: ignore[assignment]
    norm = property(lambda self: self.head.norm)                            # type: ignore[assignment]
    cond_dim = property(lambda self: self.inner.cond_dim)                   # type: ignore[assignment]
    features = property(lambda self: self.inner.features)                   # type: ignore[assignment]

    def to_device(self, device: str) -> LinearHead:
        self.inner.to_device(device)
        return self

    def seed(self, seed: int) -> None:
        self.inner.seed(seed)

    inference_keys = property(lambda self: self.inner.inference_keys)     # type: ignore[assignment]

    def set_inference(self, **settings) -> None:
        self.inner.set_inference(**settings)

    # ---- the residual data set ----------------------------------------------------------------
    def _shift(self, ctx: Context) -> tuple[np.ndarray, Context]:
        """(L(c) (B, h, 3), the context with its history residuals H − L(c_hist)) for one context."""
        lin = self.head.predict(ctx)
        c = dataclasses.replace(ctx)
        if ctx.hist_H.size:
            B, C = ctx.hist_H.shape[:2]
            hist_lin = self.head.predict(Context(ctx.hist_cond.reshape(B * C, -1)))[:, 0].reshape(B, C, 3)
            c.hist_H = np.where(ctx.hist_mask[..., None], ctx.hist_H - hist_lin, 0.0)
        return lin, c

    def _residual_split(self, split):
        if len(split) == 0:
            return split
        lin, c = self._shift(split.context())
        h = split.target.shape[1]
        target = np.array(split.target, dtype=float)
        target[:, :self.horizon] -= lin[:, :h]
        return dataclasses.replace(split, target=target.astype(np.float32),
                                   hist_H=c.hist_H.astype(np.float32))

    def fit(self, data, progress=None, **kw: Any) -> FitReport:
        head = self.head.fit(data)
        tr, va = self._residual_split(data.train), self._residual_split(data.val)
        res = dataclasses.replace(data, train=tr, val=va, norm=Normaliser.fit(tr.cond, tr.target))
        report = self.inner.fit(res, progress=progress, **kw)
        report.extra = {**report.extra, "linear_head": {"alpha": head.extra["alpha"], "val_rmse": head.val_rmse}}
        if len(data.val):       # the validation score of the whole model, in N (the inner one scored the residual)

            # of the first step only: an autoregressive inner model computes just that (one pass, not horizon)
            pred = predict_in_chunks(lambda ctx: self.predict(ctx, steps=1), data.val, 1024)
            report.val_rmse = first_step_rmse(pred, data.val.target)
        return report

    def predict(self, ctx: Context, steps: int | None = None) -> np.ndarray:
        """L(c) + inner(c'); ``steps``: only the leading steps are needed (passed on to an inner model
        that can compute fewer, :func:`~ddbench.models.base.predicts_leading_steps`)."""
        lin, c = self._shift(ctx)
        if steps is None or not self._inner_leading:
            return lin + self.inner.predict(c)
        out = self.inner.predict(c, steps=steps)
        return lin[:, :out.shape[1]] + out

    def feature_layer(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """The ridge map's layer (φ_L, W_L), joined with the inner model's (φ_M, W_M) where it exposes one:
        φ = [φ_L without its 1, φ_M], W = [W_L without its bias; W_M + the bias row] (Ĥ_1 = L + M is linear
        in both). For an inner model without one (the DDPM), the inner estimate is the part held fixed."""
        phi, W = self.head.feature_layer(ctx)
        if not exposes_features(type(self.inner)):
            return phi, W
        _, c = self._shift(ctx)
        phi_m, W_m = self.inner.feature_layer(c)
        W_m = W_m.copy()
        W_m[-1] += W[-1]
        return np.concatenate([phi[:, :-1], phi_m], axis=1), np.vstack([W[:-1], W_m])

    def sample(self, ctx: Context, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        lin, c = self._shift(ctx)
        return lin[:, None] + self.inner.sample(c, n, rng)

    def sample_seeded(self, ctx: Context, n: int, seeds) -> np.ndarray:
        """The inner model's seeded draws (batched where it batches them) plus the linear map."""
        lin, c = self._shift(ctx)
        return lin[:, None] + self.inner.sample_seeded(c, n, seeds)

    # ---- checkpoints ----------------------------------------------------------------------------
    def save(self, path: str | Path, provenance: dict[str, Any] | None = None) -> Path:
        directory = Path(path)
        self.inner.save(directory / INNER, provenance)
        self.head.save(directory / HEAD, provenance)
        write_json(directory / "model.json", {
            "model": self.inner.name, "linear_head": True, "horizon": self.horizon, "preset": self.preset,
            "config": self.config, "device": self.device, "features": self.features, "cond_dim": self.cond_dim,
            "norm": self.norm.to_dict(), "provenance": provenance or {}})
        return directory

    @classmethod
    def load(cls, path: str | Path, backend: str | None = None) -> LinearHead:
        directory = Path(path)
        obj = cls(load_registered(directory / INNER, backend=backend))
        obj.head = RidgeModel.load(directory / HEAD)
        return obj

    def _save_weights(self, directory: Path) -> None:      # save() writes both parts
        raise NotImplementedError

    def _load_weights(self, directory: Path) -> None:
        raise NotImplementedError
