"""No function over 80 lines (issue 35 item 6), as a ratchet: the functions that were longer when the rule
came are listed in ``LONG_FUNCTIONS`` with their length then. The test fails on a function over the limit
that is not listed, on a listed one that grew, and on a listed one that is now short enough (take it off
the list): the list can only shrink. The check parses the sources (no import)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 80

#: "path:qualified name" -> its length (lines, decorators excluded) when the rule came (session 16)
LONG_FUNCTIONS: dict[str, int] = {}


def function_lengths(path: Path, rel: str) -> dict[str, int]:
    """``rel:qualified name`` -> lines of every function and method in ``path`` (nested ones included)."""
    out: dict[str, int] = {}

    def visit(node, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                out[f"{rel}:{name}"] = child.end_lineno - child.lineno + 1
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(ast.parse(path.read_text(), str(path)), "")
    return out


def _package_lengths() -> dict[str, int]:
    out: dict[str, int] = {}
    for folder in ("ddbench", "baselines"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            out.update(function_lengths(f, str(f.relative_to(ROOT))))
    return out


def test_no_new_function_over_the_limit_and_the_old_ones_only_shrink():
    lengths = _package_lengths()
    new = {k: v for k, v in lengths.items() if v > MAX_LINES and k not in LONG_FUNCTIONS}
    grew = {k: (lengths[k], v) for k, v in LONG_FUNCTIONS.items() if k in lengths and lengths[k] > v}
    done = [k for k, v in LONG_FUNCTIONS.items() if lengths.get(k, 0) <= MAX_LINES]
    assert not new, f"functions over {MAX_LINES} lines (split them along their seams): {new}"
    assert not grew, f"listed long functions grew (now, listed): {grew}"
    assert not done, f"now within {MAX_LINES} lines or gone: remove from LONG_FUNCTIONS: {done}"


def test_the_check_measures_nested_functions_and_methods(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("class A:\n    def m(self):\n        def inner():\n            pass\n        return 1\n")
    assert function_lengths(f, "m.py") == {"m.py:A.m": 4, "m.py:A.m.inner": 2}
