"""DDPM residual model: schedule, network, samplers, training on a bimodal residual, persistence."""

from __future__ import annotations

import math

import diptest
import numpy as np
import pytest
import torch

from ddbench.data.dataset import Normaliser, SequenceDataset, SequenceSplit
from ddbench.errors import DataError, UserError
from ddbench.models.ddpm.core import DiffusionCore
from ddbench.models.ddpm.model import WEIGHTS, DDPMResidualModel
from ddbench.models.ddpm.schedule import Schedule, cosine_betas, trailing_timesteps
from ddbench.models.ddpm.unet import TemporalUnet, n_params
from ddbench.types import Context

torch.set_num_threads(1)
HORIZON = 8


def bimodal_split(n: int, seed: int, horizon: int = HORIZON) -> SequenceSplit:
    """H_x = 0.8 sin(c_0), H_y = 0.5 c_1 (smooth in the condition); H_z = ±1 N with p = 1/2 (hidden regime)."""
    rng = np.random.default_rng(seed)
    cond = rng.normal(size=(n, 12)).astype(np.float32)
    regime = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    H = np.zeros((n, horizon, 3), np.float32)
    H[:, :, 0] = 0.8 * np.sin(cond[:, :1])
    H[:, :, 1] = 0.5 * cond[:, 1:2]
    H[:, :, 2] = regime[:, None]
    z = np.zeros((n, 0, 12), np.float32)
    return SequenceSplit(cond, H, z, np.zeros((n, 0, 3), np.float32), np.zeros((n, 0), bool),
                         np.zeros(n, np.int32), np.arange(n, dtype=np.int32))


def bimodal_dataset(n_train: int = 2000, n_val: int = 200) -> SequenceDataset:
    tr, va = bimodal_split(n_train, 0), bimodal_split(n_val, 1)
    return SequenceDataset(tr, va, HORIZON, 0, Normaliser.fit(tr.cond, tr.target))


@pytest.fixture(scope="module")
def trained():
    data = bimodal_dataset()
    model = DDPMResidualModel(horizon=HORIZON, preset="tiny", steps=400, eval_every=400, val_rows=200)
    report = model.fit(data)
    return model, data, report


# ---- schedule and samplers' timesteps ----------------------------------------------------------
def test_cosine_schedule_matches_squaredcos_cap_v2():
    K = 20
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    b = cosine_betas(K)
    assert b.max() <= 0.999 + 1e-12 and b[-1] == pytest.approx(0.999)
    assert np.all(np.diff(b) > 0)
    ab = Schedule.cosine(K).alpha_bar.double().numpy()
    # unclipped steps: ᾱ_k = f((k+1)/K) / f(0) exactly
    np.testing.assert_allclose(ab[:-1], [f((k + 1) / K) / f(0) for k in range(K - 1)], rtol=1e-6)
    assert ab[-1] == pytest.approx(6.06e-6, rel=0.01)       # the ≈ 400× amplification point


def test_trailing_timesteps_start_at_noisiest_step():
    assert trailing_timesteps(20, 20) == list(range(19, -1, -1))
    assert trailing_timesteps(20, 4) == [19, 14, 9, 4]
    assert trailing_timesteps(20, 1) == [19]
    with pytest.raises(UserError, match="sampler steps"):
        trailing_timesteps(20, 0)


# ---- network ---------------------------------------------------------------------------------
def test_paper_unet_size_and_horizon64():
    net = TemporalUnet(3, 12, 16)
    assert 0.9e6 < n_params(net) < 1.1e6          # public code: 994 290 with 18 channels
    net64 = TemporalUnet(3, 12, 64, dim=8, groups=4)
    out = net64(torch.randn(2, 64, 3), torch.tensor([0, 19]), torch.randn(2, 12))
    assert out.shape == (2, 64, 3)


def test_condition_changes_output_in_both_conditioning_modes():
    for film in (False, True):
        torch.manual_seed(0)
        net = TemporalUnet(3, 12, 16, film=film)
        x, k = torch.randn(1, 16, 3).expand(2, -1, -1), torch.tensor([5, 5])
        out = net(x, k, torch.randn(2, 12))
        assert (out[0] - out[1]).abs().max() > 1e-4


def test_horizon_not_divisible_is_a_user_error():
    with pytest.raises(UserError, match="horizon 12 must be a positive multiple of 2\\^3"):
        DDPMResidualModel(horizon=12, preset="paper")
    with pytest.raises(UserError, match="multiple of 2\\^1"):
        DDPMResidualModel(horizon=7, preset="tiny")


