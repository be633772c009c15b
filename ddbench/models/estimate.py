"""The in-flight estimate of a method: which statistic of its model's draws the controller uses.

A method's ``estimate`` (task TOML, ``[methods]``) changes how a trained model is *queried* in flight,
never how it is trained, so the variants of one model share its cached training:

* ``draws = n`` and ``statistic = "mean" | "median"``: Ĥ = mean_i / median_i of n draws
  Ĥ^(i) ~ p(H | ζ_t, u_{t−1}), per element, in N (``draws = 1``: the model's own ``predict``, one draw
  for a stochastic model, the mean for a deterministic one);
* ``sampler`` / ``sampler_steps``: inference settings the model declares in
  :attr:`~ddbench.models.base.ResidualModel.inference_keys` (the DDPM: DDPM / DDIM / DPM-Solver++ and
  its number of steps).

The ablations task (``tasks/ablations.toml``) flies DM-AC with one draw, DDIM and the mean of
16 draws on the same trained models.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field

from ddbench.config import StrictModel
from ddbench.types import Context


class EstimateSpec(StrictModel):
    draws: int = Field(1, ge=1, le=256, description="draws per 30 Hz step the statistic is taken over")
    statistic: Literal["mean", "median"] = Field("mean", description="per-element statistic of the draws")
    sampler: str | None = Field(None, description="model inference setting (the DDPM: ddpm | ddim | dpmpp)")
    sampler_steps: int | None = Field(None, ge=1, le=1000, description="model inference setting: sampler steps")

    def inference(self) -> dict[str, Any]:
        """The model inference settings it sets (those not None)."""
        return {k: v for k, v in (("sampler", self.sampler), ("sampler_steps", self.sampler_steps)) if v is not None}

    def label(self) -> str:
        parts = [f"{self.statistic} of {self.draws}"] if self.draws > 1 else []
        parts += [f"{k}={v}" for k, v in self.inference().items()]
        return ", ".join(parts) or "one draw"


class DrawStatistic:
    """Ĥ = ``statistic`` over ``draws`` draws of ``model`` (B, horizon, 3), N; every other attribute is the
    model's. The draws come from a numpy generator reseeded by :meth:`seed`, as the model's own are."""

    def __init__(self, model, draws: int, statistic: str):
        self.model, self.draws, self.statistic = model, int(draws), statistic
        self._rng = np.random.default_rng(0)

    def __getattr__(self, name: str):
        return getattr(self.model, name)

    def seed(self, seed: int) -> None:
        self.model.seed(seed)
        self._rng = np.random.default_rng(seed)

    def predict(self, ctx: Context) -> np.ndarray:
        H = np.asarray(self.model.sample(ctx, self.draws, self._rng), dtype=float)   # (B, n, horizon, 3)
        return np.median(H, axis=1) if self.statistic == "median" else H.mean(axis=1)


def apply_estimate(model, spec: EstimateSpec | dict | None):
    """``model`` queried as ``spec`` says (inference settings set on it, wrapped in
    :class:`DrawStatistic` when ``draws > 1``); ``model`` itself when ``spec`` is None."""
    if spec is None:
        return model
    spec = EstimateSpec.model_validate(spec)
    if spec.inference():
        model.set_inference(**spec.inference())
    return DrawStatistic(model, spec.draws, spec.statistic) if spec.draws > 1 else model
