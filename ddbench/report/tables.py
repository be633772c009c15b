"""Paper-shaped result tables: mean ± 95 % two-level bootstrap CI per cell, best in bold, paired test p.

Input is a task-matrix run directory (``records.parquet``, optional ``prediction.parquet``,
``task.json``). The table shape follows ``task.json["table"]``:

* ``"I"``   (paper Table I): rows = methods, left half prediction RMSE of Ĥ (N) per trajectory from
  ``prediction.parquet``, right half 3-D tracking RMSE (m) per trajectory from ``records.parquet``.
* ``"II"``  (paper Table II): rows = methods, columns (payload, speed) pairs for the windless
  flights, then one column per external wind (hover); one table per training set when the records
  carry several (``table-II`` for ``[training]``, ``table-II-<label>`` for the others; see
  :mod:`ddbench.report.blocks`).
* ``"generic"``: rows = methods, columns = every combination of the axes that vary.

Cell statistics (all from :mod:`ddbench.metrics.stats`, the one statistics module): the mean over
training seeds of the per-seed trial means with its two-level (seeds, then trials) expanded-percentile
bootstrap CI, crash / failure counts, and the two-sided paired two-level bootstrap p-value of the row
against the reference method in the same column (paired by training seed and trial), Holm-corrected
over the table.
"""

from __future__ import annotations

import io
import json
import math
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from ddbench.errors import DataError, UserError
from ddbench.metrics.stats import (
    cell_rng,
    hierarchical_ci,
    holm,
    infeasible_mask,
    paired_hierarchical,
    seed_shared_mask,
    wilson_interval,
)
from ddbench.report.blocks import block_footnote, block_name, training_blocks

#: the axes a cell of a task matrix varies on (one definition: the tables' columns, the tests' pairing
#: and the aggregates' cells all read it)
AXES = ("trajectory", "payload", "speed", "wind", "scenario", "vehicle", "n_reuse")
#: the vehicle of a record that names none: records written before 2026-12-23 carry ``vehicle`` only
#: when it was not the Iris (results/agile, results/ablations); :func:`load_run` fills it in
DEFAULT_VEHICLE = "iris"
RECORD_COLUMNS = ("method", "trajectory", "payload", "speed", "wind", "trial", "rmse_m",
                  "crashed", "status")
PREDICTION_COLUMNS = ("method", "trajectory", "flight", "pred_rmse_n")
METHOD_ORDER = ("Nominal-AC", "PID", "L1", "INDI-AC", "Ridge-AC", "GP-AC", "DNN-AC", "GPT-AC", "DM-AC")
#: upper-bound rows, listed after every other row (the reference method included)
LAST_ROWS = ("Oracle-delayed-AC", "Oracle-AC")
FORMATS = {"md": ".md", "latex": ".tex", "csv": ".csv"}
TABLE_KINDS = ("I", "II", "generic")
NO_WIND = {"", "none", "calm", "no", "off", "zero", "nan", "0", "0.0"}
METRIC_NAMES = {"rmse_m": ("tracking RMSE", "m"), "rmse_x": ("tracking RMSE x", "m"),
                "rmse_y": ("tracking RMSE y", "m"), "rmse_z": ("tracking RMSE z", "m"),
                "max_error_m": ("max position error", "m"), "pred_rmse_n": ("prediction RMSE", "N"),
                "pred_rmse_x": ("prediction RMSE x", "N"), "pred_rmse_y": ("prediction RMSE y", "N"),
                "pred_rmse_z": ("prediction RMSE z", "N"),
                "energy_score": ("energy score", "N"), "crps_x": ("CRPS x", "N"),
                "crps_y": ("CRPS y", "N"), "crps_z": ("CRPS z", "N"),
                "coverage90": ("90% interval coverage", ""), "mmd": ("MMD", ""),
                "model_ms": ("model time per call", "ms"), "ete": ("ETE", ""),
                "effort": ("control effort", "N")}
CRASH_NOTE = ("Tracking error is over completed flights: crashed trials are excluded and counted as "
              "'k/n crashed' (their rate, with a Wilson interval, is the crash-rate table); trials whose "
              "drawn vehicle cannot hover (max T/W < 1.05) are excluded as 'k infeasible'; failed trials "
              "(status failed) are excluded and counted as "
              "'k failed'.")
CSV_COLUMNS = ("table", "group", "column", "method", "metric", "unit", "mean", "ci_low", "ci_high",
               "n", "n_seeds", "crashed", "infeasible", "failed", "total", "p", "p_holm", "n_pairs", "best")


# ---- data model ---------------------------------------------------------------------------------
@dataclass
class Column:
    """One table column: ``key`` is unique in the table, ``group`` is the spanning header above."""

    key: str
    label: str
    group: str = ""
    metric: str = "rmse_m"
    unit: str = "m"
    better: str | float = "lower"   # "lower", "higher", or a target value (closest is best)


@dataclass
class Cell:
    """Statistics of one (row, column): ``mean`` ± CI over ``n`` trials (of ``n_seeds`` training
    seeds) of ``total`` rows."""

    mean: float
    ci_low: float
    ci_high: float
    n: int
    total: int = 0
    crashed: int = 0
    failed: int = 0
    infeasible: int = 0
    n_seeds: int = 0
    shared: bool = False             # flown once; its records stand for every training seed
    p: float = float("nan")          # paired two-level bootstrap test against the reference
    p_holm: float = float("nan")     # p, Holm-corrected over every test of the table
    n_pairs: int = 0
    best: bool = False


