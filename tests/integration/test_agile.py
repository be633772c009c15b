"""Agile tasks: speed-scaled paths (ScaledTrajectory, the a_max rule), path feasibility on the BEM Iris,
and tasks/agile.toml (every cell feasible, vehicle and a_max carried to the flight)."""

import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.errors import UserError
from ddbench.eval.closed_loop import FlightSpec
from ddbench.eval.task import conditions, load_task
from ddbench.sim.feasibility import (
    FEASIBLE_THRUST_FRACTION,
    FEASIBLE_TILT_DEG,
    path_feasibility,
    spec_feasibility,
)
from ddbench.sim.vehicle import load_vehicle
from ddbench.trajectories import get_trajectory, path_scale, peak_acceleration, sample


def test_a_scaled_path_keeps_its_mean_speed_and_divides_its_acceleration_by_the_scale():
    base = get_trajectory("complex-a", speed=3.0)
    s = 5.0
    tr = get_trajectory("complex-a", speed=3.0, scale=s)
    assert tr.length() == pytest.approx(s * base.length(), rel=1e-9)
    assert tr.length() / tr.duration == pytest.approx(3.0, rel=1e-9)           # same mean speed
    assert peak_acceleration(tr) == pytest.approx(peak_acceleration(base) / s, rel=1e-9)
    t, ref = sample(tr, 30.0)
    # the start point is kept (up to the lift that keeps the scaled ground clearance s * 0.3 m)
    np.testing.assert_allclose(ref.p[0, :2], base.at(0.0).p[:2], atol=1e-12)
    assert ref.p[:, 2].min() >= s * 0.3 - 1e-6
    # the derivatives are consistent: the velocity integrates to the position
    dp = np.diff(ref.p, axis=0)
    np.testing.assert_allclose(dp, 0.5 * (ref.v[1:] + ref.v[:-1]) / 30.0, atol=2e-2)
    # scale = 1 is the path as it is
    same = get_trajectory("complex-a", speed=0.4, a_max=4.0)
    assert path_scale("complex-a", 0.4, 4.0) == 1.0 and same is get_trajectory("complex-a", speed=0.4)


def test_the_a_max_rule_gives_the_smallest_scale_with_peak_acceleration_at_most_a_max():
    # at 3 m/s complex-a as drawn needs 44.9 m/s^2
    assert peak_acceleration(get_trajectory("complex-a", speed=3.0)) == pytest.approx(44.9, abs=0.05)
    for name in ("complex-b", "double-infinity", "sine-yz"):
        for v in (1.0, 3.0, 5.0):
            tr = get_trajectory(name, speed=v, a_max=4.0)
            s = path_scale(name, v, 4.0)
            assert peak_acceleration(tr) <= 4.0 * (1 + 1e-9)
            if s > 1:                          # no smaller enlargement would do: the peak sits at a_max
                assert peak_acceleration(tr) == pytest.approx(4.0, rel=1e-9)
    with pytest.raises(UserError, match="scale or a_max"):
        get_trajectory("complex-a", speed=1.0, scale=2.0, a_max=4.0)
    with pytest.raises(UserError, match="a_max"):
        get_trajectory("complex-a", speed=1.0, a_max=0.0)


def test_path_feasibility_flags_a_path_the_iris_cannot_fly():
    # complex-a at 3 m/s unscaled: 44.9 m/s^2 needs > 4 g of thrust and > 75 deg of tilt
    f = path_feasibility("iris-bem", get_trajectory("complex-a", speed=3.0))
    assert not f["feasible"] and f["thrust_fraction"] > 1.5 and f["peak_tilt_deg"] > 75
    # hover in still air: thrust = weight, no tilt
    h = path_feasibility("iris-bem", get_trajectory("hover", duration=2.0))
    assert h["peak_tilt_deg"] == pytest.approx(0.0, abs=1e-6)
    assert h["peak_thrust_n"] == pytest.approx(load_vehicle("iris-bem").mass * GRAVITY, rel=1e-9)
    # a steady 12 m/s wind tilts the hovering vehicle into it (drag), and costs thrust
    w = path_feasibility("iris-bem", get_trajectory("hover", duration=2.0), wind_mean=(12.0, 0.0, 0.0))
    assert 2.0 < w["peak_tilt_deg"] < 20.0 and w["peak_thrust_n"] > h["peak_thrust_n"]


def _agile_specs():
    cfg = load_task("agile")
    return [FlightSpec(trajectory=c["trajectory"], speed=c["speed"], wind=c["wind"], scenario=c["scenario"],
                       vehicle=c.get("vehicle", "iris"), a_max=c.get("a_max")) for c in conditions(cfg)]


def test_every_cell_of_the_agile_task_is_feasible_on_the_bem_iris():
    specs = _agile_specs()
    assert {(s.trajectory, s.speed) for s in specs} >= {(t, v) for t in ("complex-a", "complex-d", "double-infinity")
                                                        for v in (1.0, 3.0, 5.0)}
    assert {s.wind for s in specs} == {"none", "dryden-mean-6", "dryden-mean-12"}
    rows = []
    for s in specs:
        assert s.vehicle == "iris-bem" and s.a_max == 4.0            # BEM on, the rule applied explicitly
        f = spec_feasibility(s)
        rows.append(f"{s.trajectory:16s} {s.speed:3.0f} m/s {s.wind:15s} s = {f['path_scale']:5.2f}  "
                    f"a = {f['peak_acc']:.2f} m/s^2  tilt = {f['peak_tilt_deg']:4.1f} deg  "
                    f"thrust = {f['thrust_fraction']:.2f} of available")
        assert f["peak_acc"] <= s.a_max * (1 + 1e-9)
        assert f["thrust_fraction"] <= FEASIBLE_THRUST_FRACTION and f["peak_tilt_deg"] <= FEASIBLE_TILT_DEG, rows[-1]
        assert f["feasible"]
    print("\n" + "\n".join(rows))


def test_conditions_carry_vehicle_and_a_max_only_when_set():
    for c in conditions(load_task("agile")):
        assert c["vehicle"] == "iris-bem" and c["a_max"] == 4.0
    # a task without them keeps its condition ids (and so its trial seeds)
    for c in conditions(load_task("quick")):
        assert "vehicle" not in c and "a_max" not in c


def test_a_collect_spec_can_leave_out_infeasible_flights_and_says_which():
    from ddbench.data.collect import CollectSpec, plan

    spec = CollectSpec(trajectories=["kite-yz", "line-xy"], speeds=[5.0], vehicle="iris-bem", a_max=4.0,
                       skip_infeasible=True)
    skipped: list[str] = []
    kept = [f["name"] for f in plan(spec, skipped)]
    assert kept == ["line-xy_v5_m0_none_nominal_r0"] and skipped == ["kite-yz_v5_m0_none_nominal_r0"]
    # without the flag both are flown
    assert len(plan(spec.model_copy(update={"skip_infeasible": False}))) == 2
