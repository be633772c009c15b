"""Aggregates over a task's cells, in the style of rliable (Agarwal et al. 2021, "Deep RL at the
edge of the statistical precipice"): ``report tables RUN`` writes ``tables/aggregates.{md,json}`` and
``figures/profile-<block>.png``, one block per training set (:mod:`ddbench.report.blocks`).

**Score of a flight.** A run is one flight (training seed s, trial t) of a method in a cell
(condition: trajectory, payload, speed, wind, scenario, reuse). Its score is the normalised
tracking error

    z = RMSE_flight / mean(RMSE of the PID flights in the same cell)      (dimensionless)

so 1 = PID's level, < 1 better. Why PID as the yardstick: it learns nothing and has no model, so it
is the same flights in every training-set block and every seed (in-dist and shifted aggregates are
on one scale); it is the paper's classical baseline; its stiff gains complete the flights where the
nominal-model row crashes. The alternatives fail where this benchmark needs them: dividing by the
Nominal-AC row is unbounded when that row crashes in every trial of a cell (the stress cells);
the min–max position (x − oracle) / (nominal − oracle) divides by a headroom that is then infinite,
or near zero in easy cells (the verdict reports those positions per column instead); dividing by
the reference method (DM-AC) makes the scale depend on one of the compared methods and differ
between blocks. A cell whose PID flights all crashed or failed has no yardstick: it is left out of
the aggregates and listed.

**Crashes** score z = +inf (worse than any completed flight): the IQM trims them while they are
fewer than 25 % of a method's flights (else IQM = +inf, "∞"), the improvement probability ranks
them last (two crashes tie), and a profile never counts them (it saturates at the completion
rate). Failed flights (status failed) and infeasible draws (max T/W < 1.05) are excluded.

**Statistics** (:mod:`ddbench.metrics.stats`, rliable's definitions):

* IQM: ``scipy.stats.trim_mean(z, 0.25)`` over all the method's flights of all cells pooled;
* P(X better than Y): per cell the Mann–Whitney probability that a random flight of X has a lower
  score than one of Y (ties ½), averaged over the cells both have; against the block's reference
  method (0.5 = no difference);
* 95 % CIs: stratified bootstrap percentile intervals — cells are never resampled; training seeds
  are drawn with replacement once per replicate for the whole block (one trained model flies every
  cell, so its seed is a cluster across cells), then within each cell as many trials as the slot
  holds from the drawn seed (the two-level scheme of the tables, so trials of one trained model are
  not counted as independent methods' runs); X and Y resampled independently. Rows flown once for every seed
  (``train_seed_shared``) contribute one copy, resampled over trials;
* performance profile F(τ) = fraction of flights with z ≤ τ, averaged over cells (log τ axis).

Caveat of any ratio score: a cell where PID is nearly perfect (calm hover, a few mm) spreads the
ratios of the others over decades, and the pooled IQM leans on such cells; the per-cell tables keep
the absolute errors, and P(better) is unaffected (it ranks within each cell).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats

from ddbench.errors import DataError
from ddbench.io import save_figure, write_json, write_text
from ddbench.metrics.stats import (
    PROFILE_COLUMNS,
    cell_rng,
    column_keys,
    improvement_probability,
    infeasible_mask,
    iqm,
    performance_profile,
    seed_shared_mask,
)
from ddbench.report.blocks import slug, training_blocks
from ddbench.report.tables import AXES as CELL_AXES
from ddbench.report.tables import order_methods

YARDSTICK = "PID"
NORMALISATION = ("flight tracking RMSE / mean tracking RMSE of the PID flights in the same cell "
                 "(1 = PID, lower is better); a crashed flight scores +inf")


@dataclass
class Runs:
    """One method's flight scores in one cell: values ordered by seed, and the seed of each (None: one level)."""

    values: np.ndarray
    seeds: np.ndarray | None


