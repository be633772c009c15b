""""Can this task tell models apart?" — the discrimination verdict computed for every table column.

For a column whose metric is an error (lower is better), with rows classified by the model they fly
(:func:`role`):

* gap  g = x̄_ref − x̄_oracle, with x̄_ref the best (lowest-mean) *non-learning* row — no model
  (``nominal``/``zero``), ``indi``, or a controller without a residual model (PID, L1) — and
  x̄_oracle the same-step ``oracle`` row: how much knowing the residual can buy over not learning it;
* verdict *discriminates* iff g exceeds the seed-to-seed CI — the widest 95 % CI (full width) of the
  two rows that define it, each from the two-level bootstrap over training seeds, then trials (when
  neither has one, e.g. deterministic references scored once, the widest CI of the column) — AND the
  oracle row is the best entry of the column (no row has a lower mean); otherwise *does not
  discriminate*, with the reason. If a learned model beats the oracle the column is *flagged* (a bug or
  a leak: no model can know more than the true residual) and does not discriminate;
* a tracking column whose rows' controllers the run's model-sensitivity ladder flagged
  model-insensitive (:mod:`ddbench.eval.ladder`) is not used to rank models: *does not discriminate*,
  with that reason;
* for information, position of each row r, (x̄_nominal − x̄_r) / (x̄_nominal − x̄_oracle) (0 = no model,
  1 = the oracle), and the best learned row tested against the ``indi`` and ``ridge`` rows with the
  table's paired test (:func:`ddbench.report.tables.paired_test`), Holm-corrected over the table.

Columns without an oracle row and a non-learning row with completed flights get *no verdict*.
A role flown in several variants (e.g. at two gain presets) is represented by its strongest row.
Nothing here is written by hand: the verdict follows from the cells of the table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ddbench.metrics.stats import cell_rng, holm
from ddbench.report.tables import paired_test

ALPHA = 0.05
#: closed-loop tracking metrics: the ones a ladder-flagged controller cannot rank models by (prediction
#: columns scored offline on held-out logs do not depend on the controller)
TRACKING_METRICS = ("rmse_m", "rmse_x", "rmse_y", "rmse_z", "max_error_m")
#: roles that learn nothing from data: the verdict's gap is measured from the best of them
NON_LEARNING = ("nominal", "indi", "baseline")
DISCRIMINATES, DOES_NOT, NO_VERDICT = "discriminates", "does not discriminate", "no verdict"


def is_error_metric(metric: str) -> bool:
    """Metrics the headroom applies to: errors of the residual or of the tracking (not time, effort, ETE)."""
    return metric in ("rmse_m", "rmse_x", "rmse_y", "rmse_z", "max_error_m", "pred_rmse_n", "mean_rmse_n",
                      "truth_rmse_n", "energy_score", "mmd") or metric.startswith(("crps_", "rmse_h", "es_h",
                                                                                    "pred_rmse_"))


def role(model_type: str | None) -> str:
    """What a row is for the verdict: nominal | oracle | indi | ridge | reference | learned | baseline."""
    m = (model_type or "").strip()
    if not m or m == "nan":
        return "baseline"                      # a controller without a residual model (PID, L1)
    if m in ("nominal", "zero"):
        return "nominal"
    if m in ("oracle", "indi", "ridge"):
        return m
    if m in ("mean", "oracle-delayed"):
        return "reference"                     # bounds that are not the verdict's: the delayed oracle
    return "learned"


@dataclass
class ColumnVerdict:
    column: str                      # column label (with its group)
    metric: str
    verdict: str
    reason: str
    headroom: float = float("nan")   # the gap: best non-learning row − oracle row
    widest_ci: float = float("nan")  # the wider 95 % CI of those two rows
    nominal: str | None = None       # the best non-learning row
    oracle: str | None = None
    best_learned: str | None = None
    flagged: bool = False            # a learned row beats the oracle (a bug or a leak)
    p_vs_indi: float = float("nan")  # Holm-adjusted
    p_vs_ridge: float = float("nan")
    positions: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _pick(rows: list[str], roles: dict[str, str], want: str, mean: dict[str, float],
          prefer_model: str | None = None, models: dict[str, str] | None = None) -> str | None:
    """The row that stands for reference role ``want``: its strongest variant (lowest mean), so that a
    table flying a reference twice (e.g. at the paper's and at tuned gains) is judged conservatively."""
    cand = [r for r in rows if roles.get(r) == want]
    if prefer_model and models:
        pref = [r for r in cand if models.get(r) == prefer_model]
        cand = pref or cand
    return min(cand, key=lambda r: mean[r]) if cand else None


def table_verdicts(table, insensitive: set[str] | frozenset[str] = frozenset()) -> list[ColumnVerdict]:
    """One :class:`ColumnVerdict` per error-metric column (:func:`is_error_metric`) of a
    :class:`~ddbench.report.tables.TableData`; ``insensitive``: controllers the run's ladder flagged."""
    roles = {r: role(table.models.get(r)) for r in table.rows}
    out: list[ColumnVerdict] = []
    tests: list[tuple[int, str, Any]] = []          # (verdict index, "indi"|"ridge", p)
    for col in table.columns:
        if col.better != "lower" or not is_error_metric(col.metric):
            continue
        label = f"{col.group}: {col.label}" if col.group else col.label
        present = [r for r in table.rows if (c := table.cells.get((r, col.key))) and c.n > 0 and np.isfinite(c.mean)]
        mean = {r: table.cells[(r, col.key)].mean for r in present}
        ref = min((r for r in present if roles[r] in NON_LEARNING), key=lambda r: mean[r], default=None)
        oracle = _pick(present, roles, "oracle", mean)
        v = ColumnVerdict(label, col.metric, NO_VERDICT, "", nominal=ref, oracle=oracle)
        out.append(v)
        if ref is None or oracle is None:
            v.reason = "no " + " and no ".join(n for n, r in (("non-learning row", ref), ("oracle row", oracle))
                                                if r is None) + " with completed flights: gap unknown"
            continue
        _describe(v, table, col, present, roles, mean, tests, len(out) - 1)
        _decide(v, table, col, present, roles, mean, insensitive)
    adj = holm([p for _, _, p in tests]) if tests else []
    for (i, ref, _), p in zip(tests, adj):
        setattr(out[i], f"p_vs_{ref}", float(p))
    return out


def _describe(v: ColumnVerdict, table, col, present, roles, mean, tests, index: int) -> None:
    """The informative parts: gap, widest CI, positions, best learned row and its paired tests."""

    cells = {r: table.cells[(r, col.key)] for r in present}
    v.headroom = mean[v.nominal] - mean[v.oracle]
    width = {r: cells[r].ci_high - cells[r].ci_low for r in present}
    own = [width[r] for r in (v.nominal, v.oracle) if np.isfinite(width[r])]
    # two deterministic rows scored once (prediction columns) have no interval of their own: then the
    # seed-to-seed scale is the widest interval of the column's other rows (the learned rows' retraining)
    rest = [w for w in width.values() if np.isfinite(w)]
    v.widest_ci = max(own) if own else (max(rest) if rest else float("nan"))
    nominal = _pick(present, roles, "nominal", mean, "nominal", table.models)
    room = mean[nominal] - mean[v.oracle] if nominal is not None else float("nan")
    if np.isfinite(room) and room != 0:
        v.positions = {r: float((mean[nominal] - mean[r]) / room) for r in present}
    learned = [r for r in present if roles[r] == "learned"]
    v.best_learned = min(learned, key=lambda r: mean[r]) if learned else None
    for name in ("indi", "ridge"):
        r_ref = _pick(present, roles, name, mean)
        if v.best_learned is None or r_ref is None:
            continue
        a, b = table.paired.get((v.best_learned, col.key)), table.paired.get((r_ref, col.key))
        if a is None or b is None:
            continue
        t = paired_test(a, b, table.seeded, table.n_boot, cell_rng(table.seed, v.best_learned, r_ref, col.key),
                        both_shared=v.best_learned in table.shared and r_ref in table.shared)
        tests.append((index, name, t.p if mean[v.best_learned] < mean[r_ref] else 1.0))


def _decide(v: ColumnVerdict, table, col, present, roles, mean, insensitive) -> None:
    """The verdict and its reason (module docstring)."""
    best = min(present, key=lambda r: mean[r])
    beaten_by = [r for r in present if roles[r] == "learned" and mean[r] < mean[v.oracle]]
    flagged_ctrl = sorted({table.controllers.get(r, "") for r in present} & set(insensitive)) \
        if col.metric in TRACKING_METRICS else []
    if beaten_by:
        v.flagged = True
        v.verdict = DOES_NOT
        v.reason = (f"FLAGGED: learned {', '.join(beaten_by)} beats the oracle {v.oracle} "
                    f"({mean[beaten_by[0]]:.4g} < {mean[v.oracle]:.4g}): a bug or a leak, not a result")
    elif flagged_ctrl:
        v.verdict = DOES_NOT
        v.reason = (f"controller(s) {', '.join(flagged_ctrl)} flagged model-insensitive by the ladder "
                    "(ladder.json): this column does not rank models")
    elif best != v.oracle:
        v.verdict = DOES_NOT
        v.reason = f"the oracle {v.oracle} is not the best entry: {best} has {mean[best]:.4g} < {mean[v.oracle]:.4g}"
    elif not np.isfinite(v.widest_ci):
        v.verdict, v.reason = DOES_NOT, "no confidence intervals (a single trial per cell)"
    elif not v.headroom > v.widest_ci:
        v.verdict = DOES_NOT
        v.reason = (f"gap {v.nominal} − oracle = {v.headroom:.4g} does not exceed the seed-to-seed CI "
                    f"{v.widest_ci:.4g}")
    else:
        v.verdict = DISCRIMINATES
        v.reason = (f"gap {v.nominal} − oracle = {v.headroom:.4g} > CI {v.widest_ci:.4g} and the oracle is "
                    "the best entry")


def _f(x: float, d: int = 4) -> str:
    if x is not None and np.isinf(x):
        return "∞"
    return f"{x:.{d}g}" if x is not None and np.isfinite(x) else "—"


def render_verdicts_markdown(table, verdicts: list[ColumnVerdict]) -> str:
    """The "Can this task tell models apart?" section for one table."""
    if not verdicts:
        return ""
    lines = [f"**Can this task tell models apart? ({table.title})**", "",
             "| column | verdict | best non-learning | gap to oracle | widest CI | best learned | p vs indi | "
             "p vs ridge | why |",
             "|---|---|---|---:|---:|---|---:|---:|---|"]
    for v in verdicts:
        lines.append(f"| {v.column} | **{v.verdict}** | {v.nominal or '—'} | {_f(v.headroom)} | {_f(v.widest_ci)} | "
                     f"{v.best_learned or '—'} | "
                     f"{_f(v.p_vs_indi, 3)} | {_f(v.p_vs_ridge, 3)} | {v.reason} |")
    rows = [r for r in table.rows if any(r in v.positions for v in verdicts)]
    if rows:
        lines += ["", "Position in the headroom (0 = the nominal-model row, 1 = the oracle row):", "",
                  "| method | " + " | ".join(v.column for v in verdicts) + " |",
                  "|---|" + "---:|" * len(verdicts)]
        for r in rows:
            lines.append(f"| {r} | " + " | ".join(_f(v.positions.get(r, float('nan')), 3) for v in verdicts) + " |")
    lines += ["", ("- Gap = mean(best non-learning row: no model, indi, or a controller without a model) − "
              "mean(same-step oracle row). Discriminates iff the gap exceeds the wider 95% CI of those two rows "
              "(two-level bootstrap over training seeds, then trials) and the oracle is the best entry; a learned "
              "row below the oracle is flagged (a bug or a leak); a controller the ladder flags model-insensitive "
              f"does not rank models. p vs indi / ridge (paired, Holm over the table, α = {ALPHA:g}) are "
              "information.")]
    roles = [role(table.models.get(r)) for r in table.rows]
    several = [x for x in ("nominal", "oracle", "indi", "ridge") if roles.count(x) > 1]
    if several:
        lines.append(f"- Flown in several variants here: {', '.join(several)}. Each role counts as its lowest-mean "
                     "row in the column (the strongest reference, so the verdict is the conservative one).")
    return "\n".join(lines) + "\n"
