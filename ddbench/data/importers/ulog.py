"""PX4 ULog reader (via pyulog): uORB topics -> resampled ENU/FLU arrays for :func:`build_log`.

Topics used (instance 0):

=================================  =========================================================  =========
topic                              fields                                                     needed
=================================  =========================================================  =========
vehicle_local_position             x y z (m), vx vy vz (m/s), ax ay az (m/s², kinematic), NED  required
vehicle_attitude                   q[0..3] (w, x, y, z), FRD body -> NED                       required
vehicle_thrust_setpoint            xyz[0..2]: normalised thrust vector, FRD (z < 0 is up)      one of
actuator_controls_0                control[3]: normalised collective thrust, up-positive       these two
hover_thrust_estimate              hover_thrust (normalised); else parameter MPC_THR_HOVER     one of
vehicle_angular_velocity           xyz[0..2] (rad/s, FRD); else sensor_combined gyro_rad;      optional
                                   else zeros
trajectory_setpoint                position/velocity/acceleration[0..2] (NED; NaN = unused);   optional
                                   else vehicle_local_position_setpoint x.., vx.., acceleration
actuator_motors                    control[0..n-1]: normalised motor commands 0…1 (NaN =       optional
                                   no motor); stored as motor_0… (the ``motor`` feature, and
                                   the input of ``--thrust-model``)
=================================  =========================================================  =========

Rate: ``rate_hz`` None resamples to the rate of ``vehicle_local_position`` (1 / median dt), the
stream p, v and a come from. Acceleration: ``smoother`` "logged" (default) keeps its ax, ay, az;
a deriving smoother (:data:`~ddbench.data.importers.derive.SMOOTHERS`) computes p̈ from vx, vy, vz
at that stream's own times, before resampling.

Thrust in newtons: the normalised command s maps to force through the hover estimate h (the
normalised thrust that holds the vehicle's weight), |T| = s · m·g / h, so at hover T = m·g exactly.
The body thrust vector T_b (FLU) is rotated into the world: u = R_enu_flu · T_b.

A truncated file (cut mid-message, as a copy that stopped early) is rejected: ULog has no footer and
pyulog silently stops at a cut, so the message framing (uint16 size, uint8 type, payload) is walked
from the header to check that the last message ends exactly at the end of the file.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
from pyulog import ULog
from pyulog.core import ULogException

from ddbench import GRAVITY
from ddbench.data.importers.derive import check_smoother, derive_acceleration
from ddbench.data.importers.frames import frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu, thrust_force_world
from ddbench.data.importers.resample import (
    check_increasing,
    infer_rate,
    interp_hold,
    interp_linear,
    slerp,
    uniform_grid,
)
from ddbench.errors import DataError

ULOG_MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16
#: shortest airborne run kept as a flight, s
MIN_FLIGHT_S = 2.0
#: the field suffixes of a 3-vector in a uORB topic
_AX3 = ["[0]", "[1]", "[2]"]


def check_complete(path: Path) -> None:
    """DataError unless ``path`` starts with the ULog magic and its last message is complete."""
    b = path.read_bytes()
    if len(b) < HEADER_BYTES or not b.startswith(ULOG_MAGIC):
        raise DataError(f"{path}: not a PX4 ULog file (bad or missing 'ULog' header)")
    off, n = HEADER_BYTES, 0
    while off + 3 <= len(b):
        (size,) = struct.unpack_from("<H", b, off)
        off += 3 + size
        n += 1
    if off != len(b):
        raise DataError(f"{path}: ULog file is truncated (message {n} needs {off - len(b)} more bytes "
                        f"than the file's {len(b)}); re-copy the complete log")


def read_ulog(path: Path, *, mass: float, rate_hz: float | None, airborne_only: bool = True,
              smoother: str | None = None, thrust_model: Any = None) -> list[dict[str, Any]]:
    """Flights as dicts of grid arrays t, p, v, a, q, omega, u, ref_p/v/a (motor) and a ``meta`` dict.

    ``rate_hz`` None: the local-position stream's rate; ``smoother``: how p̈ is obtained (module doc);
    ``thrust_model``: an identified T = Σ f(σ_i) of ``actuator_motors`` (:mod:`.thrust_id`) in place of
    the hover-estimate conversion.

    ``airborne_only``: one flight per airborne run of ``vehicle_land_detected.landed`` (at least
    :data:`MIN_FLIGHT_S` long), so ground time — thrust ≈ 0 while the ground carries the weight — does
    not enter H; otherwise (or without a land detector) the whole overlap of the streams, one flight.
    """
    path = Path(path)
    ulog = _open_ulog(path, smoother)
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    t0 = int(ulog.start_timestamp)

    def stream(topic: str, fields: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
        return _stream(topics, t0, path, topic, fields)

    pos = _required(topics, t0, path, "vehicle_local_position",
                    ["x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az"])
    att = _required(topics, t0, path, "vehicle_attitude", [f"q{i}" for i in ["[0]", "[1]", "[2]", "[3]"]])
    thr_t, thrust_flu, thrust_source = _thrust_command(stream, path)
    hover, hover_source = _hover_thrust(topics, t0, ulog, path)
    motors = _motor_commands(topics, stream)
    if thrust_model is not None and motors is None:
        raise DataError(f"{path}: --thrust-model needs motor commands; the ULog has no usable 'actuator_motors'")
    grid, rate_hz, rate_source = _time_grid(path, pos, att, thr_t, rate_hz)

    pva = interp_linear(pos[0], pos[1], grid)
    p, v, a = (ned_to_enu(pva[:, i:i + 3]) for i in (0, 3, 6))
    a, smoother, smoother_source, smoother_params, a_source = _acceleration(smoother, pos, grid, a)
    q = quat_ned_frd_to_enu_flu(slerp(att[0], att[1], grid))
    motor = interp_linear(motors[0], motors[1], grid) if motors is not None else None
    if thrust_model is not None:
        T = thrust_model.thrust(motor, str(path))
        thrust_b = np.stack([np.zeros_like(T), np.zeros_like(T), T], axis=1)               # N, FLU
        thrust_source = f"identified thrust model ({thrust_model.equation()}) of actuator_motors"
    else:
        h = interp_linear(hover[0], hover[1], grid)
        thrust_b = interp_linear(thr_t, thrust_flu, grid) * (mass * GRAVITY / h)[:, None]   # N, FLU
    u = thrust_force_world(q, thrust_b)
    omega, omega_source = _angular_velocity(stream, grid)

    out: dict[str, Any] = {"t": grid, "p": p, "v": v, "a": a, "q": q, "omega": omega, "u": u}
    if motor is not None:
        out["motor"] = motor
    ref_source = _add_references(out, topics, t0, grid)
    meta = {"ref_source": ref_source, "thrust_source": thrust_source, "hover_source": hover_source,
            "omega_source": omega_source, "ulog_sys": ulog.msg_info_dict.get("sys_name", ""),
            "ulog_hw": ulog.msg_info_dict.get("ver_hw", ""), "src_rows": len(pos[0]),
            "a_source": a_source, "smoother": smoother, "smoother_source": smoother_source,
            "smoother_params": smoother_params, "rate_hz": float(rate_hz), "rate_source": rate_source,
            "src_rate_hz": float(infer_rate(pos[0], str(path), "timestamp"))}
    if thrust_model is not None:
        meta["hover_source"] = "not used (--thrust-model)"
    return _segment_flights(path, out, meta, stream, grid, rate_hz, airborne_only)


def _open_ulog(path: Path, smoother: str | None):
    """Check ``smoother`` and the file's framing, then parse it with pyulog (DataError if unreadable)."""

    check_smoother(smoother)
    check_complete(path)
    try:
        ulog = ULog(str(path))
    except (ULogException, struct.error, ValueError, IndexError) as err:
        raise DataError(f"{path}: not a readable ULog ({type(err).__name__}: {err})") from None
    if ulog.file_corruption:
        raise DataError(f"{path}: pyulog reports file corruption; the log cannot be trusted")
    return ulog


