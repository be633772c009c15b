"""Trajectory library: min-snap optimality, waypoint pass-through, continuity to snap, speed scaling,
rest at the ends, safe heights, complex-vs-primitive shape, names/plugins/errors, at() cost."""

from __future__ import annotations

import time
from math import factorial

import numpy as np
import pytest

from ddbench import registry
from ddbench.errors import ConfigError, UserError
from ddbench.trajectories import (
    HOVER_POINT,
    HoverTrajectory,
    PolynomialTrajectory,
    Trajectory,
    complex_names,
    get_trajectory,
    names,
    primitive_names,
    sample,
)
from ddbench.trajectories.geometry import sharp_turns
from ddbench.trajectories.minsnap import A_TAU, A_TAU_INV, snap_cost, solve_minsnap

POLY_NAMES = [n for n in names() if n != "hover"]
SPEEDS = [0.2, 0.35, 0.4, 0.5]


def _kkt_minsnap(wp: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Independent reference: the min-snap QP in physical polynomial coefficients, solved through its
    KKT system (equality constraints: waypoints, rest at both ends, continuity of orders 1..4)."""
    K, S = 10, len(T)
    n = S * K

    def row(order, t):
        r = np.zeros(K)
        for k in range(order, K):
            r[k] = factorial(k) / factorial(k - order) * t ** (k - order)
        return r

    H = np.zeros((n, n))
    for i in range(S):
        for k in range(4, K):
            for m in range(4, K):
                H[i * K + k, i * K + m] = (factorial(k) / factorial(k - 4) * factorial(m) / factorial(m - 4)
                                           * T[i] ** (k + m - 7) / (k + m - 7))
    A, b = [], []

    def add(cols, val):
        A.append(cols)
        b.append(val)

    for i in range(S):
        r = np.zeros(n); r[i * K:(i + 1) * K] = row(0, 0.0); add(r, wp[i])
        r = np.zeros(n); r[i * K:(i + 1) * K] = row(0, T[i]); add(r, wp[i + 1])
    for j in range(1, 5):
        r = np.zeros(n); r[:K] = row(j, 0.0); add(r, 0.0)
        r = np.zeros(n); r[-K:] = row(j, T[-1]); add(r, 0.0)
        for i in range(S - 1):
            r = np.zeros(n)
            r[i * K:(i + 1) * K] = row(j, T[i])
            r[(i + 1) * K:(i + 2) * K] = -row(j, 0.0)
            add(r, 0.0)
    A, b = np.array(A), np.array(b)
    m = len(b)
    kkt = np.block([[2 * H, A.T], [A, np.zeros((m, m))]])
    return np.linalg.solve(kkt, np.concatenate([np.zeros(n), b]))[:n].reshape(S, K)


def test_closed_form_equals_constrained_qp_optimum():
    rng = np.random.default_rng(3)
    wp = rng.normal(size=(6, 1))
    T = rng.uniform(0.5, 3.0, size=5)
    c_tau = solve_minsnap(wp, T)[:, :, 0]
    c_phys = c_tau / T[:, None] ** np.arange(10)
    ref = _kkt_minsnap(wp[:, 0], T)
    assert np.allclose(c_phys, ref, rtol=1e-6, atol=1e-8)
    # and it is a minimum among feasible trajectories: moving any free interior derivative (orders
    # 1..4, shared by both neighbouring segments, so still continuous and through the waypoints)
    # raises the snap cost
    c = solve_minsnap(wp, T)
    base = snap_cost(c, T)
    for vertex in (1, 3):
        for order in range(1, 5):
            for eps in (1e-2, -1e-2):
                cp = c.copy()
                for seg, side in ((vertex - 1, 5), (vertex, 0)):
                    d = A_TAU @ cp[seg, :, 0]                 # end-point derivatives, tau units
                    d[side + order] += eps * T[seg] ** order  # physical derivative + eps
                    cp[seg, :, 0] = A_TAU_INV @ d
                assert snap_cost(cp, T) > base


@pytest.mark.parametrize("name", POLY_NAMES)
def test_passes_waypoints_and_is_continuous_to_snap(name):
    tr = get_trajectory(name)
    assert isinstance(tr, PolynomialTrajectory)
    tb = tr.breakpoints
    wp = tr.waypoints()
    assert len(tb) == len(wp)
    assert np.max(np.abs(tr.at(tb).p - wp)) < 1e-9
    for k, t in enumerate(tb):                 # scalar path too
        assert np.max(np.abs(tr.at(float(t)).p - wp[k])) < 1e-9
    S = len(tr.segment_times)
    _, ref = sample(tr, 200.0)
    scale = [np.abs(x).max() + 1e-12 for x in (ref.p, ref.v, ref.a, ref.jerk, ref.snap)]
    for i in range(S - 1):
        left = tr.segment_derivatives(i, 1.0)[:, :3]
        right = tr.segment_derivatives(i + 1, 0.0)[:, :3]
        for order in range(5):                 # p, v, a, jerk, snap
            assert np.max(np.abs(left[order] - right[order])) <= 1e-7 * scale[order], (name, i, order)


@pytest.mark.parametrize("speed", SPEEDS)
def test_mean_speed_matches_request(speed):
    for name in POLY_NAMES:
        tr = get_trajectory(name, speed=speed)
        t = np.linspace(0.0, tr.duration, int(tr.duration * 400) + 2)
        p = tr.at(t).p
        measured = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) / tr.duration
        assert abs(measured - speed) <= 0.02 * speed, (name, measured)     # the requirement
        assert abs(measured - speed) <= 1e-3 * speed, (name, measured)     # and in fact much tighter
        assert abs(tr.length() / tr.duration - speed) < 1e-9


def test_default_speed_is_0_4():
    for name in POLY_NAMES:
        tr = get_trajectory(name)
        assert tr.length() / tr.duration == pytest.approx(0.4, rel=1e-9)


def test_time_scaling_laws():
    """Same path at two speeds: at matching times t2 = k t1, v ~ 1/k, a ~ 1/k^2, snap ~ 1/k^4."""
    slow, fast = get_trajectory("complex-a", speed=0.2), get_trajectory("complex-a", speed=0.5)
    k = slow.duration / fast.duration
    assert k == pytest.approx(2.5, rel=1e-9)
    t = np.linspace(0, fast.duration, 97)
    f, s = fast.at(t), slow.at(k * t)
    assert np.allclose(s.p, f.p, atol=1e-9)
    assert np.allclose(s.v * k, f.v, atol=1e-9)
    assert np.allclose(s.a * k ** 2, f.a, atol=1e-9)
    assert np.allclose(s.jerk * k ** 3, f.jerk, atol=1e-8)
    assert np.allclose(s.snap * k ** 4, f.snap, atol=1e-8)


@pytest.mark.parametrize("name", names())
def test_starts_at_hover_at_rest_ends_at_rest_and_stays_high(name):
    tr = get_trajectory(name)
    for t in (0.0, -1.0):
        r = tr.at(t)
        assert np.allclose(r.p, HOVER_POINT, atol=1e-12)
        for x in (r.v, r.a, r.jerk, r.snap):
            assert np.allclose(x, 0.0, atol=1e-12)
    end = tr.at(tr.duration)
    later = tr.at(tr.duration + 5.0)
    assert np.allclose(later.p, end.p) and np.allclose(later.p, tr.waypoints()[-1], atol=1e-9)
    for r in (end, later):
        assert np.allclose(r.v, 0.0, atol=1e-9) and np.allclose(r.a, 0.0, atol=1e-9)
    # approaching the end, the motion dies out smoothly (no jump into the hold)
    near = tr.at(tr.duration - 1e-4)
    assert np.linalg.norm(near.p - end.p) < 1e-6 and np.linalg.norm(near.v) < 1e-4
    _, ref = sample(tr, 100.0)
    assert ref.p[:, 2].min() > 0.3
    if name != "hover":                      # time scaling keeps the path: same bound at other speeds
        assert sample(get_trajectory(name, speed=0.5), 100.0)[1].p[:, 2].min() > 0.3


def test_complex_are_not_primitives():
    for name in primitive_names():            # every primitive lies in a plane: one axis is constant
        ptp = np.ptp(sample(get_trajectory(name), 50.0)[1].p, axis=0)
        assert ptp.min() < 1e-9, name
    for name in complex_names():
        tr = get_trajectory(name)
        ptp = np.ptp(sample(tr, 50.0)[1].p, axis=0)
        assert ptp.min() >= 0.8, (name, ptp)          # simultaneous x-y-z motion, all axes >= 0.8 m
        assert sharp_turns(tr, angle_deg=90.0, arc=0.5) >= 3, name
        # genuinely 3-D: the path does not fit any plane (RMS distance from the best-fit plane >= 0.1 m)
        p = sample(tr, 50.0)[1].p
        assert np.linalg.svd(p - p.mean(0), compute_uv=False)[-1] / np.sqrt(len(p)) >= 0.1, name


def test_sharp_turn_measure_distinguishes_line_from_circle():
    assert sharp_turns(get_trajectory("line-xy"), 90.0, 0.5) == 1      # the reversal
    assert sharp_turns(get_trajectory("circle-xy"), 90.0, 0.5) == 0    # gentle curvature only


def test_double_infinity_lobes_along_x_then_y():
    tr = get_trajectory("double-infinity")
    wp = tr.waypoints()
    mid = len(wp) // 2
    assert np.allclose(wp[mid], HOVER_POINT) and np.allclose(wp[-1], HOVER_POINT)
    tm = tr.breakpoints[mid]
    t = np.linspace(0, tr.duration, 4001)
    p = tr.at(t).p
    first, second = p[t <= tm], p[t >= tm]
    assert np.ptp(first[:, 0]) > 1.5 * np.ptp(first[:, 1])
    assert np.ptp(second[:, 1]) > 1.5 * np.ptp(second[:, 0])
    assert np.ptp(p[:, 2]) < 1e-9


def test_hover_default_and_custom_duration():
    tr = get_trajectory("hover")
    assert isinstance(tr, HoverTrajectory) and tr.duration == 30.0 and tr.length() == 0.0
    assert get_trajectory("hover", duration=12.5).duration == 12.5
    assert get_trajectory("hover", speed=0.5).duration == 30.0      # speed does not apply to hover
    _, ref = sample(get_trajectory("hover", duration=2.0), 30.0)
    assert ref.p.shape == (61, 3) and np.allclose(ref.p, HOVER_POINT) and np.all(ref.v == 0)


def test_shapes_of_at_and_sample():
    tr = get_trajectory("circle-yz")
    r = tr.at(1.0)
    for x in (r.p, r.v, r.a, r.jerk, r.snap):
        assert x.shape == (3,)
    assert isinstance(r.yaw, float)
    rb = tr.at(np.array([0.5, 1.0, 2.0]))
    for x in (rb.p, rb.v, rb.a, rb.jerk, rb.snap):
        assert x.shape == (3, 3)
    assert rb.yaw.shape == (3,)
    assert np.allclose(rb.p[1], r.p) and np.allclose(rb.snap[1], r.snap)   # scalar and batch agree
    t, ref = sample(tr, 30.0)
    assert np.allclose(np.diff(t), 1 / 30.0) and t[0] == 0.0 and t[-1] <= tr.duration < t[-1] + 1 / 30.0
    assert ref.p.shape == (len(t), 3)
    # velocity is the derivative of position (finite differences)
    h = 1e-5
    for tt in (0.7, 3.3, 7.9):
        fd = (tr.at(tt + h).p - tr.at(tt - h).p) / (2 * h)
        assert np.allclose(fd, tr.at(tt).v, atol=1e-6)
        fd = (tr.at(tt + h).jerk - tr.at(tt - h).jerk) / (2 * h)
        assert np.allclose(fd, tr.at(tt).snap, atol=1e-4)


def test_yaw_follows_its_waypoints():
    tr = get_trajectory("complex-b")
    from ddbench.trajectories.library import _data_path, load_waypoint_file
    yaw = np.asarray(load_waypoint_file(_data_path("complex-b")).yaw)
    assert np.allclose(tr.at(tr.breakpoints).yaw, yaw, atol=1e-9)
    assert tr.at(0.0).yaw == 0.0 and tr.at(tr.duration).yaw == pytest.approx(yaw[-1])


def test_names():
    assert len(primitive_names()) == 18 and len(set(primitive_names())) == 18
    assert primitive_names()[0] == "line-xy" and "spiral-xz" in primitive_names()
    assert complex_names() == ["complex-a", "complex-b", "complex-c", "complex-d"]
    assert set(names()) == set(primitive_names()) | set(complex_names()) | {"hover", "double-infinity"}


def test_unknown_name_lists_known_names():
    with pytest.raises(UserError) as err:
        get_trajectory("cirlce-xy")
    msg = str(err.value)
    assert "cirlce-xy" in msg and "circle-xy" in msg and "complex-d" in msg and "hover" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("kwargs,field", [({"speed": -0.1}, "speed"), ({"speed": float("nan")}, "speed"),
                                          ({"speed": "fast"}, "speed"), ({"duration": 0.0}, "duration")])
def test_bad_speed_or_duration(kwargs, field):
    with pytest.raises(UserError, match=field):
        get_trajectory("circle-xy", **kwargs)


def test_duration_applies_to_hover_only():
    kite = get_trajectory("kite-xy", speed=0.4)
    same = get_trajectory("kite-xy", speed=0.4, duration=10.0)
    assert same.duration == pytest.approx(kite.duration) and kite.duration != pytest.approx(10.0)
    assert get_trajectory("hover", speed=0.4, duration=10.0).duration == 10.0


def test_from_waypoints_to_a_total_duration():
    wp = np.array([[0, 0, 0.8], [1, 0, 1.0], [1, 1, 1.2]])
    tr = PolynomialTrajectory.from_waypoints("w", wp, duration=20.0)
    assert tr.duration == pytest.approx(20.0)
    with pytest.raises(UserError, match="not both"):
        PolynomialTrajectory.from_waypoints("w", wp, speed=0.4, duration=20.0)
    with pytest.raises(UserError, match="waypoints must be"):
        PolynomialTrajectory.from_waypoints("w", wp[:, :2])
    with pytest.raises(UserError, match="yaw must be 3"):
        PolynomialTrajectory.from_waypoints("w", wp, yaw=[0.0, 1.0])


def test_plugin_trajectory_from_registry():
    class Line(Trajectory):
        def __init__(self, speed):
            self.name, self.speed = "my-line", speed
            self._inner = PolynomialTrajectory.from_waypoints("my-line", [[0, 0, 1], [1, 0, 1]], speed=speed)
            self.duration = self._inner.duration

        def at(self, t):
            return self._inner.at(t)

        def length(self):
            return self._inner.length()

        def waypoints(self):
            return self._inner.waypoints()

    registry.trajectories.register("my-line", lambda speed=None, duration=None: Line(speed or 0.4))
    registry.trajectories.register("broken", lambda speed=None, duration=None: 42)
    try:
        tr = get_trajectory("my-line", speed=0.25)
        assert tr.name == "my-line" and tr.length() / tr.duration == pytest.approx(0.25)
        with pytest.raises(UserError, match="broken"):
            get_trajectory("broken")
        with pytest.raises(UserError) as err:
            get_trajectory("nope")
        assert "my-line" in str(err.value)
    finally:
        registry.trajectories.unregister("my-line")
        registry.trajectories.unregister("broken")


def test_waypoint_file_by_path_and_its_errors(tmp_path):
    good = tmp_path / "mine.toml"
    good.write_text('name = "mine"\nwaypoints = [[0, 0, 0.8], [1, 1, 1.2], [0, 1, 1.0]]\n')
    tr = get_trajectory(str(good), speed=0.3)
    assert tr.name == "mine" and np.allclose(tr.at(tr.breakpoints).p, tr.waypoints(), atol=1e-9)
    cases = {
        'name = "x"\nwaypoints = [[0, 0, 0.8], [1, 1]]\n': "waypoints.1",
        'name = "x"\nwaypoints = [[0, 0, 0.8], [1, 1, 0.1]]\n': "z >= 0.3",
        'name = "x"\nwaypoints = [[0, 0, 0.8], [0, 0, 0.8]]\n': "coincide",
        'name = "x"\nwaypoints = [[0, 0, 0.8], [1, 0, 0.8]]\nyaw = [0.0]\n': "one per waypoint",
        'name = "x"\nwaypoints = [[0, 0, 0.8], [1, 0, 0.8]]\nspeed = 3\n': "speed: unknown key",
    }
    for i, (text, expect) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError) as err:
            get_trajectory(str(bad))
        assert str(bad) in str(err.value) and expect in str(err.value), str(err.value)


def test_at_scalar_call_is_cheap():
    tr = get_trajectory("complex-d")
    ts = np.random.default_rng(0).uniform(0, tr.duration, 2000).tolist()
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for t in ts:
            tr.at(t)
        best = min(best, (time.perf_counter() - t0) / len(ts))
    print(f"at() scalar: {best * 1e6:.1f} us/call")
    assert best < 50e-6       # budget ~20 us on an idle core; margin for a shared machine
