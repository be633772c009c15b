"""A method's in-flight ``estimate`` (ddbench.models.estimate): the mean / median of n draws and another
sampler on the same trained model, and its one-line errors."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset

from ddbench.cli import main
from ddbench.errors import UserError
from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.ddpm.model import DDPMResidualModel
from ddbench.models.estimate import DrawStatistic, EstimateSpec, apply_estimate
from ddbench.models.linear_head import LinearHead
from ddbench.types import Context

torch.set_num_threads(1)


class NoisyConstant(ResidualModel):
    """Ĥ = 1 N + N(0, 1) per element: a stochastic model whose draw statistics are known."""
    name, stochastic = "noisy-constant", True

    def fit(self, data, progress=None):
        return FitReport(self.name, self.preset, 0, 0.0, 0.0, 0.0)

    def predict(self, ctx):
        return 1.0 + self._rng.standard_normal((ctx.batch, self.horizon, 3))

    def sample(self, ctx, n, rng=None):
        g = self._rng if rng is None else rng
        return 1.0 + g.standard_normal((ctx.batch, n, self.horizon, 3))

    def _save_weights(self, directory): ...
    def _load_weights(self, directory): ...


def _ctx(B: int) -> Context:
    return Context(np.zeros((B, 12)), np.zeros((B, 0, 12)), np.zeros((B, 0, 3)), np.zeros((B, 0), bool))


@pytest.mark.parametrize("statistic, var_ratio", [("mean", 1 / 16), ("median", np.pi / 2 / 16)])
def test_statistic_of_16_draws_has_the_variance_of_that_statistic(statistic, var_ratio):
    m = NoisyConstant(horizon=4)
    one = m.predict(_ctx(500))
    est = apply_estimate(m, {"draws": 16, "statistic": statistic})
    assert isinstance(est, DrawStatistic) and est.horizon == 4 and est.name == "noisy-constant"
    est.seed(3)
    many = est.predict(_ctx(500))
    assert many.shape == one.shape == (500, 4, 3)
    assert abs(many.mean() - 1.0) < 0.01                              # unbiased for a symmetric noise
    assert many.var() / one.var() == pytest.approx(var_ratio, rel=0.15)
    est.seed(3)
    assert np.array_equal(est.predict(_ctx(500)), many)                 # reproducible from the flight seed


def test_one_draw_is_the_model_itself():
    m = NoisyConstant()
    assert apply_estimate(m, None) is m and apply_estimate(m, {"draws": 1}) is m
    assert EstimateSpec(draws=16).label() == "mean of 16" and EstimateSpec().label() == "one draw"


def _flat(state, prefix=""):
    """Every tensor of a (nested) state dict, by its dotted key, cloned."""
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif torch.is_tensor(v):
            out[prefix + k] = v.clone()
    return out


def test_sampler_switch_on_a_trained_ddpm_keeps_its_weights():
    data = synthetic_dataset(n_flights=2, steps=80, horizon=8, seed=1)
    m = DDPMResidualModel(horizon=8, preset="tiny", steps=20, eval_every=20, val_rows=4)
    m.fit(data)
    w = _flat(m.core.state_dict())
    wrapped = LinearHead(m)
    assert wrapped.inference_keys == ("sampler", "sampler_steps")
    apply_estimate(wrapped, {"sampler": "ddim", "sampler_steps": 4})
    assert m.cfg["sampler"] == "ddim" and m.cfg["sampler_steps"] == 4
    after = _flat(m.core.state_dict())
    assert w.keys() == after.keys() and all(torch.equal(w[k], after[k]) for k in w)
    ctx = Context(data.val.cond[:5], np.zeros((5, 0, 12)), np.zeros((5, 0, 3)), np.zeros((5, 0), bool))
    assert np.all(np.isfinite(m.predict(ctx)))
    with pytest.raises(UserError, match="sampler"):
        m.set_inference(sampler="euler")
    with pytest.raises(UserError, match="no inference setting sampler"):
        NoisyConstant().set_inference(sampler="ddim")


@pytest.mark.parametrize("method, message", [
    ('{ controller = "ac", model = "gp", estimate = { sampler = "ddim" } }',
     "methods.X.estimate.sampler: model gp has no inference setting sampler"),
    ('{ controller = "pid", estimate = { draws = 4 } }', "methods.X.estimate: the method has no model"),
    ('{ controller = "ac", model = "gp", estimate = { draws = 0 } }', "draws"),
])
def test_a_bad_estimate_is_a_one_line_error(tmp_path, capsys, method, message):
    task = tmp_path / "t.toml"
    task.write_text(textwrap.dedent(f"""
        name = "t"
        table = "generic"
        reference_method = "X"
        [training]
        collect = "quick-train"
        [models.gp]
        [methods]
        "X" = {method}
        [[matrix]]
        trajectories = ["hover"]
        duration = 2.0
        """))
    with pytest.raises(SystemExit) as ex:
        main(["eval", "matrix", str(task), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert ex.value.code == 2 and len(err.splitlines()) == 1 and message in err and str(task) in err
