"""``ddbench report html``: one self-contained HTML page of a run directory.

The page holds every table of the run (the same :class:`~ddbench.report.tables.TableData` that
``report tables`` renders as Markdown, cell texts from :func:`~ddbench.report.tables.format_cells`),
each with its discrimination verdict (:func:`~ddbench.report.verdict.table_verdicts`), sortable by
any column (click a header); a drill-down per cell (click it) drawn from the flight saved for it under
``RUN/flights/`` (3-D path against the reference, position error over time, the residual H against
the model's Ĥ, the commands); the model-sensitivity ladder (``RUN/ladder.csv``) and the sim-to-real
comparison (``RUN/sim-to-real.json``, what ``ddbench check sim-to-real --out RUN`` writes) when the run
has them; and the run's provenance.

Self-contained: plotly.js (``plotly.offline.get_plotlyjs()``, embedded once) and each flight's trace
are stored gzip-compressed and base64-encoded in the page and unpacked by the browser
(``DecompressionStream``: Chromium 80+, Firefox 113+, Safari 16.4+), so the page needs no network and
stays under :data:`MAX_BYTES` (plotly.js alone is 4.8 MB uncompressed). Traces are downsampled to at
most :data:`MAX_POINTS` points; flights beyond the size budget are listed as not embedded.
"""

from __future__ import annotations

import base64
import gzip
import html
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ddbench.analysis.sim_to_real import JSON_NAME
from ddbench.data.features import motor_columns
from ddbench.data.flightlog import FlightLog
from ddbench.errors import DataError, UserError
from ddbench.eval.ladder import insensitive_controllers, load_ladder, summarise
from ddbench.eval.matrix import flight_replicate
from ddbench.io import atomic_path, strict_json
from ddbench.metrics.errors import rms
from ddbench.report.tables import TableData, build_tables, format_cells, load_run
from ddbench.report.verdict import (
    DISCRIMINATES,
    DOES_NOT,
    ColumnVerdict,
    render_verdicts_markdown,
    table_verdicts,
)

#: the page's size cap (bytes); the flights embedded are cut to fit
MAX_BYTES = 5_000_000
#: points per embedded trace (uniformly spaced rows of the 30 Hz log, first and last kept)
MAX_POINTS = 200
_STEM = re.compile(r"^(?P<cell>.+)_t(?P<trial>\d+)$")


# ---- flights ------------------------------------------------------------------------------------
def stored_flights(run_dir: Path) -> dict[str, list[str]]:
    """``cell_id`` -> the stems of its saved flights under ``run_dir/flights`` (first replicate first)."""
    out: dict[str, list[str]] = {}
    folder = run_dir / "flights"
    if not folder.is_dir():
        return out
    for f in sorted(folder.glob("*.parquet"), key=lambda f: (flight_replicate(f.stem), f.stem)):
        m = _STEM.match(f.stem)
        if m and not f.name.startswith("."):
            out.setdefault(m["cell"], []).append(f.stem)
    return out


def _round(a: np.ndarray, decimals: int) -> list:
    """Values rounded to ``decimals`` as a JSON-ready list (NaN and ±inf -> None)."""
    a = np.round(np.asarray(a, dtype=float).ravel(), decimals)
    return [float(x) if np.isfinite(x) else None for x in a]


def _vec(log: FlightLog, name: str, idx: np.ndarray, decimals: int = 4) -> list | None:
    """Components x, y, z of vector ``name`` at rows ``idx`` (None when not logged or all NaN)."""
    if not log.has(name):
        return None
    v = log.vec(name)[idx]
    if not np.isfinite(v).any():
        return None
    return [_round(v[:, i], decimals) for i in range(3)]


def flight_trace(log: FlightLog, max_points: int = MAX_POINTS) -> dict[str, Any]:
    """The drill-down data of one flight, downsampled to ``max_points`` rows: time, flown (true when
    logged) and reference position, position error, the true residual (``H_oracle`` = u − m̄·p̈_true
    when logged, else H of paper eq. 3 from the estimated p̈) and the model's Ĥ, the commands
    (per-motor when logged, else the collective thrust T = ‖u‖ and the desired force u_cmd), and its
    metadata."""
    n = len(log)
    idx = np.unique(np.linspace(0, n - 1, min(n, max_points)).round().astype(int))
    pos = "true_p" if log.has("true_p") else "p"
    res = "H_oracle" if log.has("H_oracle") else "H"
    full_e = np.linalg.norm(log.vec(pos) - log.vec("ref_p"), axis=1)
    motors = motor_columns(log)
    cmd: dict[str, Any]
    if motors:
        cmd = {"motors": {c: _round(log.df[c].to_numpy(dtype=float)[idx], 3) for c in motors}}
    else:
        cmd = {"T": _round(np.linalg.norm(log.vec("u"), axis=1)[idx], 2),
               "u_cmd": _vec(log, "u_cmd", idx, 2)}
    meta = {k: log.meta.get(k) for k in ("method", "trajectory", "speed", "payload", "wind", "scenario",
                                         "controller", "model", "seed", "trial", "crashed", "crash_time")}
    meta["sim"] = log.meta.get("sim")
    meta = strict_json(meta)
    return {"t": _round(log.t[idx], 2), "p": _vec(log, pos, idx, 3), "ref": _vec(log, "ref_p", idx, 3),
            "e": _round(full_e[idx], 4), "rms_e": strict_json(rms(full_e)), "pos": pos,
            "H": _vec(log, res, idx, 2), "H_source": res, "h_hat": _vec(log, "h_hat", idx, 2), **cmd, "meta": meta}




