"""ResultStore: one Parquet file per finished cell under ``RUN/records/``, written atomically, and a
consolidated ``RUN/records.parquet``. A resumed run skips cells whose stored config hash matches."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pandas as pd

from ddbench.io import dir_lock, write_bytes


class ResultStore:
    def __init__(self, run_dir: str | Path):
        self.dir = Path(run_dir)
        self.cells_dir = self.dir / "records"
        self.cells_dir.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def locked(run_dir: str | Path, wait: bool = False, log=None):
        """The run's exclusive lock on ``run_dir`` for a ``with`` block (:func:`ddbench.io.dir_lock`:
        flock on ``RUN/.ddbench.lock``; busy -> one-line exit 2 naming the holder's PID, or with ``wait``
        (a ``--resume``) a logged line and a wait for the holder, whose finished cells are then reused;
        a killed holder's lock is released by the kernel and taken over)."""

        return dir_lock(run_dir, "--out", wait=wait, log=log)

    def _path(self, cell_id: str) -> Path:
        return self.cells_dir / f"{cell_id}.parquet"

    def stored_hash(self, cell_id: str) -> str | None:
        p = self._path(cell_id)
        if not p.is_file():
            return None
        try:
            df = pd.read_parquet(p, columns=["config_hash"])
        except Exception:  # a foreign/corrupt file is treated as missing and rewritten
            return None
        return str(df["config_hash"].iloc[0]) if len(df) else None

    def has(self, cell_id: str, config_hash: str) -> bool:
        return self.stored_hash(cell_id) == config_hash

    def any_records(self) -> bool:
        return any(self.cells_dir.glob("*.parquet"))

    def write_cell(self, cell_id: str, records: list[dict[str, Any]]) -> Path:
        path = self._path(cell_id)
        write_bytes(path, _parquet_bytes(pd.DataFrame(records)))   # its size known: a full disk names it
        return path

    def load(self, cell_ids: list[str] | None = None) -> pd.DataFrame:
        files = ([self._path(c) for c in cell_ids] if cell_ids is not None
                 else sorted(self.cells_dir.glob("*.parquet")))
        frames = [pd.read_parquet(f) for f in files if f.is_file()]
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()

    def consolidate(self, cell_ids: list[str] | None = None) -> pd.DataFrame:
        df = self.load(cell_ids)
        if len(df):
            df = df.sort_values(["cell_id", "trial"]).reset_index(drop=True)
        write_bytes(self.dir / "records.parquet", _parquet_bytes(df))
        return df


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()