@dataclass
class TableData:
    name: str
    title: str
    rows: list[str]
    columns: list[Column]
    cells: dict[tuple[str, str], Cell]      # (row, column.key) -> Cell
    reference: str | None = "DM-AC"
    row_header: str = "Method"
    footnotes: list[str] = field(default_factory=list)
    #: (row, column.key) -> the cell's finite values indexed by the pairing keys (for paired tests)
    paired: dict[tuple[str, str], pd.Series] = field(default_factory=dict, repr=False)
    #: row -> the model type it flies ("" for a controller without a model), when the data say so
    models: dict[str, str] = field(default_factory=dict)
    #: row -> the controller it flies, when the data say so (the ladder's model-insensitive flags)
    controllers: dict[str, str] = field(default_factory=dict)
    #: the pairing keys start with ``train_seed`` (records of several training seeds)
    seeded: bool = False
    n_boot: int = 2000
    seed: int = 0
    #: cells show "mean [low, high]" instead of "mean ± half-width" (asymmetric intervals)
    interval: bool = False
    #: rows flown once for every training seed (their intervals and tests are over trials)
    shared: set[str] = field(default_factory=set)
    #: (row, column.key) -> the sorted ``cell_id`` values of the records behind the cell (empty when the
    #: data have no ``cell_id``, e.g. prediction rows): how a report finds the cell's saved flights
    cell_ids: dict[tuple[str, str], list[str]] = field(default_factory=dict, repr=False)

    def cell(self, row: str, column: str) -> Cell | None:
        """Cell by row name and column key or label (first match)."""
        if (row, column) in self.cells:
            return self.cells[(row, column)]
        for c in self.columns:
            if c.label == column and (row, c.key) in self.cells:
                return self.cells[(row, c.key)]
        return None


# ---- helpers ------------------------------------------------------------------------------------
def require_columns(df: pd.DataFrame, required: Sequence[str], source: str) -> None:
    """Raise DataError naming ``source`` and the missing columns."""
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise DataError(f"{source}: missing column{'s' if len(missing) > 1 else ''} "
                        f"{', '.join(missing)} (has: {', '.join(map(str, df.columns[:20]))})")


def _fmt_num(v) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{float(v):g}"
    return str(v)


def trajectory_label(name) -> str:
    """``complex_a`` -> ``A`` (paper Table I headers); other names unchanged."""
    m = re.fullmatch(r"complex[_\- ]?([a-z0-9])", str(name), flags=re.IGNORECASE)
    return m.group(1).upper() if m else str(name)


def axis_label(axis: str, value) -> str:
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        return {"speed": "v = default", "payload": "payload default"}.get(axis, f"{axis} —")
    if axis == "trajectory":
        return trajectory_label(value)
    if axis == "payload":
        return f"payload {_fmt_num(value)} kg"
    if axis == "speed":
        return f"v = {_fmt_num(value)} m/s"
    if axis == "wind":
        return f"wind {value}"
    if axis == "n_reuse":
        return f"reuse {_fmt_num(value)}"
    if axis == "vehicle":
        return f"vehicle {value}"
    return str(value)


def _sort_value(v):
    """Numbers ascending, then strings, NaN last."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return (1, 0.0, str(v))
    return (0, f, "") if np.isfinite(f) else (2, 0.0, "")


def order_methods(methods, reference: str | None) -> list[str]:
    """References first (Nominal-AC, PID, L1, INDI-AC, Ridge-AC), then the paper's order (GP-AC,
    DNN-AC, GPT-AC), unknown names alphabetically, the reference method, and the oracle bound last."""
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted({str(m) for m in methods},
                  key=lambda m: (m in LAST_ROWS, m == reference, rank.get(m, len(METHOD_ORDER) - 1.5), m))


def varying_axes(df: pd.DataFrame, axes: Sequence[str] = AXES) -> list[str]:
    """Axes with more than one distinct value, dropping any that is a function of the others."""
    axes = [a for a in axes if a in df.columns and df[a].astype(str).nunique() > 1]
    for a in reversed(list(axes)):
        rest = [b for b in axes if b != a]
        if rest and df[rest].astype(str).drop_duplicates().shape[0] == \
                df[axes].astype(str).drop_duplicates().shape[0]:
            axes.remove(a)
    return axes


def _is_windy(w) -> bool:
    return str(w).strip().lower() not in NO_WIND


def _cell_seed(seed: int, row: str, key: str) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), zlib.crc32(f"{row}|{key}".encode())])


# ---- table construction -------------------------------------------------------------------------
def paired_test(x: pd.Series, y: pd.Series, seeded: bool, n_boot: int, rng, both_shared: bool = False):
    """The table's paired test of x against y (Series indexed by the pairing keys, ``train_seed``
    first when ``seeded``): :func:`ddbench.metrics.stats.paired_hierarchical` on the inner join.
    ``both_shared``: neither row depends on the training seed (each was flown once and its records
    stand for every seed), so one seed's copy is tested, over trials only."""

    j = pd.concat([x.rename("x"), y.rename("y")], axis=1, join="inner")
    j = j[np.isfinite(j["x"].astype(float)) & np.isfinite(j["y"].astype(float))]
    if seeded and both_shared and len(j):
        lv = j.index.get_level_values("train_seed")
        j, seeded = j[lv == lv.min()], False
    seeds = j.index.get_level_values("train_seed").to_numpy() if seeded else None
    return paired_hierarchical(j["x"].to_numpy(dtype=float), j["y"].to_numpy(dtype=float), seeds,
                               n_boot=n_boot, rng=rng)