def _dumps(obj: Any) -> str:
    """Compact strict JSON of :func:`_clean` ``(obj)``."""
    return json.dumps(strict_json(obj), separators=(",", ":"), allow_nan=False)


def _pack(obj: Any) -> str:
    """gzip + base64 of the compact JSON of ``obj``, already clean (:func:`_clean`; unpacked in the page
    by ``gunzip``)."""
    raw = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    return base64.b64encode(gzip.compress(raw, 6, mtime=0)).decode("ascii")


def embed_flights(run_dir: Path, stems: Sequence[str], budget: int) -> dict[str, str]:
    """stem -> packed :func:`flight_trace`, in the order of ``stems``, while the packed total stays
    within ``budget`` bytes (later stems are left out; a flight that cannot be read is skipped)."""
    out, used = {}, 0
    for stem in dict.fromkeys(stems):
        try:
            trace = flight_trace(FlightLog.load(run_dir / "flights" / f"{stem}.parquet"))
        except DataError:
            continue
        if re.search(r"-s\d+_t\d+$", stem):              # flown once per training seed: say which
            trace["meta"]["train_seed"] = flight_replicate(stem)[0]
        packed = _pack(trace)
        cost = len(packed) + len(_dumps(stem)) + 2        # the entry in the page's JSON: "stem":"…",
        if used + cost > budget:
            break
        out[stem], used = packed, used + cost
    return out


# ---- tables -------------------------------------------------------------------------------------
def _e(s: Any) -> str:
    """``s`` as HTML text (quotes escaped too, for attributes)."""
    return html.escape(str(s), quote=True)


def _num(x: float) -> str:
    """A ``data-sort`` number: the float's repr, "" for None / NaN / ±inf (sorted last)."""
    return "" if x is None or not np.isfinite(x) else repr(float(x))


def _verdict_badge(v: ColumnVerdict | None) -> str:
    """The column header's verdict mark (✓ discriminates, ✗ does not, – no verdict), reason as tooltip."""
    if v is None:
        return ""
    cls, sym = {DISCRIMINATES: ("ok", "✓"), DOES_NOT: ("no", "✗")}.get(v.verdict, ("none", "–"))
    return f' <span class="badge {cls}" title="{_e(v.verdict + ": " + v.reason)}">{sym}</span>'


def _header_html(table: TableData, verdicts: dict[str, ColumnVerdict]) -> str:
    """The ``<thead>``: a row of column groups when there are any, then the sortable labels."""
    rows = []
    if any(c.group for c in table.columns):
        runs, cells = [], ["<th></th>"]
        for c in table.columns:
            if runs and runs[-1][0] == c.group:
                runs[-1][1] += 1
            else:
                runs.append([c.group, 1])
        cells += [f'<th colspan="{n}" class="group">{_e(g)}</th>' for g, n in runs]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    heads = [f'<th class="sort" title="click to sort">{_e(table.row_header)}</th>']
    for c in table.columns:
        label = f"{c.group}: {c.label}" if c.group else c.label
        unit = f" ({c.unit})" if c.unit else ""
        heads.append(f'<th class="sort" title="{_e(label + unit)}: click to sort">{_e(c.label)}'
                     f"{_verdict_badge(verdicts.get(label))}</th>")
    rows.append("<tr>" + "".join(heads) + "</tr>")
    return "<thead>" + "".join(rows) + "</thead>"


def _cell_html(table: TableData, row: str, col, text: tuple[str, list[str]], flights: list[str]) -> str:
    """One ``<td>``: the Markdown cell's text (bold when best, flags below), ``data-sort`` = the mean,
    the exact interval as a tooltip, and the stems of the cell's stored flights for the drill-down."""
    cell = table.cells.get((row, col.key))
    main, extras = text
    cls = ["cell"]
    if cell is not None:
        cls += [n for n, on in (("best", cell.best), ("crashed", cell.crashed), ("failed", cell.failed),
                                ("infeasible", cell.infeasible), ("n1", cell.n == 1),
                                ("signif", np.isfinite(cell.p_holm) and cell.p_holm < 0.05)) if on]
    sort = _num(cell.mean) if cell is not None and cell.n > 0 else ""
    tip = "" if cell is None else (f"mean {cell.mean:.6g}, 95% CI [{cell.ci_low:.6g}, {cell.ci_high:.6g}], "
                                   f"n={cell.n} of {cell.total}" + (f", p={cell.p:.3g}, Holm p={cell.p_holm:.3g}"
                                                                    if np.isfinite(cell.p) else ""))
    body = f"<b>{_e(main)}</b>" if cell is not None and cell.best else _e(main)
    if extras:
        body += f'<span class="flags">{_e("; ".join(extras))}</span>'
    label = f"{col.group}: {col.label}" if col.group else col.label
    return (f'<td class="{" ".join(cls)}" data-sort="{sort}" data-row="{_e(row)}" data-col="{_e(label)}" '
            f'data-flights="{_e(" ".join(flights))}" title="{_e(tip)}">{body}</td>')


