"""Error norms of forces and positions, the one definition of each RMSE in the tables (part of :mod:`ddbench.metrics`).

* :func:`rms` — sqrt(mean_t x_t²) of a scalar series (m for a position axis, N for a force axis).
* :func:`vector_rmse` — sqrt(mean_t ‖d_t‖²) of (T, 3) vector errors, the norm over the three axes: the
  tracking error ``rmse_m`` (m, d = p − p_ref) and the prediction errors ``pred_rmse_n`` / ``truth_rmse_n``
  (N, d = Ĥ − H).
* :func:`first_step_rmse` — :func:`vector_rmse` of the first horizon step of (windows, horizon, 3) arrays: a
  model's validation score during training, the same definition as ``eval prediction``'s ``pred_rmse_n``.

Pure numpy and imported by the model layer (training validation) as well as by the experiments and the
report, so it sits with the core modules in the layer map (tests/unit/test_layers.py).
"""

from __future__ import annotations

import numpy as np


def rms(x: np.ndarray) -> float:
    """sqrt(mean x²) of a series, in its own unit (NaN for an empty one, with numpy's warning)."""
    return float(np.sqrt(np.mean(x ** 2)))


def vector_rmse(d: np.ndarray) -> float:
    """sqrt(mean_t ‖d_t‖²) of (..., 3) vector errors: the Euclidean norm over the last axis, the mean over the rest."""
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=-1))))


def first_step_rmse(pred: np.ndarray, target: np.ndarray) -> float:
    """RMSE (N) of the first horizon step: sqrt(mean over windows of ‖Ĥ_t − H_t‖²). ``pred`` and ``target``
    are (windows, horizon, 3); NaN for no windows."""
    if len(target) == 0:
        return float("nan")
    return vector_rmse(pred[:, 0] - target[:, 0])
