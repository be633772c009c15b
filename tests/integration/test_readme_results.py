"""The results index (results/README.md) and README's headline are generated from results/
(ddbench/report/readme.py): each must equal the generated text, every decimal figure in README and in the
index must occur in a file under results/ (the index itself not counted), and a claim
whose supporting figure is not in its file is refused."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from clirun import run_in_process

from ddbench.errors import DataError
from ddbench.report.readme import (
    BEGIN,
    END,
    HEADLINE_BEGIN,
    HEADLINE_END,
    INDEX_NAME,
    headline_section,
    load_claims,
    results_section,
    splice,
    write_readme,
)

ROOT = Path(__file__).resolve().parents[2]
INDEX = ROOT / "results" / INDEX_NAME
FIGURE = re.compile(r"(?<![\w.])\d+\.\d+(?![\w.])")


def _section(text: str, begin: str = BEGIN, end: str = END) -> str:
    return text.split(begin, 1)[1].split(end, 1)[0]


def test_the_results_index_and_readme_headline_are_the_generated_ones():
    assert _section(INDEX.read_text()).strip() == results_section(ROOT / "results").strip(), (
        "results/README.md's Results section differs from `ddbench report readme results`: rerun it")
    headline = _section((ROOT / "README.md").read_text(), HEADLINE_BEGIN, HEADLINE_END)
    assert headline.strip() == headline_section(ROOT / "results").strip(), (
        "README's headline differs from `ddbench report readme results`: rerun it")
    assert "verdict" in headline and "Oracle-AC" in headline


def test_readme_fits_on_a_screen():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


def _results_texts() -> str:
    return "\n".join(p.read_text(errors="replace") for p in (ROOT / "results").rglob("*")
                     if p.is_file() and p.suffix in (".md", ".json", ".csv", ".tex", ".toml") and p != INDEX)


@pytest.mark.parametrize("where", ["README.md", "results/README.md"])
def test_every_decimal_figure_is_in_a_results_file(where):
    """The hand-written notes as well as the generated parts: a figure typed by hand must be in a file."""
    text = (ROOT / where).read_text()
    figures = set(FIGURE.findall(text))
    assert figures, f"{where} quotes no figure"
    texts = _results_texts()
    missing = sorted(f for f in figures if f not in texts)
    assert not missing, f"figures in {where} with no file under results/: {missing[:10]}"


def test_a_refused_headline_writes_neither_file(tmp_path):
    res = tmp_path / "results"
    res.mkdir()
    (res / INDEX_NAME).write_text(f"# r\n{BEGIN}\nold\n{END}\n")
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{HEADLINE_BEGIN}\nold\n{HEADLINE_END}\n")
    with pytest.raises(DataError, match="paper-sim"):
        write_readme(res, readme)
    assert (res / INDEX_NAME).read_text() == f"# r\n{BEGIN}\nold\n{END}\n"
    assert readme.read_text() == f"# x\n{HEADLINE_BEGIN}\nold\n{HEADLINE_END}\n"


def _results(tmp_path: Path, claim_figure: str) -> Path:
    res = tmp_path / "results"
    (res / "abl").mkdir(parents=True)
    (res / "abl" / "t.md").write_text("| INDI-AC | 0.043 |\n")
    (res / "claims.toml").write_text(
        f'[[claim]]\ntext = "INDI-AC tracks as well."\nfile = "abl/t.md"\nfigure = "{claim_figure}"\n')
    return res


def test_a_supported_claim_is_cited_with_its_file(tmp_path):
    res = _results(tmp_path, "0.043")
    assert load_claims(res)[0]["file"] == "abl/t.md"
    assert "INDI-AC tracks as well. (`results/abl/t.md`: 0.043)" in results_section(res)


def test_a_claim_whose_figure_is_not_in_its_file_is_refused(tmp_path):
    res = _results(tmp_path, "0.031")
    with pytest.raises(DataError, match="does not occur"):
        load_claims(res)
    index = res / INDEX_NAME
    index.write_text(f"# x\n{BEGIN}\nold\n{END}\ntail\n")
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{HEADLINE_BEGIN}\nold\n{HEADLINE_END}\n")
    r = run_in_process("report", "readme", str(res), "--readme", str(readme))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "claim[0]" in r.stderr
    assert index.read_text() == f"# x\n{BEGIN}\nold\n{END}\ntail\n"      # nothing half-written


def test_splice_needs_both_markers_and_keeps_the_rest():
    assert splice(f"a\n{BEGIN}\nold\n{END}\nb\n", "new\n") == f"a\n{BEGIN}\nnew\n{END}\nb\n"
    with pytest.raises(DataError, match="expected one"):
        splice("no markers here", "x")


def test_a_table_too_wide_for_readme_is_pointed_to_not_copied():
    """A table with more than MAX_README_COLUMNS columns (one per cell of a large task) becomes a line
    naming its file; narrower tables and the text around them are kept as they are."""
    from ddbench.report.readme import MAX_README_COLUMNS, _narrow

    wide = "| m | " + " | ".join(f"c{i}" for i in range(MAX_README_COLUMNS)) + " |"
    text = "\n".join(["**title**", "", "| a | b |", "|---|---|", "| 1 | 2 |", "", "note", wide,
                      "|---|" + "---|" * MAX_README_COLUMNS, "after"])
    out = _narrow(text, "results/t/tables/x.md").splitlines()
    assert out[:7] == ["**title**", "", "| a | b |", "|---|---|", "| 1 | 2 |", "", "note"]
    assert out[7:] == [f"*(a table of {MAX_README_COLUMNS + 1} columns, one per cell: in `results/t/tables/x.md`)*",
                       "after"]


def test_a_verdict_table_with_a_row_per_cell_is_counted_not_copied():
    """A verdict table taller than MAX_README_ROWS (one row per cell of a large task) becomes one line
    that still says how many columns discriminate; a short one is copied whole."""
    from ddbench.report.readme import MAX_README_ROWS, _narrow

    head = ["| column | verdict | why |", "|---|---|---|"]
    rows = [f"| c{i} | **{'discriminates' if i < 2 else 'does not discriminate'}** | x |"
            for i in range(MAX_README_ROWS + 1)]
    out = _narrow("\n".join(["t", *head, *rows, "after"]), "results/t/tables/verdict.md").splitlines()
    n = MAX_README_ROWS + 1
    assert out == ["t", f"*(verdicts of {n} columns: {n - 2} does not discriminate, 2 discriminates; "
                        "one row per column in `results/t/tables/verdict.md`)*", "after"]
    short = "\n".join([*head, *rows[:MAX_README_ROWS]])
    assert _narrow(short, "x") == short