def table_html(table: TableData, verdicts: list[ColumnVerdict], flights: dict[str, list[str]], tid: str) -> str:
    """One table as an HTML section: title, sortable table, footnotes and its verdict block."""
    by_col = {v.column: v for v in verdicts}
    text = format_cells(table)
    body = []
    for r in table.rows:
        tds = [f'<th scope="row" data-sort="{_e(r)}">{_e(r)}</th>']
        for c in table.columns:
            stems = [s for cid in table.cell_ids.get((r, c.key), []) for s in flights.get(cid, [])]
            tds.append(_cell_html(table, r, c, text[(r, c.key)], stems))
        body.append("<tr>" + "".join(tds) + "</tr>")
    notes = "".join(f"<li>{_e(n)}</li>" for n in table.footnotes)
    return (f'<section class="tbl" id="{tid}"><h2>{_e(table.title)}</h2>'
            f'<table class="sortable" data-name="{_e(table.name)}">{_header_html(table, by_col)}'
            f'<tbody>{"".join(body)}</tbody></table><ul class="notes">{notes}</ul>'
            f"{verdict_html(table, verdicts)}</section>")


def _md_inline(text: str) -> str:
    """Escaped ``text`` with Markdown ``**bold**`` as ``<b>``."""
    return re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", _e(text))


def _md_cells(line: str) -> list[str]:
    """The cells of a Markdown pipe-table row (``\\|`` is a literal bar)."""
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def markdown_html(md: str) -> str:
    """HTML of the Markdown that the report modules write (pipe tables, ``- `` bullets, paragraphs):
    tables become sortable, numbers sort numerically."""
    out, table, bullets = [], [], []

    def flush():            # the pending table / bullet list as HTML
        if table:
            head = "".join(f'<th class="sort">{_md_inline(c)}</th>' for c in _md_cells(table[0]))
            rows = "".join("<tr>" + "".join(f'<td data-sort="{_e(_sort_text(c))}">{_md_inline(c)}</td>'
                                            for c in _md_cells(r)) + "</tr>" for r in table[2:])
            out.append(f'<table class="sortable"><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>')
            table.clear()
        if bullets:
            out.append('<ul class="notes">' + "".join(f"<li>{_md_inline(b)}</li>" for b in bullets) + "</ul>")
            bullets.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            table.append(line)
        elif line.startswith("- "):
            bullets.append(line[2:])
        else:
            flush()
            if line.strip():
                out.append(f"<p>{_md_inline(line)}</p>")
    flush()
    return "".join(out)


def _sort_text(cell: str) -> str:
    """The sort key of a Markdown cell: its leading number when it has one, else its text."""
    m = re.match(r"^\**\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)", cell)
    return m[1] if m else ("" if cell.strip("* ") in ("—", "-", "") else cell.replace("*", ""))


def verdict_html(table: TableData, verdicts: list[ColumnVerdict]) -> str:
    """The "Can this task tell models apart?" block of a table: the Markdown of ``tables/verdict.md``
    (:func:`~ddbench.report.verdict.render_verdicts_markdown`) as HTML."""
    if not verdicts:
        return '<p class="verdict none">No verdict: the table has no error-metric column.</p>'
    return (f'<details class="verdict" open><summary>Can this task tell models apart?</summary>'
            f"{markdown_html(render_verdicts_markdown(table, verdicts))}</details>")


# ---- optional sections ----------------------------------------------------------------------------
def frame_html(df: pd.DataFrame, max_rows: int = 500) -> str:
    """A sortable HTML table of a DataFrame (first ``max_rows`` rows)."""
    head = "".join(f'<th class="sort">{_e(c)}</th>' for c in df.columns)
    rows = []
    for _, r in df.head(max_rows).iterrows():
        tds = []
        for v in r:
            num = isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
            sort = _num(float(v)) if num else _e(v)
            tds.append(f'<td data-sort="{sort}">{_e(f"{v:.6g}" if num and isinstance(v, float) else v)}</td>')
        rows.append("<tr>" + "".join(tds) + "</tr>")
    more = f"<p>{len(df) - max_rows} more rows not shown.</p>" if len(df) > max_rows else ""
    return f'<table class="sortable"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>{more}'


