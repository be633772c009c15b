"""The learned-basis adaptive controller (issue 38 item 2): DM-AC over Ĥ = φᵀ â, â adapted online."""

from __future__ import annotations

import numpy as np
import pytest

from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller

STREAM = {"type": "tunnel", "speed": 8.5, "direction": [-1.0, 0.0, 0.0]}


def test_hover_holds_within_2_cm():
    res = fly(FlightSpec(trajectory="hover", duration=10.0), build_controller("adaptive-basis"), None, [0])
    log = res.logs[0]
    e = np.linalg.norm(log.vec("true_p") - log.vec("ref_p"), axis=1)[log.t >= 2.0]
    assert np.sqrt(np.mean(e ** 2)) < 0.02


def test_adaptation_learns_a_stream_the_basis_lacks():
    """No model (basis = weight + constant) in a steady 8.5 m/s stream: within 5 s the adapted residual's
    error against the measured H falls to under half of the unadapted one (the weight alone), and the
    vehicle tracks better than DM-AC with the same (no) model, which the drag pushes off its path."""
    spec = FlightSpec(trajectory="hover", duration=12.0, vehicle="windtunnel-quad", wind="stream", wind_spec=STREAM)
    res = fly(spec, build_controller("adaptive-basis"), None, [0])
    log = res.logs[0]
    H = log.vec("H")
    unadapted = np.linalg.norm(H - np.array([0.0, 0.0, 2.6 * 9.81]), axis=1)
    late = (log.t > 5.0) & (log.t < 12.0)
    assert log.df["adapt_pred_err_n"].to_numpy()[late].mean() < 0.5 * unadapted[late].mean()
    assert log.df["adapt_offset_n"].to_numpy()[late].mean() > 3.0          # it found the drag (N)
    ac = fly(spec, build_controller("ac"), None, [0]).metrics[0]
    assert res.metrics[0]["rmse_m"] < 0.5 * ac["rmse_m"], (res.metrics[0]["rmse_m"], ac["rmse_m"])


@pytest.mark.parametrize("gains, what", [({"bogus": 1.0}, "bogus"), ({"R": -1.0}, "R must be a positive")])
def test_bad_gains_are_one_line(gains, what):
    with pytest.raises(UserError) as e:
        build_controller("adaptive-basis", params=gains)
    assert what in str(e.value) and "\n" not in str(e.value)
