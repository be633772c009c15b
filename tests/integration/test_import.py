"""Real flight-log import (PX4 ULog, Crazyflie CSV), frame conversions, bad input, and data summaries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ddbench import GRAVITY
from ddbench.data.dataset import SequenceDataset
from ddbench.data.flightlog import FlightLog, load_logs
from ddbench.data.importers import import_log, import_to_dir
from ddbench.data.importers.frames import (
    euler_zyx_to_quat,
    frd_to_flu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
    quat_to_euler_zyx,
    thrust_force_world,
)
from ddbench.data.importers.resample import slerp, uniform_grid
from ddbench.data.residual import next_step, previous, residual
from ddbench.data.summary import format_summary, show, summarise
from ddbench.errors import ConfigError, DataError, UserError
from ddbench.types import quat_to_rot

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
ULG = DATA / "px4-sitl-flight.ulg"
CF = DATA / "crazyflie-flight.csv"
IRIS_MASS = 1.545      # ddbench/sim/vehicles/iris.toml
CF_MASS = 0.040        # ddbench/sim/vehicles/crazyflie.toml


def _q_axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return np.array([math.cos(h), *(math.sin(h) * axis)])


@pytest.fixture(scope="module")
def px4() -> FlightLog:
    (log,) = import_log(ULG, "ulog", vehicle="iris")
    return log


@pytest.fixture(scope="module")
def cf() -> FlightLog:
    (log,) = import_log(CF, "csv", vehicle="crazyflie", mapping="crazyflie")
    return log


def _hover(log: FlightLog, z_min: float, v_max: float = 0.3, vz_max: float = 0.3) -> np.ndarray:
    """Steady flight: airborne, slow, unaccelerated (so thrust carries the weight)."""
    p, v, a = log.vec("p"), log.vec("v"), log.vec("a")
    return ((p[:, 2] > z_min) & (np.linalg.norm(v, axis=1) < v_max) & (np.abs(v[:, 2]) < vz_max)
            & (np.linalg.norm(a, axis=1) < 0.5))


# ---- frames ------------------------------------------------------------------------------------
def test_ned_enu_and_frd_flu_on_known_vectors():
    # 1 m north, 2 m east, 3 m down  ->  2 m east, 1 m north, 3 m below the origin
    np.testing.assert_allclose(ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(ned_to_enu(ned_to_enu([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 3.0]])
    # body forward stays forward; right becomes -left; down becomes -up
    np.testing.assert_allclose(frd_to_flu([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
                               [[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


def test_ned_yaw_90_is_enu_yaw_0_and_body_axes_map():
    q_ned = _q_axis_angle([0, 0, 1], 90)          # FRD->NED: nose points east
    q_enu = quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(quat_to_euler_zyx(q_enu), [0.0, 0.0, 0.0], atol=1e-12)  # nose along ENU +x
    np.testing.assert_allclose(q_enu, [1.0, 0, 0, 0], atol=1e-12)
    # level, nose north in NED -> ENU yaw +90 deg (nose along +y)
    np.testing.assert_allclose(quat_to_euler_zyx(quat_ned_frd_to_enu_flu([1.0, 0, 0, 0])),
                               [0.0, 0.0, math.pi / 2], atol=1e-12)


def test_attitude_conversion_maps_every_body_vector_like_the_vector_conversions():
    rng = np.random.default_rng(1)
    q_ned = rng.normal(size=(50, 4))
    q_ned /= np.linalg.norm(q_ned, axis=1, keepdims=True)
    b_frd = rng.normal(size=(50, 3))
    world_ned = np.einsum("nij,nj->ni", quat_to_rot(q_ned), b_frd)
    world_enu = np.einsum("nij,nj->ni", quat_to_rot(quat_ned_frd_to_enu_flu(q_ned)), frd_to_flu(b_frd))
    np.testing.assert_allclose(world_enu, ned_to_enu(world_ned), atol=1e-12)
    # PX4 thrust set-point (0, 0, -1) FRD at level attitude pushes up in ENU
    u = thrust_force_world(quat_ned_frd_to_enu_flu([1.0, 0, 0, 0]), frd_to_flu([0, 0, -1.0]))
    np.testing.assert_allclose(u, [0, 0, 1.0], atol=1e-12)


def test_positive_flu_pitch_tilts_thrust_forward():
    q = euler_zyx_to_quat(0.0, math.radians(10), 0.0)
    u = thrust_force_world(q, [0, 0, 1.0])
    assert u[0] > 0.17 and u[2] > 0.98                    # accelerates along +x
    np.testing.assert_allclose(quat_to_euler_zyx(euler_zyx_to_quat(0.1, -0.2, 2.5)), [0.1, -0.2, 2.5])


# ---- resampling and residual -------------------------------------------------------------------
def test_uniform_grid_and_slerp_midpoint():
    g = uniform_grid(0.0, 1.0, 30.0)
    assert len(g) == 31 and np.allclose(np.diff(g), 1 / 30)
    q = slerp(np.array([0.0, 1.0]), np.stack([[1.0, 0, 0, 0], _q_axis_angle([0, 0, 1], 90)]), np.array([0.5]))
    np.testing.assert_allclose(q[0], _q_axis_angle([0, 0, 1], 45), atol=1e-12)
    # q and -q are the same attitude: slerp takes the short way
    q2 = slerp(np.array([0.0, 1.0]), np.stack([[1.0, 0, 0, 0], -_q_axis_angle([0, 0, 1], 90)]), np.array([0.5]))
    np.testing.assert_allclose(q2[0], _q_axis_angle([0, 0, 1], 45), atol=1e-12)


def test_residual_and_shifts():
    u = np.array([[0, 0, 10.0], [1, 0, 11.0], [0, 2, 12.0]])
    a = np.array([[0, 0, 0.0], [1, 0, 1.0], [0, 1, 2.0]])
    np.testing.assert_allclose(residual(u, a, 2.0), [[0, 0, 10], [-1, 0, 9], [0, 0, 8]])
    np.testing.assert_allclose(previous(u), [[0, 0, 0], [0, 0, 10], [1, 0, 11]])
    np.testing.assert_allclose(next_step(a), [[1, 0, 1], [0, 1, 2], [0, 1, 2]])
    with pytest.raises(DataError, match="m_bar"):
        residual(u, a, 0.0)


# ---- real logs ---------------------------------------------------------------------------------
def test_px4_ulog_altitude_up_and_hover_residual_is_weight(px4):
    assert np.allclose(np.diff(px4.t), 1 / 30)
    p = px4.vec("p")
    assert p[:, 2].max() == pytest.approx(2.15, abs=0.1)       # takeoff to ≈ 2.2 m, up is +z
    hov = _hover(px4, 1.5)
    assert hov.sum() >= 10
    assert p[hov, 2].mean() == pytest.approx(2.1, abs=0.15)
    H = px4.vec("H")
    assert H[hov, 2].mean() == pytest.approx(IRIS_MASS * GRAVITY, rel=0.10)
    assert np.abs(H[hov, :2].mean(0)).max() < 0.05 * IRIS_MASS * GRAVITY
    np.testing.assert_allclose(px4.vec("u_prev")[1:], px4.vec("u")[:-1])
    assert px4.meta["m_bar"] == IRIS_MASS and px4.meta["trajectory"] == "imported"


def test_px4_ulog_keeps_the_airborne_run_only(px4):
    from ddbench.data.importers.ulog import airborne_runs

    assert airborne_runs(np.array([0, 1, 1, 1, 0, 1, 0, 1, 1], bool), min_rows=2) == [(1, 4), (7, 9)]
    assert px4.meta["segment"].startswith("airborne 0")
    assert 16.0 < px4.meta["t_takeoff"] < 17.5 and 27.5 < px4.meta["t_landing"] < 28.5
    (whole,) = import_log(ULG, "ulog", airborne_only=False)
    assert len(whole) == pytest.approx(31 * 30, abs=3) and len(px4) < 0.4 * len(whole)
    assert np.abs(whole.vec("u")[:30, 2]).max() < 0.05 * IRIS_MASS * GRAVITY   # on the ground: no thrust


def test_px4_ulog_attitude_and_reference(px4):
    from pyulog import ULog

    np.testing.assert_allclose(np.linalg.norm(px4.q, axis=1), 1.0, atol=1e-9)
    # ENU yaw = 90° - NED heading: compare with PX4's own heading estimate
    lp = ULog(str(ULG), ["vehicle_local_position"]).data_list[0].data
    heading = float(np.median(lp["heading"][len(lp["heading"]) // 2:]))
    yaw = quat_to_euler_zyx(px4.q)[:, 2]
    assert float(np.median(yaw[len(yaw) // 2:])) == pytest.approx(math.pi / 2 - heading, abs=0.02)
    # the reference comes from trajectory_setpoint and climbs to the hover altitude
    assert px4.meta["ref_source"].startswith("trajectory_setpoint")
    assert px4.vec("ref_p")[:, 2].max() == pytest.approx(2.1, abs=0.15)
    assert np.isfinite(px4.vec("ref_p")).all()


def test_crazyflie_csv_altitude_hover_residual_and_pitch_sign(cf):
    assert np.allclose(np.diff(cf.t), 1 / 30)
    assert cf.meta["src_rate_hz"] == pytest.approx(101, abs=2)
    assert len(cf) == pytest.approx(9.85 * 30, abs=3)          # 100 Hz -> 30 Hz rows
    p = cf.vec("p")
    assert p[:, 2].min() > 0.9 and p[:, 2].max() < 1.2           # flies at ≈ 1 m, up is +z
    hov = _hover(cf, 0.5, v_max=1.0, vz_max=0.1)   # cruising at ≈ 0.3 m/s, level
    assert hov.sum() > 50
    assert cf.vec("H")[hov, 2].mean() == pytest.approx(CF_MASS * GRAVITY, rel=0.10)
    # with the pitch sign convention right, the horizontal thrust drives the horizontal acceleration
    u, a = cf.vec("u"), cf.vec("a")
    for i in (0, 1):
        assert np.corrcoef(u[:, i], a[:, i])[0, 1] > 0.8


def test_imported_logs_train_through_the_simulated_data_path(px4, cf, tmp_path):
    import torch

    from ddbench import registry

    torch.set_num_threads(1)
    ds = SequenceDataset.from_logs([px4, cf], horizon=16, context=4, val_flights=[1])
    assert len(ds.train) == len(px4) - 15 and len(ds.val) == len(cf) - 15
    model = registry.models.get("mean")(horizon=16, preset="tiny")
    model.fit(ds)
    pred = model.predict(ds.val.context(np.arange(5)))
    assert pred.shape == (5, 16, 3)
    np.testing.assert_allclose(pred[0, 0], ds.train.target.reshape(-1, 3).mean(0), rtol=1e-5)
    try:
        import baselines.sn_dnn  # noqa: F401
    except ImportError:
        pytest.skip("baselines.sn_dnn not available yet")
    sn = registry.models.get("sn-dnn")(horizon=16, preset="tiny", steps=200)
    sn.fit(ds)
    tr = ds.train
    rmse = lambda pred: float(np.sqrt(((pred[:, 0] - tr.target[:, 0]) ** 2).mean()))
    # the network learns the real flight's residual structure: well below the mean predictor
    assert rmse(sn.predict(tr.context())) < 0.5 * rmse(model.predict(tr.context()))


def test_parquet_with_mapping_matches_csv(cf, tmp_path):
    pq_file = tmp_path / "cf.parquet"
    pd.read_csv(CF).to_parquet(pq_file)
    (log,) = import_log(pq_file, "parquet", vehicle="crazyflie", mapping="crazyflie")
    np.testing.assert_allclose(log.vec("H"), cf.vec("H"))


def test_import_to_dir_and_show(tmp_path):
    out = import_to_dir(CF, "csv", tmp_path / "flights", vehicle="crazyflie", mapping="crazyflie", m_bar=0.05)
    assert [p.name for p in out] == ["crazyflie-flight.parquet"]
    (log,) = load_logs(tmp_path / "flights")
    assert log.m_bar == 0.05 and log.meta["mass"] == CF_MASS and log.meta["format"] == "csv"
    s = show(tmp_path / "flights", tmp_path / "png")
    assert s["flights"] == 1 and s["rates_hz"] == [30.0]
    assert s["total_duration_s"] == pytest.approx(log.t[-1])
    H = log.vec("H")
    assert s["H"]["z"]["mean"] == pytest.approx(H[:, 2].mean()) and s["H"]["x"]["max"] == pytest.approx(H[:, 0].max())
    assert len(s["plots"]) == 2
    for p in s["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "crazyflie-flight" in format_summary(s)


def test_summarise_works_on_simulated_style_logs():
    T = 40
    t = np.arange(T) / 30
    H = np.tile([0.0, 0.0, 15.0], (T, 1)) + np.arange(T)[:, None] * [0.1, 0.0, 0.0]
    z = np.zeros((T, 3))
    log = FlightLog.from_arrays(t, meta={"m_bar": 1.0, "name": "sim0", "trajectory": "hover"},
                                p=z, v=z, a=z, omega=z, u=H, u_prev=previous(H), H=H, ref_p=z, ref_v=z, ref_a=z,
                                q=np.tile([1.0, 0, 0, 0], (T, 1)))
    s = summarise([log, log])
    assert s["flights"] == 2 and s["rows"] == 2 * T
    assert s["H"]["x"]["max"] == pytest.approx(3.9) and s["H"]["z"]["std"] == pytest.approx(0.0)
    assert s["per_flight"][0]["rate_hz"] == pytest.approx(30.0)


# ---- bad input ---------------------------------------------------------------------------------
def test_truncated_and_garbage_ulog_are_rejected(tmp_path):
    b = ULG.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(b[: int(0.3 * len(b))])
    with pytest.raises(DataError, match=r"cut\.ulg.*truncated"):
        import_log(cut, "ulog")
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(bytes(range(256)) * 20)
    with pytest.raises(DataError, match=r"junk\.ulg.*not a PX4 ULog"):
        import_log(junk, "ulog")


def _csv(tmp_path, df, name="bad.csv") -> Path:
    f = tmp_path / name
    df.to_csv(f, index=False)
    return f


def test_csv_missing_mapped_column_is_named(tmp_path):
    f = _csv(tmp_path, pd.read_csv(CF).drop(columns=["motor.m3"]))
    with pytest.raises(DataError, match=r"bad\.csv: column 'motor\.m3' \(mapping crazyflie\.toml: thrust\.columns\[2\]\)"):
        import_log(f, "csv", vehicle="crazyflie", mapping="crazyflie")


def test_csv_nan_rows_few_are_dropped_with_warning_many_fail(tmp_path):
    df = pd.read_csv(CF)
    few = df.copy()
    few.loc[[100, 400, 401], "stateEstimate.vz"] = np.nan
    with pytest.warns(UserWarning, match=r"dropped 3 of 999 rows with NaN \(data rows 100, 400, 401\)"):
        (log,) = import_log(_csv(tmp_path, few), "csv", vehicle="crazyflie", mapping="crazyflie")
    assert log.meta["rows_dropped"] == 3 and np.isfinite(log.vec("v")).all()
    many = df.copy()
    many.loc[200:, "stateEstimate.yaw"] = np.nan
    with pytest.raises(DataError, match=r"bad\.csv: column 'stateEstimate\.yaw' is NaN in 799 of 999 rows"):
        import_log(_csv(tmp_path, many), "csv", vehicle="crazyflie", mapping="crazyflie")


def test_csv_non_monotonic_time_is_named(tmp_path):
    df = pd.read_csv(CF)
    df.loc[500, "timestamp"] = df.loc[498, "timestamp"]
    with pytest.raises(DataError, match=r"bad\.csv: time column 'timestamp' is not strictly increasing: data row 500"):
        import_log(_csv(tmp_path, df), "csv", vehicle="crazyflie", mapping="crazyflie")


def test_mapping_with_unknown_key_names_file_and_key(tmp_path):
    text = (Path(__file__).resolve().parents[2] / "ddbench/data/mappings/crazyflie.toml").read_text()
    m = tmp_path / "m.toml"
    m.write_text(text.replace('unit = "g"', 'unit = "g"\ngravity_included = true'))
    with pytest.raises(ConfigError, match=r"m\.toml: acceleration\.gravity_included: unknown key"):
        import_log(CF, "csv", vehicle="crazyflie", mapping=m)
    with pytest.raises(UserError, match="--mapping TOML is required"):
        import_log(CF, "csv", vehicle="crazyflie")


def test_ned_csv_with_quaternions_and_newtons_imports_to_the_same_enu_flight(cf, tmp_path):
    """An NED/FRD export of a flight (quaternion attitude, thrust in N) comes back as the ENU flight."""
    p, v, a, w = (ned_to_enu(cf.vec(k)) if k != "omega" else frd_to_flu(cf.vec(k)) for k in ("p", "v", "a", "omega"))
    q_ned = quat_ned_frd_to_enu_flu(cf.q)           # the conversion is its own inverse
    T = np.linalg.norm(cf.vec("u"), axis=1)
    cols = {"t_us": cf.t * 1e6, **{f"{k}{i}": x[:, j] for k, x in (("p", p), ("v", v), ("a", a), ("w", w))
                                               for j, i in enumerate("NED")},
            **{f"q{c}": q_ned[:, j] for j, c in enumerate("wxyz")}, "T": T}
    f = _csv(tmp_path, pd.DataFrame(cols), "ned.csv")
    m = tmp_path / "ned.toml"
    m.write_text("\n".join([
        'frame = "ned"', '[time]', 'column = "t_us"', 'unit = "us"',
        *[f'[{sec}]\ncolumns = ["{k}N", "{k}E", "{k}D"]' for sec, k in
          (("position", "p"), ("velocity", "v"), ("acceleration", "a"), ("angular_rate", "w"))],
        '[attitude]', 'kind = "quaternion"', 'columns = ["qw", "qx", "qy", "qz"]',
        '[thrust]', 'kind = "newtons"', 'columns = ["T"]']))
    (log,) = import_log(f, "csv", vehicle="crazyflie", mapping=m)
    assert len(log) == len(cf)
    for k in ("p", "v", "a", "omega", "u"):
        np.testing.assert_allclose(log.vec(k), cf.vec(k), atol=1e-6, err_msg=k)
    np.testing.assert_allclose(np.abs(np.sum(log.q * cf.q, axis=1)), 1.0, atol=1e-9)
