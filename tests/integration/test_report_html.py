"""``ddbench report html``: one self-contained page from the same tables as the Markdown, opened in a
real browser (headless Debian Chromium driven by Playwright): it loads without console errors, a
header click re-sorts the rows, a cell click draws its flight; bad input is a one-line exit 2."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
from clirun import run_in_process

from ddbench.errors import DataError, UserError
from ddbench.eval.matrix import run_matrix
from ddbench.io import atomic_path
from ddbench.report.html import MAX_BYTES, build_page, write_html
from ddbench.report.tables import build_tables, format_cells

#: a run the test flies in ~15 s: a 6 s spiral under a breeze with two payloads, PID and three reference rows
#: (no learned model, so nothing slow to train), two trials, the first trial's flight saved per cell
TASK = """
name = "tiny-html"
description = "HTML report test: a spiral under a breeze, two payloads"
table = "generic"
reference_method = "Ridge-AC"
trials = 2
seed = 1
save_flights = 1
[training]
collect = "quick-train"
horizon = 4
[models.nominal]
[models.ridge]
[models.oracle]
[methods]
"PID" = { controller = "pid" }
"Nominal-AC" = { controller = "ac", model = "nominal" }
"Ridge-AC" = { controller = "ac", model = "ridge" }
"Oracle-AC" = { controller = "ac", model = "oracle" }
[[matrix]]
trajectories = ["spiral-xy"]
speeds = [1.0]
payloads = [0.0, 0.3]
winds = ["breeze"]
"""
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-gpu", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "img" / "report.png"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A real task-matrix run folder (records, flights, provenance) of :data:`TASK`."""
    d = tmp_path_factory.mktemp("html")
    (d / "task.toml").write_text(TASK)
    out = d / "run"
    run_matrix(str(d / "task.toml"), out, workers=1, cache=d / "cache")
    return out


def cli(*args: str) -> subprocess.CompletedProcess:
    return run_in_process("report", "html", *args)


def test_one_self_contained_file_from_the_markdown_tables(run, tmp_path):
    out = tmp_path / "r.html"
    t0 = time.perf_counter()
    r = cli(str(run), "-o", str(out), "--json")
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["out"] == str(out) and wall < 20
    page = out.read_text()
    assert len(page.encode()) <= MAX_BYTES
    # nothing is fetched: no external script, stylesheet or image
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=", page)
    assert page.count('id="plotly-gz"') == 1
    # every table of `report tables`, every cell with the Markdown's text (one formatting, one computation)
    for t in build_tables(run):
        assert f'data-name="{t.name}"' in page
        for (row, key), (main, flags) in format_cells(t).items():
            assert html.escape(main) in page and all(html.escape(f) in page for f in flags), (t.name, row, key)
    assert "Can this task tell models apart?" in page and "provenance" in page
    data = json.loads(re.search(r'<script type="application/json" id="ddb-data">(.*?)</script>', page, re.DOTALL)[1])
    assert len(data["flights"]) == data["stored"] == len(list((run / "flights").glob("*.parquet"))) == 8