@dataclass
class MethodAggregate:
    method: str
    iqm: float
    iqm_ci: tuple[float, float]
    poi: float
    poi_ci: tuple[float, float]
    n_cells: int
    n_flights: int
    n_crashed: int
    n_seeds: int = 0         # training seeds resampled as the cluster level (0: one level — no training, or one seed)


@dataclass
class BlockAggregate:
    label: str
    reference: str
    yardstick: str
    cells: list[str]
    dropped: list[str]
    methods: list[MethodAggregate] = field(default_factory=list)
    profile: pd.DataFrame | None = None
    note: str = ""


def _cell_keys(df: pd.DataFrame) -> pd.Series:
    return pd.Series(column_keys(df, [a for a in CELL_AXES if a in df.columns]), index=df.index)


def _flags(df: pd.DataFrame) -> tuple[pd.Series, pd.Series]:
    """(excluded: failed or infeasible, crashed) masks."""
    failed = df["status"].astype(str) == "failed" if "status" in df else pd.Series(False, index=df.index)
    infeasible = infeasible_mask(df)
    crashed = df["crashed"].fillna(False).astype(bool) if "crashed" in df else pd.Series(False, index=df.index)
    if "status" in df:
        crashed |= df["status"].astype(str) == "crashed"
    return failed | infeasible, crashed & ~(failed | infeasible)


def _one_copy(g: pd.DataFrame) -> tuple[pd.DataFrame, bool]:
    """A method's records with one level of seeds: a row flown once for every training seed keeps one copy."""
    if "train_seed" not in g.columns:
        return g, False
    shared = "train_seed_shared" in g.columns and bool(seed_shared_mask(g).all())
    if shared or pd.to_numeric(g["train_seed"], errors="coerce").nunique() <= 1:
        return g[g["train_seed"] == g["train_seed"].min()], False
    return g, True


def flight_scores(records: pd.DataFrame, *, yardstick: str = YARDSTICK, metric: str = "rmse_m"
                  ) -> tuple[dict[str, dict[str, Runs]], list[str], list[str]]:
    """({method: {cell: Runs}}, the cells kept, the cells dropped for want of a yardstick) — see the
    module doc for the score."""
    df = records.assign(_cell=_cell_keys(records).to_numpy(), _method=records["method"].astype(str))
    excluded, crashed = _flags(df)
    df = df.assign(_z=np.where(crashed, np.inf, pd.to_numeric(df[metric], errors="coerce").to_numpy(dtype=float)))
    df = df[~excluded.to_numpy()]
    cells = list(dict.fromkeys(df["_cell"]))
    scale: dict[str, float] = {}
    for c, g in df[df["_method"] == yardstick].groupby("_cell", sort=False):
        g, _ = _one_copy(g)
        v = g["_z"].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        if v.size and v.mean() > 0:
            scale[c] = float(v.mean())
    kept, dropped = [c for c in cells if c in scale], [c for c in cells if c not in scale]
    out: dict[str, dict[str, Runs]] = {}
    for (m, c), g in df[df["_cell"].isin(kept)].groupby(["_method", "_cell"], sort=True):
        g, two = _one_copy(g)
        g = g.sort_values(["train_seed", "trial"] if two else [x for x in ("trial",) if x in g.columns], kind="stable")
        z = g["_z"].to_numpy(dtype=float) / scale[c]
        ok = ~np.isnan(z)
        out.setdefault(m, {})[c] = Runs(z[ok], g["train_seed"].to_numpy()[ok] if two else None)
    return out, kept, dropped


