"""One validation score: every model's ``fit`` reports the first-step RMSE that ``eval prediction``
tables (``pred_rmse_n`` = sqrt(mean_t ‖Ĥ_t − H_t‖²), the norm over the three force axes), so
``fit.json`` and the prediction table of the same windows agree; a per-axis RMSE would read √3×
lower for the GP, SN-DNN and GPT than for the DDPM and the references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import synthetic_dataset

from ddbench.models.linear_head import LinearHead
from ddbench.train import build_model

torch.set_num_threads(1)
HORIZON = 4


def _norm_rmse(pred: np.ndarray, target: np.ndarray) -> float:
    """eval prediction's pred_rmse_n (ddbench/eval/prediction.py), written out."""
    return float(np.sqrt(np.mean(np.sum((pred[:, 0] - target[:, 0]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset(n_flights=3, steps=120, horizon=HORIZON, context=4, seed=5)


@pytest.mark.parametrize("name,cfg", [("gp", {}), ("sn-dnn", {}), ("gpt", {"steps": 30}), ("ridge", {}),
                                      ("indi", {})])
def test_fit_reports_the_prediction_tables_rmse(name, cfg, data):
    m = build_model(name, "tiny", HORIZON, seed=0, **cfg)
    rep = m.fit(data)
    m.seed(0)
    assert rep.val_rmse == pytest.approx(_norm_rmse(m.predict(data.val.context()), data.val.target), rel=1e-5)


def test_the_linear_head_reports_the_same_rmse_as_a_bare_model(data):
    m = LinearHead(build_model("sn-dnn", "tiny", HORIZON, seed=0))
    rep = m.fit(data)
    assert rep.val_rmse == pytest.approx(_norm_rmse(m.predict(data.val.context()), data.val.target), rel=1e-5)
