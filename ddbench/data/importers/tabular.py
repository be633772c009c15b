"""CSV / Parquet flight-log reader driven by a column-mapping TOML (see ``ddbench/data/mappings/``).

The mapping names, per quantity, the source columns and their units; everything is converted to SI,
world ENU, body FLU (``frame = "ned"`` marks NED world / FRD body sources), then resampled to the
control rate. Quantities:

* ``[time]``          one column, unit s | ms | us | ns
* ``[position]``      3 columns, world, unit m | cm | mm
* ``[velocity]``      3 columns, world, unit m/s | cm/s | mm/s
* ``[acceleration]``  3 columns, world, unit m/s2 | g; ``includes_gravity = true`` if the columns are
  specific force a - g_v (reading +1 g up at rest): then a = column - (0, 0, g). Optional: without it
  the acceleration is derived from the velocity by a Kalman/RTS smoother (:mod:`.derive`), whose
  ``velocity_std`` (m/s) and ``jerk_psd`` (m²/s⁵) an optional ``[derive_acceleration]`` table sets
* ``[attitude]``      ``kind = "euler"`` (roll, pitch, yaw; Z-Y-X; unit deg | rad) or ``"quaternion"``
  (w, x, y, z) body -> world
* ``[angular_rate]``  optional, 3 columns, body, unit rad/s | deg/s | mrad/s (zeros when absent)
* ``[thrust]``        collective thrust T (N) along body up, one of
    - ``kind = "motor_polynomial"``: T = Σ_motors f(σ_i), σ_i = column_i / pwm_max,
      f(σ) = Σ_k coeffs[k] σ^(n-1-k) (highest power first, e.g. c2 σ² + c1 σ + c0)
    - ``kind = "newtons"``: T = scale · Σ columns
    - ``kind = "normalised"``: T = Σ columns · scale, or · m g / hover when ``hover`` is given
* ``[reference]``     optional position / velocity / acceleration tables (same form as above)
* ``[motor]``         optional per-motor commands (any number of columns, times ``scale``), stored
  as ``motor_0, motor_1, …`` for the ``motor`` model feature; without it a ``motor_polynomial``
  thrust stores its normalised commands σ_i = column_i / pwm_max

Every vector table takes ``signs`` (3 numbers, default 1) applied after the unit conversion, for
logs whose axis conventions differ (the Crazyflie logs pitch nose-up positive: sign -1).

Vector-string columns: a column whose cells hold a whole vector as text, ``"[0.1, -2, 3e-1]"``
(brackets or parentheses optional, comma or space separated), is addressed element by element as
``"NAME[0]"``, ``"NAME[1]"``, … in any ``columns`` list (when the file has no column of that literal
name). Every non-empty cell of such a column must hold the same number of elements.

Top-level keys: ``mass`` (kg, the vehicle's; converts normalised thrust and is the default m̄),
``m_bar`` (kg, nominal mass of H = u - m̄ a), ``align`` ("next": H_t = u_t - m̄ a_{t+1}, the
simulator's convention and the default; "same": H_t = u_t - m̄ a_t, for logs whose acceleration is
already stamped with the command that caused it). The CLI's ``--mass``, ``--m-bar``, ``--align`` and
``--hover-thrust`` override them.

Import options (CLI ``data import``): ``--rate`` (default: the log's own rate, 1 / median dt of the
time column, :func:`~ddbench.data.importers.resample.infer_rate`), ``--smoother`` (how p̈ is obtained,
:data:`~ddbench.data.importers.derive.SMOOTHERS`; default ``logged`` with ``[acceleration]``, else
``kalman-rts``), ``--thrust-model FILE`` (an identified T = Σ f(σ_i) in place of ``[thrust]``,
:mod:`.thrust_id`) and ``--target-column COL`` (a logged force as the training target H in place of
the derived u − m̄ p̈: :func:`target_columns`). Each is recorded in the flight's metadata.

NaN policy (``[nan]``): rows with a NaN in any mapped column are dropped (with a warning naming
how many and where) when they are at most ``max_fraction`` of the rows and leave no time gap longer
than ``max_gap_s``; otherwise the import fails with a DataError naming the worst column.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import pyarrow as pa
from pydantic import Field, model_validator

from ddbench import GRAVITY
from ddbench.config import StrictModel, load_config
from ddbench.data.importers.derive import (
    JERK_PSD,
    SMOOTHERS,
    VELOCITY_STD,
    check_smoother,
    derive_acceleration,
)
from ddbench.data.importers.frames import (
    euler_zyx_to_quat,
    frd_to_flu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
    thrust_force_world,
)
from ddbench.data.importers.resample import check_increasing, infer_rate, interp_linear, slerp, uniform_grid
from ddbench.errors import DataError, UserError

UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "m": 1.0, "cm": 1e-2, "mm": 1e-3,
         "m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3, "m/s2": 1.0, "g": GRAVITY,
         "rad": 1.0, "deg": math.pi / 180, "rad/s": 1.0, "deg/s": math.pi / 180, "mrad/s": 1e-3}


# ---- mapping schema -----------------------------------------------------------------------------
class TimeSpec(StrictModel):
    column: str
    unit: Literal["s", "ms", "us", "ns"] = "s"


class _Vector(StrictModel):
    columns: list[str] = Field(min_length=3, max_length=3)
    signs: list[float] = Field(default=[1.0, 1.0, 1.0], min_length=3, max_length=3)


class PositionSpec(_Vector):
    unit: Literal["m", "cm", "mm"] = "m"


class VelocitySpec(_Vector):
    unit: Literal["m/s", "cm/s", "mm/s"] = "m/s"


class AccelerationSpec(_Vector):
    unit: Literal["m/s2", "g"] = "m/s2"
    includes_gravity: bool = False


class RateSpec(_Vector):
    unit: Literal["rad/s", "deg/s", "mrad/s"] = "rad/s"


class AttitudeSpec(StrictModel):
    kind: Literal["euler", "quaternion"]
    columns: list[str] = Field(min_length=3, max_length=4)
    unit: Literal["rad", "deg"] = "rad"
    signs: list[float] | None = None

    @model_validator(mode="after")
    def _check(self) -> AttitudeSpec:
        n = 3 if self.kind == "euler" else 4
        if len(self.columns) != n:
            raise ValueError(f"attitude kind '{self.kind}' needs {n} columns, got {len(self.columns)}")
        if self.signs is not None and len(self.signs) != n:
            raise ValueError(f"attitude signs must have {n} entries")
        return self


class ThrustSpec(StrictModel):
    kind: Literal["motor_polynomial", "newtons", "normalised"]
    columns: list[str] = Field(min_length=1)
    pwm_max: float = Field(default=65536.0, gt=0)
    coeffs: list[float] | None = None
    scale: float | None = None
    hover: float | None = Field(default=None, gt=0, le=1)

    @model_validator(mode="after")
    def _check(self) -> ThrustSpec:
        if self.kind == "motor_polynomial" and not self.coeffs:
            raise ValueError("kind 'motor_polynomial' needs coeffs = [c_n, ..., c1, c0] (highest power first)")
        if self.kind == "normalised" and (self.scale is None) == (self.hover is None):
            raise ValueError("kind 'normalised' needs exactly one of scale (N at 1.0) or hover (normalised hover thrust)")
        return self


class DeriveSpec(StrictModel):
    """Smoother settings for acceleration derived from velocity (:mod:`.derive`)."""

    velocity_std: float = Field(default=VELOCITY_STD, gt=0)    # m/s
    jerk_psd: float = Field(default=JERK_PSD, gt=0)            # (m/s^3)^2/Hz


class MotorSpec(StrictModel):
    columns: list[str] = Field(min_length=1)
    scale: float = 1.0


class ReferenceSpec(StrictModel):
    position: PositionSpec | None = None
    velocity: VelocitySpec | None = None
    acceleration: AccelerationSpec | None = None


class NanPolicy(StrictModel):
    max_fraction: float = Field(default=0.05, ge=0, le=1)
    max_gap_s: float = Field(default=0.25, gt=0)


class Mapping(StrictModel):
    description: str = ""
    frame: Literal["enu", "ned"] = "enu"
    mass: float | None = Field(default=None, gt=0)       # kg
    m_bar: float | None = Field(default=None, gt=0)      # kg
    align: Literal["next", "same"] | None = None
    time: TimeSpec
    position: PositionSpec
    velocity: VelocitySpec
    acceleration: AccelerationSpec | None = None
    derive_acceleration: DeriveSpec | None = None
    attitude: AttitudeSpec
    angular_rate: RateSpec | None = None
    thrust: ThrustSpec
    reference: ReferenceSpec | None = None
    motor: MotorSpec | None = None
    nan: NanPolicy = NanPolicy()

    @model_validator(mode="after")
    def _one_acceleration(self) -> Mapping:
        if self.acceleration is not None and self.derive_acceleration is not None:
            raise ValueError("give [acceleration] columns or [derive_acceleration] settings, not both")
        return self


def load_mapping(path: str | Path) -> Mapping:
    return load_config(Mapping, path)


# ---- reader -------------------------------------------------------------------------------------
def read_table(path: Path, fmt: str, mapping_file: Path, *, rate_hz: float | None, mass: float | None,
               hover: float | None = None, smoother: str | None = None, target_column: str | None = None,
               thrust_model: Any = None) -> list[dict[str, Any]]:
    """One flight per file: grid arrays t, p, v, a, q, omega, u (and ref_*, motor, target) plus a ``meta`` dict.

    ``mass`` (kg) converts normalised thrust with a hover value; ``hover`` overrides ``[thrust] hover``.
    ``rate_hz`` None: the log's own rate (:func:`infer_rate`). ``smoother``: one of :data:`SMOOTHERS`
    (None: ``logged`` when the mapping has ``[acceleration]``, else ``kalman-rts``). ``target_column``:
    the logged force (N, world, the mapping's frame) returned as ``target`` (:func:`target_columns`).
    ``thrust_model``: a :class:`~ddbench.data.importers.thrust_id.ThrustModel` of the motor commands."""
    mp = _checked_mapping(path, mapping_file, mass=mass, hover=hover, smoother=smoother,
                          thrust_model=thrust_model)
    df = _read_frame(path, fmt)
    used = _used_columns(mp)
    tcols = target_columns(path, df, target_column) if target_column is not None else None
    if tcols is not None:
        used += [(f"--target-column[{i}]", c) for i, c in enumerate(tcols)]
    df = _expand_vector_columns(path, df, [c for _, c in used])
    raw = _numeric_columns(path, mapping_file, df, used)
    keep = _nan_rows(path, raw, mp.nan, len(df))
    rows = np.flatnonzero(keep)
    X = {c: v[keep] for c, v in raw.items()}
    t_src, grid, rate_hz, rate_source = _time_grid(path, X, mp, rows, len(df), rate_hz)
    ned = mp.frame == "ned"

    p, v = _world(X, mp.position, ned), _world(X, mp.velocity, ned)
    a, smoother, smoother_source, smoother_params, a_source = _acceleration(X, mp, ned, smoother, t_src, v)
    q_src = _attitude(X, mp.attitude)
    q_src = quat_ned_frd_to_enu_flu(q_src) if ned else q_src
    omega = _vector(X, mp.angular_rate) if mp.angular_rate else np.zeros((len(t_src), 3))
    omega = frd_to_flu(omega) if ned else omega
    motor_src, T, thrust_source = _motors_and_thrust(path, mapping_file, X, mp, rows, mass, thrust_model)

    q = slerp(t_src, q_src, grid)
    Tg = interp_linear(t_src, T, grid)
    out: dict[str, Any] = {
        "t": grid, "p": interp_linear(t_src, p, grid), "v": interp_linear(t_src, v, grid),
        "a": interp_linear(t_src, a, grid), "q": q, "omega": interp_linear(t_src, omega, grid),
        "u": thrust_force_world(q, np.stack([np.zeros_like(Tg), np.zeros_like(Tg), Tg], axis=1)),
    }
    if motor_src is not None:
        out["motor"] = interp_linear(t_src, motor_src, grid)
    target_meta: dict[str, Any] = {}
    if tcols is not None:
        f = np.stack([X[c] for c in tcols], axis=1)
        out["target"] = interp_linear(t_src, ned_to_enu(f) if ned else f, grid)
        target_meta = {"target_column": target_column, "target_columns": list(tcols),
                       "target_frame": "world NED -> ENU" if ned else "world ENU"}
    ref_source = _add_references(out, X, mp, ned, t_src, grid)
    out["meta"] = {"ref_source": ref_source, "mapping": str(mapping_file), "thrust_source": thrust_source,
                   "omega_source": "mapping" if mp.angular_rate else "zeros", "a_source": a_source,
                   "smoother": smoother, "smoother_source": smoother_source, "smoother_params": smoother_params,
                   "rate_hz": float(rate_hz), "rate_source": rate_source,
                   "src_rows": len(df),
                   "rows_dropped": int(len(df) - len(rows)),
                   "src_rate_hz": float((len(t_src) - 1) / (t_src[-1] - t_src[0])), **target_meta}
    return [out]


def _checked_mapping(path: Path, mapping_file: Path, *, mass: float | None, hover: float | None,
                     smoother: str | None, thrust_model: Any) -> Mapping:
    """The mapping of ``mapping_file`` with ``hover`` applied, once the options are checked against it."""
    mp = load_mapping(mapping_file)
    check_smoother(smoother)
    if smoother == "logged" and mp.acceleration is None:
        raise UserError(f"--smoother logged: mapping {mapping_file.name} has no [acceleration] columns to use; "
                        f"choose one that derives p̈ from velocity: "
                        f"{', '.join(k for k in SMOOTHERS if k != 'logged')}")
    if thrust_model is not None and mp.motor is None and mp.thrust.kind != "motor_polynomial":
        raise UserError(f"--thrust-model needs per-motor commands: mapping {mapping_file.name} has no [motor] "
                        f"table and its [thrust] kind is '{mp.thrust.kind}' (not motor_polynomial)")
    if hover is not None:
        if mp.thrust.kind != "normalised":
            raise UserError(f"--hover-thrust applies to [thrust] kind 'normalised', not '{mp.thrust.kind}' "
                            f"(mapping {mapping_file.name})")
        if not (0 < hover <= 1):
            raise UserError(f"--hover-thrust must be a normalised thrust in (0, 1] (got {hover})")
        mp = mp.model_copy(update={"thrust": mp.thrust.model_copy(update={"hover": float(hover), "scale": None})})
    if mp.thrust.kind == "normalised" and mp.thrust.hover is not None and mass is None:
        raise UserError(f"{path}: normalised thrust with a hover value needs the vehicle mass: give --mass KG, "
                        f"--vehicle NAME or `mass = …` in mapping {mapping_file.name}")
    return mp


def _numeric_columns(path: Path, mapping_file: Path, df: pd.DataFrame,
                     used: list[tuple[str, str]]) -> dict[str, np.ndarray]:
    """Each used column as floats (NaN where a cell is not a number); DataError if missing or not numeric."""
    for key, col in used:
        if col not in df.columns:
            shown = ", ".join(map(str, df.columns[:8])) + (" …" if len(df.columns) > 8 else "")
            raise DataError(f"{path}: column '{col}' (mapping {mapping_file.name}: {key}) not found; "
                            f"file has {len(df.columns)} columns: {shown}")
    cols = sorted({c for _, c in used})
    raw = {}
    for c in cols:
        x = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float)
        nonnum = int((~np.isfinite(x) & df[c].notna().to_numpy()).sum())
        if nonnum and nonnum == int(df[c].notna().sum()):
            raise DataError(f"{path}: column '{c}' is not numeric (e.g. {df[c].dropna().iloc[0]!r})")
        raw[c] = x
    return raw


def _time_grid(path: Path, X: dict[str, np.ndarray], mp: Mapping, rows: np.ndarray, n_rows: int,
               rate_hz: float | None) -> tuple[np.ndarray, np.ndarray, float, str]:
    """(source times s, uniform grid s, rate Hz, its source); DataError on a gap the dropped rows leave."""
    t_src = X[mp.time.column] * UNITS[mp.time.unit]
    check_increasing(t_src, str(path), mp.time.column, rows)
    gaps = np.flatnonzero(np.diff(t_src) > mp.nan.max_gap_s)
    if gaps.size and len(rows) < n_rows:
        i = gaps[0]
        raise DataError(f"{path}: dropping NaN rows leaves a {t_src[i + 1] - t_src[i]:.3f} s gap after data "
                        f"row {rows[i]} (limit nan.max_gap_s = {mp.nan.max_gap_s} s)")
    if rate_hz is None:
        rate_hz = infer_rate(t_src, str(path), mp.time.column)
        rate_source = (f"inferred: 1 / median dt of '{mp.time.column}' "
                       f"({1e3 / rate_hz:.4g} ms -> {rate_hz:.6g} Hz)")
    else:
        rate_source = "--rate"
    return t_src, uniform_grid(t_src[0], t_src[-1], rate_hz), rate_hz, rate_source


def _world(X: dict[str, np.ndarray], spec, ned: bool) -> np.ndarray:
    """A mapped world vector (n, 3) in SI units, ENU (converted from NED when ``ned``)."""
    v = _vector(X, spec)
    return ned_to_enu(v) if ned else v


def _acceleration(X: dict[str, np.ndarray], mp: Mapping, ned: bool, smoother: str | None,
                  t_src: np.ndarray, v: np.ndarray):
    """(p̈ (n, 3) m/s² ENU, smoother, its source, params, a_source): the mapped columns, or derived from v."""
    smoother_source = "--smoother" if smoother is not None else "default"
    smoother = smoother or ("logged" if mp.acceleration is not None else "kalman-rts")
    if smoother == "logged":
        a = _world(X, mp.acceleration, ned)
        if mp.acceleration.includes_gravity:
            a = a - np.array([0.0, 0.0, GRAVITY])
        a_source, smoother_params = "mapping [acceleration]", {}
    else:
        d = mp.derive_acceleration or DeriveSpec()
        a, smoother_params, a_source = derive_acceleration(smoother, t_src, v, velocity_std=d.velocity_std,
                                                           jerk_psd=d.jerk_psd)
    return a, smoother, smoother_source, smoother_params, a_source


def _motors_and_thrust(path: Path, mapping_file: Path, X: dict[str, np.ndarray], mp: Mapping,
                       rows: np.ndarray, mass: float | None,
                       thrust_model: Any) -> tuple[np.ndarray | None, np.ndarray, str]:
    """(motor commands (n, motors) or None, collective thrust T (n,) N, its source); T < 0 or NaN fails."""
    if mp.motor is not None:
        motor_src = np.stack([X[c] for c in mp.motor.columns], axis=1) * mp.motor.scale
    elif mp.thrust.kind == "motor_polynomial":
        motor_src = np.stack([X[c] for c in mp.thrust.columns], axis=1) / mp.thrust.pwm_max
    else:
        motor_src = None
    if thrust_model is not None:
        T = thrust_model.thrust(motor_src, str(path))
        thrust_source = f"identified thrust model ({thrust_model.equation()})"
        where = "--thrust-model"
    else:
        T = _thrust(X, mp.thrust, mass)
        thrust_source, where = mp.thrust.kind, f"[thrust] in {mapping_file.name}"
    bad = np.flatnonzero(~np.isfinite(T) | (T < 0))
    if bad.size:
        raise DataError(f"{path}: thrust conversion gives {bad.size} negative or non-finite values "
                        f"(first at data row {rows[bad[0]]}: {T[bad[0]]:g} N); check {where}")
    return motor_src, T, thrust_source


def _add_references(out: dict[str, Any], X: dict[str, np.ndarray], mp: Mapping, ned: bool,
                    t_src: np.ndarray, grid: np.ndarray) -> str:
    """Add the mapping's [reference] ref_p/v/a (m, m/s, m/s², ENU, on ``grid``) to ``out``; return its source."""
    ref_source = "measured (mapping has no [reference])"
    if mp.reference is not None:
        parts = []
        for key, spec in (("ref_p", mp.reference.position), ("ref_v", mp.reference.velocity),
                          ("ref_a", mp.reference.acceleration)):
            if spec is not None:
                out[key] = interp_linear(t_src, _world(X, spec, ned), grid)
                parts.append(key)
        ref_source = f"mapping [reference] ({', '.join(parts) or 'none'}; others measured)"
    return ref_source


def target_columns(path: Path, df: pd.DataFrame, spec: str) -> list[str]:
    """The three columns (x, y, z; N, world, the mapping's frame) of ``--target-column SPEC``:

    * ``"FX,FY,FZ"``: three column names;
    * ``"NAME"`` where the file has ``NAME_x/_y/_z`` or ``NAME.x/.y/.z`` (either case) or
      ``NAME[0]``, ``NAME[1]``, ``NAME[2]``;
    * ``"NAME"`` of a vector-string column (cells ``"[fx, fy, fz]"``), addressed as ``NAME[0..2]``.

    A one-line DataError naming the file and the column when none of these is there."""
    cols = [str(c) for c in df.columns]
    shown = ", ".join(cols[:8]) + (" …" if len(cols) > 8 else "")
    names = [n.strip() for n in str(spec).split(",")]
    if len(names) > 1:
        if len(names) != 3 or not all(names):
            raise UserError(f"--target-column {spec!r}: expected one vector column or three columns X,Y,Z")
        missing = [n for n in names if n not in cols]
        if missing:
            raise DataError(f"{path}: --target-column '{missing[0]}' not found; file has {len(cols)} columns: {shown}")
        return names
    name = names[0]
    for suffixes in (("_x", "_y", "_z"), (".x", ".y", ".z"), ("_X", "_Y", "_Z"), (".X", ".Y", ".Z"),
                     ("[0]", "[1]", "[2]")):
        cand = [name + s for s in suffixes]
        if all(c in cols for c in cand):
            return cand
    if name in cols:
        x = pd.to_numeric(df[name], errors="coerce")
        if x.notna().sum() == df[name].notna().sum():       # numeric: one component, not a force vector
            raise DataError(f"{path}: --target-column '{name}' is one number per row; a force target needs "
                            f"x, y, z: give three columns X,Y,Z or a vector column")
        k = _parse_vectors(path, name, df[name]).shape[1]
        if k != 3:
            raise DataError(f"{path}: --target-column '{name}' holds {k}-element vectors; expected 3 (x, y, z)")
        return [f"{name}[{i}]" for i in range(3)]
    raise DataError(f"{path}: --target-column '{name}' not found; file has {len(cols)} columns: {shown}")


def _read_frame(path: Path, fmt: str) -> pd.DataFrame:
    try:
        df = pd.read_csv(path) if fmt == "csv" else pd.read_parquet(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError, OSError) as err:
        raise DataError(f"{path}: not a readable {fmt.upper()} file ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''})") from None
    except pa.ArrowException as err:  # pyarrow's own types for corrupt Parquet
        raise DataError(f"{path}: not a readable {fmt.upper()} file ({type(err).__name__})") from None
    if len(df) < 2:
        raise DataError(f"{path}: fewer than 2 data rows")
    return df


_ELEMENT = re.compile(r"^(?P<base>.+)\[(?P<i>\d+)\]$")


def _expand_vector_columns(path: Path, df: pd.DataFrame, names: list[str]) -> pd.DataFrame:
    """Add a numeric column ``NAME[i]`` for every requested ``NAME[i]`` that the file lacks but whose
    ``NAME`` column holds vector strings ``"[a, b, c]"`` (DataError on cells of unequal length)."""
    parsed: dict[str, np.ndarray] = {}
    new = {}
    for name in names:
        m = _ELEMENT.match(name)
        if name in df.columns or m is None or m["base"] not in df.columns:
            continue
        base = m["base"]
        if base not in parsed:
            parsed[base] = _parse_vectors(path, base, df[base])
        arr = parsed[base]
        i = int(m["i"])
        if i >= arr.shape[1]:
            raise DataError(f"{path}: column '{name}': '{base}' holds {arr.shape[1]}-element vectors "
                            f"(indices 0..{arr.shape[1] - 1})")
        new[name] = arr[:, i]
    return df.assign(**new) if new else df


def _parse_vectors(path: Path, col: str, cells: pd.Series) -> np.ndarray:
    """(rows, k) floats from text cells like "[1, 2, 3]"; empty / NaN cells give a NaN row."""
    text = cells.astype("string").str.strip().str.strip("[]()").str.strip()
    parts = text.str.split(r"[,;\s]+", regex=True)
    lens = parts.map(lambda x: len(x) if isinstance(x, list) and x != [""] else 0)
    k = int(lens.max()) if len(lens) else 0
    bad = np.flatnonzero((lens.to_numpy() != k) & (lens.to_numpy() != 0))
    if k == 0:
        raise DataError(f"{path}: column '{col}' holds no vectors (e.g. {cells.iloc[0]!r})")
    if bad.size:
        raise DataError(f"{path}: column '{col}': data row {bad[0]} holds {lens.iloc[bad[0]]} elements, "
                        f"other rows {k} ({cells.iloc[bad[0]]!r})")
    out = np.full((len(cells), k), np.nan)
    for r, x in enumerate(parts):
        if isinstance(x, list) and x != [""]:
            try:
                out[r] = [float(e) for e in x]
            except ValueError:
                raise DataError(f"{path}: column '{col}': data row {r} is not a vector of numbers "
                                f"({cells.iloc[r]!r})") from None
    return out


def _used_columns(mp: Mapping) -> list[tuple[str, str]]:
    out = [("time.column", mp.time.column)]
    specs: list[tuple[str, Any]] = [("position", mp.position), ("velocity", mp.velocity),
                                    ("acceleration", mp.acceleration), ("attitude", mp.attitude),
                                    ("angular_rate", mp.angular_rate), ("thrust", mp.thrust), ("motor", mp.motor)]
    if mp.reference is not None:
        specs += [(f"reference.{k}", getattr(mp.reference, k)) for k in ("position", "velocity", "acceleration")]
    for key, spec in specs:
        if spec is not None:
            out += [(f"{key}.columns[{i}]", c) for i, c in enumerate(spec.columns)]
    return out


def _nan_rows(path: Path, raw: dict[str, np.ndarray], policy: NanPolicy, n: int) -> np.ndarray:
    """Boolean mask of rows to keep; DataError if NaNs exceed the policy (names the worst column)."""
    nan = {c: ~np.isfinite(x) for c, x in raw.items()}
    worst = max(nan, key=lambda c: nan[c].sum())
    k = int(nan[worst].sum())
    if k > policy.max_fraction * n:
        where = np.flatnonzero(nan[worst])
        raise DataError(f"{path}: column '{worst}' is NaN in {k} of {n} rows ({100 * k / n:.0f}%, data rows "
                        f"{where[0]}..{where[-1]}); at most {100 * policy.max_fraction:g}% may be dropped "
                        f"(mapping nan.max_fraction)")
    bad = np.zeros(n, bool)
    for m in nan.values():
        bad |= m
    nb = int(bad.sum())
    if nb > policy.max_fraction * n:
        raise DataError(f"{path}: {nb} of {n} rows have a NaN in some mapped column "
                        f"({100 * nb / n:.0f}%); at most {100 * policy.max_fraction:g}% may be dropped")
    if nb:
        where = np.flatnonzero(bad)
        warnings.warn(f"{path}: dropped {nb} of {n} rows with NaN (data rows {', '.join(map(str, where[:5]))}"
                      f"{' …' if nb > 5 else ''}); values there are interpolated", stacklevel=3)
    return ~bad


def _vector(X: dict[str, np.ndarray], spec) -> np.ndarray:
    v = np.stack([X[c] for c in spec.columns], axis=1)
    return v * UNITS[spec.unit] * np.asarray(spec.signs, dtype=float)


def _attitude(X: dict[str, np.ndarray], spec: AttitudeSpec) -> np.ndarray:
    v = np.stack([X[c] for c in spec.columns], axis=1)
    if spec.signs is not None:
        v = v * np.asarray(spec.signs, dtype=float)
    if spec.kind == "euler":
        v = v * UNITS[spec.unit]
        return euler_zyx_to_quat(v[:, 0], v[:, 1], v[:, 2])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _thrust(X: dict[str, np.ndarray], spec: ThrustSpec, mass: float) -> np.ndarray:
    """Collective thrust T (N) along body up."""
    cols = np.stack([X[c] for c in spec.columns], axis=1)
    if spec.kind == "motor_polynomial":
        return np.polyval(np.asarray(spec.coeffs), cols / spec.pwm_max).sum(axis=1)
    total = cols.sum(axis=1)
    if spec.kind == "newtons":
        return total * (1.0 if spec.scale is None else spec.scale)
    return total * (spec.scale if spec.scale is not None else mass * GRAVITY / spec.hover)