def _stream(topics: dict[str, Any], t0: int, path: Path, topic: str,
            fields: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """(t s from the log's start, x (n, fields)) of ``topic``'s finite rows, t increasing; or None."""
    d = topics.get(topic)
    if d is None or any(f not in d for f in fields):
        return None
    t = (d["timestamp"].astype(np.int64) - t0) * 1e-6
    x = np.stack([d[f].astype(float) for f in fields], axis=1)
    keep = np.isfinite(x).all(axis=1)
    t, x = t[keep], x[keep]
    if len(t) == 0:
        return None
    t, idx = np.unique(t, return_index=True)   # PX4 may repeat a timestamp: keep the first
    x = x[idx]
    check_increasing(t, f"{path} [{topic}]", "timestamp")
    return t, x


def _required(topics: dict[str, Any], t0: int, path: Path, topic: str,
              fields: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_stream` of a topic the import cannot do without (DataError when it is unusable)."""
    s = _stream(topics, t0, path, topic, fields)
    if s is None:
        raise DataError(f"{path}: ULog has no usable topic '{topic}' with fields {', '.join(fields)} "
                        f"(topics present: {len(topics)}; is the file complete?)")
    return s


def _acceleration(smoother: str | None, pos, grid: np.ndarray, a_logged: np.ndarray):
    """(p̈ (n, 3) m/s² ENU, smoother, its source, params, a_source): the logged one, or derived from v."""
    smoother_source = "--smoother" if smoother is not None else "default"
    smoother = smoother or "logged"
    a = a_logged
    if smoother == "logged":
        a_source, smoother_params = "vehicle_local_position ax, ay, az", {}
    else:
        a_src, smoother_params, a_source = derive_acceleration(smoother, pos[0], pos[1][:, 3:6])
        a = ned_to_enu(interp_linear(pos[0], a_src, grid))
    return a, smoother, smoother_source, smoother_params, a_source


def _thrust_command(stream, path: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """(t s, normalised thrust (n, 3) FLU, source) of the thrust set-point, else of actuator_controls_0."""
    thr = stream("vehicle_thrust_setpoint", [f"xyz{i}" for i in _AX3])
    if thr is not None:
        thr_t, thr_x = thr
        thrust_flu = frd_to_flu(thr_x)        # normalised, FRD -> FLU: up is +z
        thrust_source = "vehicle_thrust_setpoint"
    else:
        ac = stream("actuator_controls_0", ["control[3]"])
        if ac is None:
            raise DataError(f"{path}: ULog has neither 'vehicle_thrust_setpoint' nor 'actuator_controls_0' "
                            f"(a thrust command is needed to compute u and H)")
        thr_t = ac[0]
        thrust_flu = np.concatenate([np.zeros((len(thr_t), 2)), ac[1]], axis=1)
        thrust_source = "actuator_controls_0"
    return thr_t, thrust_flu, thrust_source


def _hover_thrust(topics: dict[str, Any], t0: int, ulog,
                  path: Path) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """((t s, normalised hover thrust), source): hover_thrust_estimate, else the parameter MPC_THR_HOVER."""
    hte = topics.get("hover_thrust_estimate")
    hover: tuple[np.ndarray, np.ndarray] | None = None
    if hte is not None and "hover_thrust" in hte:
        valid = hte["valid"].astype(bool) if "valid" in hte else np.ones(len(hte["timestamp"]), bool)
        sel = valid if valid.any() else np.ones_like(valid)
        ht = (hte["timestamp"][sel].astype(np.int64) - t0) * 1e-6
        hv = hte["hover_thrust"][sel].astype(float)
        ok = np.isfinite(hv) & (hv > 0.05) & (hv < 1.0)
        if ok.any():
            ht, idx = np.unique(ht[ok], return_index=True)
            hover = (ht, hv[ok][idx])
            hover_source = "hover_thrust_estimate" + ("" if valid.any() else " (none flagged valid)")
    if hover is None:
        h = ulog.initial_parameters.get("MPC_THR_HOVER")
        if h is None or not (0.05 < float(h) < 1.0):
            raise DataError(f"{path}: no hover thrust: topic 'hover_thrust_estimate' is absent and parameter "
                            f"MPC_THR_HOVER is missing or outside (0.05, 1)")
        hover = (np.array([0.0]), np.array([float(h)]))
        hover_source = "parameter MPC_THR_HOVER"
    return hover, hover_source


def _motor_commands(topics: dict[str, Any], stream) -> tuple[np.ndarray, np.ndarray] | None:
    """(t s, normalised commands (n, motors)) of the actuator_motors controls holding a value, or None."""
    motors = None
    am = topics.get("actuator_motors")
    if am is not None:
        idx = [i for i in range(16) if f"control[{i}]" in am and np.isfinite(am[f"control[{i}]"].astype(float)).any()]
        motors = stream("actuator_motors", [f"control[{i}]" for i in idx]) if idx else None
    return motors


def _time_grid(path: Path, pos, att, thr_t: np.ndarray,
               rate_hz: float | None) -> tuple[np.ndarray, float, str]:
    """(uniform grid s over the overlap of position, attitude and thrust, rate Hz, the rate's source)."""
    t_start = max(pos[0][0], att[0][0], thr_t[0])
    t_end = min(pos[0][-1], att[0][-1], thr_t[-1])
    if t_end <= t_start:
        raise DataError(f"{path}: local position, attitude and thrust streams do not overlap in time")
    if rate_hz is None:
        rate_hz = infer_rate(pos[0], f"{path} [vehicle_local_position]", "timestamp")
        rate_source = (f"inferred: 1 / median dt of vehicle_local_position.timestamp "
                       f"({1e3 / rate_hz:.4g} ms -> {rate_hz:.6g} Hz)")
    else:
        rate_source = "--rate"
    return uniform_grid(t_start, t_end, rate_hz), rate_hz, rate_source


def _angular_velocity(stream, grid: np.ndarray) -> tuple[np.ndarray, str]:
    """(body rates (n, 3) rad/s FLU on ``grid``, source): vehicle_angular_velocity, sensor_combined or 0."""
    omega_source = "zeros (no vehicle_angular_velocity or sensor_combined)"
    omega = np.zeros((len(grid), 3))
    for topic, fields in (("vehicle_angular_velocity", [f"xyz{i}" for i in _AX3]),
                          ("sensor_combined", [f"gyro_rad{i}" for i in _AX3])):
        s = stream(topic, fields)
        if s is not None:
            omega = frd_to_flu(interp_linear(s[0], s[1], grid))
            omega_source = topic
            break
    return omega, omega_source


def _add_references(out: dict[str, Any], topics: dict[str, Any], t0: int, grid: np.ndarray) -> str:
    """Add ref_p/v/a (m, m/s, m/s², ENU) of the first logged set-point topic to ``out``; return the source."""
    ref_source = "measured (no set-point topic)"
    for topic, names in (("trajectory_setpoint", (["position" + i for i in _AX3], ["velocity" + i for i in _AX3],
                                                  ["acceleration" + i for i in _AX3])),
                         ("vehicle_local_position_setpoint", (["x", "y", "z"], ["vx", "vy", "vz"],
                                                              ["acceleration" + i for i in _AX3]))):
        d = topics.get(topic)
        if d is None or any(f not in d for fs in names for f in fs):
            continue
        ts = (d["timestamp"].astype(np.int64) - t0) * 1e-6
        order = np.argsort(ts, kind="stable")
        for key, fields in zip(("ref_p", "ref_v", "ref_a"), names):
            x = np.stack([d[f].astype(float) for f in fields], axis=1)[order]
            r = ned_to_enu(interp_hold(ts[order], x, grid))
            r[grid < ts[order][0]] = np.nan          # before the first set-point: fall back to measured
            out[key] = r
        ref_source = f"{topic} (NaN components: measured)"
        break
    return ref_source


def _segment_flights(path: Path, out: dict[str, Any], meta: dict[str, Any], stream, grid: np.ndarray,
                     rate_hz: float, airborne_only: bool) -> list[dict[str, Any]]:
    """``out`` cut into its airborne runs (of at least :data:`MIN_FLIGHT_S` s), or whole, each with meta."""
    if not airborne_only:
        return [{**out, "meta": {**meta, "segment": "whole log"}}]
    land = stream("vehicle_land_detected", ["landed"])
    if land is None:
        return [{**out, "meta": {**meta, "segment": "whole log (no vehicle_land_detected)"}}]
    flights = []
    for i, (a0, a1) in enumerate(airborne_runs(interp_hold(land[0], land[1][:, 0], grid) < 0.5,
                                               min_rows=int(MIN_FLIGHT_S * rate_hz))):
        fl = {k: x[a0:a1] for k, x in out.items()}
        fl["meta"] = {**meta, "segment": f"airborne {i} (vehicle_land_detected)",
                      "t_takeoff": float(grid[a0]), "t_landing": float(grid[a1 - 1])}
        flights.append(fl)
    if not flights:
        raise DataError(f"{path}: no airborne segment of at least {MIN_FLIGHT_S:g} s "
                        f"(vehicle_land_detected.landed); import the whole log with airborne_only=False")
    return flights


def airborne_runs(air: np.ndarray, min_rows: int) -> list[tuple[int, int]]:
    """[start, stop) row ranges of the runs of True in ``air`` that are at least ``min_rows`` long."""
    d = np.diff(np.concatenate([[0], air.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= max(min_rows, 2)]