def ladder_figure(summary: dict[str, dict[str, Any]]) -> dict:
    """A plotly figure (JSON dict) of the sensitivity ladder: tracking RMSE against in-flight prediction
    RMSE per rung, one line per controller (as ``ladder.png`` of :mod:`ddbench.eval.ladder`)."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for ctrl, s in summary.items():
        fig.add_trace(go.Scatter(x=s["pred_rmse_n"], y=s["rmse_m"], text=s["rungs"], mode="lines+markers",
                                 hovertemplate="%{text}: %{x:.3f} N, %{y:.4f} m",
                                 name=f"{ctrl}: τ = {s['tau']:.2f} ({s['verdict']})"))
    fig.update_layout(title="Model-sensitivity ladder (degraded same-step oracle)", height=420,
                      xaxis_title="in-flight prediction RMSE vs true residual (N)", yaxis_title="tracking RMSE (m)",
                      margin={"l": 60, "r": 20, "t": 50, "b": 50})
    return fig.to_plotly_json()


def ladder_section(run_dir: Path) -> tuple[str, dict | None]:
    """(HTML, figure) of the run's sensitivity ladder: the per-controller summaries of ``ladder.json``
    (:func:`ddbench.eval.ladder.load_ladder`), else :func:`ddbench.eval.ladder.summarise` of
    ``ladder.csv``; the summary table and the flights' table. ("", None) when the run has neither."""
    csv = run_dir / "ladder.csv"
    try:
        flights = pd.read_csv(csv) if csv.is_file() else None
        summary = load_ladder(run_dir) or (summarise(flights) if flights is not None and len(flights) else None)
        fig = ladder_figure(summary) if summary else None
    except (OSError, ValueError, KeyError, TypeError) as err:
        return (f'<section id="ladder"><h2>Model-sensitivity ladder</h2><p class="warn">ladder.csv / ladder.json: '
                f"not readable ({_e(type(err).__name__)}: {_e(err)})</p></section>"), None
    if summary is None and flights is None:
        return "", None
    parts = ['<section id="ladder"><h2>Model-sensitivity ladder</h2>']
    if summary:
        rows = pd.DataFrame([{"controller": c, "verdict": s.get("verdict"), "tau": s.get("tau"),
                              "tau_ci_low": (s.get("tau_ci") or [None, None])[0],
                              "tau_ci_high": (s.get("tau_ci") or [None, None])[1], "slope_m_per_n": s.get("slope_m_per_n"),
                              "flights": s.get("flights"), "crashed": s.get("crashed"), "why": s.get("why")}
                             for c, s in summary.items()])
        parts += ['<div id="ladder-plot" class="plot wide"></div>', frame_html(rows)]
    if flights is not None:
        parts.append(f"<details><summary>ladder.csv ({len(flights)} flights)</summary>{frame_html(flights)}</details>")
    return "".join(parts) + "</section>", fig


#: the Markdown tables ``report tables`` writes beside the main ones, shown as written
MORE_TABLES = ("aggregates", "ci-levels", "seed-spread")


def more_tables_html(run_dir: Path) -> str:
    """The aggregates, CI-level and seed-spread tables of ``run_dir/tables/*.md`` (as ``report tables``
    wrote them) as HTML; "" when there are none."""
    parts = [f"<details><summary>{_e(name)}</summary>{markdown_html(path.read_text())}</details>"
             for name in MORE_TABLES if (path := run_dir / "tables" / f"{name}.md").is_file()]
    return f'<section id="more"><h2>More tables (tables/*.md)</h2>{"".join(parts)}</section>' if parts else ""


def _sim_real_pairs(obj: Any) -> list[dict]:
    """Records (dicts) in ``obj`` that carry a numeric sim and real value (keys containing those words)."""
    out = []
    if isinstance(obj, dict):
        keys = {k.lower(): k for k in obj}
        sim = next((k for lk, k in keys.items() if "sim" in lk and isinstance(obj[k], (int, float))), None)
        real = next((k for lk, k in keys.items() if "real" in lk and isinstance(obj[k], (int, float))), None)
        if sim and real:
            out.append({"sim": obj[sim], "real": obj[real], "label": " ".join(
                str(v) for k, v in obj.items() if isinstance(v, str))})
        for v in obj.values():
            out += _sim_real_pairs(v)
    elif isinstance(obj, list):
        for v in obj:
            out += _sim_real_pairs(v)
    return out


def sim_to_real_section(run_dir: Path) -> tuple[str, dict | None]:
    """(HTML, figure) of ``run_dir/sim-to-real.json`` (:data:`ddbench.analysis.sim_to_real.JSON_NAME`): a
    sim-vs-real scatter of the records holding a sim and a real figure, and every top-level field; ("",
    None) when the file is absent."""
    import plotly.graph_objects as go

    path = run_dir / JSON_NAME
    if not path.is_file():
        return "", None
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        return (f'<section id="sim-to-real"><h2>Sim-to-real</h2><p class="warn">{_e(path.name)}: not readable '
                f"({_e(type(err).__name__)})</p></section>"), None
    pairs, fig = _sim_real_pairs(obj), None
    if pairs:
        lo = min(min(p["sim"], p["real"]) for p in pairs)
        hi = max(max(p["sim"], p["real"]) for p in pairs)
        fig = go.Figure([go.Scatter(x=[p["sim"] for p in pairs], y=[p["real"] for p in pairs], mode="markers",
                                    text=[p["label"] for p in pairs], name="conditions"),
                         go.Scatter(x=[lo, hi], y=[lo, hi], mode="lines", name="sim = real",
                                    line={"dash": "dash", "color": "gray"})])
        fig.update_layout(title="Sim-to-real", xaxis_title="simulation", yaxis_title="real", height=420)
        fig = fig.to_plotly_json()
    items = obj.items() if isinstance(obj, dict) else [("value", obj)]
    rows = "".join(f"<tr><th>{_e(k)}</th><td><pre>{_e(json.dumps(v, indent=1, default=str)[:4000])}</pre></td></tr>"
                   for k, v in items)
    plot = '<div id="s2r-plot" class="plot wide"></div>' if fig else ""
    return f'<section id="sim-to-real"><h2>Sim-to-real</h2>{plot}<table class="kv">{rows}</table></section>', fig