def build_table(df: pd.DataFrame, colkey: pd.Series, columns: list[Column], *, name: str,
                title: str, rows: str = "method", pair_on: Sequence[str] = ("trial",),
                reference: str | None = "DM-AC", n_boot: int = 2000, seed: int = 0,
                footnotes: Sequence[str] = (), exclude_crashed: bool = False) -> TableData:
    """Summarise ``df`` into cells. ``colkey`` gives each row of ``df`` its :class:`Column` key.

    Statistics (:mod:`ddbench.metrics.stats`): the mean over training seeds of the per-seed trial
    means with the two-level (seeds, then trials) bootstrap CI when ``train_seed`` varies, the trial
    bootstrap otherwise; the paired two-level bootstrap test against ``reference``, paired by
    (train seed, ``pair_on``); every p of the table Holm-corrected together (``Cell.p_holm``).

    Excluded from the statistics and counted: failed trials (``status == "failed"``), trials flagged
    ``feasible == False`` (the drawn vehicle cannot hover), and — with ``exclude_crashed`` (tracking
    tables: the RMSE is over completed flights) — crashed trials.
    """

    df, row_names, seeded = _flag_rows(df, colkey, rows, reference)
    pair_on = [p for i, p in enumerate(pair_on) if p in df.columns and
               (i == 0 or (df.groupby("_col")[p].nunique() > 1).any())]
    if seeded and pair_on:
        pair_on = ["train_seed", *pair_on]
    ref_present = reference is not None and reference in row_names
    shared = _shared_rows(df, seeded)
    groups = {k: g for k, g in df.groupby(["_row", "_col"], sort=False)}
    cell_ids = {k: sorted(g["cell_id"].astype(str).unique()) for k, g in groups.items()} if "cell_id" in df else {}
    cells, paired = _cell_statistics(groups, columns, row_names, shared, seeded, pair_on, exclude_crashed,
                                     n_boot, seed)
    tested: list[Cell] = []
    for col in columns:
        if ref_present:
            tested += _test_against(cells, paired, col, row_names, reference, shared, seeded, n_boot, seed)
        _mark_best(cells, col, row_names)
    for c, ph in zip(tested, holm([c.p for c in tested])):
        c.p_holm = float(ph)

    better = columns[0].better if columns else "lower"
    notes = _stat_footnotes(reference if ref_present else None, pair_on, n_boot, seed, better,
                            seeded=seeded, n_tests=int(np.isfinite([c.p for c in tested]).sum())) \
        + list(footnotes)
    if reference is not None and not ref_present:
        notes.append(f"Reference method {reference} is not in the data: no paired tests.")
    used_rows = [r for r in row_names if any((r, c.key) in cells for c in columns)]
    models, controllers = {}, {}
    for key, into in (("model", models), ("controller", controllers)):
        if key in df.columns:
            for r, g in df.groupby("_row"):
                into[str(r)] = str(g[key].fillna("").astype(str).iloc[0])
    return TableData(name=name, title=title, rows=used_rows, columns=columns, cells=cells,
                     reference=reference if ref_present else None, footnotes=notes, paired=paired,
                     models=models, controllers=controllers, seeded=seeded, n_boot=n_boot, seed=seed, shared=shared, cell_ids=cell_ids)


def _flag_rows(df: pd.DataFrame, colkey: pd.Series, rows: str, reference: str | None):
    """(records with their column key ``_col``, row ``_row`` and the ``_failed`` / ``_crashed`` /
    ``_infeasible`` flags, in a canonical order; the row names in table order; whether training seeds vary)."""

    df = df.assign(_col=colkey.to_numpy())
    row_names = order_methods(df[rows].astype(str).unique(), reference)
    df = df.assign(_row=df[rows].astype(str))
    failed_mask = (df["status"].astype(str) == "failed") if "status" in df else pd.Series(False, index=df.index)
    crashed_mask = pd.Series(False, index=df.index)
    if "crashed" in df:
        crashed_mask |= df["crashed"].fillna(False).astype(bool)
    if "status" in df:
        crashed_mask |= df["status"].astype(str) == "crashed"
    infeasible = infeasible_mask(df)
    df = df.assign(_failed=failed_mask.to_numpy(), _crashed=crashed_mask.to_numpy(),
                   _infeasible=infeasible.to_numpy() & ~failed_mask.to_numpy())
    seeded = "train_seed" in df.columns and pd.to_numeric(df["train_seed"], errors="coerce").notna().any()
    if seeded:
        df = df.assign(train_seed=pd.to_numeric(df["train_seed"], errors="coerce").fillna(-1).astype(int))
    # a canonical order: the bootstrap draws trials by position, and a run writes its records in the
    # order its cells finished, which varies with the workers
    df = df.sort_values(["_row", "_col", *(c for c in ("train_seed", "trial", "seed") if c in df.columns)],
                        kind="stable")
    return df, row_names, seeded


def _shared_rows(df: pd.DataFrame, seeded: bool) -> set[str]:
    """Rows flown once whose records stand for every training seed (``train_seed_shared``): their copies
    are not independent seeds, so their intervals are over the trials of one copy."""

    if seeded and "train_seed_shared" in df.columns:
        return {r for r, g in seed_shared_mask(df).groupby(df["_row"]) if g.all()}
    return set()


