"""Latency in the loop (ddbench/eval/latency.py): an estimate is applied only once it would be ready."""

import math

import numpy as np
import pytest

from ddbench.control.pid import PIDController
from ddbench.data.dataset import SequenceDataset
from ddbench.errors import ConfigError, UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.latency import LatencyQueue, check_latency, delay_steps
from ddbench.eval.matrix import build_controller
from ddbench.models.reference import IndiModel

TS = 1.0 / 30.0


@pytest.fixture(scope="module")
def indi():
    pid = fly(FlightSpec(trajectory="hover", duration=1.0, hold=0.0), PIDController(), None, [3]).logs[0]
    m = IndiModel(horizon=1)
    m.fit(SequenceDataset.from_logs([pid], horizon=1, val_fraction=0.0))
    return m


def _fly(model, latency, traj="line-xy", speed=0.5, seeds=(4,)):
    return fly(FlightSpec(trajectory=traj, speed=speed, hold=0.0), build_controller("ac", has_model=True), model,
               list(seeds), latency_ms=latency)


def test_delay_is_the_ceiling_of_the_compute_time_in_outer_periods():
    assert delay_steps(0.0, TS) == 0
    assert delay_steps(0.5, TS) == 1            # any compute time misses the step it was asked at
    assert delay_steps(40.0, TS) == 2
    assert delay_steps(2e3 * TS, TS) == 2       # an exact multiple stays k, not k + 1
    assert delay_steps(200.0, TS) == 6
    # "measured": the batch call's time is shared by the B trials it served
    assert LatencyQueue("measured", TS, batch=4).steps_for(4 * 40.0) == 2
    assert LatencyQueue(40.0, TS, batch=4).steps_for(1e6) == 2        # fixed: the call's time is ignored
    for bad in (-1.0, float("nan"), "slow", None):
        with pytest.raises(UserError):
            check_latency(bad)


def test_newest_ready_estimate_wins_and_an_older_late_one_never_overrides_it():
    q = LatencyQueue("measured", TS, batch=1)
    q.push(0, np.full((1, 3), 0.0), ready=5)     # a slow call ...
    q.push(1, np.full((1, 3), 1.0), ready=2)     # ... overtaken by a fast one
    h, age = q.applied(1)
    assert h[0, 0] == 0.0 and age == 1          # start-up: nothing ready, the first estimate
    assert q.applied(2)[0][0, 0] == 1.0
    h, age = q.applied(5)
    assert h[0, 0] == 1.0 and age == 4          # the step-0 estimate, ready now, is older: dropped


def test_fixed_latency_applies_the_estimate_computed_k_steps_earlier(indi):
    lg = _fly(indi, 40.0).logs[0]
    k = 2                                        # ceil(40 ms / 33.3 ms)
    computed = lg.vec("u_prev") - indi.m_bar * lg.vec("a")      # INDI's estimate from step j's condition
    applied = lg.vec("h_hat")
    np.testing.assert_array_equal(applied[k:], computed[:-k])
    np.testing.assert_array_equal(applied[:k], np.repeat(computed[:1], k, axis=0))
    age = lg.df["latency_steps"].to_numpy()
    assert age[:k].tolist() == list(range(k)) and np.all(age[k:] == k)
    assert lg.meta["latency_ms"] == 40.0


def test_zero_latency_reproduces_the_undelayed_flight_bit_for_bit(indi):
    base = _fly(indi, None, seeds=(4, 5))
    zero = _fly(indi, 0.0, seeds=(4, 5))
    for a, b in zip(base.logs, zero.logs):
        assert (b.df["latency_steps"] == 0).all()
        cols = [c for c in a.df.columns if c != "model_ms"]          # model_ms: wall time, never equal
        assert cols == [c for c in b.df.columns if c not in ("latency_steps", "model_ms")]
        diff = [c for c in cols if not np.array_equal(a.df[c].to_numpy(), b.df[c].to_numpy())]
        assert not diff
    assert [m["rmse_m"] for m in base.metrics] == [m["rmse_m"] for m in zero.metrics]


def test_a_200_ms_latency_makes_indi_ac_track_a_fast_circle_worse(indi):
    fast = dict(traj="circle-xy", speed=1.0, seeds=(1, 2))
    r0 = [m["rmse_m"] for m in _fly(indi, 0.0, **fast).metrics]
    r200 = _fly(indi, 200.0, **fast)
    assert not any(m["crashed"] for m in r200.metrics)
    rmse = [m["rmse_m"] for m in r200.metrics]
    # measured: 0.16 m -> 0.33 m (6 steps of delay on a 4.3 m/s^2 circle)
    assert all(b > 1.5 * a for a, b in zip(r0, rmse)), (r0, rmse)
    assert all(math.isclose(m["delay_steps"], 6, abs_tol=0.2) for m in r200.metrics)


def test_latency_on_a_method_without_a_model_is_a_config_error(tmp_path):
    from ddbench.eval.task import load_task

    p = tmp_path / "t.toml"
    p.write_text('name = "t"\n[methods]\n"PID" = { controller = "pid", latency_ms = 40 }\n'
                 '[[matrix]]\ntrajectories = ["hover"]\n')
    with pytest.raises(ConfigError, match="methods.PID.latency_ms"):
        load_task(p)
    p.write_text('name = "t"\n[methods]\n"PID" = { controller = "pid", latency_ms = "slow" }\n'
                 '[[matrix]]\ntrajectories = ["hover"]\n')
    with pytest.raises(ConfigError, match="latency_ms"):
        load_task(p)
