"""COMPARISON.md's horizon section (Fig. 12) is the study's row only: the reference rows a rerun
hover-horizon task flies at reuse 1 (a Nominal-AC that always crashes among them) must not enter it."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from ddbench.report.compare import compare_horizon, paper_reference


def test_horizon_section_reads_the_reference_method_only(tmp_path):
    run = tmp_path / "hover-horizon"
    run.mkdir()
    rows = []
    for method, reuses, err, crashed in (("DM-AC", (1, 32), 0.006, False), ("Nominal-AC", (1,), np.nan, True),
                                         ("PID", (1,), 0.08, False)):
        for n in reuses:
            for k in range(5):
                rows.append({"method": method, "n_reuse": n, "trial": k, "rmse_m": err * n ** 0.5 + 1e-4 * k,
                             "crashed": crashed, "ete": 0.1 / n, "model_ms": 3.0})
    pd.DataFrame(rows).to_parquet(run / "records.parquet")
    (run / "task.json").write_text(json.dumps({"name": "hover-horizon", "reference_method": "DM-AC"}))
    lines = compare_horizon(tmp_path, paper_reference())
    row1 = next(ln for ln in lines if ln.startswith("| 1 |"))
    assert "| 0.0062 ± " in row1 and "| 0% [" in row1          # DM-AC's flights alone, none crashed
    assert any("`DM-AC` rows" in ln for ln in lines)
