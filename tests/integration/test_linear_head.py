"""The linear head wraps any registered model: same contract (shapes, checkpoint round trip through
load_checkpoint, determinism), and a wrapped zero predictor is exactly the ridge reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset

from ddbench import registry
from ddbench.models import load_checkpoint
from ddbench.models.linear_head import LinearHead
from ddbench.models.reference import RidgeModel
from ddbench.train import build_model

torch.set_num_threads(1)
HORIZON = 4
#: the slow trainers run with fewer steps here; the oracle needs the simulator's truth
FAST = {"ddpm": {"steps": 60}, "gpt": {"steps": 40}}
NAMES = [n for n in registry.models.names() if n not in ("oracle", "oracle-delayed")]


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset(n_flights=5, steps=120, horizon=HORIZON, context=4, seed=2)


@pytest.mark.parametrize("name", NAMES)
def test_linear_head_wraps_every_model(name, data, tmp_path):
    m = LinearHead(build_model(name, "tiny", HORIZON, seed=0, **FAST.get(name, {})))
    m.fit(data)
    assert m.name == name
    ctx = data.val.context(slice(0, 6))
    m.seed(4)
    p = m.predict(ctx)
    assert p.shape == (6, HORIZON, 3) and np.all(np.isfinite(p))
    assert m.sample(ctx, 3, np.random.default_rng(0)).shape == (6, 3, HORIZON, 3)
    m2 = load_checkpoint(m.save(tmp_path / "ck"))
    assert isinstance(m2, LinearHead) and m2.name == name
    m.seed(4)
    m2.seed(4)
    np.testing.assert_allclose(m2.predict(ctx), m.predict(ctx), rtol=1e-6, atol=1e-6)


def test_zero_model_under_a_linear_head_is_the_ridge_reference(data):
    wrapped = LinearHead(build_model("zero", "tiny", HORIZON))
    wrapped.fit(data)
    ridge = RidgeModel(horizon=HORIZON)
    ridge.fit(data)
    ctx = data.val.context()
    np.testing.assert_array_equal(wrapped.predict(ctx), ridge.predict(ctx))


def test_the_inner_model_learns_the_residual_of_the_linear_map(data):
    """The wrapped model sees targets with the ridge map removed: their mean is ~0 in every axis."""
    m = LinearHead(build_model("mean", "tiny", HORIZON))
    m.fit(data)
    assert np.all(np.abs(m.inner.norm.H_mean) < 0.05 * np.abs(data.norm.H_std))