def test_bad_config_is_a_user_error():
    with pytest.raises(UserError, match="unknown config key"):
        DDPMResidualModel(preset="tiny", learning_rate=1e-3)
    with pytest.raises(UserError, match="unknown sampler"):
        DDPMResidualModel(preset="tiny", sampler="euler")
    with pytest.raises(UserError, match="prediction"):
        DDPMResidualModel(preset="tiny", prediction="v")
    with pytest.raises(UserError, match="sampler steps must be an integer in 1..20"):
        DDPMResidualModel(preset="tiny", sampler="ddim", sampler_steps=50)
    with pytest.raises(UserError, match="unknown preset"):
        DDPMResidualModel(preset="huge")
    with pytest.raises(UserError, match="'fast_train' must be true or false, got 'yes'"):
        DDPMResidualModel(preset="tiny", fast_train="yes")        # a string would switch it on silently
    with pytest.raises(UserError, match="'steps' must be an integer"):
        DDPMResidualModel(preset="tiny", steps=1.5)
    with pytest.raises(UserError, match="'dim_mults' must be a list of integers"):
        DDPMResidualModel(preset="tiny", dim_mults="12")
    DDPMResidualModel(preset="tiny", clip=None, lr=1, sampler_steps=None)   # None and an int lr are fine


# ---- trained model -----------------------------------------------------------------------------
def test_fit_report_and_shapes(trained):
    model, data, report = trained
    assert report.steps == 400 and np.isfinite(report.train_loss) and report.curve[-1]["step"] == 400
    ctx = data.val.context(slice(0, 5))
    assert model.predict(ctx).shape == (5, HORIZON, 3)
    assert model.sample(ctx, 7, np.random.default_rng(0)).shape == (5, 7, HORIZON, 3)


def test_seeded_predictions_are_reproducible_and_stochastic(trained):
    model, data, _ = trained
    ctx = data.val.context(slice(0, 20))
    model.seed(3)
    a, b = model.predict(ctx), model.predict(ctx)
    model.seed(3)
    np.testing.assert_array_equal(model.predict(ctx), a)
    assert np.abs(a - b).max() > 1e-3                       # a fresh draw each call (not a frozen key)
    s1 = model.sample(ctx, 4, np.random.default_rng(7))
    s2 = model.sample(ctx, 4, np.random.default_rng(7))
    np.testing.assert_array_equal(s1, s2)


def test_smooth_axes_beat_the_mean_predictor(trained):
    model, data, report = trained
    va = data.val
    model.seed(0)
    H = model.predict(va.context())[:, 0]
    truth = va.target[:, 0]
    for ax in (0, 1):
        rmse = np.sqrt(np.mean((H[:, ax] - truth[:, ax]) ** 2))
        assert rmse < 0.5 * truth[:, ax].std(), (ax, rmse)
    # a sampler that draws the ±1 N regime at random has RMSE sqrt(2) on z alone (a mean: 1)
    assert 1.2 < report.val_rmse < 1.6


@pytest.mark.parametrize("sampler,steps", [("ddpm", None), ("ddim", 4), ("dpmpp", 4)])
def test_samples_recover_both_modes_of_a_bimodal_residual(trained, sampler, steps):
    model, data, _ = trained
    ctx = data.val.context(slice(0, 2))
    g = torch.Generator().manual_seed(11)
    for i in range(2):
        cond = np.repeat(ctx.cond[i:i + 1], 400, axis=0)
        Hz = model._sample_N(cond, g, sampler, steps)[:, 0, 2]
        assert diptest.diptest(Hz)[1] < 0.01
        hi, lo = Hz[Hz > 0], Hz[Hz < 0]
        assert 0.3 < len(hi) / len(Hz) < 0.7
        assert abs(hi.mean() - 1.0) < 0.1 and abs(lo.mean() + 1.0) < 0.1, (hi.mean(), lo.mean())