def _cell_statistics(groups, columns: list[Column], row_names: list[str], shared: set[str], seeded: bool,
                     pair_on: list[str], exclude_crashed: bool, n_boot: int, seed: int):
    """(cells, paired values): each (row, column)'s mean and two-level CI over its kept trials, and its
    per-pair means for the paired tests (every seed's copy, so a shared row pairs with seeded rows)."""

    cells: dict[tuple[str, str], Cell] = {}
    paired: dict[tuple[str, str], pd.Series] = {}
    for col in columns:
        for r in row_names:
            sub = groups.get((r, col.key))
            if sub is None:
                continue
            drop = sub["_failed"] | sub["_infeasible"] | (sub["_crashed"] if exclude_crashed else False)
            ok = sub[~drop]
            vals = pd.to_numeric(ok[col.metric], errors="coerce")
            if pair_on:     # every seed's copy, so that the row pairs with seed-dependent rows by (seed, trial)
                paired[(r, col.key)] = ok.assign(_v=vals).groupby(pair_on)["_v"].mean()
            if r in shared:                     # statistics and counts over one copy
                sub = sub[sub["train_seed"] == sub["train_seed"].min()]
                drop = sub["_failed"] | sub["_infeasible"] | (sub["_crashed"] if exclude_crashed else False)
                ok = sub[~drop]
                vals = pd.to_numeric(ok[col.metric], errors="coerce")
            ci = hierarchical_ci(vals.to_numpy(dtype=float),
                                 ok["train_seed"].to_numpy() if seeded and r not in shared else None,
                                 n_boot=n_boot, rng=cell_rng(seed, r, col.key))
            cells[(r, col.key)] = Cell(ci.mean, ci.ci_low, ci.ci_high, ci.n_trials, total=len(sub),
                                       crashed=int((sub["_crashed"] & ~sub["_infeasible"]).sum()),
                                       failed=int(sub["_failed"].sum()),
                                       infeasible=int(sub["_infeasible"].sum()), n_seeds=ci.n_seeds,
                                       shared=r in shared)
    return cells, paired


def _test_against(cells, paired, col: Column, row_names: list[str], reference: str, shared: set[str],
                  seeded: bool, n_boot: int, seed: int) -> list[Cell]:
    """Column ``col``'s paired tests of every row against ``reference``; sets each cell's p and pair count
    and returns the cells tested (Holm-corrected by the caller, over the whole table)."""

    if (reference, col.key) not in paired:
        return []
    ref = paired[(reference, col.key)]
    tested = []
    for r in row_names:
        if r != reference and (r, col.key) in paired:
            t = paired_test(paired[(r, col.key)], ref, seeded, n_boot, cell_rng(seed, r, reference, col.key),
                            both_shared=r in shared and reference in shared)
            c = cells[(r, col.key)]
            c.p, c.n_pairs = t.p, t.n_pairs
            tested.append(c)
    return tested


def _score(mean: float, better) -> float:
    if better == "lower":
        return mean
    if better == "higher":
        return -mean
    return abs(mean - float(better))


def _mark_best(cells, col: Column, row_names) -> None:
    present = [(r, cells[(r, col.key)]) for r in row_names if (r, col.key) in cells]
    scores = [(_score(c.mean, col.better), c) for _, c in present if c.n > 0 and np.isfinite(c.mean)]
    if not scores:
        return
    best = min(s for s, _ in scores)
    for s, c in scores:
        c.best = bool(np.isclose(s, best, rtol=1e-9, atol=1e-12))


def _columns_from_axes(df: pd.DataFrame, cols: Sequence[str], metric: str,
                       better: str | float = "lower") -> tuple[pd.Series, list[Column]]:
    name, unit = METRIC_NAMES.get(metric, (metric, ""))
    cols = [c for c in cols if c in df.columns]
    if not cols:
        return pd.Series(["all"] * len(df), index=df.index), [Column("all", name, "", metric, unit, better)]
    combos = df[cols].drop_duplicates()
    combos = combos.iloc[sorted(range(len(combos)),
                                key=lambda i: [_sort_value(v) for v in combos.iloc[i]])]
    columns, lookup = [], {}
    for _, combo in combos.iterrows():
        vals = [combo[c] for c in cols]
        key = "|".join(map(str, vals))
        labels = [axis_label(a, v) for a, v in zip(cols, vals)]
        group, label = ("", labels[0]) if len(labels) == 1 else (labels[0], ", ".join(labels[1:]))
        columns.append(Column(key, label, group, metric, unit, better))
        lookup[tuple(map(str, vals))] = key
    keys = df[cols].astype(str).apply(lambda r: lookup[tuple(r)], axis=1)
    return keys, columns


def _stat_footnotes(reference: str | None, pair_on: Sequence[str], n_boot: int, seed: int,
                    better: str | float = "lower", *, seeded: bool = False, n_tests: int = 0) -> list[str]:
    best = {"lower": "lowest", "higher": "highest"}.get(better, f"closest to {better}")  # type: ignore[arg-type]
    how = ("mean over training seeds of the per-seed trial means ± half-width of the 95% two-level "
           "bootstrap CI (seeds resampled, then trials within each seed; expanded percentile)"
           if seeded else "mean ± half-width of the 95% bootstrap CI of the trial mean (expanded percentile)")
    notes = [
        (f"Cell: {how}, {n_boot} resamples, seed {seed}; exact bounds in the CSV. "
         "n=1: a single trial, no CI; — : no data."),
        f"Bold: {best} mean in the column.",
    ]
    if reference is not None:
        notes.append(f"p: two-sided paired bootstrap test against {reference} in the same column, paired by "
                     f"{', '.join(pair_on)}, Holm-corrected over the table's {n_tests} tests; no p for "
                     f"{reference} itself or without pairs.")
    return notes


def tracking_table(records: pd.DataFrame, rows: str = "method", cols: Sequence[str] = ("trajectory",),
                   metric: str = "rmse_m", reference: str | None = "DM-AC", n_boot: int = 2000,
                   seed: int = 0, *, name: str = "tracking", title: str | None = None,
                   source: str = "records") -> TableData:
    """Tracking table: one row per ``rows`` value, one column per combination of ``cols``.

    ``metric`` is a records column (default 3-D RMS position error, m), over completed flights.
    Trials are paired for the test by (train seed,) ``trial`` plus every other varying axis.
    """
    require_columns(records, [rows, metric, "trial", *cols], source)
    keys, columns = _columns_from_axes(records, cols, metric)
    pair_on = ["trial", *[a for a in varying_axes(records) if a != rows]]
    mname, unit = METRIC_NAMES.get(metric, (metric, ""))
    notes = [CRASH_NOTE]
    return build_table(records, keys, columns, name=name, rows=rows, pair_on=pair_on,
                       title=title or (f"{mname[0].upper() + mname[1:]} ({unit})" if unit else mname),
                       reference=reference, n_boot=n_boot, seed=seed, footnotes=notes, exclude_crashed=True)


