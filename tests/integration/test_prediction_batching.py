"""`eval prediction` batches windows (and draws) into few model calls: the scores must not depend on
the batching, for every model type, and a window's draws must come from its own seed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset, synthetic_logs

from baselines.gp import GPResidualModel
from baselines.gpt2 import GPTResidualModel
from baselines.sn_dnn import SNDNNResidualModel
from ddbench.errors import UserError
from ddbench.eval.prediction import evaluate_model, model_outputs
from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.ddpm.model import DDPMResidualModel
from ddbench.models.linear_head import LinearHead
from ddbench.models.reference import IndiModel, NominalModel, RidgeModel
from ddbench.types import Context

torch.set_num_threads(1)
H = 8                                   # horizon of every model here (rmse_h1/h4/h8 are scored)


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset(n_flights=3, steps=100, horizon=H, seed=2)


@pytest.fixture(scope="module")
def test_logs():
    return synthetic_logs(n_flights=2, steps=110, seed=7)        # 2 × 83 scored windows, 28 drawn each


@pytest.fixture(scope="module")
def short_logs():
    return synthetic_logs(n_flights=1, steps=60, seed=8)         # 33 scored windows, 11 drawn


@pytest.fixture(scope="module")
def ddpm(data):
    m = DDPMResidualModel(horizon=H, preset="tiny", steps=40, eval_every=40, val_rows=4)
    m.fit(data)
    return m


def _numeric(rows):
    """The scores of each row (not its labels: flight, payload, speed)."""
    return [{k: v for k, v in r.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
             and k not in ("flight", "payload", "speed")} for r in rows]


def _assert_rows_close(a, b, atol, rel=0.0):
    assert len(a) == len(b) > 0
    for ra, rb in zip(_numeric(a), _numeric(b)):
        assert ra.keys() == rb.keys() and {"es_h8", "cov90_h4", "energy_score", "mmd"} <= ra.keys()
        for k in ra:
            assert ra[k] == pytest.approx(rb[k], rel=rel, abs=atol, nan_ok=True), k


class _GPLike(ResidualModel):
    """A fast stand-in for the GP: deterministic mean (the training mean), draws mean + N(0, 0.1²)
    from the generator it is given, like the GP's (stochastic = False)."""

    name = "gp-like"

    def fit(self, data, progress=None):
        self.check_data(data)
        self.norm = data.norm
        return FitReport(self.name, self.preset)

    def predict(self, ctx):
        self.check_context(ctx)
        return np.broadcast_to(self.norm.H_mean + 0.1 * np.tanh(ctx.cond[:, None, :3]), (ctx.batch, self.horizon, 3))

    def sample(self, ctx, n, rng=None):
        return self.predict(ctx)[:, None] + 0.1 * rng.standard_normal((ctx.batch, n, 1, 3))

    def _save_weights(self, directory):
        pass

    def _load_weights(self, directory):
        pass


_slow = pytest.mark.slow     # the fast cases (references, gp-like) cover the same property


@pytest.mark.parametrize("make, rel", [
    (lambda: NominalModel(horizon=H), 0.0), (lambda: IndiModel(horizon=H), 0.0), (lambda: RidgeModel(horizon=H), 0.0),
    (lambda: _GPLike(horizon=H), 0.0),
    pytest.param(lambda: GPResidualModel(horizon=H, preset="tiny", points=12), 0.0, marks=_slow),
    pytest.param(lambda: SNDNNResidualModel(horizon=H, preset="tiny", steps=30), 1e-6, marks=_slow),
    pytest.param(lambda: GPTResidualModel(horizon=H, preset="tiny", steps=5, context=8, width=16, layers=1, heads=1),
                 1e-6, marks=_slow),
], ids=["nominal", "indi", "ridge", "gp-like", "gp", "sn-dnn", "gpt"])
def test_deterministic_models_score_the_same_in_one_batch_and_in_small_ones(make, rel, data, test_logs):
    """Whole-flight batches give the metrics of 48-window calls to 1e-9 (models that draw from the
    generator they are given, the GP: the chunks continue one generator, so even the energy score
    and coverage are unchanged). The float32
    torch nets (SN-DNN, GPT) to 1e-6 relative: a float32 matrix product's rounding depends on how many
    rows it multiplies (measured: 1e-9 relative differences)."""
    m = make()
    m.fit(data)
    _assert_rows_close(evaluate_model(m, test_logs), evaluate_model(m, test_logs, batch_rows=48), atol=1e-9, rel=rel)


