"""``ddbench report tables RUN``: every table of a run folder written, with its verdicts, aggregates, CI
levels and seed spread: the one place that joins :mod:`ddbench.report.tables` (the tables) with
:mod:`~ddbench.report.verdict`, :mod:`~ddbench.report.aggregates`, :mod:`~ddbench.report.ci_levels` and
:mod:`~ddbench.report.seed_spread`, so that none of those imports another back."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ddbench.errors import UserError
from ddbench.eval.ladder import insensitive_controllers
from ddbench.io import write_json, write_text
from ddbench.report.aggregates import write_aggregates
from ddbench.report.ci_levels import write_ci_levels
from ddbench.report.seed_spread import write_seed_spread
from ddbench.report.tables import FORMATS, TableData, build_tables, load_run, render, varying_axes
from ddbench.report.verdict import render_verdicts_markdown, table_verdicts


def make_tables(run_dir: str | Path, fmt: str | Sequence[str] = "md", n_boot: int = 2000,
                seed: int = 0, tables: Sequence[TableData] | None = None) -> dict[str, str]:
    """Render every table of ``run_dir`` in ``fmt`` (md | latex | csv, or several of them: the tables,
    verdicts and aggregates are then computed once and rendered in each) and write each atomically to
    ``run_dir/tables/<name>.<md|tex|csv>``, plus the discrimination verdicts of every table
    (:mod:`ddbench.report.verdict`) as ``tables/verdict.md`` and ``tables/verdict.json``, and the
    aggregates over the cells (:mod:`ddbench.report.aggregates`: ``tables/aggregates.{md,json}``,
    ``figures/profile-*.png``), and for runs with training seeds ``tables/ci-levels.*`` and
    ``tables/seed-spread.*`` (:mod:`ddbench.report.seed_spread`). Returns ``{name: text}`` of the
    first format, with the verdict section under ``"verdict"`` and the aggregates under
    ``"aggregates"``. ``tables``: the run's :func:`build_tables` with the same ``n_boot`` and
    ``seed``, when the caller has them already."""

    # imported here: eval.ladder (experiment layer) sits below report; see docs/architecture.md

    fmts = [fmt] if isinstance(fmt, str) else list(fmt)
    if not fmts:
        raise UserError(f"report formats: expected one or more of {', '.join(FORMATS)}")
    for f in fmts:
        if f not in FORMATS:
            raise UserError(f"report format {f!r}: expected one of {', '.join(FORMATS)}")
    run_dir = Path(run_dir)
    out, sections, verdicts = {}, [], {}
    for t in build_tables(run_dir, n_boot=n_boot, seed=seed) if tables is None else tables:
        texts = {f: render(t, f) for f in fmts}
        for f, text in texts.items():
            write_text(run_dir / "tables" / f"{t.name}{FORMATS[f]}", text)
        out[t.name] = texts[fmts[0]]
        vs = table_verdicts(t, insensitive_controllers(run_dir))
        if vs:
            verdicts[t.name] = [v.to_dict() for v in vs]
            sections.append(render_verdicts_markdown(t, vs))
    if sections:
        text = "\n".join(sections)
        write_text(run_dir / "tables" / "verdict.md", text)
        write_json(run_dir / "tables" / "verdict.json", verdicts)
        out["verdict"] = text
    records, _, task = load_run(run_dir)
    paths = write_aggregates(run_dir, records, task, n_boot=n_boot, seed=seed)
    out["aggregates"] = paths["aggregates.md"].read_text()

    cl = write_ci_levels(run_dir, records, varying_axes(records) or ["trajectory"], task.get("name", run_dir.name),
                         n_boot=n_boot, seed=seed)
    if cl:
        out["ci-levels"] = cl["ci-levels.md"].read_text()

    ss = write_seed_spread(run_dir, records, varying_axes(records) or ["trajectory"], task.get("name", run_dir.name))
    if ss:
        out["seed-spread"] = ss["seed-spread.md"].read_text()
    return out