def _resample_cells(cols: dict[str, Runs], n_boot: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """{cell: (n_boot, n) resampled scores} of one method over all its cells.

    Training seeds are the clusters: seed s's model flies every cell, so its effect on the scores
    can be shared across cells. Each replicate therefore draws the seed of every slot **once for the
    whole block** (with replacement from the union of the method's seeds) and uses that draw in every
    cell; within a cell each slot then takes as many trials as it holds from the drawn seed's trials
    there. Drawing seeds per cell instead would average a shared seed effect down by the number of
    cells and give intervals too narrow (``tests/unit/test_aggregates.py`` measures both). A cell that
    lacks the drawn seed (a failed or excluded model's flights) draws one of its own seeds for that
    slot; a row with one level (flown once for every seed, or one seed) resamples its trials."""
    two = {c: r for c, r in cols.items() if r.seeds is not None and np.unique(r.seeds).size >= 2}
    union = np.unique(np.concatenate([r.seeds for r in two.values()])) if two else np.zeros(0)
    pick = rng.integers(0, union.size, (n_boot, union.size)) if union.size else None   # drawn seed per slot
    out = {}
    for c, r in cols.items():
        x, n = r.values, r.values.size
        if c not in two:
            out[c] = x[rng.integers(0, n, (n_boot, n))]
            continue
        seeds, codes = np.unique(r.seeds, return_inverse=True)
        counts = np.bincount(codes)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        local = np.full(union.size, -1)
        local[np.searchsorted(union, seeds)] = np.arange(seeds.size)
        parts = []
        for k, s in enumerate(seeds):
            drawn = local[pick[:, np.searchsorted(union, s)]]
            lacking = drawn < 0
            drawn[lacking] = rng.integers(0, seeds.size, int(lacking.sum()))
            parts.append(starts[drawn][:, None] + np.floor(rng.random((n_boot, counts[k])) *
                                                           counts[drawn][:, None]).astype(np.int64))
        out[c] = x[np.concatenate(parts, axis=1)]
    return out


def _ci(boot: np.ndarray, value: float, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval [q_{α/2}, q_{1−α/2}] of the replicates (empirical quantiles, no
    interpolation, so that +inf replicates give an +inf bound, not NaN), widened to hold ``value``."""
    a = 1.0 - level
    lo, hi = (float(v) for v in np.quantile(boot, [a / 2, 1 - a / 2], method="inverted_cdf"))
    if np.isnan(value):
        return lo, hi
    return min(lo, value), max(hi, value)


def aggregate_block(records: pd.DataFrame, reference: str, *, label: str = "", yardstick: str = YARDSTICK,
                    metric: str = "rmse_m", n_boot: int = 2000, seed: int = 0) -> BlockAggregate:
    """IQM and P(better than ``reference``) with stratified two-level bootstrap CIs for every method
    of ``records`` (one block), and the performance profiles."""
    if yardstick not in set(records["method"].astype(str)):
        return BlockAggregate(label, reference, yardstick, [], [],
                              note=f"no aggregates: the yardstick row {yardstick} is not in the records "
                                   "(the scores are normalised by its mean in each cell)")
    scores, kept, dropped = flight_scores(records, yardstick=yardstick, metric=metric)
    out = BlockAggregate(label, reference, yardstick, kept, dropped)
    if reference not in scores:
        out.note = f"reference method {reference} has no scored flights: no improvement probabilities"
    for m in sorted(scores):
        cols = scores[m]
        rng = cell_rng(seed, "aggregate", label, m)
        boot = np.concatenate(list(_resample_cells(cols, n_boot, rng).values()), axis=1)
        pooled = np.concatenate([r.values for r in cols.values()])
        val = iqm(pooled)
        q = stats.trim_mean(boot, 0.25, axis=1)
        poi, poi_ci = float("nan"), (float("nan"), float("nan"))
        if m != reference and reference in scores:
            both = [c for c in cols if c in scores[reference] and cols[c].values.size and scores[reference][c].values.size]
            if both:
                poi = float(np.mean([improvement_probability(cols[c].values, scores[reference][c].values, "lower")
                                     for c in both]))
                rr = cell_rng(seed, "poi", label, m, reference)
                xs = _resample_cells({c: cols[c] for c in both}, n_boot, rr)
                ys = _resample_cells({c: scores[reference][c] for c in both}, n_boot, rr)
                bp = np.mean([improvement_probability(xs[c], ys[c], "lower") for c in both], axis=0)
                poi_ci = _ci(bp, poi)
        seeds = [r.seeds for r in cols.values() if r.seeds is not None and np.unique(r.seeds).size >= 2]
        out.methods.append(MethodAggregate(m, val, _ci(q, val), poi, poi_ci, len(cols), int(pooled.size),
                                           int(np.isinf(pooled).sum()),
                                           int(np.unique(np.concatenate(seeds)).size) if seeds else 0))
    fin = [r.values[np.isfinite(r.values) & (r.values > 0)] for cols in scores.values() for r in cols.values()]
    fin = np.concatenate(fin) if fin else np.zeros(0)
    lo, hi = (min(0.5, float(fin.min())), max(2.0, float(fin.max()))) if fin.size else (0.5, 2.0)
    taus = np.geomspace(lo / 1.05, hi * 1.05, 401)          # ratios: a log axis from the best to the worst
    out.profile = pd.concat([pd.DataFrame({"method": m, "tau": taus, "fraction": performance_profile(
        {c: r.values for c, r in cols.items()}, taus)}) for m, cols in scores.items()], ignore_index=True) \
        if scores else None
    return out


# ---- output -------------------------------------------------------------------------------------
def _num(x: float):
    """JSON number: finite floats as is, +inf as "inf" (an unbounded IQM), NaN as null."""
    if x is None or np.isnan(x):
        return None
    return float(x) if np.isfinite(x) else ("inf" if x > 0 else "-inf")


def _txt(x: float, d: int = 3) -> str:
    if x is None or np.isnan(x):
        return "—"
    return ("∞" if x > 0 else "−∞") if np.isinf(x) else f"{x:.{d}f}"


def to_dict(blocks: list[BlockAggregate], n_boot: int, seed: int) -> dict:
    return {"normalisation": NORMALISATION, "n_boot": n_boot, "seed": seed, "blocks": [
        {"label": b.label, "reference": b.reference, "yardstick": b.yardstick, "cells": b.cells,
         "dropped_cells": b.dropped, "note": b.note,
         "methods": [{"method": m.method, "iqm": _num(m.iqm), "iqm_ci": [_num(v) for v in m.iqm_ci],
                      "poi_vs_reference": _num(m.poi), "poi_ci": [_num(v) for v in m.poi_ci],
                      "n_cells": m.n_cells, "n_flights": m.n_flights, "n_crashed": m.n_crashed,
                      "n_seeds": m.n_seeds}
                     for m in b.methods]} for b in blocks]}


def render_markdown(blocks: list[BlockAggregate], task_name: str, n_boot: int, seed: int) -> str:
    lines = []
    for b in blocks:
        head = f"**Aggregates over the cells of {task_name}{', ' + b.label + ' training' if b.label else ''}**"
        lines += [head, ""]
        if b.note and not b.methods:
            lines += [f"- {b.note}", ""]
            continue
        lines += [(f"| Method | IQM of score [95% CI] | P(better than {b.reference}) [95% CI] | cells | seeds | "
                   "flights | crashed |"), "|---|---:|---:|---:|---:|---:|---:|"]
        by = {m.method: m for m in b.methods}
        for name in order_methods(by, b.reference):
            m = by[name]
            poi = "—" if np.isnan(m.poi) else f"{_txt(m.poi, 2)} [{_txt(m.poi_ci[0], 2)}, {_txt(m.poi_ci[1], 2)}]"
            lines.append(f"| {name} | {_txt(m.iqm)} [{_txt(m.iqm_ci[0])}, {_txt(m.iqm_ci[1])}] | {poi} | "
                         f"{m.n_cells} | {m.n_seeds or '—'} | {m.n_flights} | {m.n_crashed} |")
        left = f"; left out (no completed {b.yardstick} flight): {', '.join(b.dropped)}" if b.dropped else ""
        lines += ["", f"- Score: {NORMALISATION}. Aggregated over {len(b.cells)} cells{left}.",
                  ("- IQM: mean of the middle 50 % of a method's flight scores over all cells (∞: more than a "
                   "quarter crashed). P(better): per cell the probability that a random flight of the row "
                   "scores lower than one of the reference (ties ½), averaged over cells; 0.5 = no difference."),
                  (f"- 95% CIs: stratified bootstrap (cells fixed; training seeds drawn once per resample for "
                   f"all cells, then trials within a seed in each cell), {n_boot} resamples, seed {seed}." + (f" {b.note}." if b.note else "")),
                  ("- seeds: training seeds, the cluster level of the bootstrap (—: one level, a row that learns "
                   "nothing is flown once for every seed)." + (
                       f" With {few} seeds the seed level is resampled from {few} clusters only and its "
                       "interval is likely too narrow; read it as the trial-level spread of those models."
                       if (few := min((m.n_seeds for m in b.methods if m.n_seeds), default=5)) < 5 else "")),
                  ""]
    return "\n".join(lines)


def write_aggregates(run_dir: str | Path, records: pd.DataFrame, task: dict, *, n_boot: int = 2000,
                     seed: int = 0) -> dict[str, Path]:
    """``tables/aggregates.md``, ``tables/aggregates.json`` and one ``figures/profile-<block>.png``
    per training-set block of a run (atomic writes); returns the paths written."""
    run_dir = Path(run_dir)
    name = task.get("name", run_dir.name)
    aggs = [aggregate_block(b.records, b.reference, label=b.label, n_boot=n_boot, seed=seed)
            for b in training_blocks(records, task)]
    paths = {"aggregates.md": write_text(run_dir / "tables" / "aggregates.md",
                                         render_markdown(aggs, name, n_boot, seed)),
             "aggregates.json": write_json(run_dir / "tables" / "aggregates.json", to_dict(aggs, n_boot, seed))}
    for a in aggs:
        if a.profile is None or a.profile.empty:
            continue
        fn = f"profile-{slug(a.label) if a.label else 'tracking'}.png"
        paths[fn] = performance_profile_figure(
            a.profile, run_dir / "figures" / fn, logx=True,
            xlabel=f"τ (tracking RMSE / {a.yardstick} mean in the cell, log scale)",
            title=f"{name}{', ' + a.label + ' training' if a.label else ''}: performance profile")
    return paths


def aggregates_section(run_dir: str | Path) -> list[str]:
    """The run's aggregates section (``tables/aggregates.md``) as lines, or a line saying it is missing."""
    f = Path(run_dir) / "tables" / "aggregates.md"
    if f.is_file():
        return f.read_text().splitlines() + [""]
    return [f"*No aggregates in `{run_dir}`: run `ddbench report tables {run_dir}`.*", ""]


__all__ = ["aggregate_block", "aggregates_section", "flight_scores", "write_aggregates"]


def performance_profile_figure(df: pd.DataFrame, path: str | Path, *, title: str = "",
                               xlabel: str = "τ (error / reference mean error)", logx: bool = False) -> Path:
    """Step plot F(τ) per method from a long table (method, tau, fraction) of :func:`performance_profile`
    values (``ddbench.report.aggregates.aggregate_block`` builds it); PNG written atomically
    (matplotlib ``Figure``, no pyplot state, i.e. the Agg canvas). ``logx``: τ on a log axis (ratios
    spanning decades; τ ≤ 0 is then not drawn)."""
    missing = [c for c in PROFILE_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"performance profile table: missing column(s) {', '.join(missing)}")
    if df.empty:
        raise DataError("performance profile table: no rows to plot")

    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = fig.subplots()
    for m, g in df.groupby("method", sort=True):
        g = g.sort_values("tau")
        ax.step(g["tau"], g["fraction"], where="post", label=str(m))
    ax.axvline(1.0, color="k", lw=0.8, ls=":")
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel="fraction of runs with score ≤ τ", ylim=(0.0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
