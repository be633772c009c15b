"""Our reproduction beside the paper's published figures (Tables I–III, the horizon study).

``compare_results(RESULTS)`` reads what ``ddbench reproduce paper`` wrote — the table CSVs
(``*/tables/table-*.csv``), ``multimodality/multimodal/multimodality.json`` and
``hover-horizon/records.parquet`` — and the paper's numbers from ``paper_reference.toml``, and
writes Markdown: for every cell *ours (95% CI) | paper*, then the orderings the paper claims and
whether ours reproduce them.

An ordering "holds" when our means are in the paper's order; it holds *significantly* when, in
addition, the table's paired two-level bootstrap test against DM-AC (Holm-adjusted, ``p_holm`` in the
CSV) gives p < 0.05. Kendall's τ
compares the whole ranking of the methods in a column (1: same order, −1: reversed).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from ddbench.analysis.horizon import run_horizon_table
from ddbench.errors import UserError
from ddbench.report.aggregates import aggregates_section

REFERENCE = Path(__file__).with_name("paper_reference.toml")
ALPHA = 0.05


def paper_reference() -> dict[str, Any]:
    with open(REFERENCE, "rb") as fh:
        return tomllib.load(fh)


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise UserError(f"{path}: table not found (run `ddbench reproduce paper` first)")
    return pd.read_csv(path)


def _fmt(v: float, d: int = 3) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v:.{d}f}"


def _cell(row: pd.Series | None, d: int = 3) -> str:
    if row is None:
        return "—"
    s = _fmt(row["mean"], d)
    if np.isfinite(row.get("ci_low", np.nan)):
        s += f" [{_fmt(row['ci_low'], d)}, {_fmt(row['ci_high'], d)}]"
    if row.get("crashed", 0):
        s += f" ({int(row['crashed'])}/{int(row['total'])} crashed)"
    return s


def _ours_frame(df: pd.DataFrame, group_prefix: str, column_of) -> dict[tuple[str, str], pd.Series]:
    """(method, paper column) -> our CSV row, for rows whose group starts with ``group_prefix``."""
    out = {}
    for _, r in df[df["group"].astype(str).str.startswith(group_prefix)].iterrows():
        col = column_of(r)
        if col is not None:
            out[(r["method"], col)] = r
    return out


def _methods(ref: dict[str, Any]) -> list[str]:
    """The method rows of one reference table (every list-valued key but ``columns``)."""
    return [m for m in ref if isinstance(ref[m], list) and m != "columns"]


def _orderings(ref: dict[str, Any], ours: dict[tuple[str, str], pd.Series], reference_method: str = "DM-AC",
               worst: str | None = None) -> list[str]:
    """One line per column: the paper's best (and worst) method, ours, Kendall τ of the rankings."""
    lines = []
    methods = _methods(ref)
    for j, col in enumerate(ref["columns"]):
        paper = {m: ref[m][j] for m in methods}
        mine = {m: float(ours[(m, col)]["mean"]) for m in methods if (m, col) in ours}
        if len(mine) < 2:
            lines.append(f"- **{col}**: no data in our results.")
            continue
        p_best = min(paper, key=paper.get)
        o_best = min(mine, key=mine.get)
        common = [m for m in methods if m in mine]
        tau = stats.kendalltau([paper[m] for m in common], [mine[m] for m in common]).statistic
        txt = f"- **{col}**: paper best {p_best}, ours best {o_best}"
        if p_best == o_best == reference_method:
            others = [m for m in common if m != reference_method]
            ps = [ours[(m, col)].get("p_holm", np.nan) for m in others]
            sig = all(np.isfinite(p) and p < ALPHA for p in ps)
            txt += " — **holds**" + (" (p < 0.05 against every other method)" if sig else
                                     " (not significant against all: p = " +
                                     ", ".join(f"{m} {_fmt(p, 3)}" for m, p in zip(others, ps)) + ")")
        elif p_best == o_best:
            txt += " — holds"
        else:
            gap = mine[p_best] / mine[o_best] - 1.0
            txt += f" — **does not hold** ({p_best} is {100 * gap:.0f}% above {o_best} in ours)"
        if worst is not None:
            o_worst = max(mine, key=mine.get)
            txt += f"; worst: paper {max(paper, key=paper.get)}, ours {o_worst}"
        txt += f"; Kendall τ of the rankings {tau:+.2f}."
        lines.append(txt)
    return lines


