"""Properties specific to the baseline residual models (GP, SN-DNN, GPT)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset

from baselines.gp import GPResidualModel
from baselines.gpt2 import GPTConfig, GPTResidualModel, build_net
from baselines.sn_dnn import SNDNNResidualModel
from ddbench.errors import ConfigError, UserError
from ddbench.types import Context

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def smooth():
    return synthetic_dataset(n_flights=8, steps=240, horizon=16, context=20, seed=1)


# ---- GPT ----------------------------------------------------------------------------------------
def test_gpt_output_at_step_t_ignores_later_inputs():
    """Causal mask: Ĥ_t (read at c_t) must not change when c_{>t} or h_{>=t} change — and must change
    when an earlier input changes (so the check can fail)."""
    torch.manual_seed(0)
    K = 8
    net = build_net(GPTConfig(context=K, width=32, layers=2, heads=2, dropout=0.0)).eval()
    c, h = torch.randn(2, K, 12), torch.randn(2, K - 1, 3)
    real = torch.ones(2, K, dtype=torch.bool)
    base = net(c, h, real)
    for t in range(K - 1):
        c2, h2 = c.clone(), h.clone()
        c2[:, t + 1:] = torch.randn_like(c2[:, t + 1:])
        h2[:, t:] = torch.randn_like(h2[:, t:])
        out = net(c2, h2, real)
        torch.testing.assert_close(out[:, :t + 1], base[:, :t + 1], rtol=0, atol=1e-6)
        assert (out[:, t + 1:] - base[:, t + 1:]).abs().max() > 1e-3
    c3 = c.clone()
    c3[:, 0] += 1.0
    assert (net(c3, h, real)[:, -1] - base[:, -1]).abs().max() > 1e-3


def test_gpt_padding_is_invisible():
    """Left padding (real = False) must not influence the real tokens' outputs."""
    torch.manual_seed(0)
    K = 8
    net = build_net(GPTConfig(context=K, width=32, layers=2, heads=1, dropout=0.0)).eval()
    c, h = torch.randn(1, K, 12), torch.randn(1, K - 1, 3)
    real = torch.ones(1, K, dtype=torch.bool)
    real[:, :3] = False
    base = net(c, h, real)
    c[:, :3], h[:, :3] = 50.0, -50.0
    out = net(c, h, real)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:, 3:], base[:, 3:], rtol=0, atol=1e-6)


def test_gpt_uses_history(smooth):
    """With H history available the GPT's first-step error is lower than without it (it reads the
    measured residuals, as a sequence model should)."""
    m = GPTResidualModel(horizon=16, preset="tiny")
    m.fit(smooth)
    val = smooth.val
    with_hist = m.predict(val.context())[:, 0]
    no_hist = m.predict(Context(val.cond))[:, 0]
    err = lambda p: np.sqrt(np.mean((p - val.target[:, 0]) ** 2))
    assert err(with_hist) < err(no_hist)


# ---- SN-DNN -------------------------------------------------------------------------------------
def test_sn_dnn_lipschitz_bound_holds_and_control_exceeds_it(smooth):
    """∏‖W_i‖₂ ≤ γ after training with the projection; the same training without it exceeds γ."""
    gamma = 8.0
    sn = SNDNNResidualModel(horizon=16, preset="tiny", gamma=gamma)
    sn.fit(smooth)
    free = SNDNNResidualModel(horizon=16, preset="tiny", gamma=gamma, spectral_norm=False)
    free.fit(smooth)
    assert sn.lipschitz_bound() <= gamma * (1 + 1e-5)
    assert free.lipschitz_bound() > gamma
    # the bound is a real bound on the map (normalised units): check random pairs
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.standard_normal((500, 12)), dtype=torch.float32)
    dx = torch.as_tensor(rng.standard_normal((500, 12)) * 0.1, dtype=torch.float32)
    with torch.no_grad():
        ratio = (sn.net(x + dx) - sn.net(x)).norm(dim=1) / dx.norm(dim=1)
    assert float(ratio.max()) <= sn.lipschitz_bound() * (1 + 1e-4)
    # and the constrained model still learns the residual (better than the training mean)
    val = smooth.val
    p = sn.predict(val.context())[:, 0]
    assert np.sqrt(np.mean((p - val.target[:, 0]) ** 2)) < 0.8 * np.sqrt(
        np.mean((smooth.norm.H_mean - val.target[:, 0]) ** 2))


def test_sn_dnn_default_gamma_is_16(smooth):
    m = SNDNNResidualModel(horizon=4, preset="tiny", steps=100)
    m.fit(smooth)
    assert m.cfg.gamma == 16.0 and m.lipschitz_bound() <= 16.0 * (1 + 1e-5)


def test_sn_dnn_predicts_mixture_mean_on_bimodal_residual():
    """H_z = ±1 N by a hidden coin flip: a mean-regression net predicts ≈ the mixture mean, far from
    both modes (the limitation DroneDiffusion's generative model addresses)."""
    sep = 2.0
    data = synthetic_dataset(n_flights=8, steps=240, horizon=16, context=0, seed=2,
                             residual="bimodal", mode_sep=sep)
    m = SNDNNResidualModel(horizon=16, preset="tiny")
    m.fit(data)
    pz = m.predict(data.val.context())[:, 0, 2]
    mix = data.train.target[:, 0, 2].mean()
    assert np.mean(np.abs(pz - mix)) < 0.15 * sep
    assert np.min(np.abs(np.abs(pz - mix) - sep / 2)) > 0.25 * sep  # never near a mode