def test_default_output_is_beside_the_records_and_writes_nothing_else(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    before = sorted(p.relative_to(copy) for p in copy.rglob("*"))
    path = write_html(copy)
    assert path == copy / "report.html"
    assert sorted(p.relative_to(copy) for p in copy.rglob("*")) == sorted([*before, Path("report.html")])


def test_ladder_and_sim_to_real_render_when_present_and_are_skipped_when_not(run, tmp_path):
    page = build_page(run, n_boot=200)
    assert 'id="ladder"' not in page and 'id="sim-to-real"' not in page
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    rungs = [("oracle", 0.0, 0.05), ("noise 0.2 N", 0.2, 0.08), ("zero", 9.0, 0.6)]
    pd.DataFrame([{"controller": "ac", "rung": rung, "trajectory": "hover", "trial": k, "truth_rmse_n": x + k / 100,
                   "rmse_m": y + k / 1000, "crashed": False} for rung, x, y in rungs for k in range(3)]
                 ).to_csv(copy / "ladder.csv", index=False)
    (copy / "sim-to-real.json").write_text(json.dumps({"kendall_tau": 0.8, "conditions": [
        {"condition": "hover", "sim_rmse_m": 0.05, "real_rmse_m": 0.07},
        {"condition": "complex-a", "sim_rmse_m": 0.09, "real_rmse_m": 0.12}]}))
    page = build_page(copy, n_boot=200)
    data = json.loads(re.search(r'id="ddb-data">(.*?)</script>', page, re.DOTALL)[1])
    assert 'id="ladder"' in page and 'id="sim-to-real"' in page and "kendall_tau" in page
    assert data["figures"]["ladder-plot"]["data"][0]["x"] and len(data["figures"]["s2r-plot"]["data"][0]["x"]) == 2


def test_the_size_cap_bounds_the_page_by_leaving_flights_out(run):
    full = build_page(run, n_boot=200)
    cap = len(full.encode()) - 30_000                # room for fewer than the 8 flights
    page = build_page(run, n_boot=200, max_bytes=cap)
    data = json.loads(re.search(r'id="ddb-data">(.*?)</script>', page, re.DOTALL)[1])
    assert len(page.encode()) <= cap and 0 < len(data["flights"]) < data["stored"] == 8
    assert "trace not embedded" in page          # what the drill-down says for the others


def test_a_run_without_flights_says_so_per_cell(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("flights"))
    page = build_page(copy, n_boot=200)
    assert 'data-flights=""' in page and 'data-flights="PID-' not in page
    assert "no trace stored for this cell" in page


@pytest.mark.parametrize("case", ["not-a-run", "missing", "no-records", "empty-records"])
def test_bad_runs_are_one_line_exit_2_and_write_nothing(run, tmp_path, case):
    d = tmp_path / "d"
    if case != "missing":
        d.mkdir()
    if case == "no-records":                     # a matrix killed before its first cell finished
        (d / "records").mkdir()
        shutil.copy(run / "task.json", d / "task.json")
    if case == "empty-records":
        pd.read_parquet(run / "records.parquet").iloc[:0].to_parquet(d / "records.parquet")
    out = tmp_path / "o" / "r.html"
    r = cli(str(d), "-o", str(out))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(d) in r.stderr
    assert not out.exists() and (not out.parent.exists() or not any(out.parent.iterdir()))
    with pytest.raises(UserError):               # DataError is a UserError
        write_html(d, out)


@pytest.mark.parametrize("where", ["file-in-the-way", "folder", "proc"])
def test_an_unwritable_output_is_one_line_exit_2_without_a_half_written_file(run, tmp_path, where):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    out = {"file-in-the-way": blocker / "r.html", "folder": tmp_path, "proc": Path("/proc/ddbench-report.html")}[where]
    if where == "proc" and not Path("/proc/self").exists():
        pytest.skip("no /proc on this system")
    before = sorted(tmp_path.rglob("*"))
    r = cli(str(run), "-o", str(out))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1 and str(out) in r.stderr
    assert sorted(tmp_path.rglob("*")) == before
    assert blocker.read_text() == "x" and not Path("/proc/ddbench-report.html").exists()


def test_data_error_names_the_file(tmp_path):
    (tmp_path / "records.parquet").write_text("not parquet")
    with pytest.raises(DataError, match="records.parquet"):
        build_page(tmp_path)


# ---- in a real browser --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    """Headless Debian Chromium under Playwright (no browser download: the system's binary)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed (pip install -e '.[dev]')")
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no {CHROMIUM}: install Debian's chromium (`apt-get install -y chromium`; "
                    "`make setup` does it when run as root)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def _open(browser, path: Path):
    page = browser.new_page(viewport={"width": 1360, "height": 1000})
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
    page.goto(path.as_uri())
    page.wait_for_function("document.body.dataset.plotly === 'ready'", timeout=60_000)
    return page, problems


def _column(page, i: int) -> list:
    return page.evaluate(f"""Array.from(document.querySelector("table.sortable").tBodies[0].rows)
        .map(r => [r.cells[0].textContent, Number(r.cells[{i}].dataset.sort)])""")


def test_in_a_browser_sort_drill_down_and_screenshot(run, tmp_path, browser):
    path = write_html(run, tmp_path / "report.html")
    page, problems = _open(browser, path)
    before = _column(page, 1)
    header = page.locator("table.sortable").first.locator("thead tr").last.locator("th").nth(1)
    header.click()
    asc = _column(page, 1)
    assert [v for _, v in asc] == sorted(v for _, v in before)
    assert [m for m, _ in asc] != [m for m, _ in before]         # the reference row order was not sorted
    header.click()
    assert [v for _, v in _column(page, 1)] == sorted((v for _, v in before), reverse=True)
    header.click()                                                # ascending again for the screenshot

    page.locator("table.sortable").first.locator("tbody tr", has_text="Ridge-AC").locator("td.cell").first.click()
    page.wait_for_function("['plot-3d', 'plot-err', 'plot-res', 'plot-cmd'].every(id => "
                           "(document.getElementById(id).data || []).length > 0)", timeout=30_000)
    traces = page.evaluate("['plot-3d', 'plot-err', 'plot-res', 'plot-cmd'].map(id => "
                           "document.getElementById(id).data.length)")
    assert traces[0] == 2 and traces[1] == 4 and traces[2] == 6 and traces[3] >= 2   # Ĥ drawn beside H
    assert page.locator("#plot-err .main-svg .scatterlayer .trace").count() == 4
    assert "Ridge-AC" in page.locator("#drill-title").text_content()
    page.wait_for_timeout(500)
    with atomic_path(SCREENSHOT) as tmp:                          # the README's picture, never half-written
        page.screenshot(path=str(tmp), type="png")
    assert SCREENSHOT.stat().st_size > 20_000
    assert problems == []
    page.close()


def test_in_a_browser_a_cell_without_a_trace_says_so(run, tmp_path, browser):
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("flights"))
    page, problems = _open(browser, write_html(copy, tmp_path / "old.html"))
    page.locator("td.cell").first.click()
    assert page.locator("#drill").is_visible()
    assert page.locator("#plot-3d").text_content() == "no trace stored for this cell"
    assert problems == []
    page.close()