def crash_table(table: TableData, *, name: str = "crash-rate", title: str | None = None) -> TableData:
    """Crash rate k/n per cell of a tracking table (n = its feasible, non-failed trials) with the
    95 % Wilson interval; same rows and columns."""
    cells: dict[tuple[str, str], Cell] = {}
    cols = [replace(c, metric="crash_rate", unit="", better="lower") for c in table.columns]
    for (r, key), c in table.cells.items():
        n = c.total - c.failed - c.infeasible
        lo, hi = wilson_interval(c.crashed, n)
        cells[(r, key)] = Cell(c.crashed / n if n else float("nan"), lo, hi, n, total=c.total,
                               failed=c.failed, infeasible=c.infeasible, n_seeds=c.n_seeds)
    return TableData(name=name, title=title or f"{table.title}: crash rate", rows=list(table.rows), columns=cols,
                     cells=cells, reference=None, models=dict(table.models),
                     controllers=dict(table.controllers), interval=True,
                     cell_ids=dict(table.cell_ids),
                     footnotes=["Cell: crashed / flown trials (feasible, not failed) [95% Wilson interval]."])


def prediction_table(pred: pd.DataFrame, rows: str = "method", cols: Sequence[str] = ("trajectory",),
                     metric: str = "pred_rmse_n", reference: str | None = "DM-AC",
                     n_boot: int = 2000, seed: int = 0, *, name: str = "prediction",
                     title: str | None = None, source: str = "prediction") -> TableData:
    """Prediction table from PID-flown held-out flights (one sample per flight).

    ``metric`` is a prediction column: ``pred_rmse_n`` (N, lower is better), ``energy_score``,
    ``crps_*``, ``mmd`` (lower) or ``coverage90`` (best closest to 0.9). Flights are paired by
    ``flight`` plus every other varying axis.
    """
    if rows not in pred.columns and rows == "method" and "model" in pred.columns:
        rows = "model"
    require_columns(pred, [rows, metric, "flight", *cols], source)
    better: str | float = 0.9 if metric == "coverage90" else "lower"
    keys, columns = _columns_from_axes(pred, cols, metric, better)
    axes = varying_axes(pred, ("trajectory", "payload", "speed"))
    pair_on = ["flight", *axes]
    mname, unit = METRIC_NAMES.get(metric, (metric, ""))
    notes = ["Prediction error of Ĥ against H (paper eq. 3) on held-out flights flown by PID."]
    return build_table(pred, keys, columns, name=name, rows=rows, pair_on=pair_on,
                       title=title or (f"{mname[0].upper() + mname[1:]} ({unit})" if unit else mname),
                       reference=reference, n_boot=n_boot, seed=seed, footnotes=notes)


def adaptation_table(records: pd.DataFrame, metric: str = "rmse_m", reference: str | None = "DM-AC",
                     n_boot: int = 2000, seed: int = 0, *, source: str = "records") -> TableData:
    """Paper Table II: (payload, speed) columns for windless flights, one column per wind (hover).
    When the windless flights use more than one scenario (a feasible cell beside a named stress cell),
    the scenario joins the column group."""
    require_columns(records, [*RECORD_COLUMNS, metric], source)
    mname, unit = METRIC_NAMES.get(metric, (metric, ""))
    windy = records["wind"].map(_is_windy)
    scen = records["scenario"].astype(str) if "scenario" in records else pd.Series("", index=records.index)
    many = scen[~windy].nunique() > 1
    calm = records.loc[~windy, ["payload", "speed"]].assign(scenario=scen[~windy]).drop_duplicates()
    calm = calm.iloc[sorted(range(len(calm)), key=lambda i: [_sort_value(v) for v in calm.iloc[i]])]
    columns, lookup = [], {}
    for _, r in calm.iterrows():
        key = f"payload={r['payload']}|speed={r['speed']}" + (f"|scenario={r['scenario']}" if many else "")
        lookup[(str(r["payload"]), str(r["speed"]), r["scenario"] if many else "")] = key
        columns.append(Column(key, f"v = {_fmt_num(r['speed'])} m/s",
                              f"Payload = {_fmt_num(r['payload'])} kg" + (f", {r['scenario']}" if many else ""),
                              metric, unit))
    for w in sorted(records.loc[windy, "wind"].astype(str).unique()):
        key = f"wind={w}"
        columns.append(Column(key, str(w), "External wind", metric, unit))
    keys = pd.Series([f"wind={w}" if is_w else lookup[(str(p), str(s), sc if many else "")]
                      for w, is_w, p, s, sc in zip(records["wind"].astype(str), windy,
                                                   records["payload"], records["speed"], scen)],
                     index=records.index)
    pair_on = ["trial", *[a for a in varying_axes(records) if a != "method"]]
    notes = [CRASH_NOTE, "External wind: hover under the named wind."]
    return build_table(records, keys, columns, name="table-II",
                       title=f"Table II: adaptation to payload, speed and wind, {mname} ({unit})",
                       reference=reference, pair_on=pair_on, n_boot=n_boot, seed=seed,
                       footnotes=notes, exclude_crashed=True)


