"""Behaviour preservation across moves (issue 35 item 8): the built-in task ``quick``, run from a fresh model
cache with one training seed and one trial per cell, gives the records stored in
``tests/data/quick-reference.parquet`` to within 1e-8 in every metric (wall-clock figures excepted).

The models are retrained here, so this also checks that training is reproducible. The reference was made at
ee7c5da, and that code's full ``quick`` run (2 training seeds, 54 records) equals the records of 4c1b616, the
revision before the session that began moving modules, to the bit in every metric. A change meant to change
behaviour rewrites the reference (``python tests/integration/test_behaviour_preserved.py --store``) and says why in its
commit message.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "tests" / "data" / "quick-reference.parquet"
KEY = ["cell_id", "method", "trial", "train_seed"]
#: measured wall-clock times, which no code change can hold fixed
TIMING = {"model_ms", "ete"}
TOL = 1e-8


def run_quick(out: Path, cache: Path) -> pd.DataFrame:
    env = {**os.environ, "DDBENCH_CACHE": str(cache)}
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "eval", "matrix", "quick", "--out", str(out),
                        "--workers", "1", "--train-seeds", "1", "--trials", "1"],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    return pd.read_parquet(out / "records.parquet")


def metric_columns(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if c not in KEY and c not in TIMING and pd.api.types.is_numeric_dtype(df[c])]


def test_quick_records_equal_the_stored_ones(tmp_path):
    ref = pd.read_parquet(REFERENCE)
    new = run_quick(tmp_path / "run", tmp_path / "cache")
    assert sorted(map(tuple, new[KEY].astype(str).to_numpy())) == sorted(map(tuple, ref[KEY].astype(str).to_numpy()))
    m = ref.merge(new, on=KEY, suffixes=("_ref", "_new"))
    assert list(new["status"]) == list(m["status_ref"]) and set(new["status"]) == {"ok"}
    worst = {}
    for c in metric_columns(ref):
        a, b = m[f"{c}_ref"].astype(float).to_numpy(), m[f"{c}_new"].astype(float).to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), f"{c}: NaN where the reference has a value (or back)"
        d = np.abs(a - b)[~np.isnan(a)]
        worst[c] = float(d.max()) if d.size else 0.0
    bad = {c: v for c, v in worst.items() if v > TOL}
    assert not bad, f"metrics that moved by more than {TOL} from tests/data/quick-reference.parquet: {bad}"


if __name__ == "__main__" and "--store" in sys.argv:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        df = run_quick(Path(d) / "run", Path(d) / "cache")
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(REFERENCE)
    print(f"stored {len(df)} records from revision {df['git_revision'].iloc[0]} -> {REFERENCE}")