def _side_by_side(ref: dict[str, Any], ours: dict[tuple[str, str], pd.Series], title: str, d: int) -> list[str]:
    methods = _methods(ref)
    head = "| Method | " + " | ".join(f"{c}: ours [95% CI] | {c}: paper" for c in ref["columns"]) + " |"
    lines = [f"**{title}** ({ref['unit']})", "", head, "|---|" + "---:|---:|" * len(ref["columns"])]
    for m in methods:
        cells = []
        for j, c in enumerate(ref["columns"]):
            cells += [_cell(ours.get((m, c)), d), _fmt(ref[m][j], 3)]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines + [""]


def _letter(r: pd.Series) -> str | None:
    for s in (str(r["column"]), str(r["group"]).rsplit(": ", 1)[-1]):
        if s in ("A", "B", "C", "D"):
            return s
    return None


#: the scenario of paper-adaptation's cells that stand for the paper's flights (its other windless
#: scenario, `multimodal`, is the named stress cell: no paper column)
PAPER_SCENARIO = "multimodal-feasible"


def _table2_column(r: pd.Series) -> str | None:
    """The paper's column of one Table II CSV row: ``"0.4 kg, 0.35 m/s"`` or ``"wind"``; the group holds
    the scenario after a comma when the windless cells use several (then only PAPER_SCENARIO maps)."""
    g, c = str(r["group"]), str(r["column"])
    if g.startswith("External wind"):
        return "wind"
    if g.startswith("Payload = "):
        kg, _, scen = g.removeprefix("Payload = ").partition(", ")
        if scen.strip() not in ("", PAPER_SCENARIO):
            return None
        return f"{kg.strip()}, {c.removeprefix('v = ').strip()}"
    return None


def compare_table1(results: Path, ref: dict[str, Any]) -> list[str]:
    df = _read_csv(results / "paper-sim" / "tables" / "table-I.csv")
    out = ["### Table I — unseen complex trajectories (simulation)", ""]
    for part, prefix, title, d in (("prediction", "Model prediction error", "Model prediction error", 3),
                                   ("tracking", "Trajectory tracking error", "Trajectory tracking error", 4)):
        ours = _ours_frame(df, prefix, _letter)
        out += _side_by_side(ref["table-I"][part], ours, title, d)
        out += [f"Orderings ({part}):", ""] + _orderings(ref["table-I"][part], ours) + [""]
    return out + verdict_section(results / "paper-sim") + aggregates_section(results / "paper-sim")


def verdict_section(run_dir: Path) -> list[str]:
    """The run's "Can this task tell models apart?" section (``tables/verdict.md``, written by
    ``report tables``), or a line saying it is missing."""
    f = run_dir / "tables" / "verdict.md"
    if f.is_file():
        return f.read_text().splitlines() + [""]
    return [f"*No discrimination verdict in `{run_dir}`: its records predate the reference rows "
            f"(Nominal-, INDI-, Ridge-, Oracle-AC); rerun the task to get one.*", ""]


def _paper_method(method: str, names: list[str]) -> str:
    """Our row name as the paper's: a block's suffixed row ("DM-AC in-dist") as its paper method ("DM-AC")."""
    for n in names:
        if method.startswith(n + " "):
            return n
    return method


def compare_table2(results: Path, ref: dict[str, Any]) -> list[str]:
    """Table II beside the paper: the first block (``table-II.csv``, the nominal training set, the
    paper's set-up), then each further training-set block (``table-II-<label>.csv``, e.g. in-dist)."""
    tables = results / "paper-adaptation" / "tables"
    ref2 = ref["table-II"]["tracking"]
    out = []
    others = sorted(tables.glob("table-II-*.csv"))
    task = results / "paper-adaptation" / "task.json"
    first = (json.loads(task.read_text()).get("training") or {}).get("label") or "" if others and task.is_file() else ""
    for path in [tables / "table-II.csv", *others]:
        df = _read_csv(path)
        ours = {}
        for _, r in df.iterrows():
            col = _table2_column(r)
            if col is not None:
                ours[(_paper_method(str(r["method"]), _methods(ref2)), col)] = r
        block = path.stem.removeprefix("table-II").lstrip("-") or first
        which = f" ({block} training)" if block else ""
        out += [f"### Table II{which} — payload, speed and wind (paper: real flights; ours: `{PAPER_SCENARIO}`)", ""]
        out += _side_by_side(ref2, ours, "Tracking RMSE", 3)
        out += ["Orderings:", ""] + _orderings(ref2, ours, worst="L1") + [""]
    return out + verdict_section(results / "paper-adaptation") + aggregates_section(results / "paper-adaptation")


