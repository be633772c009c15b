"""Toy 1-D experiment (paper Fig. 2) at small settings, and the horizon-study aggregation."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ddbench.analysis.horizon import horizon_figure, horizon_table
from ddbench.analysis.toy import (
    ToyConfig,
    d0,
    load_toy_config,
    run_toy,
    training_data,
    treatment,
    write_toy_outputs,
)
from ddbench.errors import ConfigError, UserError
from ddbench.eval.task import builtin_tasks

SMALL = {"seeds": [0], "x0": [-2.0, -1.2, -0.4, 0.4, 1.2, 2.0], "sim_s": 4.0, "gp": {"max_points": 250},
             "dnn": {"steps": 300}, "ddpm": {"steps": 800, "n_samples": 8}}


def test_training_labels_are_the_disturbance():
    cfg = ToyConfig()
    x, d = training_data(cfg, "gaussian", np.random.default_rng(0))
    assert len(x) == 800  # 8 s at 100 Hz
    assert x.min() < -1.5 and x.max() > 1.5  # exploration covers the initial conditions
    resid = d - d0(x, cfg)
    assert abs(np.std(resid) - cfg.gaussian_sigma) < 0.03  # finite differences recover d exactly


@pytest.fixture(scope="module")
def toy_result():
    return run_toy(ToyConfig(**SMALL))


def _get(res, noise, model, col):
    tab = res["table"]
    return float(tab.loc[(tab.noise == noise) & (tab.model == model), col].iloc[0])


def test_every_model_compensates_under_equal_treatment(toy_result):
    g = lambda n, m, c="excess_median": _get(toy_result, n, m, c)
    # compensation matters: without it x settles near d0(0) / (K - a) = 0.5 (plus noise)
    for noise in ("gaussian", "cauchy"):
        assert g(noise, "none", "final_abs_x_median") > 0.4
    # every model, given the same (asinh) targets and the same statistic (the median), brings the
    # loop to within a few percent of the no-compensation error of the oracle, under both noises
    for noise in ("gaussian", "cauchy"):
        for m in ("gp", "dnn", "ddpm"):
            assert g(noise, m) < 0.05 * g(noise, "none"), (noise, m)
    tab = toy_result["table"]
    assert set(tab.loc[tab.model.isin(["gp", "dnn", "ddpm"]), "treatment"]) == {"asinh/median"}


def test_squared_error_on_raw_heavy_tailed_targets_breaks_the_fit():
    """What the robust targets are for: the same DNN on raw standardised targets with the squared error
    (the first wave's GP/DNN treatment) fits d0 far worse under Cauchy noise than under equal treatment."""
    kw = {**SMALL, "models": ["dnn"], "noises": ["cauchy"]}
    robust = run_toy(ToyConfig(**kw))
    raw = run_toy(ToyConfig(**kw, transform="none", estimate="mean"))
    d_rmse = lambda r: float(r["table"].set_index("model").loc["dnn", "d_rmse"])
    assert d_rmse(raw) > 3 * d_rmse(robust)


def test_the_ddpm_only_ablation_gives_the_ddpm_alone_its_settings():
    cfg = load_toy_config(builtin_tasks(matrix_only=False)["toy-ddpm-only"])
    assert treatment(cfg, "gp") == treatment(cfg, "dnn") == ("none", "mean")
    assert treatment(cfg, "ddpm") == ("asinh", "median") and cfg.ddpm.clip == 8.0
    fair = load_toy_config(builtin_tasks(matrix_only=False)["toy"])
    assert {treatment(fair, m) for m in fair.models} == {("asinh", "median")} and fair.ddpm.clip is None


def test_outputs_written(toy_result, tmp_path):
    paths = write_toy_outputs(toy_result, tmp_path)
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"
    tab = pd.read_csv(paths["csv"])
    assert set(tab.model) == {"none", "oracle", "gp", "dnn", "ddpm"} and set(tab.noise) == {"gaussian", "cauchy"}
    assert "| cauchy | ddpm |" in paths["md"].read_text()
    assert toy_result["traces"]["cauchy"]["ddpm"].shape == (6, 401)


def test_toy_config_file_and_errors(tmp_path):
    cfg = load_toy_config(builtin_tasks(matrix_only=False)["toy"])
    assert cfg.dt == 0.01 and cfg.train_s == 8.0 and cfg.a == 1.0 and cfg.K == 2.0
    bad = tmp_path / "t.toml"
    bad.write_text("[ddpm]\nstep = 3\n")
    with pytest.raises(ConfigError, match=r"t.toml: ddpm.step: unknown key"):
        load_toy_config(bad)
    with pytest.raises(UserError, match="K must exceed a"):
        run_toy(ToyConfig(K=0.5, models=[]))


# ---- horizon study -----------------------------------------------------------------------------
def _records():
    rng = np.random.default_rng(0)
    rows = []
    for n in (1, 2, 4, 8, 16, 32, 64):
        for trial in range(10):
            crashed = trial < {32: 2, 64: 6}.get(n, 0)
            rows.append({"n_reuse": n, "trial": trial, "rmse_m": 0.02 * (1 + n / 16) + 0.002 * rng.standard_normal(),
                             "crashed": crashed, "ete": 0.6 / n, "model_ms": 20.0 + rng.standard_normal()})
    return pd.DataFrame(rows)


def test_horizon_table_and_figure(tmp_path):
    rec = _records()
    tab = horizon_table(rec)
    assert list(tab.n_reuse) == [1, 2, 4, 8, 16, 32, 64]
    assert tab.set_index("n_reuse").loc[32, "crash_rate"] == pytest.approx(0.2)
    assert tab.set_index("n_reuse").loc[64, "crash_rate"] == pytest.approx(0.6)
    r1 = tab.iloc[0]
    sub = rec[rec.n_reuse == 1].rmse_m
    assert r1.rmse_m_mean == pytest.approx(sub.mean())
    assert r1.rmse_m_ci_lo < r1.rmse_m_mean < r1.rmse_m_ci_hi
    # the RMS error is over flights that did not crash
    ok64 = rec[(rec.n_reuse == 64) & ~rec.crashed].rmse_m
    assert tab.iloc[-1].rmse_m_mean == pytest.approx(ok64.mean())
    assert tab.iloc[0].ete_mean == pytest.approx(0.6)
    assert horizon_figure(tab, tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(UserError, match="missing columns.*crashed"):
        horizon_table(rec.drop(columns="crashed"))
