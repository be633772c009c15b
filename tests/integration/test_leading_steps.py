"""A model that can compute only the leading steps of its horizon (``predict(ctx, steps=k)``, the GPT's
autoregressive rollout) is asked for ``reuse`` steps in flight: the same flight, fewer passes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset

from baselines.gpt2 import GPTResidualModel
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.models.base import predicts_leading_steps
from ddbench.models.linear_head import LinearHead

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def gpt():
    data = synthetic_dataset(n_flights=2, steps=120, horizon=8, seed=3)
    m = GPTResidualModel(horizon=8, preset="tiny", steps=30)
    m.fit(data)
    return m, data


class FullHorizonOnly:
    """The same model seen through ``predict(ctx)`` alone (as a plugin without ``steps`` is called)."""

    def __init__(self, model):
        self.model = model

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict(self, ctx):
        return self.model.predict(ctx)


def _ctx(data, B=6):
    return data.val.context(slice(0, B))


def test_leading_steps_are_the_first_steps_of_the_full_rollout(gpt):
    m, data = gpt
    full = m.predict(_ctx(data))
    assert predicts_leading_steps(m) and not predicts_leading_steps(FullHorizonOnly(m))
    for k in (1, 3):
        assert np.allclose(m.predict(_ctx(data), steps=k), full[:, :k], atol=1e-6)
    lh = LinearHead(m)
    lh.fit(data)
    assert np.allclose(lh.predict(_ctx(data), steps=2), lh.predict(_ctx(data))[:, :2], atol=1e-6)


def test_a_flight_asks_for_reuse_steps_and_flies_the_same(gpt):
    m, _ = gpt
    spec = FlightSpec(trajectory="hover", duration=2.0)
    calls = []
    real = m.predict

    def counting(ctx, steps=None):
        calls.append(steps)
        return real(ctx, steps=steps)

    m.predict = counting
    try:
        a = fly(spec, build_controller("ac", "paper", {}, has_model=True), m, [0, 1])
    finally:
        del m.predict
    b = fly(spec, build_controller("ac", "paper", {}, has_model=True), FullHorizonOnly(m), [0, 1])
    assert calls and set(calls) == {1}                       # reuse = 1: one rollout pass per query
    for la, lb in zip(a.logs, b.logs):
        assert np.allclose(la.df.filter(like="p").to_numpy(), lb.df.filter(like="p").to_numpy(), atol=1e-9)


def _fit_asking(model, data) -> tuple[object, list]:
    """``model.fit(data)`` and the ``steps`` of every GPT predict call it made."""
    asked, real = [], GPTResidualModel.predict

    def spy(self, ctx, steps=None):
        asked.append(steps)
        return real(self, ctx, steps=steps)

    GPTResidualModel.predict = spy
    try:
        return model.fit(data), asked
    finally:
        GPTResidualModel.predict = real


def test_training_validates_on_the_first_step_only_with_the_same_rmse():
    """fit's validation RMSE is of the first horizon step; it asks for that step alone (one forward
    pass per window instead of ``horizon``) and gets the RMSE the full rollout gives."""
    from ddbench.metrics.errors import first_step_rmse

    data = synthetic_dataset(n_flights=2, steps=120, horizon=8, seed=3)
    m = GPTResidualModel(horizon=8, preset="tiny", steps=30)
    rep, asked = _fit_asking(m, data)
    assert asked and set(asked) == {1}
    full = m.predict(data.val.context())
    assert rep.val_rmse == pytest.approx(first_step_rmse(full, data.val.target), rel=1e-6)
    # wrapped in the linear head, the whole model's validation asks for the first step too
    lh = LinearHead(GPTResidualModel(horizon=8, preset="tiny", steps=30))
    rep, asked = _fit_asking(lh, data)
    assert asked and set(asked) == {1}
    err = lh.predict(data.val.context())[:, 0] - data.val.target[:, 0]
    assert rep.val_rmse == pytest.approx(float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))), rel=1e-6)