# ---- GP -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gp(smooth):
    m = GPResidualModel(horizon=16, preset="tiny")
    m.fit(smooth)
    return m


def test_gp_variance_grows_far_from_data(gp, smooth):
    near = gp.predict_var(smooth.val.context())[:, 0].mean(0)
    far = gp.predict_var(Context(smooth.val.cond + 20 * smooth.norm.cond_std))[:, 0].mean(0)
    assert np.all(far > 10 * near), (near, far)


def test_gp_samples_follow_predictive_gaussian(gp, smooth):
    ctx = smooth.val.context(slice(0, 4))
    s = gp.sample(ctx, 4000, np.random.default_rng(0))[:, :, 0]          # (4, n, 3)
    mu, var = gp.predict(ctx)[:, 0], gp.predict_var(ctx)[:, 0]
    np.testing.assert_allclose(s.mean(1), mu, atol=4 * np.sqrt(var.max() / 4000) + 1e-9)
    np.testing.assert_allclose(s.var(1), var, rtol=0.1)


def test_gp_noise_floor_bounds_the_fitted_noise_variance(smooth):
    """``noise_floor`` (the gp-stability task's variant) is the lower bound of the fitted white-noise
    variance of every axis; the default 1e-6 lets a fit interpolate."""
    m = GPResidualModel(horizon=16, preset="tiny", noise_floor=0.05)
    m.fit(smooth)
    noise = [g.kernel_.k2.noise_level for g in m.gps]
    assert min(noise) >= 0.05 - 1e-12 and len(noise) == 3
    with pytest.raises(UserError, match="noise_floor"):
        GPResidualModel(horizon=16, preset="tiny", noise_floor=0.0)


def test_gp_points_seed_fixes_the_training_points_across_seeds(smooth):
    """``points_seed`` draws the same training points whatever ``seed`` (gp-stability's fixed-points row)."""
    a = GPResidualModel(horizon=16, preset="tiny", seed=1, points_seed=0)
    b = GPResidualModel(horizon=16, preset="tiny", seed=2, points_seed=0)
    c = GPResidualModel(horizon=16, preset="tiny", seed=2)
    for m in (a, b, c):
        m.fit(smooth)
    assert np.array_equal(a.X_train, b.X_train) and not np.array_equal(b.X_train, c.X_train)
    with pytest.raises(UserError, match="points_seed"):
        GPResidualModel(horizon=16, preset="tiny", points_seed=-1)


def test_gp_auto_points_picks_best_validation_size(smooth):
    m = GPResidualModel(horizon=16, preset="tiny", points="auto", auto_points=[10, 40])
    rep = m.fit(smooth)
    rmse = {int(c["points"]): c["val_rmse"] for c in rep.curve}
    assert set(rmse) == {10, 40}
    best = min(rmse, key=rmse.get)
    assert rep.extra["points"] == best and rep.val_rmse == pytest.approx(rmse[best])


# ---- config -------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [GPResidualModel, SNDNNResidualModel, GPTResidualModel])
def test_unknown_config_key_and_preset_are_one_line_errors(cls):
    with pytest.raises(ConfigError, match="bogus"):
        cls(horizon=16, preset="tiny", bogus=1)
    with pytest.raises(UserError, match="preset"):
        cls(horizon=16, preset="huge")


# ---- resumable training (SN-DNN, GPT) --------------------------------------------------------------
class _Killed(Exception):
    pass


@pytest.mark.parametrize("cls,cfg", [(SNDNNResidualModel, {"steps": 40, "batch": 64}),
                                     (GPTResidualModel, {"steps": 20, "warmup": 5, "dropout": 0.1})])
def test_interrupted_training_resumes_to_the_uninterrupted_model(cls, cfg, smooth, tmp_path):
    """Kill training mid-way (after a checkpoint), resume from ``train-state``: the finished model
    predicts exactly what an uninterrupted run with the same seed predicts (dropout RNG included)."""
    ctx = smooth.val.context(slice(0, 32))
    torch.manual_seed(0)
    ref = cls(preset="tiny", **cfg)
    ref.fit(smooth)
    want = ref.predict(ctx)

    def die(k, n, info):
        if k == cfg["steps"] // 2 + 1:  # checkpoints every steps // 20: one at steps // 2 at least
            raise _Killed

    torch.manual_seed(0)
    m = cls(preset="tiny", **cfg)
    with pytest.raises(_Killed):
        m.fit(smooth, progress=die, checkpoint_dir=tmp_path)
    assert list(tmp_path.glob("*_train_state.pt"))
    torch.manual_seed(123)  # the saved RNG state, not the process's, must drive the rest
    m2 = cls(preset="tiny", **cfg)
    seen: list[int] = []
    rep = m2.fit(smooth, checkpoint_dir=tmp_path, resume=True, progress=lambda k, n, info: seen.append(k))
    assert cfg["steps"] // 2 <= seen[0] - 1 <= cfg["steps"] // 2 + 1, "resume must continue from the last checkpoint"
    np.testing.assert_array_equal(m2.predict(ctx), want)
    assert rep.curve[-1]["step"] == cfg["steps"] and any("val_rmse" in c for c in rep.curve)