def compare_table3(results: Path, ref: dict[str, Any]) -> list[str]:
    out = ["### Table III — combined p-values of Hartigan's dip test", ""]
    ref3 = ref["table-III"]
    rows = []
    for scen in ("multimodal", "nominal"):
        p = results / "multimodality" / scen / "multimodality.json"
        if not p.is_file():
            continue
        summ = json.loads(p.read_text())["summary"]
        for method in ("Fisher", "Stouffer", "Tippett"):
            ours = summ.get(f"detrended/{method}", {})
            rows.append(f"| {scen} | {method} | " + " | ".join(
                f"{_p(ours.get(a))} | {f'{ref3[method][i]:.4f}' if scen == 'multimodal' else '—'}"
                for i, a in enumerate(ref3["axes"])) + " |")
    if not rows:
        return out + ["No multimodality results found.", ""]
    head = "| Scenario | Method | " + " | ".join(f"{a}: ours | {a}: paper" for a in ref3["axes"]) + " |"
    out += [head, "|---|---|" + "---:|---:|" * len(ref3["axes"])] + rows + [""]
    out += ["Ours: detrended residual segments (see `multimodality/*/multimodality.md`); the paper's are real "
            "flights, compared here with our `multimodal` scenario; `nominal` is the control (no multimodal "
            "disturbance), where the test should not reject.", ""]
    return out


def _p(v) -> str:
    if v is None or not np.isfinite(v):
        return "—"
    return f"{v:.4f}" if v >= 1e-4 else f"{v:.0e}"


def compare_horizon(results: Path, ref: dict[str, Any]) -> list[str]:
    p = results / "hover-horizon" / "records.parquet"
    out = ["### Fig. 12 — predictions used per diffusion sample (hover 60 s)", ""]
    if not p.is_file():
        return out + ["No horizon results found.", ""]

    t, method = run_horizon_table(p.parent)
    t = t.set_index("n_reuse")
    out += [f"Ours: the `{method}` rows of `hover-horizon/records.parquet`, every training seed's trials pooled.", ""]
    refh = dict(zip(ref["horizon"]["n"], ref["horizon"]["crash_rate"]))
    out += ["| n | RMS error (m), ours | crash rate, ours [95% CI] | crash rate, paper | ETE, ours |",
            "|---:|---:|---:|---:|---:|"]
    for n, r in t.iterrows():
        out.append(f"| {n} | {_fmt(r['rmse_m_mean'], 4)} ± {_fmt(r['rmse_m_pm'], 4)} | "
                   f"{100 * r['crash_rate']:.0f}% [{100 * r['crash_ci_lo']:.0f}%, {100 * r['crash_ci_hi']:.0f}%] | "
                   f"{100 * refh[n]:.0f}% | {_fmt(r['ete_mean'], 3)} |" if n in refh else
                   f"| {n} | {_fmt(r['rmse_m_mean'], 4)} | {100 * r['crash_rate']:.0f}% | — | {_fmt(r['ete_mean'], 3)} |")
    return out + [""]


def compare_results(results: str | Path) -> str:
    """The whole comparison as Markdown (Tables I, II, III and the horizon study)."""
    results = Path(results)
    ref = paper_reference()
    parts = ["## Our reproduction beside the paper", "",
             "Cells: ours as in the run's table CSV (with training seeds: the mean of the per-seed trial means "
             "and its 95% two-level bootstrap CI, seeds then trials; without: the mean over trials and its 95% "
             "bootstrap CI); the paper's published value. Orderings: see `ddbench/report/compare.py`.", ""]
    parts += compare_table1(results, ref)
    parts += compare_table2(results, ref)
    parts += compare_table3(results, ref)
    parts += compare_horizon(results, ref)
    return "\n".join(parts) + "\n"