def test_ddpm_batched_draws_equal_the_row_by_row_draws(ddpm, data):
    """sample_seeded stacks rows × draws into one sampler call; row i's draws equal those of the
    one-row calls under seeds[i] (the base-class loop) to 1e-5 N — and differ between two rows with the
    same condition but other seeds (the seed, not the batch position, decides the draws)."""
    ctx = data.val.context(slice(0, 6))
    ctx.cond[5] = ctx.cond[4]
    seeds = np.array([11, 12, 13, 14, 15, 16], dtype=np.uint64)
    batched = ddpm.sample_seeded(ctx, 5, seeds)
    loop = ResidualModel.sample_seeded(ddpm, ctx, 5, seeds)
    assert batched.shape == (6, 5, H, 3)
    np.testing.assert_allclose(batched, loop, rtol=0, atol=1e-5)
    assert np.abs(batched[4] - batched[5]).max() > 1e-2
    # the same seed gives the same draws in another batch, at another position
    again = ddpm.sample_seeded(Context(ctx.cond[[3, 0]]), 5, seeds[[3, 0]])
    np.testing.assert_allclose(again, batched[[3, 0]], rtol=0, atol=1e-5)
    with pytest.raises(UserError, match="one seed per context row"):
        ddpm.sample_seeded(ctx, 5, seeds[:2])


def test_ddpm_scores_do_not_depend_on_the_batch_size(ddpm, short_logs):
    """A flight scored in calls of the default size (all windows at once) and in 4-row calls (one window's 4
    draws per call) gives the same scores to 1e-5; another evaluation seed gives other draws."""
    big = evaluate_model(ddpm, short_logs, n_samples=4)
    _assert_rows_close(big, evaluate_model(ddpm, short_logs, n_samples=4, batch_rows=4), atol=1e-5)
    other = evaluate_model(ddpm, short_logs, n_samples=4, seed=1)
    assert abs(other[0]["energy_score"] - big[0]["energy_score"]) > 1e-6


def test_linear_head_passes_the_batched_draws_through(ddpm, data):
    lh = LinearHead(DDPMResidualModel(horizon=H, preset="tiny", steps=10, eval_every=10, val_rows=4))
    lh.fit(data)
    ctx = data.val.context(slice(0, 4))
    seeds = np.arange(4, dtype=np.uint64)
    np.testing.assert_allclose(lh.sample_seeded(ctx, 3, seeds), ResidualModel.sample_seeded(lh, ctx, 3, seeds),
                               rtol=0, atol=1e-5)


class _NoisyPlugin(ResidualModel):
    """A stochastic plugin without a batched entry point: Ĥ = training mean + N(0, 1) per draw; it
    records the rows of every call."""

    name = "noisy-plugin"
    stochastic = True

    def __init__(self, horizon=H, **kw):
        super().__init__(horizon, "tiny")
        self.calls: list[int] = []

    def fit(self, data, progress=None):
        self.check_data(data)
        self.norm = data.norm
        return FitReport(self.name, self.preset)

    def predict(self, ctx):
        return self.sample(ctx, 1, self._rng)[:, 0]

    def sample(self, ctx, n, rng=None):
        self.check_context(ctx)
        self.calls.append(ctx.batch * n)
        return self.norm.H_mean + rng.standard_normal((ctx.batch, n, self.horizon, 3))

    def _save_weights(self, directory):
        pass

    def _load_weights(self, directory):
        pass


def test_a_plugin_without_a_batched_entry_point_is_scored_through_the_loop(data, test_logs):
    """The default sample_seeded calls the plugin once per window with that window's seed: finite
    scores, the same with three rows per call."""
    m = _NoisyPlugin()
    m.fit(data)
    rows = evaluate_model(m, test_logs[:1], n_samples=8)
    assert max(m.calls) == 8 and len(m.calls) == 83 + 28
    assert all(np.isfinite(v) for v in _numeric(rows)[0].values())
    _assert_rows_close(rows, evaluate_model(m, test_logs[:1], n_samples=8, batch_rows=3), atol=1e-12)


def test_model_calls_stay_within_the_row_budget(ddpm, test_logs):
    """No sampler call gets more than batch_rows rows (window × draw): the memory bound."""
    seen = []
    orig = ddpm._sample_N

    def spy(cond, *a, **kw):
        seen.append(len(cond))
        return orig(cond, *a, **kw)

    ddpm._sample_N = spy
    try:
        w_ctx = lambda r: Context(np.zeros((40, 12))[r])
        pred, samp = model_outputs(ddpm, w_ctx, np.arange(20, 60), np.arange(0, 40, 3), 8, 0, 0, batch_rows=30)
    finally:
        del ddpm._sample_N
    assert pred.shape == (40, H, 3) and samp.shape == (14, 8, H, 3)
    assert max(seen) <= 30 and sum(seen) == 40 + 14 * 8
    # identical conditions at different steps: different draws (one seed per window)
    assert np.abs(samp[0] - samp[1]).max() > 1e-2 and np.abs(pred[0] - pred[1]).max() > 1e-2