def _read_json(path: Path) -> Any:
    """The JSON in ``path``; None when it is absent or not JSON (provenance files are optional)."""
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError):
        return None


def provenance_html(run_dir: Path, records: pd.DataFrame, task: dict, sim: Any) -> str:
    """The run's provenance: revision, config, seeds, machine, backend, versions (from
    ``provenance.json``, ``task.json``, ``summary.json``, ``invocations.json`` and the records)."""
    prov = _read_json(run_dir / "provenance.json") or {}
    summ = _read_json(run_dir / "summary.json") or {}
    inv = _read_json(run_dir / "invocations.json") or []
    revs = sorted(records["git_revision"].dropna().astype(str).unique()) if "git_revision" in records else []
    seeds = {"task seed": task.get("seed", prov.get("seed")), "training seeds": task.get("train_seeds"),
             "trials per cell": task.get("trials"),
             "trial seeds": f"{records['seed'].nunique()} distinct (per cell and trial)" if "seed" in records else None}
    kv = {"revision": ", ".join(revs) or prov.get("git_revision"), "created": prov.get("created"),
          "executor": f"{prov.get('executor', summ.get('executor'))}, {prov.get('workers', summ.get('workers'))} workers",
          "wall time": f"{summ['wall_s']} s" if "wall_s" in summ else None,
          "invocations": len(inv) if isinstance(inv, list) else None, **seeds,
          "machine": prov.get("machine"), "backend": {"native": prov.get("native"), "sim": sim},
          "versions": prov.get("versions")}
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v if isinstance(v, (str, int, float)) else json.dumps(v, default=str))}"
                   f"</td></tr>" for k, v in kv.items() if v is not None)
    blobs = "".join(f"<details><summary>{_e(name)}</summary><pre>{_e(json.dumps(obj, indent=1, default=str))}</pre></details>"
                    for name, obj in (("task config (task.json)", task), ("provenance.json", prov),
                                      ("invocations.json", inv)) if obj)
    return f'<section id="provenance"><h2>Provenance</h2><table class="kv">{rows}</table>{blobs}</section>'


# ---- the page -------------------------------------------------------------------------------------
def _script_json(obj: Any) -> str:
    """Strict JSON safe inside a ``<script>`` element."""
    return _dumps(obj).replace("</", "<\\/")


def _flight_sim(run_dir: Path, stem: str) -> Any:
    """The simulator back-end a saved flight records (its ``sim`` metadata); None when unreadable."""
    try:
        return FlightLog.load(run_dir / "flights" / f"{stem}.parquet").meta.get("sim")
    except DataError:
        return None


def _plotly_js_packed() -> str:
    """plotly.js (``plotly.offline.get_plotlyjs()``), gzip-compressed and base64-encoded."""
    import plotly.offline

    return base64.b64encode(gzip.compress(plotly.offline.get_plotlyjs().encode(), 6, mtime=0)).decode("ascii")


def build_page(run_dir: str | Path, n_boot: int = 2000, seed: int = 0, max_bytes: int = MAX_BYTES) -> str:
    """The HTML text of the report of ``run_dir`` (tables with ``n_boot`` resamples and ``seed``, as
    ``report tables``), at most ``max_bytes`` long: flights are embedded while they fit. Raises
    DataError / UserError for a folder that is not a readable run."""
    run_dir = Path(run_dir)
    records, _, task = load_run(run_dir)
    tables = build_tables(run_dir, n_boot=n_boot, seed=seed)
    flights = stored_flights(run_dir)
    insensitive = insensitive_controllers(run_dir)          # as make_tables: the ladder's flags
    sections = [(f"table-{i}", t.name, table_html(t, table_verdicts(t, insensitive), flights, f"table-{i}"))
                for i, t in enumerate(tables)]
    ladder, ladder_fig = ladder_section(run_dir)
    s2r, s2r_fig = sim_to_real_section(run_dir)
    sections += [(sid, title, h) for sid, title, h in (("ladder", "ladder", ladder), ("sim-to-real", "sim-to-real", s2r),
                                                       ("more", "more tables", more_tables_html(run_dir))) if h]
    # every cell's first replicate (training seed 0, trial 0) before any second one, so that a cut
    # budget still covers the cells (a stable sort: cells keep their order within a replicate)
    wanted = sorted((s for f in flights.values() for s in f), key=flight_replicate)
    sim = _flight_sim(run_dir, wanted[0]) if wanted else None
    sections.append(("provenance", "provenance", provenance_html(run_dir, records, task, sim)))
    data = {"figures": {"ladder-plot": ladder_fig, "s2r-plot": s2r_fig}, "flights": {}, "stored": len(wanted)}
    plotly_js = _plotly_js_packed()
    budget = max_bytes - len(_page(run_dir, task, records, sections, data, plotly_js).encode()) - 1024
    data["flights"] = embed_flights(run_dir, wanted, budget)
    return _page(run_dir, task, records, sections, data, plotly_js)


