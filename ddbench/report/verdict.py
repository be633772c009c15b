""""Can this task tell models apart?" — the discrimination verdict computed for every table column.

For a column whose metric is an error (lower is better), with rows classified by the model they fly
(:func:`role`):

* headroom  h = x̄_nominal − x̄_oracle: how much a model could improve on "knows nothing" (the row
  flying the ``nominal`` model, else ``zero``) up to "knows the true residual" (``oracle``); a role
  flown in several variants (e.g. at the paper's and at tuned gains) is represented by its strongest
  row, the lowest mean, here and for the references below, so the verdict is the conservative one;
* position of each row r, (x̄_nominal − x̄_r) / h: 0 = no better than no model, 1 = as good as the oracle;
* the best learned row (lowest mean among rows whose model is not a reference) is tested against the
  ``indi`` and ``ridge`` rows with the table's paired test (:func:`ddbench.report.tables.paired_test`:
  the two-level bootstrap over training seeds, then trials, paired by (seed, trial)); the p-values of
  every column's two tests are Holm-corrected together (one family per table);
* verdict *discriminates* iff the records hold at least two training seeds (with one, nothing is known
  of how much the ranking moves when the models are retrained), h ≥ 10 × the widest 95 % CI (full
  width) in the column, AND the best learned row has a lower mean than both references with
  Holm-adjusted p < 0.05 against each; otherwise *does not discriminate*, with the reason. Columns
  without a nominal and an oracle row with completed flights get *no verdict* (headroom unknown).

Nothing here is written by hand: the verdict follows from the cells of the table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ddbench.report.protocol import cell_rng, holm

#: headroom must be at least this many times the widest CI width in the column
HEADROOM_OVER_CI = 10.0
ALPHA = 0.05
DISCRIMINATES, DOES_NOT, NO_VERDICT = "discriminates", "does not discriminate", "no verdict"


def is_error_metric(metric: str) -> bool:
    """Metrics the headroom applies to: errors of the residual or of the tracking (not time, effort, ETE)."""
    return metric in ("rmse_m", "rmse_x", "rmse_y", "rmse_z", "max_error_m", "pred_rmse_n", "mean_rmse_n",
                      "truth_rmse_n", "energy_score", "mmd") or metric.startswith(("crps_", "rmse_h", "es_h"))


def role(model_type: str | None) -> str:
    """What a row is for the verdict: nominal | oracle | indi | ridge | reference | learned | baseline."""
    m = (model_type or "").strip()
    if not m or m == "nan":
        return "baseline"                      # a controller without a residual model (PID, L1)
    if m in ("nominal", "zero"):
        return "nominal"
    if m in ("oracle", "indi", "ridge"):
        return m
    if m == "mean":
        return "reference"
    return "learned"


@dataclass
class ColumnVerdict:
    column: str                      # column label (with its group)
    metric: str
    verdict: str
    reason: str
    headroom: float = float("nan")
    widest_ci: float = float("nan")
    nominal: str | None = None
    oracle: str | None = None
    best_learned: str | None = None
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


def table_verdicts(table) -> list[ColumnVerdict]:
    """One :class:`ColumnVerdict` per error-metric column (:func:`is_error_metric`) of a
    :class:`~ddbench.report.tables.TableData`."""
    from ddbench.report.tables import paired_test

    roles = {r: role(table.models.get(r)) for r in table.rows}
    out: list[ColumnVerdict] = []
    key_of: dict[str, str] = {}
    tests: list[tuple[int, str, Any]] = []          # (verdict index, "indi"|"ridge", PairedTest)
    for col in table.columns:
        if col.better != "lower" or not is_error_metric(col.metric):
            continue
        label = f"{col.group}: {col.label}" if col.group else col.label
        present = [r for r in table.rows if (c := table.cells.get((r, col.key))) and c.n > 0 and np.isfinite(c.mean)]
        mean = {r: table.cells[(r, col.key)].mean for r in present}
        nominal = _pick(present, roles, "nominal", mean, "nominal", table.models)
        # a nominal-model row that completed no flight (it crashed in every trial) is worse than any
        # completed flight: the headroom is unbounded
        crashed_nominal = None
        if nominal is None:
            cands = [r for r in table.rows if roles.get(r) == "nominal" and (c := table.cells.get((r, col.key)))
                     and c.n == 0 and c.crashed > 0]
            crashed_nominal = cands[0] if cands else None
        oracle = _pick(present, roles, "oracle", mean)
        v = ColumnVerdict(label, col.metric, NO_VERDICT, "", nominal=nominal or crashed_nominal, oracle=oracle)
        key_of[label] = col.key
        out.append(v)
        if (nominal or crashed_nominal) is None or oracle is None:
            v.reason = "no " + " and no ".join(n for n, r in (("nominal-model row", nominal or crashed_nominal),
                                                              ("oracle row", oracle)) if r is None) \
                + " with completed flights: headroom unknown"
            continue
        v.headroom = float("inf") if crashed_nominal is not None else mean[nominal] - mean[oracle]
        widths = [table.cells[(r, col.key)].ci_high - table.cells[(r, col.key)].ci_low for r in present]
        widths = [w for w in widths if np.isfinite(w)]
        v.widest_ci = max(widths) if widths else float("nan")
        if np.isfinite(v.headroom) and v.headroom != 0:
            v.positions = {r: float((mean[nominal] - mean[r]) / v.headroom) for r in present}
        elif np.isinf(v.headroom):
            v.positions = {}                 # no finite scale: positions are undefined
        learned = [r for r in present if roles[r] == "learned"]
        v.best_learned = min(learned, key=lambda r: mean[r]) if learned else None
        for ref in ("indi", "ridge"):
            r_ref = _pick(present, roles, ref, mean)
            if v.best_learned is None or r_ref is None:
                continue
            a, b = table.paired.get((v.best_learned, col.key)), table.paired.get((r_ref, col.key))
            if a is None or b is None:
                continue
            t = paired_test(a, b, table.seeded, table.n_boot, cell_rng(table.seed, v.best_learned, r_ref, col.key),
                            both_shared=v.best_learned in table.shared and r_ref in table.shared)
            better = mean[v.best_learned] < mean[r_ref]
            tests.append((len(out) - 1, ref, t.p if better else 1.0))
    adj = holm([p for _, _, p in tests]) if tests else []
    for (i, ref, _), p in zip(tests, adj):
        setattr(out[i], f"p_vs_{ref}", float(p))
    for v in out:
        if v.reason:                         # no verdict: the headroom is unknown
            continue
        if not (v.headroom > 0):
            v.verdict, v.reason = DOES_NOT, f"no headroom: nominal {v.headroom:+.4g} from the oracle"
        elif not np.isfinite(v.widest_ci):
            v.verdict, v.reason = DOES_NOT, "no confidence intervals (a single trial per cell)"
        elif v.headroom < HEADROOM_OVER_CI * v.widest_ci:
            v.verdict = DOES_NOT
            v.reason = f"headroom {v.headroom:.4g} < {HEADROOM_OVER_CI:g} × widest CI {v.widest_ci:.4g}"
        elif v.best_learned is None:
            v.verdict, v.reason = DOES_NOT, "no learned model in the column"
        elif table.cells[(v.best_learned, key_of[v.column])].n_seeds < 2:
            v.verdict = DOES_NOT
            v.reason = (f"{v.best_learned} has one training seed: the variance of retraining is unknown "
                        "(set train_seeds)")
        else:
            missing = [n for n in ("indi", "ridge") if not np.isfinite(getattr(v, f"p_vs_{n}"))]
            weak = [f"{n} (p={getattr(v, f'p_vs_{n}'):.3g})" for n in ("indi", "ridge")
                    if np.isfinite(getattr(v, f"p_vs_{n}")) and getattr(v, f"p_vs_{n}") >= ALPHA]
            if missing:
                v.verdict, v.reason = DOES_NOT, f"no {' / '.join(missing)} reference row to test against"
            elif weak:
                v.verdict = DOES_NOT
                v.reason = f"best learned {v.best_learned} not significantly better than {' and '.join(weak)}"
            else:
                v.verdict = DISCRIMINATES
                room = ("unbounded headroom (the nominal-model row crashed in every trial)" if np.isinf(v.headroom)
                        else f"headroom {v.headroom:.4g} ≥ {HEADROOM_OVER_CI:g} × CI {v.widest_ci:.4g}")
                v.reason = f"{room}; {v.best_learned} beats indi (p={v.p_vs_indi:.3g}) and ridge (p={v.p_vs_ridge:.3g})"
    return out


def _f(x: float, d: int = 4) -> str:
    if x is not None and np.isinf(x):
        return "∞"
    return f"{x:.{d}g}" if x is not None and np.isfinite(x) else "—"


def render_verdicts_markdown(table, verdicts: list[ColumnVerdict]) -> str:
    """The "Can this task tell models apart?" section for one table."""
    if not verdicts:
        return ""
    lines = [f"**Can this task tell models apart? ({table.title})**", "",
             "| column | verdict | headroom | widest CI | best learned | p vs indi | p vs ridge | why |",
             "|---|---|---:|---:|---|---:|---:|---|"]
    for v in verdicts:
        lines.append(f"| {v.column} | **{v.verdict}** | {_f(v.headroom)} | {_f(v.widest_ci)} | {v.best_learned or '—'} | "
                     f"{_f(v.p_vs_indi, 3)} | {_f(v.p_vs_ridge, 3)} | {v.reason} |")
    rows = [r for r in table.rows if any(r in v.positions for v in verdicts)]
    if rows:
        lines += ["", "Position in the headroom (0 = the nominal-model row, 1 = the oracle row):", "",
                  "| method | " + " | ".join(v.column for v in verdicts) + " |",
                  "|---|" + "---:|" * len(verdicts)]
        for r in rows:
            lines.append(f"| {r} | " + " | ".join(_f(v.positions.get(r, float('nan')), 3) for v in verdicts) + " |")
    lines += ["", (f"- Headroom = mean(nominal-model row) − mean(oracle row). Discriminates iff headroom ≥ "
              f"{HEADROOM_OVER_CI:g} × the widest 95% CI in the column and the best learned model is lower than "
              f"both the indi and the ridge rows with Holm-corrected p < {ALPHA:g} (paired two-level "
              f"bootstrap over training seeds and trials; one Holm family per table), with at least two "
              f"training seeds.")]
    roles = [role(table.models.get(r)) for r in table.rows]
    several = [x for x in ("nominal", "oracle", "indi", "ridge") if roles.count(x) > 1]
    if several:
        lines.append(f"- Flown in several variants here: {', '.join(several)}. Each role counts as its lowest-mean "
                     "row in the column (the strongest reference, so the verdict is the conservative one).")
    return "\n".join(lines) + "\n"
