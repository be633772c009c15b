"""The wind-tunnel task's parts (issue 37): a figure-8 reference, a tunnel wind, named inline
definitions in a task, an outer rate and a warm-up cut that travel with every condition, and a vehicle
whose body force has a linear term and a still-air offset (native C == numpy)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from clirun import run_in_process

from ddbench.errors import ConfigError
from ddbench.sim.wind import make_wind
from ddbench.trajectories import get_trajectory

FIG8 = {"type": "figure-8", "amplitude": [1.0, 0.5], "period": 4.0, "plane": "yz", "loops": 2}


def test_figure8_derivatives_rest_ends_and_closure():
    tr = get_trajectory("f8", spec=FIG8)
    assert tr.duration == pytest.approx(4 * 4.0)                    # (loops + 2) periods
    t = np.linspace(0.0, tr.duration, 4001)
    r = tr.at(t)
    h = t[1] - t[0]
    for lo, hi in ((r.p, r.v), (r.v, r.a), (r.a, r.jerk)):             # each column is the derivative of the last
        fd = np.gradient(lo, h, axis=0)[2:-2]
        assert np.abs(fd - hi[2:-2]).max() < 2e-3 * max(1.0, np.abs(hi).max())
    for k in (0, -1):                                               # at rest at the centre at both ends
        assert np.allclose(r.p[k], [0.0, 0.0, 1.5], atol=1e-12)
        assert np.allclose(r.v[k], 0.0, atol=1e-12) and np.allclose(r.a[k], 0.0, atol=1e-12)
    assert np.abs(r.p[:, 0]).max() == 0.0                           # in the y-z plane only
    assert np.abs(r.p[:, 1]).max() == pytest.approx(1.0, abs=1e-3)
    assert np.abs(r.p[:, 2] - 1.5).max() == pytest.approx(0.5, abs=1e-3)
    full = r.v[(t > 4.0) & (t < 12.0)]                              # full speed between the ramps
    peak = np.linalg.norm(full, axis=1).max()
    # |v| peaks where sin(phi) = 0: sqrt(A_u^2 + (2 A_w)^2) omega
    assert peak == pytest.approx(np.hypot(1.0, 1.0) * 2 * np.pi / 4.0, rel=1e-3)


@pytest.mark.parametrize("bad, key", [({"period": 0.0}, "period"), ({"amplitude": [1.0, -1.0]}, "amplitude"),
                                      ({"plane": "xw"}, "plane"), ({"type": "spiral"}, "type")])
def test_bad_figure8_tables_are_one_line_errors(bad, key):
    with pytest.raises(ConfigError) as e:
        get_trajectory("f8", spec={**FIG8, **bad})
    assert "\n" not in str(e.value) and key in str(e.value)


def test_tunnel_wind_mean_and_turbulence_sigma():
    U, I = 8.5, (0.10, 0.05, 0.04)
    w = make_wind({"type": "tunnel", "speed": U, "direction": [-1.0, 0.0, 0.0], "intensity": list(I),
                   "length": [2.0, 2.0, 2.0]})
    w.reset([np.random.default_rng(i) for i in range(16)], 0.002)
    x = np.array([w.velocity(k * 0.002, np.zeros((16, 3))) for k in range(30000)])     # 60 s, 16 trials
    assert x[..., 0].mean() == pytest.approx(-U, abs=0.1)
    # sigma_i = I_i U per axis: along the stream, across it, vertical
    for ax, i in ((0, 0), (1, 1), (2, 2)):
        assert x[..., ax].std() == pytest.approx(I[i] * U, rel=0.15), ax


def test_modulated_tunnel_wind_peaks_at_its_frequency():
    w = make_wind({"type": "tunnel", "speed": 8.0, "modulation": 0.3, "modulation_hz": 0.25})
    w.reset([np.random.default_rng(0)], 0.01)
    x = np.array([w.velocity(k * 0.01, np.zeros((1, 3)))[0, 0] for k in range(4000)])
    spec = np.abs(np.fft.rfft(x - x.mean()))
    f = np.fft.rfftfreq(len(x), 0.01)
    assert f[np.argmax(spec)] == pytest.approx(0.25, abs=0.01)
    assert (x.max() - x.min()) / 2 == pytest.approx(0.3 * 8.0, rel=0.01)


@pytest.mark.parametrize("bad", [{"speed": -3.0}, {"modulation": 1.0}, {"intensity": [-0.1, 0, 0]},
                                 {"direction": [0.0, 0.0, 0.0]}])
def test_bad_tunnel_wind_is_one_line(bad):
    with pytest.raises(ConfigError) as e:
        make_wind({"type": "tunnel", "speed": 5.0, **bad}, "define.wind.stream")
    assert "\n" not in str(e.value)


TASK = """
name = "tunnel-parts"
table = "generic"
reference_method = "PID"
trials = 1
seed = 1
save_flights = 0
rate_hz = 50.0
warmup_s = 2.0
[methods]
"PID" = { controller = "pid" }
[define.trajectory.f8]
type = "figure-8"
amplitude = [0.6, 0.3]
period = 3.0
loops = 1
[define.wind.stream]
type = "tunnel"
speed = 3.0
direction = [-1.0, 0.0, 0.0]
[[matrix]]
trajectories = ["f8"]
winds = ["stream"]
vehicle = "windtunnel-quad"
"""


def _cli(*args):
    return run_in_process(*args)


def test_inline_definitions_rate_and_warmup_travel_with_the_condition(tmp_path):
    from ddbench.eval.closed_loop import FlightSpec
    from ddbench.eval.task import conditions, load_task

    (tmp_path / "t.toml").write_text(textwrap.dedent(TASK))
    (cond,) = conditions(load_task(tmp_path / "t.toml"))
    assert cond["trajectory_spec"]["type"] == "figure-8" and cond["wind_spec"]["type"] == "tunnel"
    assert cond["rate_hz"] == 50.0 and cond["warmup_s"] == 2.0
    spec = FlightSpec(**{k: cond[k] for k in ("trajectory", "wind", "vehicle", "trajectory_spec", "wind_spec",
                                              "rate_hz", "warmup_s")})
    from ddbench.control.pid import PIDController
    from ddbench.eval.closed_loop import fly

    res = fly(spec, PIDController(), None, [0])
    log = res.logs[0]
    assert np.median(np.diff(log.t)) == pytest.approx(1 / 50.0)      # the task's outer rate
    m = res.metrics[0]
    assert m["duration_s"] == pytest.approx(9.0 + spec.hold, abs=0.05)   # the whole flight's, not shortened
    # the warm-up cut: the RMSE of the steps at t >= 2 s, not of the whole flight
    e = np.linalg.norm(log.vec("true_p") - log.vec("ref_p"), axis=1)
    keep = log.t >= log.t[0] + 2.0
    assert m["rmse_m"] == pytest.approx(float(np.sqrt(np.mean(e[keep] ** 2))), rel=1e-9)
    # the same task at another rate or warm-up is another condition (its own cell and seed)
    other = TASK.replace("warmup_s = 2.0", "warmup_s = 1.0")
    (tmp_path / "u.toml").write_text(textwrap.dedent(other))
    (cond2,) = conditions(load_task(tmp_path / "u.toml"))
    assert cond2["cond_id"] != cond["cond_id"]


def test_a_definition_in_its_own_file(tmp_path):
    from ddbench.eval.task import conditions, load_task

    (tmp_path / "winds").mkdir()
    (tmp_path / "winds" / "fan.toml").write_text('type = "tunnel"\nspeed = 3.0\ndirection = [-1.0, 0.0, 0.0]\n')
    text = TASK.split("[define.wind.stream]")[0] + '[define.wind]\nstream = "winds/fan.toml"\n[[matrix]]' + \
        TASK.split("[[matrix]]")[1]
    (tmp_path / "t.toml").write_text(textwrap.dedent(text))
    (tmp_path / "ref.toml").write_text(textwrap.dedent(TASK))
    a, b = conditions(load_task(tmp_path / "t.toml")), conditions(load_task(tmp_path / "ref.toml"))
    assert a[0]["wind_spec"] == b[0]["wind_spec"] and a[0]["cond_id"] == b[0]["cond_id"]   # content, not path


@pytest.mark.parametrize("mutation, expect", [
    (("[define.wind.stream]", "[define.wind.breeze]"), "define.wind.breeze: shadows a built-in wind"),
    (("period = 3.0", "period = 0.0"), "define.trajectory.f8: period"),
    (("warmup_s = 2.0", "warmup_s = 60.0"), "warmup_s"),
    (("speed = 3.0", "speed = -3.0"), "define.wind.stream: speed"),
    (('vehicle = "windtunnel-quad"', 'vehicle = "heavy.toml"'), "thrust-to-weight"),   # a vehicle that cannot hover
])
def test_bad_definitions_exit_2_in_one_line_before_any_flight(tmp_path, mutation, expect):
    text = TASK.replace(*mutation)
    if "breeze" in mutation[1]:
        text = text.replace('winds = ["stream"]', 'winds = ["breeze"]')
    if "heavy" in mutation[1]:
        veh = (tmp_path / "heavy.toml")
        src = (__import__("ddbench.sim.vehicle", fromlist=["x"]).VEHICLE_DIR / "windtunnel-quad.toml").read_text()
        veh.write_text(src.replace("mass = 2.6 ", "mass = 9.0 ").replace('name = "windtunnel-quad"', 'name = "heavy"'))
        text = text.replace('"heavy.toml"', f'"{veh}"')
    (tmp_path / "t.toml").write_text(textwrap.dedent(text))
    r = _cli("eval", "matrix", str(tmp_path / "t.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip()
    assert "\n" not in err and "Traceback" not in err and expect in err, err
    assert not (tmp_path / "o").exists()


def test_linear_drag_and_offset_native_equals_numpy():
    from ddbench.sim.sim import QuadSim
    from ddbench.sim.vehicle import load_vehicle

    veh = load_vehicle("windtunnel-quad").model_copy(update={
        "body_drag": (0.02, 0.03, 0.05), "body_drag_linear": (0.11, 0.07, 0.2), "force_offset": (1.1, -0.2, 0.3)})

    def run(native):
        sim = QuadSim(veh, 2, wind={"type": "tunnel", "speed": 6.0, "direction": [-1.0, 0.0, 0.0],
                                    "intensity": [0.1, 0.05, 0.05]}, seeds=[0, 1], native_rotor=native)
        assert sim.rotor_backend == ("native" if native else "numpy")
        out = []
        for k in range(45):
            sim.step_force(np.tile([0.0, 0.0, veh.mass * 9.81], (2, 1)), 0.1 * np.sin(k / 7))
            out.append(np.concatenate([sim.truth().p, sim.f_aero], axis=1))
        return np.array(out)

    a, b = run(True), run(False)
    assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max())
    # the terms act: still air at rest, the offset is the whole body force beyond rotor drag
    sim = QuadSim(veh, 1, seeds=[0])
    sim.step_force(np.array([[0.0, 0.0, veh.mass * 9.81]]), 0.0)
    plain = QuadSim(veh.model_copy(update={"force_offset": (0.0, 0.0, 0.0)}), 1, seeds=[0])
    plain.step_force(np.array([[0.0, 0.0, veh.mass * 9.81]]), 0.0)
    assert sim.f_aero[0, 0] - plain.f_aero[0, 0] == pytest.approx(1.1, abs=0.05)


def test_windtunnel_quad_holds_a_figure8_in_the_strongest_stream():
    from ddbench.control.pid import PIDController
    from ddbench.eval.closed_loop import FlightSpec, fly

    spec = FlightSpec(trajectory="f8", trajectory_spec={**FIG8, "period": 6.0, "amplitude": [1.0, 0.5]},
                      vehicle="windtunnel-quad", wind="fan",
                      wind_spec={"type": "tunnel", "speed": 12.1, "direction": [-1.0, 0.0, 0.0],
                                 "intensity": [0.05, 0.05, 0.05]}, warmup_s=5.0)
    res = fly(spec, PIDController(), None, [0])
    m = res.metrics[0]
    assert not m["crashed"] and m["rmse_m"] < 0.5, m


# ---- the frictions of issue 37 -------------------------------------------------------------------
def _fly_json(*args):
    import json

    r = _cli("fly", "--json", *args)
    return r, (json.loads(r.stdout) if r.returncode == 0 else None)


def test_fly_gain_overrides_a_gain_and_refuses_unknown_ones():
    base = ("--trajectory", "circle-xy", "--speed", "1.0", "--duration", "6")
    _, plain = _fly_json(*base)
    _, soft = _fly_json(*base, "--gain", "kp=[1.0, 1.0, 1.0]")
    assert soft["rmse_m"] > 1.2 * plain["rmse_m"]                 # a softer position gain tracks worse
    for bad, what in ((("--gain", "bogus=1"), "bogus"), (("--gain", "kp"), "NAME=VALUE")):
        r, _ = _fly_json(*base, *bad)
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_a_scenario_with_its_own_wind_and_a_flight_wind_are_refused_not_dropped(tmp_path):
    r, _ = _fly_json("--scenario", "windy", "--wind", "constant-5")
    assert r.returncode == 2 and "brings its own wind" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    text = TASK.replace('winds = ["stream"]', 'winds = ["stream"]\nscenarios = ["windy"]')
    (tmp_path / "t.toml").write_text(textwrap.dedent(text))
    r = _cli("eval", "matrix", str(tmp_path / "t.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "brings its own wind" in r.stderr and not (tmp_path / "o").exists()
    from ddbench.sim.sim import QuadSim
    from ddbench.sim.vehicle import load_vehicle

    with pytest.raises(ConfigError):                              # the simulator's own rule, for API callers
        QuadSim(load_vehicle("iris"), 1, scenario="windy", wind="constant-5", seeds=[0])


def test_the_payload_limit_is_the_vehicles_thrust():
    from ddbench.eval.validate import check_fly

    # windtunnel-quad: 2.2 thrust-to-weight lifts 3 kg more (the old fixed cap was 2 kg)
    spec = check_fly({"trajectory": "hover", "duration": 2.0, "payload": 3.0, "vehicle": "windtunnel-quad"})
    assert spec.payload == 3.0
    from ddbench.errors import UserError

    with pytest.raises(UserError, match="infeasible for vehicle windtunnel-quad"):
        check_fly({"trajectory": "hover", "duration": 2.0, "payload": 3.5, "vehicle": "windtunnel-quad"})


def test_eval_matrix_threads_reach_the_workers(tmp_path, monkeypatch):
    from ddbench.eval import executors

    seen = []
    monkeypatch.setattr(executors, "_init_worker", lambda threads=1, parent=None: seen.append(threads))
    list(executors.run_local([], 1, threads=3, work=None))
    assert seen == [3]
    r = _cli("eval", "matrix", "quick", "--threads", "0", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--threads" in r.stderr


def test_a_vehicle_defined_in_the_task_travels_with_its_condition(tmp_path):
    from ddbench.eval.closed_loop import FlightSpec, flight_vehicle
    from ddbench.eval.task import conditions, load_task
    from ddbench.eval.validate import OPTIONAL_CONDITION_KEYS

    text = TASK.replace('vehicle = "windtunnel-quad"', 'vehicle = "heavier"') + textwrap.dedent("""
        [define.vehicle.heavier]
        extends = "windtunnel-quad"
        mass = 3.0
        """)
    (tmp_path / "t.toml").write_text(textwrap.dedent(text))
    (cond,) = conditions(load_task(tmp_path / "t.toml"))
    assert cond["vehicle_spec"] == {"extends": "windtunnel-quad", "mass": 3.0}
    spec = FlightSpec(trajectory=cond["trajectory"], vehicle=cond["vehicle"],
                      **{k: cond[k] for k in OPTIONAL_CONDITION_KEYS if k in cond})
    veh = flight_vehicle(spec)
    assert veh.mass == 3.0 and veh.max_tilt_deg == 45.0            # the rest is windtunnel-quad's
    # a vehicle file named by the task is found beside the task file, from any working directory
    (tmp_path / "quad.toml").write_text('extends = "windtunnel-quad"\nmass = 2.8\n')
    (tmp_path / "u.toml").write_text(textwrap.dedent(TASK.replace('"windtunnel-quad"', '"quad.toml"')))
    (cond2,) = conditions(load_task(tmp_path / "u.toml"))
    assert flight_vehicle(FlightSpec(trajectory="hover", vehicle=cond2["vehicle"])).mass == 2.8
    bad = text.replace("mass = 3.0", "mass = -3.0")
    (tmp_path / "b.toml").write_text(textwrap.dedent(bad))
    r = _cli("eval", "matrix", str(tmp_path / "b.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "define.vehicle.heavier" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_accelerometer_vibration_is_vertical_noise_on_the_measured_acceleration_only():
    from ddbench.sim.sim import QuadSim
    from ddbench.sim.vehicle import load_vehicle

    base = load_vehicle("windtunnel-quad").model_copy(update={"accel_vibration": (0.0, 0.0, 0.0)})
    shaky = base.model_copy(update={"accel_vibration": (0.0, 0.0, 2.0)})

    def hover(veh):
        sim = QuadSim(veh, 1, seeds=[4])
        est, true = [], []
        for _ in range(300):
            sim.step_force(np.array([[0.0, 0.0, veh.mass * 9.81]]), 0.0)
            est.append(sim.observe().a[0].copy())
            true.append(sim.truth().p[0].copy())
        return np.array(est), np.array(true)

    (ea, pa), (eb, pb) = hover(base), hover(shaky)
    assert np.array_equal(pa, pb)                             # the vehicle flies the same: only sensing changes
    assert np.array_equal(ea[:, :2], eb[:, :2])               # x, y measurement unchanged (same draws)
    assert eb[:, 2].std() > 3 * ea[:, 2].std()                # z carries the vibration


def test_a_waypoint_trajectory_file_in_a_task(tmp_path):
    from ddbench.eval.closed_loop import FlightSpec
    from ddbench.eval.task import conditions, load_task
    from ddbench.eval.validate import OPTIONAL_CONDITION_KEYS
    from ddbench.trajectories import get_trajectory

    (tmp_path / "paths").mkdir()
    (tmp_path / "paths" / "zigzag.toml").write_text(
        'type = "waypoints"\nwaypoints = [[0.0, 0.0, 1.0], [1.0, 0.5, 1.2], [2.0, 0.0, 1.0]]\n')
    text = TASK.replace("[define.trajectory.f8]", '[define.trajectory]\nzigzag = "paths/zigzag.toml"\n'
                        '[define.trajectory.f8]').replace('trajectories = ["f8"]', 'trajectories = ["zigzag"]')
    (tmp_path / "t.toml").write_text(textwrap.dedent(text))
    (cond,) = conditions(load_task(tmp_path / "t.toml"))
    assert cond["trajectory_spec"]["type"] == "waypoints"
    spec = FlightSpec(trajectory="zigzag", speed=0.5, **{k: cond[k] for k in OPTIONAL_CONDITION_KEYS if k in cond})
    tr = get_trajectory(spec.trajectory, speed=spec.speed, spec=spec.trajectory_spec)
    assert np.allclose(tr.at(0.0).p, [0.0, 0.0, 1.0]) and np.allclose(tr.at(tr.duration).p, [2.0, 0.0, 1.0])
    (tmp_path / "paths" / "zigzag.toml").write_text('type = "waypoints"\nwaypoints = [[0.0, 0.0, 1.0]]\n')
    r = _cli("eval", "matrix", str(tmp_path / "t.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "define.trajectory.zigzag" in r.stderr and len(r.stderr.strip().splitlines()) == 1