def _page(run_dir: Path, task: dict, records: pd.DataFrame, sections: list[tuple[str, str, str]],
          data: dict, plotly_js: str) -> str:
    """The document: header with the run's counts and a link per section, the sections
    ``(id, link text, html)``, the drill-down panel, the embedded data, plotly.js and the page script."""
    name = task.get("name", run_dir.name)
    n_crash = int(records["crashed"].fillna(False).astype(bool).sum()) if "crashed" in records else 0
    n_fail = int((records["status"].astype(str) == "failed").sum())
    n_cells = records["cell_id"].nunique() if "cell_id" in records else "?"
    nav = "".join(f'<a href="#{sid}">{_e(title)}</a>' for sid, title, _ in sections)
    shown = f"{len(data['flights'])} of {data['stored']} stored flights embedded"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>ddbench report: {_e(name)}</title><style>{CSS}</style></head>
<body><header><h1>ddbench report: {_e(name)}</h1>
<p>{_e(task.get("description", ""))}</p>
<p class="meta">{len(records)} records, {n_cells} cells, {n_crash} crashed, {n_fail} failed; {shown} &middot;
run folder {_e(run_dir.name)}. Click a column header to sort; click a cell for its flight.</p>
<nav>{nav}</nav></header>
<main>{"".join(h for _, _, h in sections)}</main>
<aside id="drill" hidden><div class="bar"><h2 id="drill-title"></h2><select id="drill-pick" hidden></select>
<button id="drill-close" type="button" aria-label="close">×</button></div><p id="drill-info"></p>
<div class="grid"><div id="plot-3d" class="plot"></div><div id="plot-err" class="plot"></div>
<div id="plot-res" class="plot"></div><div id="plot-cmd" class="plot"></div></div></aside>
<script type="application/json" id="ddb-data">{_script_json(data)}</script>
<script type="application/gzip-base64" id="plotly-gz">{plotly_js}</script>
<script>{JS}</script></body></html>
"""


def write_html(run_dir: str | Path, out: str | Path | None = None, n_boot: int = 2000, seed: int = 0) -> Path:
    """Write the report of ``run_dir`` to ``out`` (default ``run_dir/report.html``) atomically (temp file
    + rename: a failed write leaves no file) and return its path. Raises UserError / DataError (one
    line) for a folder that is not a run, a run without records, or an output that cannot be written."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "report.html"
    if out.is_dir():
        raise UserError(f"-o {out}: is a folder, expected a file name")
    page = build_page(run_dir, n_boot=n_boot, seed=seed)
    try:
        with atomic_path(out) as tmp:
            tmp.write_text(page, encoding="utf-8")
    except OSError as err:
        raise UserError(f"-o {out}: cannot write the report ({err.strerror or type(err).__name__})") from None
    return out


CSS = """
body{font:14px/1.4 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d2330;background:#f6f7f9}
header{background:#1d2b45;color:#fff;padding:14px 24px}header h1{margin:0 0 4px;font-size:22px}
header p{margin:2px 0}header .meta{opacity:.8;font-size:12px}nav{margin-top:8px}
nav a{color:#cfe0ff;margin-right:14px;font-size:13px}main{padding:8px 24px 40px}
section{background:#fff;border:1px solid #dde1e8;border-radius:6px;padding:10px 16px;margin:14px 0;overflow-x:auto}
tbody th[scope=row]{position:sticky;left:0;background:#fff;z-index:1}
h2{font-size:16px;margin:6px 0 10px}table{border-collapse:collapse;font-size:13px}
th,td{border-bottom:1px solid #e4e7ec;padding:4px 9px;text-align:right;vertical-align:top}
th[scope=row],td:first-child{text-align:left}thead th{background:#eef1f6;position:sticky;top:0}
th.group{text-align:center;font-weight:600;color:#44506a}th.sort{cursor:pointer;user-select:none}
th.sort:hover{background:#dfe6f2}th[aria-sort=ascending]::after{content:" ▲"}
th[aria-sort=descending]::after{content:" ▼"}td.cell{cursor:pointer;white-space:nowrap}
td.cell:hover{background:#eef5ff}td.best b{color:#0b5d1e}td.crashed{box-shadow:inset 3px 0 #e08a00}
td.failed{box-shadow:inset 3px 0 #c62828}td.signif .flags{color:#5b2b8c}td.n1{color:#777}
.flags{display:block;font-size:11px;color:#667}.badge{font-size:11px;padding:0 4px;border-radius:3px}
.badge.ok{background:#d7f5dd;color:#0b5d1e}.badge.no{background:#fde2e1;color:#9b1c1c}.badge.none{background:#eee}
td.selected{outline:2px solid #2b6cd4}.notes{font-size:12px;color:#556;margin:8px 0 4px 18px;padding:0}
details.verdict summary{cursor:pointer;font-weight:600;margin:6px 0}.v-discriminates{color:#0b5d1e}
.v-does-not-discriminate{color:#9b1c1c}.kv th{text-align:left;width:160px}.kv td{text-align:left}
pre{margin:0;white-space:pre-wrap;font-size:12px;max-height:360px;overflow:auto}.warn{color:#9b1c1c}
#drill{position:fixed;left:0;right:0;bottom:0;height:60vh;background:#fff;border-top:3px solid #2b6cd4;
box-shadow:0 -4px 16px rgba(0,0,0,.15);padding:4px 18px;z-index:10;display:flex;flex-direction:column}
#drill[hidden]{display:none}
#drill .bar{display:flex;align-items:center;gap:12px}#drill h2{flex:1;margin:4px 0}
#drill-close{font-size:20px;border:0;background:none;cursor:pointer}#drill-info{margin:2px 0 6px;font-size:12px}
.grid{display:grid;grid-template-columns:1fr 1fr;grid-template-rows:1fr 1fr;gap:4px;flex:1;min-height:0}
.grid .plot{min-width:0;min-height:200px}.plot.wide{height:420px}body.drill-open main{padding-bottom:62vh}
.empty{padding:30px;color:#667;text-align:center;font-size:15px}
"""