def hstack(tables: Sequence[TableData], groups: Sequence[str], *, name: str, title: str) -> TableData:
    """Put tables side by side; each table's columns go under its ``groups`` header."""
    columns, cells, notes, paired, models, cell_ids, controllers = [], {}, [], {}, {}, {}, {}
    for i, (t, g) in enumerate(zip(tables, groups)):
        models.update(t.models)
        controllers.update(t.controllers)
        for c in t.columns:
            key = f"{i}:{c.key}"
            columns.append(replace(c, key=key, group=f"{g}: {c.group}" if c.group else g))
            for r in t.rows:
                if (r, c.key) in t.cells:
                    cells[(r, key)] = t.cells[(r, c.key)]
                if (r, c.key) in t.cell_ids:
                    cell_ids[(r, key)] = t.cell_ids[(r, c.key)]
                if (r, c.key) in t.paired:
                    paired[(r, key)] = t.paired[(r, c.key)]
        shared = [n for n in t.footnotes if all(n in o.footnotes for o in tables)]
        notes += [n for n in shared if n not in notes]
        notes += [f"{g}: {n}" for n in t.footnotes if n not in shared]
    refs = [t.reference for t in tables if t.reference]
    rows = order_methods({r for t in tables for r in t.rows}, refs[0] if refs else None)
    return TableData(name=name, title=title, rows=rows, columns=columns, cells=cells,
                     reference=refs[0] if refs else None, footnotes=notes, paired=paired, models=models,
                     controllers=controllers,
                     seeded=any(t.seeded for t in tables), n_boot=tables[0].n_boot if tables else 2000,
                     seed=tables[0].seed if tables else 0, shared=set().union(*(t.shared for t in tables)),
                     cell_ids=cell_ids)


# ---- rendering ----------------------------------------------------------------------------------
def _decimals(table: TableData, col: Column) -> int:
    """Decimals for a column: max(3, 1 − ⌊log10 min|x̄|⌋, ⌈−log10 min half-width⌉), at most 6, i.e.
    two significant digits for the smallest mean and one for the narrowest CI."""
    cells = [c for r in table.rows if (c := table.cells.get((r, col.key))) and c.n > 0]
    means = [abs(c.mean) for c in cells if np.isfinite(c.mean) and c.mean != 0]
    halves = [(c.ci_high - c.ci_low) / 2 for c in cells if np.isfinite(c.ci_low)]
    halves = [h for h in halves if h > 0]
    d = 3
    if means:
        d = max(d, 1 - math.floor(math.log10(min(means))))
    if halves:
        d = max(d, math.ceil(-math.log10(min(halves))))
    return int(min(6, d))


def _p_text(p: float, latex: bool) -> str:
    if p < 0.001:
        return "$p<0.001$" if latex else "p<0.001"
    return f"$p={p:.3f}$" if latex else f"p={p:.3f}"


def _cell_parts(cell: Cell | None, d: int, latex: bool, interval: bool = False) -> tuple[str, list[str]]:
    pm = " $\\pm$ " if latex else " ± "
    if cell is None or cell.n == 0:
        main = "--" if latex else "—"
    elif not np.isfinite(cell.ci_low):
        main = f"{cell.mean:.{d}f}"
    elif interval:
        main = f"{cell.mean:.2f} [{cell.ci_low:.2f}, {cell.ci_high:.2f}]"
    else:
        main = f"{cell.mean:.{d}f}{pm}{(cell.ci_high - cell.ci_low) / 2:.{d}f}"
    extras = []
    if cell is not None:
        if cell.n == 1:
            extras.append("n=1")
        if np.isfinite(cell.p_holm):
            extras.append(_p_text(cell.p_holm, latex))
        if cell.n_seeds > 1:
            extras.append(f"{cell.n_seeds} seeds")
        elif cell.shared:
            extras.append("flown once")
        if cell.crashed:
            extras.append(f"{cell.crashed}/{cell.total} crashed")
        if cell.infeasible:
            extras.append(f"{cell.infeasible} infeasible")
        if cell.failed:
            extras.append(f"{cell.failed} failed")
    return main, extras


def format_cells(table: TableData, latex: bool = False) -> dict[tuple[str, str], tuple[str, list[str]]]:
    """(row, column.key) -> (main text, flags) of every row × column of ``table``: the mean ± CI (or "—")
    with the column's decimals, and the flags shown in brackets (n=1, p, seeds, crashed, …). The one
    formatting of a cell that the Markdown, LaTeX and HTML renderers share."""
    dec = {c.key: _decimals(table, c) for c in table.columns}
    return {(r, c.key): _cell_parts(table.cells.get((r, c.key)), dec[c.key], latex=latex, interval=table.interval)
            for r in table.rows for c in table.columns}


def _md_escape(s: str) -> str:
    return str(s).replace("|", "\\|")


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}",
                  "±": r"$\pm$", "Ĥ": r"$\hat{H}$", "—": "--", "–": "--"}


def latex_escape(s: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(s))


def _header_label(c: Column, with_group: bool) -> str:
    return f"{c.group}: {c.label}" if with_group and c.group else c.label


def render_markdown(table: TableData) -> str:
    cols = table.columns
    header = [table.row_header] + [_md_escape(_header_label(c, True)) for c in cols]
    lines = [f"**{_md_escape(table.title)}**", "",
             "| " + " | ".join(header) + " |",
             "|" + "---|" + "---:|" * len(cols)]
    text = format_cells(table)
    for r in table.rows:
        out = [_md_escape(r)]
        for c in cols:
            cell = table.cells.get((r, c.key))
            main, extras = text[(r, c.key)]
            txt = f"**{main}**" if cell is not None and cell.best else main
            out.append(txt + (f" ({'; '.join(extras)})" if extras else ""))
        lines.append("| " + " | ".join(out) + " |")
    lines.append("")
    lines += [f"- {n}" for n in table.footnotes]
    return "\n".join(lines) + "\n"


