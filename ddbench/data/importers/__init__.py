"""Import real flight logs (PX4 ULog, CSV / Parquet with a column mapping) as ddbench FlightLogs.

Pipeline for every format: read the source streams -> convert units and frames to SI, world ENU
z-up, body FLU (:mod:`.frames`) -> resample every stream onto the uniform control-rate grid
(:mod:`.resample`; ``rate_hz`` None: the log's own rate, 1 / median dt of its time stamps; the
Python API's default stays 30 Hz, the CLI's ``--rate`` defaults to the inferred rate) -> derive

    u_t      = R_t · T_b,t                      world thrust force, N
    u_prev_t = u_{t-1}  (0 at t = 0)
    H_t      = u_t - m_bar · a_{t+1}            paper eq. 3, aligned like the simulator's logs
               (``align = "next"``, the default; ``"same"``: H_t = u_t - m_bar · a_t)

The vehicle mass m (kg) comes from, in this order: ``mass`` (CLI ``--mass``), the mapping's ``mass``,
the ``vehicle`` file, (ULog only) the Iris vehicle file, else ``m_bar``; ``meta["mass_source"]`` says
which. It converts normalised thrust (ULog always; CSV ``[thrust] kind = "normalised"`` with a hover
value). m_bar (kg) is ``m_bar`` (CLI ``--m-bar``), else the mapping's ``m_bar``, else m. The result is an ordinary
:class:`~ddbench.data.flightlog.FlightLog`, so imported flights train and evaluate through the same
code as simulated ones. Reference columns (ref_p, ref_v, ref_a) come from the log's set-points where
it has them (ULog ``trajectory_setpoint``, else ``vehicle_local_position_setpoint``; a mapping's
``[reference]`` table) and otherwise equal the measured p, v, a (so tracking error reads 0 there);
``meta["ref_source"]`` says which.

Target (``target_column``, CSV / Parquet): a logged force f (N, world, the mapping's frame) in place
of the derived residual. ``target_kind = "external"`` (default): f is the external force on the
vehicle (aerodynamics, disturbances; e.g. a load cell or a data set's ``fa``), m p̈ = u − m g ẑ + f, so
the target is the residual the nominal model leaves, H_t = m̄ g ẑ − f_t (exact when m = m̄);
``"residual"``: the column already is H (N, paper eq. 3, weight included), H_t = f_t. Either way the
derived u − m̄ p̈ is kept as ``H_derived`` and ``meta["target_vs_derived_rmse_n"]`` gives the RMS
difference per axis (N). Provenance of every choice is in the flight's metadata: ``rate_hz`` /
``rate_source``, ``smoother`` / ``smoother_source`` / ``smoother_params``, ``thrust_source`` (and
``thrust_model``), ``H_source``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ddbench import GRAVITY, OUTER_RATE_HZ
from ddbench.data.flightlog import FlightLog
from ddbench.data.importers.derive import check_smoother
from ddbench.data.importers.tabular import load_mapping, read_table
from ddbench.data.importers.thrust_id import ThrustModel
from ddbench.data.importers.ulog import read_ulog
from ddbench.data.residual import next_step, previous, residual
from ddbench.errors import DataError, UserError
from ddbench.sim.vehicle import VEHICLE_DIR as vdir
from ddbench.sim.vehicle import load_vehicle

FORMATS = ("ulog", "csv", "parquet")
#: what a ``target_column`` holds: "external" force f (H = m̄ g ẑ − f) or the "residual" H itself
TARGET_KINDS = ("external", "residual")
#: residual alignment: "next" H_t = u_t - m_bar a_{t+1}; "same" H_t = u_t - m_bar a_t
ALIGNMENTS = ("next", "same")
MAPPING_DIR = Path(__file__).resolve().parents[1] / "mappings"


def import_log(path: str | Path, fmt: str, *, vehicle: str | Path | None = None, mapping: str | Path | None = None,
               rate_hz: float | None = OUTER_RATE_HZ, m_bar: float | None = None, airborne_only: bool = True,
               mass: float | None = None, hover_thrust: float | None = None, align: str | None = None,
               smoother: str | None = None, target_column: str | None = None, target_kind: str = "external",
               thrust_model: str | Path | Any = None) -> list[FlightLog]:
    """Read one log file and return its flight(s) as FlightLogs resampled to ``rate_hz`` (Hz; None:
    the log's own rate, 1 / median dt).

    ``fmt``: "ulog" (PX4, needs no mapping) or "csv" / "parquet" (needs ``mapping``: a TOML path or
    the name of a bundled mapping such as "crazyflie"). ``vehicle``: a bundled vehicle name or a
    vehicle TOML path; its mass (kg) converts normalised thrust and is the default ``m_bar``.
    ``mass`` (kg), ``hover_thrust`` (normalised, CSV ``kind = "normalised"`` only) and ``align``
    ("next" | "same") override the mapping's values (module doc).
    ``airborne_only`` (ULog): keep only the airborne runs of the land detector, one flight each
    (ground time has thrust ≈ 0 while the ground holds the weight, which is not a residual force).
    ``smoother``: how p̈ is obtained (:data:`~ddbench.data.importers.derive.SMOOTHERS`; None: ``logged``
    where the log has acceleration, else ``kalman-rts``). ``target_column`` / ``target_kind``: a logged
    force as the target H (module doc; CSV / Parquet). ``thrust_model``: a thrust-model JSON from
    ``data identify`` (or a :class:`~ddbench.data.importers.thrust_id.ThrustModel`) in place of the
    mapping's / ULog's thrust conversion.
    """

    path = Path(path)
    _check_import_options(path, fmt, rate_hz, smoother, target_column, target_kind, m_bar, mass, align)
    tm_file = None
    if thrust_model is not None and not isinstance(thrust_model, ThrustModel):
        tm_file = Path(thrust_model)
        thrust_model = ThrustModel.load(tm_file)
    mp, mfile = _import_mapping(path, fmt, mapping, hover_thrust)
    mass, mass_source, m_bar, vname, vfile = _import_masses(path, fmt, vehicle, mass, m_bar, mp, mfile)
    align = align or (mp.align if mp is not None and mp.align else "next")
    base = {"source": str(path), "format": fmt, "vehicle": vname, "vehicle_file": str(vfile) if vfile else None,
            "mass": float(mass) if mass is not None else None, "mass_source": mass_source,
            "m_bar": float(m_bar), "align": align, "rate_hz": float(rate_hz) if rate_hz is not None else None,
            "rate_source": "--rate" if rate_hz is not None else "inferred",
            "name": path.stem, "trajectory": "imported", "payload": 0.0, "imported": True}
    if thrust_model is not None:
        base["thrust_model"] = {**thrust_model.to_dict(), "file": str(tm_file) if tm_file else None}
    if target_column is not None:
        base["target_kind"] = target_kind
    if fmt == "ulog":
        flights = read_ulog(path, mass=mass, rate_hz=rate_hz, airborne_only=airborne_only, smoother=smoother,
                            thrust_model=thrust_model)
    else:
        flights = read_table(path, fmt, mfile, rate_hz=rate_hz, mass=mass, hover=hover_thrust, smoother=smoother,
                             target_column=target_column, thrust_model=thrust_model)
    return [build_log(fl, {**base, **fl.pop("meta", {})}) for fl in flights]


def _check_import_options(path: Path, fmt: str, rate_hz, smoother, target_column, target_kind, m_bar, mass,
                          align) -> None:
    """The options of :func:`import_log` that need no file read: one-line errors naming the option."""

    if fmt not in FORMATS:
        raise UserError(f"unknown import format '{fmt}'; expected one of {', '.join(FORMATS)}")
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"--rate must be a positive number of Hz (got {rate_hz})")
    check_smoother(smoother)
    if target_kind not in TARGET_KINDS:
        raise UserError(f"--target-kind: expected one of {', '.join(TARGET_KINDS)} (got {target_kind!r})")
    if target_column is not None and not str(target_column).strip():
        raise UserError("--target-column: give a column name (or three, X,Y,Z)")
    if target_column is not None and fmt == "ulog":
        raise UserError("--target-column applies to csv/parquet imports (a ULog logs no force column)")
    for name, x in (("--m-bar", m_bar), ("--mass", mass)):
        if x is not None and not (np.isfinite(x) and x > 0):
            raise UserError(f"{name} must be a positive mass in kg (got {x})")
    if align is not None and align not in ALIGNMENTS:
        raise UserError(f"--align: expected one of {', '.join(ALIGNMENTS)} (got {align!r})")


def _import_mapping(path: Path, fmt: str, mapping, hover_thrust):
    """(mapping, its file) of a CSV / Parquet import; (None, None) for a ULog, which takes neither a mapping
    nor a hover thrust."""
    if fmt == "ulog":
        if mapping is not None:
            raise UserError("--mapping applies to csv/parquet imports only, not ulog")
        if hover_thrust is not None:
            raise UserError("--hover-thrust applies to csv/parquet imports; a ULog carries its hover estimate")
        return None, None
    if mapping is None:
        raise UserError(f"{path}: a --mapping TOML is required for {fmt} import "
                        f"(bundled: {', '.join(bundled_mappings())})")

    mfile = mapping_path(mapping)
    return load_mapping(mfile), mfile


def _import_masses(path: Path, fmt: str, vehicle, mass, m_bar, mp, mfile):
    """(mass, where it came from, m̄, vehicle name, vehicle file): the mass from ``--mass``, the mapping, the
    vehicle (a ULog defaults to the Iris) or ``--m-bar``, in that order; m̄ from ``--m-bar``, the mapping, or
    the mass. No mass at all is a one-line UserError."""
    vname = vfile = None
    if vehicle is not None or (fmt == "ulog" and mass is None):
        vname, vfile, v_mass = vehicle_mass(vehicle if vehicle is not None else "iris")
    if mass is not None:
        mass_source = "--mass"
    elif mp is not None and mp.mass is not None:
        mass, mass_source = mp.mass, f"mapping {mfile.name}"
    elif vname is not None:
        mass, mass_source = v_mass, f"vehicle {vname}" + ("" if vehicle is not None else " (ULog default)")
    elif m_bar is not None:
        mass, mass_source = m_bar, "--m-bar (no vehicle mass given)"
    else:
        mass, mass_source = None, None
    if m_bar is None:
        m_bar = mp.m_bar if mp is not None and mp.m_bar is not None else mass
    if m_bar is None:
        raise UserError(f"{path}: no vehicle mass: give --mass KG, --m-bar KG, --vehicle NAME|TOML or "
                        f"`mass = …` in mapping {mfile.name if mfile else ''}")
    return mass, mass_source, m_bar, vname, vfile


def import_to_dir(path: str | Path, fmt: str, out_dir: str | Path, **kw: Any) -> list[Path]:
    """:func:`import_log`, then write each flight atomically to ``<out_dir>/<stem>[_<i>].parquet``."""
    return save_logs(import_log(path, fmt, **kw), path, out_dir)


def save_logs(logs: list[FlightLog], path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write imported flights of the log ``path`` to ``<out_dir>/<stem>[_<i>].parquet`` (atomically)."""
    out_dir = Path(out_dir)
    stem = Path(path).stem
    paths = []
    for i, log in enumerate(logs):
        name = stem if len(logs) == 1 else f"{stem}_{i}"
        paths.append(log.save(out_dir / f"{name}.parquet"))
    return paths


# ------------------------------------------------------------------------------------------------
def build_log(fl: dict[str, Any], meta: dict[str, Any]) -> FlightLog:
    """FlightLog from resampled arrays ``t`` (s), ``p v a omega u`` (T, 3), ``q`` (T, 4), optional
    ``ref_p ref_v ref_a`` (default: the measured p, v, a); adds u_prev and H (see module doc;
    ``meta["align"]`` picks the pairing, default "next")."""
    t = np.asarray(fl["t"], dtype=float)
    src = meta.get("source", "import")
    arrays = {k: np.asarray(fl[k], dtype=float) for k in ("p", "v", "a", "q", "omega", "u")}
    for k, x in arrays.items():
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            raise DataError(f"{src}: {k} has {int(bad.sum())} non-finite rows after resampling "
                            f"(first at t={t[np.flatnonzero(bad)[0]]:.3f} s)")
    ref_source = meta.get("ref_source", "measured")
    for k in ("p", "v", "a"):
        r = fl.get(f"ref_{k}")
        arrays[f"ref_{k}"] = arrays[k].copy() if r is None else np.where(np.isfinite(r), r, arrays[k])
    m_bar = float(meta["m_bar"])
    align = meta.get("align", "next")
    if align not in ALIGNMENTS:
        raise UserError(f"{src}: align must be one of {', '.join(ALIGNMENTS)} (got {align!r})")
    arrays["u_prev"] = previous(arrays["u"])
    a_paired = next_step(arrays["a"]) if align == "next" else arrays["a"]
    arrays["H"] = residual(arrays["u"], a_paired, m_bar)
    meta = {**meta, "t0": float(t[0]), "ref_source": ref_source, "align": align,
            "H_alignment": "H_t = u_t - m_bar * a_(t+1)" if align == "next" else "H_t = u_t - m_bar * a_t",
            "H_source": "derived: u - m_bar * a", "duration_s": float(t[-1] - t[0])}
    target = fl.get("target")
    if target is not None:                # a logged force as the target (module doc)
        f = np.asarray(target, dtype=float)
        bad = ~np.isfinite(f).all(axis=1)
        if bad.any():
            raise DataError(f"{src}: --target-column {meta.get('target_column')!r} has {int(bad.sum())} "
                            f"non-finite rows after resampling")
        kind = meta.get("target_kind", "external")
        if kind not in TARGET_KINDS:
            raise UserError(f"{src}: target_kind must be one of {', '.join(TARGET_KINDS)} (got {kind!r})")
        arrays["H_derived"] = arrays["H"]
        arrays["H"] = f.copy() if kind == "residual" else np.array([0.0, 0.0, m_bar * GRAVITY]) - f
        diff = arrays["H"] - arrays["H_derived"]
        meta = {**meta, "H_source": (f"logged column {meta.get('target_column')!r}: "
                                     + ("H_t = f_t (the column is the residual)" if kind == "residual"
                                        else "H_t = m_bar * g * z - f_t (f: external force on the vehicle)")),
                "H_alignment": "H_t = the logged force at t (no shift)",
                "target_vs_derived_rmse_n": {ax: float(np.sqrt(np.mean(diff[:, i] ** 2)))
                                             for i, ax in enumerate("xyz")},
                "target_vs_derived_mean_n": {ax: float(diff[:, i].mean()) for i, ax in enumerate("xyz")}}
    motor = fl.get("motor")
    if motor is not None:                 # per-motor commands as motor_0, motor_1, … (the "motor" feature)
        motor = np.asarray(motor, dtype=float).reshape(len(t), -1)
        if not np.isfinite(motor).all():
            raise DataError(f"{src}: motor commands have non-finite values after resampling")
        arrays.update({f"motor_{i}": motor[:, i] for i in range(motor.shape[1])})
        meta = {**meta, "motors": int(motor.shape[1])}
    log = FlightLog.from_arrays(t - t[0], meta=meta, **arrays)
    log.validate(src)
    return log


def vehicle_mass(vehicle: str | Path) -> tuple[str, Path, float]:
    """(name, file, mass in kg) of a bundled vehicle ("iris", "crazyflie") or a vehicle TOML path.

    Read and validated by :func:`ddbench.sim.vehicle.load_vehicle`, the simulator's own loader.
    """

    veh = load_vehicle(vehicle)
    s = str(vehicle)
    vfile = Path(s) if (s.endswith(".toml") or Path(s).is_file()) else vdir / f"{s}.toml"
    return veh.name, vfile, float(veh.mass)


def bundled_mappings() -> list[str]:
    return sorted(f.stem for f in MAPPING_DIR.glob("*.toml"))


def mapping_path(mapping: str | Path) -> Path:
    """A mapping TOML path, or the bundled mapping of that name (``ddbench/data/mappings/NAME.toml``)."""
    p = Path(mapping)
    if p.is_file():
        return p
    if p.suffix != ".toml" and (MAPPING_DIR / f"{mapping}.toml").is_file():
        return MAPPING_DIR / f"{mapping}.toml"
    raise UserError(f"mapping '{mapping}': no such file; expected a TOML path or one of "
                    f"{', '.join(bundled_mappings())}")


__all__ = ["FORMATS", "TARGET_KINDS", "build_log", "import_log", "import_to_dir", "mapping_path", "save_logs",
           "vehicle_mass"]