JS = r"""
"use strict";
const DATA = JSON.parse(document.getElementById("ddb-data").textContent);
async function gunzip(b64) {
  const bytes = Uint8Array.from(atob(b64.trim()), c => c.charCodeAt(0));
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
  return await new Response(stream).text();
}
const plotlyReady = gunzip(document.getElementById("plotly-gz").textContent).then(src => {
  const s = document.createElement("script"); s.textContent = src; document.head.appendChild(s);
  return window.Plotly;
});
plotlyReady.then(P => {
  for (const [id, fig] of Object.entries(DATA.figures)) {
    if (fig && document.getElementById(id)) P.newPlot(id, fig.data, fig.layout, {responsive: true});
  }
  document.body.dataset.plotly = "ready";
}, err => {
  document.body.dataset.plotly = "failed";
  const note = document.createElement("p");
  note.className = "warn";
  note.textContent = "This browser cannot unpack the page's plots (it needs DecompressionStream): " + err;
  document.querySelector("header").appendChild(note);
});
function sortKey(td) {
  const v = td ? td.dataset.sort : undefined;
  if (v === undefined || v === "") return null;
  const f = Number(v);
  return Number.isNaN(f) ? v : f;
}
function compare(a, b, asc) {
  if (a === null && b === null) return 0;
  if (a === null) return 1;
  if (b === null) return -1;
  const na = typeof a === "number", nb = typeof b === "number";
  if (na !== nb) return (na ? -1 : 1);                    // numbers before text, whatever the direction
  const s = (typeof a === "number" && typeof b === "number") ? a - b : String(a).localeCompare(String(b));
  return asc ? s : -s;
}
function sortBy(table, i, th) {
  const asc = th.getAttribute("aria-sort") !== "ascending";
  for (const c of th.parentNode.cells) c.removeAttribute("aria-sort");
  th.setAttribute("aria-sort", asc ? "ascending" : "descending");
  const body = table.tBodies[0];
  const rows = Array.from(body.rows);
  rows.sort((x, y) => compare(sortKey(x.cells[i]), sortKey(y.cells[i]), asc));
  for (const r of rows) body.appendChild(r);
}
for (const table of document.querySelectorAll("table.sortable")) {
  const head = table.tHead.rows[table.tHead.rows.length - 1];
  Array.from(head.cells).forEach((th, i) => th.addEventListener("click", () => sortBy(table, i, th)));
}
const axes = ["x", "y", "z"], colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];
const lay = (title, xt, yt) => ({title: {text: title, font: {size: 13}}, margin: {l: 55, r: 10, t: 36, b: 40},
  xaxis: {title: {text: xt}}, yaxis: {title: {text: yt}}, legend: {font: {size: 10}}});
function aspect(f) {          // true x : y proportions; z at least a third of the larger, so that its error shows
  const span = i => { const v = f.ref[i].concat(f.p[i]).filter(x => x !== null);
                       return Math.max(1e-3, Math.max(...v) - Math.min(...v)); };
  const [sx, sy, sz] = [span(0), span(1), span(2)], m = Math.max(sx, sy, sz);
  return {x: sx / m, y: sy / m, z: Math.max(sz / m, 0.35)};
}
function figures(f) {
  const t = f.t, out = {};
  out["plot-3d"] = [[
    {type: "scatter3d", mode: "lines", name: "reference", x: f.ref[0], y: f.ref[1], z: f.ref[2],
     line: {color: "#222", dash: "dash", width: 3}},
    {type: "scatter3d", mode: "lines", name: "flown", x: f.p[0], y: f.p[1], z: f.p[2],
     line: {color: colors[0], width: 4}}],
    {title: {text: "path vs reference (m)", font: {size: 13}}, margin: {l: 0, r: 0, t: 36, b: 0},
     scene: {xaxis: {title: {text: "x"}}, yaxis: {title: {text: "y"}}, zaxis: {title: {text: "z"}},
             aspectmode: "manual", aspectratio: aspect(f)},
     legend: {font: {size: 10}}}];
  out["plot-err"] = [[{x: t, y: f.e, mode: "lines", name: "‖p − p_ref‖", line: {color: "#222"}}]
    .concat(axes.map((a, i) => ({x: t, y: f.p[i].map((v, k) => v - f.ref[i][k]), mode: "lines",
                                 name: "e_" + a, line: {width: 1, color: colors[i]}}))),
    lay("position error, RMS " + f.rms_e.toFixed(4) + " m", "t (s)", "m")];
  const res = [];
  if (f.H) axes.forEach((a, i) => res.push({x: t, y: f.H[i], mode: "lines", name: "H_" + a,
                                             line: {color: colors[i], width: 1.2}}));
  if (f.h_hat) axes.forEach((a, i) => res.push({x: t, y: f.h_hat[i], mode: "lines", name: "Ĥ_" + a,
                                                 line: {color: colors[i], dash: "dot", width: 1.6}}));
  const truth = f.H_source === "H_oracle" ? "true residual H = u − m̄p̈_true" : "residual H (estimated p̈)";
  out["plot-res"] = [res, lay(truth + (f.h_hat ? " (solid) vs predicted Ĥ (dotted)" : " (no model: no Ĥ)"),
                              "t (s)", "N")];
  const cmd = [];
  if (f.motors) Object.entries(f.motors).forEach(([k, v], i) => cmd.push({x: t, y: v, mode: "lines", name: k,
                                                                          line: {color: colors[i % 6]}}));
  else {
    cmd.push({x: t, y: f.T, mode: "lines", name: "T = ‖u‖", line: {color: "#222"}});
    if (f.u_cmd) axes.forEach((a, i) => cmd.push({x: t, y: f.u_cmd[i], mode: "lines", name: "u_cmd " + a,
                                                   line: {color: colors[i], width: 1}}));
  }
  out["plot-cmd"] = [cmd, lay(f.motors ? "motor commands" : "commands: thrust T and desired force u_cmd",
                              "t (s)", f.motors ? "" : "N")];
  return out;
}
const drill = document.getElementById("drill"), pick = document.getElementById("drill-pick");
const plotIds = ["plot-3d", "plot-err", "plot-res", "plot-cmd"];
async function showFlight(stem) {
  const P = await plotlyReady;
  const f = JSON.parse(await gunzip(DATA.flights[stem]));
  const m = f.meta;
  if (!f.p || !f.ref) {
    document.getElementById("plot-3d").innerHTML = '<div class="empty">the stored trace has no position</div>';
    return;
  }
  document.getElementById("drill-info").textContent = "flight " + stem + ": " + [m.method, m.trajectory,
    "payload " + m.payload + " kg", "wind " + m.wind, "seed " + m.seed, "trial " + m.trial]
    .concat(m.train_seed === undefined ? [] : ["training seed " + m.train_seed]).concat([
    m.crashed ? "crashed at " + m.crash_time + " s" : "completed", f.t.length + " points shown"]).join(", ");
  const figs = figures(f);
  for (const id of plotIds) {
    const el = document.getElementById(id);
    el.innerHTML = "";
    P.newPlot(el, figs[id][0], figs[id][1], {responsive: true, displaylogo: false});
  }
  drill.dataset.stem = stem;
}
function openDrill(td) {
  document.querySelectorAll("td.selected").forEach(x => x.classList.remove("selected"));
  td.classList.add("selected");
  drill.hidden = false;
  document.body.classList.add("drill-open");
  document.getElementById("drill-title").textContent = td.dataset.row + " — " + td.dataset.col;
  const stored = td.dataset.flights.split(" ").filter(Boolean);
  const stems = stored.filter(s => s in DATA.flights);
  pick.innerHTML = "";
  stems.forEach(s => pick.add(new Option(s, s)));
  pick.hidden = stems.length < 2;
  if (!stems.length) {
    for (const id of plotIds) { const el = document.getElementById(id); if (window.Plotly) Plotly.purge(el); el.innerHTML = ""; }
    document.getElementById(plotIds[0]).innerHTML = '<div class="empty">' + (stored.length
      ? "trace not embedded: the page's size budget was spent on other cells" : "no trace stored for this cell") + "</div>";
    document.getElementById("drill-info").textContent = "";
    drill.dataset.stem = "";
    return;
  }
  showFlight(stems[0]);
}
pick.addEventListener("change", () => showFlight(pick.value));
document.addEventListener("click", e => { const td = e.target.closest("td.cell"); if (td) openDrill(td); });
document.getElementById("drill-close").addEventListener("click", () => {
  drill.hidden = true;
  document.body.classList.remove("drill-open");
});
"""