def _group_runs(cols: Sequence[Column]) -> list[tuple[str, int, int]]:
    """Consecutive runs of equal ``group``: (group, first index, last index), 0-based."""
    runs: list[tuple[str, int, int]] = []
    for i, c in enumerate(cols):
        if runs and runs[-1][0] == c.group:
            runs[-1] = (c.group, runs[-1][1], i)
        else:
            runs.append((c.group, i, i))
    return runs


def render_latex(table: TableData) -> str:
    cols = table.columns
    n = len(cols)
    lines = [r"\begin{table}[t]", r"\centering",
             rf"\caption{{{latex_escape(table.title)}}}",
             rf"\label{{tab:{re.sub(r'[^A-Za-z0-9:-]', '-', table.name)}}}",
             r"\begin{tabular}{l" + "c" * n + "}", r"\toprule"]
    if any(c.group for c in cols):
        runs = _group_runs(cols)
        head = [""] + [rf"\multicolumn{{{b - a + 1}}}{{c}}{{{latex_escape(g)}}}" for g, a, b in runs]
        lines.append(" & ".join(head) + r" \\")
        lines.append("".join(rf"\cmidrule(lr){{{a + 2}-{b + 2}}}" for g, a, b in runs if g))
    lines.append(" & ".join([latex_escape(table.row_header)] + [latex_escape(c.label) for c in cols])
                 + r" \\")
    lines.append(r"\midrule")
    text = format_cells(table, latex=True)
    for r in table.rows:
        out = [latex_escape(r)]
        for c in cols:
            cell = table.cells.get((r, c.key))
            main, extras = text[(r, c.key)]
            txt = rf"\textbf{{{main}}}" if cell is not None and cell.best else main
            if extras:
                txt += rf" {{\scriptsize ({'; '.join(extras)})}}"
            out.append(txt)
        lines.append(" & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    if table.footnotes:
        lines.append(r"\par\smallskip")
        lines.append(r"{\footnotesize " + r" \\ ".join(latex_escape(f) for f in table.footnotes)
                     + r"\par}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def table_frame(table: TableData) -> pd.DataFrame:
    """Long form: one row per (method, column) with the cell statistics (the CSV content)."""
    recs = []
    for c in table.columns:
        for r in table.rows:
            cell = table.cells.get((r, c.key))
            if cell is None:
                continue
            recs.append({"table": table.name, "group": c.group, "column": c.label, "method": r,
                         "metric": c.metric, "unit": c.unit, "mean": cell.mean,
                         "ci_low": cell.ci_low, "ci_high": cell.ci_high, "n": cell.n,
                         "n_seeds": cell.n_seeds, "crashed": cell.crashed, "infeasible": cell.infeasible,
                         "failed": cell.failed, "total": cell.total,
                         "p": cell.p, "p_holm": cell.p_holm, "n_pairs": cell.n_pairs,
                         "best": cell.best})
    return pd.DataFrame(recs, columns=list(CSV_COLUMNS))


def render_csv(table: TableData) -> str:
    buf = io.StringIO()
    table_frame(table).to_csv(buf, index=False, float_format="%.17g", lineterminator="\n")
    return buf.getvalue()


def render(table: TableData, fmt: str) -> str:
    """Render as ``md`` (GitHub Markdown), ``latex`` (booktabs) or ``csv`` (long form)."""
    if fmt == "md":
        return render_markdown(table)
    if fmt == "latex":
        return render_latex(table)
    if fmt == "csv":
        return render_csv(table)
    raise UserError(f"report format {fmt!r}: expected one of {', '.join(FORMATS)}")


# ---- run directory ------------------------------------------------------------------------------
def read_task(run_dir: Path) -> dict:
    path = run_dir / "task.json"
    if not path.is_file():
        return {}
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(obj, dict):
        raise DataError(f"{path}: expected a JSON object")
    kind = obj.get("table", "generic")
    if kind not in TABLE_KINDS:
        raise DataError(f"{path}: table = {kind!r}, expected one of {', '.join(TABLE_KINDS)}")
    return obj


def _read_parquet(path: Path, required: Sequence[str]) -> pd.DataFrame:
    try:
        df = pd.read_parquet(path)
    except Exception as err:  # noqa: BLE001 -- pyarrow raises several types for corrupt files
        raise DataError(f"{path}: not a readable Parquet file ({type(err).__name__})") from None
    require_columns(df, required, str(path))
    if df.empty:
        raise DataError(f"{path}: no rows")
    return df


def load_run(run_dir: str | Path) -> tuple[pd.DataFrame, pd.DataFrame | None, dict]:
    """(records, prediction or None, task) of a run directory, validated."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: run directory not found")
    rec_path = run_dir / "records.parquet"
    if not rec_path.is_file():
        raise DataError(f"{run_dir}: no records.parquet (expected the output of a task-matrix run)")
    records = _read_parquet(rec_path, RECORD_COLUMNS)
    if "vehicle" in records.columns:           # older records name a vehicle only when it is not the Iris
        records["vehicle"] = records["vehicle"].fillna(DEFAULT_VEHICLE)
    pred_path = run_dir / "prediction.parquet"
    pred = _read_parquet(pred_path, PREDICTION_COLUMNS) if pred_path.is_file() else None
    return records, pred, read_task(run_dir)


#: per-horizon-step prediction figures: (column prefix, group header, unit, what is best)
HORIZON_METRICS = (("rmse_h", "RMSE", "N", "lower"), ("es_h", "energy score", "N", "lower"),
                   ("cov90_h", "90% coverage", "", 0.9))


def horizon_table(pred: pd.DataFrame, rows: str = "method", reference: str | None = "DM-AC",
                  n_boot: int = 2000, seed: int = 0, *, name: str = "prediction-horizon",
                  title: str = "Prediction of Ĥ by horizon step") -> TableData | None:
    """RMSE, energy score and 90 % coverage at horizon steps 1, 4, 8, 16, 64 (``rmse_h{k}``,
    ``es_h{k}``, ``cov90_h{k}`` columns of a prediction frame), mean over flights, one column per
    (metric, step); None when the frame has no per-step figures."""
    if rows not in pred.columns and rows == "method" and "model" in pred.columns:
        rows = "model"
    keep = [c for c in (rows, "model", "flight", "train_seed", "train_seed_shared", "trajectory", "payload", "speed")
            if c in pred.columns]
    parts, groups = [], []
    for prefix, label, unit, better in HORIZON_METRICS:
        steps = sorted(int(c[len(prefix):]) for c in pred.columns if re.fullmatch(rf"{prefix}\d+", c))
        if not steps:
            continue
        long = pred.melt(id_vars=list(dict.fromkeys(keep)), value_vars=[f"{prefix}{k}" for k in steps],
                         var_name="step", value_name=prefix)
        long = long.assign(status="ok", trial=long["flight"].astype(str) + "|" + long.get("trajectory", "").astype(str))
        columns = [Column(f"{prefix}{k}", f"step {k}", "", prefix, unit, better) for k in steps]
        parts.append(build_table(long, long["step"], columns, name=name, title=title, rows=rows, pair_on=("trial",),
                                 reference=reference, n_boot=n_boot, seed=seed))
        groups.append(f"{label} ({unit})" if unit else label)
    if not parts:
        return None
    out = hstack(parts, groups, name=name, title=title)
    out.footnotes += ["Target H_{t+k−1} for the condition at t (held-out PID flights); a persistence estimate "
                      "(indi) degrades with k. Coverage: best closest to 0.9."]
    return out


def build_tables(run_dir: str | Path, n_boot: int = 2000, seed: int = 0) -> list[TableData]:
    """The tables a run directory calls for (shape from ``task.json["table"]``), followed by the
    crash-rate table when any trial crashed and the by-horizon prediction table when there are
    per-step prediction figures."""
    run_dir = Path(run_dir)
    records, pred, task = load_run(run_dir)
    kind = task.get("table", "generic")
    ref = task.get("reference_method", "DM-AC")
    rec_src, pred_src = str(run_dir / "records.parquet"), str(run_dir / "prediction.parquet")
    name = task.get("name", run_dir.name)
    axes = [a for a in varying_axes(records) if a != "method"]
    out: list[TableData] = []
    if kind == "II":
        blocks = training_blocks(records, task)     # one per training set (in-dist / shifted), see blocks.py
        for i, b in enumerate(blocks):
            track = adaptation_table(b.records, reference=b.reference, n_boot=n_boot, seed=seed, source=rec_src)
            track.name = block_name(track.name, b, i == 0)
            track.title = (f"Table II ({name}{', ' + b.label + ' training' if b.label else ''}): tracking RMSE (m) "
                           "under payload, speed and wind")
            if b.label:
                track.footnotes.append(block_footnote(b))
            out.append(track)
            if len(blocks) > 1 and any(c.crashed for c in track.cells.values()):
                out.append(crash_table(track, name=block_name("crash-rate", b, i == 0),
                                       title=f"{name}, {b.label} training: crash rate"))
        if len(blocks) > 1:
            track = None                            # each block's crash table is in place
    elif kind == "I":
        cols = ["trajectory", *[a for a in axes if a != "trajectory"]]
        track = tracking_table(records, cols=cols, reference=ref, n_boot=n_boot, seed=seed,
                               source=rec_src)
        title = f"Table I ({name}): prediction and tracking comparison"
        if pred is None:
            track.name, track.title = "table-I", title + " (tracking only: no prediction.parquet)"
            out.append(track)
        else:
            pcols = ["trajectory", *[a for a in varying_axes(pred, ("payload", "speed"))]]
            p = prediction_table(pred, cols=pcols, reference=ref, n_boot=n_boot, seed=seed,
                                 source=pred_src)
            out.append(hstack([p, track], ["Model prediction error (N)", "Trajectory tracking error (m)"],
                              name="table-I", title=title))
    else:
        axes = axes or ["trajectory"]           # nothing varies: still name the one trajectory flown
        track = tracking_table(records, cols=axes, reference=ref, n_boot=n_boot, seed=seed,
                               source=rec_src, name="tracking", title=f"{name}: tracking RMSE (m)")
        out.append(track)
        if "ete" in records and np.isfinite(pd.to_numeric(records["ete"], errors="coerce")).any():
            ete = tracking_table(records, cols=axes, metric="ete", reference=ref, n_boot=n_boot,
                                 seed=seed, source=rec_src, name="ete",
                                 title=f"{name}: ETE (model time / time between model queries)")
            ete.footnotes = [n for n in ete.footnotes if n != CRASH_NOTE] + [
                ("ETE < 1: the model keeps up with its query rate (real time). Methods without a model "
                 "have no ETE (—).")]
            out.append(ete)
        if pred is not None:
            pcols = varying_axes(pred, ("trajectory", "payload", "speed")) or ["trajectory"]
            out.append(prediction_table(pred, cols=pcols, reference=ref, n_boot=n_boot, seed=seed,
                                        source=pred_src, name="prediction",
                                        title=f"{name}: prediction RMSE of Ĥ (N)"))
    if track is not None and any(c.crashed for c in track.cells.values()):
        out.append(crash_table(track, title=f"{name}: crash rate"))
    if pred is not None and (h := horizon_table(pred, reference=ref, n_boot=n_boot, seed=seed,
                                                title=f"{name}: prediction of Ĥ by horizon step")):
        out.append(h)
    return out
