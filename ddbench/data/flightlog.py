"""FlightLog: one flight as a table (one row per outer-loop step, 30 Hz) plus metadata.

Stored as Parquet; the metadata dict is JSON in the Parquet schema metadata under key ``ddbench``.
Simulated flights, ``data collect`` output and imported real logs all share this format, so they
train and evaluate through the same code.

Columns (vectors are stored as ``NAME_x, NAME_y, NAME_z``; see :data:`VECTORS`):

==========  =====================================================================  ======
name        meaning                                                                unit
==========  =====================================================================  ======
t           time since start                                                       s
p, v        estimated position, velocity (world ENU)                               m, m/s
a           estimated acceleration (Kalman filter), world                          m/s^2
q           attitude quaternion (w, x, y, z) body FLU -> world                     -
omega       body angular rate (FLU)                                                rad/s
u           thrust force u = R [0,0,T]: commanded thrust T along the measured attitude  N
u_cmd       desired world force from the position controller (before attitude/limits) N
u_prev      u at the previous step (zero at the first)                             N
H           residual, paper eq. 3: H_t = u_t - m_bar * a_{t+1} (see below)          N
ref_p/v/a   reference position / velocity / acceleration                           SI
fault       1 where the controller rejected the model's output this step           -
model_ms    wall time of the model call this step (NaN when no model)              ms
==========  =====================================================================  ======

Time alignment of H: the command u_t is held over the period [t, t+1); the acceleration it produces
is the estimate at the next row, so ``H_t = u_t - m_bar * a_{t+1}``. A model conditioned on
(zeta_t, u_{t-1}) therefore predicts the residual of the coming period — exactly what the controller
needs to choose u_t — and every H in a model's history (steps < t) is already known at step t.
Importers follow the same convention (:func:`ddbench.data.residual.residual`).

Optional truth columns (simulation only): ``true_p``, ``true_v``, ``true_a``, ``f_aero`` (true
aerodynamic + disturbance force, world, N), ``mass`` (true mass, kg), ``H_true``
(= (m - m_bar) true_a - m g_v - f_aero = f_thrust - m_bar true_a: the residual of the realised thrust),
``H_oracle`` (= u - m_bar true_a: paper eq. 3 with the true acceleration over the period, what the
``oracle`` reads scoring a log and ``oracle-delayed`` reads one period late in flight), ``H_now`` (the
residual at the state the controller saw when it chose u_t, from the latest physics step's forces,
:func:`ddbench.data.residual.same_step_residual`: what the same-step ``oracle`` reads in flight).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ddbench.errors import DataError
from ddbench.io import atomic_path

AXES = ("x", "y", "z")
VECTORS = ("p", "v", "a", "omega", "u", "u_prev", "H", "ref_p", "ref_v", "ref_a")
QUAT = ("q_w", "q_x", "q_y", "q_z")
OPTIONAL_VECTORS = ("true_p", "true_v", "true_a", "f_aero", "H_true", "H_oracle", "H_now")
SCHEMA_VERSION = 1
META_KEY = b"ddbench"


def vec_cols(name: str) -> list[str]:
    return [f"{name}_{a}" for a in AXES]


REQUIRED_COLUMNS = ["t", *[c for v in VECTORS for c in vec_cols(v)], *QUAT, "fault", "model_ms"]


@dataclass
class FlightLog:
    df: pd.DataFrame
    meta: dict[str, Any] = field(default_factory=dict)

    # ---- construction -------------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, t: np.ndarray, meta: dict[str, Any] | None = None, **arrays: np.ndarray) -> "FlightLog":
        """Build from arrays: vectors (T, 3), ``q`` (T, 4), scalars (T,)."""
        cols: dict[str, np.ndarray] = {"t": np.asarray(t, dtype=float)}
        n = len(cols["t"])
        for name, arr in arrays.items():
            arr = np.asarray(arr)
            if name == "q":
                for i, c in enumerate(QUAT):
                    cols[c] = arr[:, i].astype(float)
            elif arr.ndim == 2 and arr.shape[1] == 3:
                for i, c in enumerate(vec_cols(name)):
                    cols[c] = arr[:, i].astype(float)
            else:
                cols[name] = arr
            if len(arr) != n:
                raise ValueError(f"column {name} has {len(arr)} rows, expected {n}")
        cols.setdefault("fault", np.zeros(n, dtype=np.int8))
        cols.setdefault("model_ms", np.full(n, np.nan))
        return cls(pd.DataFrame(cols), dict(meta or {}))

    # ---- access -------------------------------------------------------------------------------
    def vec(self, name: str) -> np.ndarray:
        return self.df[vec_cols(name)].to_numpy(dtype=float)

    def has(self, name: str) -> bool:
        return all(c in self.df.columns for c in vec_cols(name))

    @property
    def q(self) -> np.ndarray:
        return self.df[list(QUAT)].to_numpy(dtype=float)

    @property
    def t(self) -> np.ndarray:
        return self.df["t"].to_numpy(dtype=float)

    def __len__(self) -> int:
        return len(self.df)

    @property
    def m_bar(self) -> float:
        return float(self.meta.get("m_bar", 1.0))

    # ---- I/O ----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write atomically (temp file + rename)."""
        path = Path(path)
        table = pa.Table.from_pandas(self.df, preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[META_KEY] = json.dumps({"schema_version": SCHEMA_VERSION, **self.meta},
                                    default=_json_default).encode()
        table = table.replace_schema_metadata(meta)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "FlightLog":
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: flight log not found")
        try:
            table = pq.read_table(path)
        except Exception as err:  # pyarrow raises several types for corrupt files
            raise DataError(f"{path}: not a readable Parquet flight log ({type(err).__name__}: {err})") from None
        raw = (table.schema.metadata or {}).get(META_KEY)
        if raw is None:
            raise DataError(f"{path}: Parquet file has no ddbench metadata; not a flight log")
        meta = json.loads(raw)
        meta.pop("schema_version", None)
        log = cls(table.to_pandas(), meta)
        log.validate(str(path))
        return log

    def validate(self, source: str = "flight log") -> None:
        missing = [c for c in REQUIRED_COLUMNS if c not in self.df.columns]
        if missing:
            raise DataError(f"{source}: missing columns {', '.join(missing[:6])}"
                            + (f" (+{len(missing) - 6} more)" if len(missing) > 6 else ""))
        t = self.t
        if len(t) < 2:
            raise DataError(f"{source}: fewer than 2 rows")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise DataError(f"{source}: column t must be finite and strictly increasing")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def list_logs(directory: str | Path) -> list[Path]:
    """All ``*.parquet`` flight logs under ``directory`` (sorted), or the file itself."""
    directory = Path(directory)
    if directory.is_file():
        return [directory]
    if not directory.is_dir():
        raise DataError(f"{directory}: no such file or directory")
    files = sorted(p for p in directory.rglob("*.parquet") if not p.name.startswith("."))
    if not files:
        raise DataError(f"{directory}: no flight logs (*.parquet) found")
    return files


def load_logs(directory: str | Path) -> list[FlightLog]:
    return [FlightLog.load(p) for p in list_logs(directory)]