def test_few_step_curve_and_calibrated_spread(trained):
    from ddbench.benchmarks.ddpm import energy_score, few_step_curve

    model, data, _ = trained
    rows = few_step_curve(model, data.val, steps=(1, 4), n_samples=6, max_rows=48, repeats=2)
    assert [(r["sampler"], r["steps"]) for r in rows] == [("ddpm", 20), ("ddim", 1), ("ddim", 4),
                                                           ("dpmpp", 1), ("dpmpp", 4)]
    assert all(r["latency_ms"] > 0 and np.isfinite(r["rmse_N"]) for r in rows)
    # the sampled spread over the ±1 N regime beats a point prediction at the training mean
    va = data.val.subset(np.random.default_rng(0).permutation(len(data.val))[:48])
    mean_es = energy_score(np.broadcast_to(data.norm.H_mean, (48, 2, HORIZON, 3)).reshape(48, 2, -1),
                           va.target.reshape(48, -1))
    assert rows[0]["energy_score_N"] < mean_es


def test_out_of_range_conditions_are_counted(trained):
    model, data, _ = trained
    n0 = model.n_out_of_range
    cond = data.val.cond[:3].copy()
    cond[1, 0] = data.norm.cond_mean[0] + 20 * data.norm.cond_std[0]
    model.predict(Context(cond))
    assert model.n_out_of_range - n0 == 1


def test_save_load_round_trip_gives_identical_samples(trained, tmp_path):
    model, data, _ = trained
    model.save(tmp_path / "ck")
    loaded = DDPMResidualModel.load(tmp_path / "ck")
    ctx = data.val.context(slice(0, 6))
    model.seed(5)
    loaded.seed(5)
    np.testing.assert_array_equal(model.predict(ctx), loaded.predict(ctx))


def test_truncated_or_foreign_weights_are_data_errors(trained, tmp_path):
    model, _, _ = trained
    d = model.save(tmp_path / "ck")
    raw = (d / WEIGHTS).read_bytes()
    (d / WEIGHTS).write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match=WEIGHTS):
        DDPMResidualModel.load(d)
    torch.save({"hello": torch.zeros(3)}, d / WEIGHTS)
    with pytest.raises(DataError, match="not a DiffusionCore state dict"):
        DDPMResidualModel.load(d)
    other = DDPMResidualModel(horizon=HORIZON, preset="tiny", film=True)
    torch.save(other.core.state_dict(), d / WEIGHTS)
    with pytest.raises(DataError, match="another network configuration"):
        DDPMResidualModel.load(d)


def test_unfitted_model_and_bad_context_are_user_errors(trained):
    with pytest.raises(UserError, match="not fitted"):
        DDPMResidualModel(horizon=HORIZON).predict(Context(np.zeros((1, 12))))
    model, _, _ = trained
    with pytest.raises(UserError, match="shape"):
        model.predict(Context(np.zeros((1, 9))))


def test_nan_training_data_is_a_data_error():
    data = bimodal_dataset(50, 10)
    data.train.target[3, 0, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        DDPMResidualModel(horizon=HORIZON, steps=2).fit(data)


# ---- training mechanics -------------------------------------------------------------------------
def _toy(n=256):
    rng = np.random.default_rng(0)
    c = rng.normal(size=(n, 2)).astype(np.float32)
    return c, np.tanh(c[:, :1, None]).repeat(1, 1).astype(np.float32)


def test_resumed_training_equals_uninterrupted_training(tmp_path):
    c, x = _toy()
    kw = {"net": "mlp", "hidden": 32}
    straight = DiffusionCore(2, 1, 1, **kw)
    straight.fit(c, x, steps=40, batch=32, lr=1e-3)
    part = DiffusionCore(2, 1, 1, **kw)
    ck = tmp_path / "state.pt"
    part.fit(c, x, steps=20, batch=32, lr=1e-3, checkpoint_every=20, checkpoint_path=ck)
    resumed = DiffusionCore(2, 1, 1, **kw)
    curve = resumed.fit(c, x, steps=40, batch=32, lr=1e-3, checkpoint_every=20, checkpoint_path=ck, resume=True)
    assert curve[-1]["step"] == 40
    for a, b in zip(straight.ema.parameters(), resumed.ema.parameters()):
        torch.testing.assert_close(a, b)


def test_x0_prediction_and_ema_warmup_learn_a_toy_map():
    c, x = _toy(512)
    core = DiffusionCore(2, 1, 1, net="mlp", hidden=64, prediction="x0")
    core.fit(c, x, steps=300, batch=64, lr=3e-3)
    s = core.sample(c[:200], generator=torch.Generator().manual_seed(0), sampler="ddim", steps=5)
    # EMA after a short run must not be near-random: the error is far below the data spread
    assert np.sqrt(np.mean((s - x[:200]) ** 2)) < 0.3 * x.std()
